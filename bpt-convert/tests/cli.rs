//! The CLI as a user meets it: errors name the tensor, exit code 1, no
//! partial output; warnings for unused tensors; describe's JSON lines.

mod common;
use common::root;
use safetensors::tensor::{Dtype, TensorView};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bpt-convert"))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bpt-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The small fixture's tensors as `(dtype, shape, bytes)`.
fn small_tensors() -> BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(root().join("tests/fixtures/ckpt/small.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(n, v)| (n, (v.dtype(), v.shape().to_vec(), v.data().to_vec())))
        .collect()
}

fn write_ckpt(path: &Path, t: &BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>) {
    let views: Vec<(String, TensorView<'_>)> = t
        .iter()
        .map(|(n, (d, s, b))| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let data = safetensors::serialize(views, None).unwrap();
    std::fs::write(path, data).unwrap();
}

const SMALL: [&str; 8] = [
    "--s1-points",
    "64",
    "--s1-k",
    "8",
    "--s2-points",
    "32",
    "--s2-k",
    "8",
];

/// Converts `ckpt`; returns (exit code, stderr) and checks no output is left on failure.
fn convert(dir: &Path, ckpt: &Path) -> (i32, String) {
    let out = dir.join("out.bpt");
    let _ = std::fs::remove_file(&out);
    let o = bin()
        .arg("convert")
        .arg(ckpt)
        .arg("-o")
        .arg(&out)
        .args(SMALL)
        .output()
        .unwrap();
    let code = o.status.code().expect("exited by signal");
    if code != 0 {
        assert!(!out.exists(), "a failed conversion left {}", out.display());
        let leftovers: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains("tmp"))
            .collect();
        assert!(leftovers.is_empty(), "temporary files left behind");
    }
    (code, String::from_utf8_lossy(&o.stderr).into_owned())
}

fn expect_error(
    case: &str,
    mutate: impl FnOnce(&mut BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>),
    needle: &str,
) {
    let dir = tmpdir(case);
    let mut t = small_tensors();
    mutate(&mut t);
    let ck = dir.join("ck.safetensors");
    write_ckpt(&ck, &t);
    let (code, err) = convert(&dir, &ck);
    assert_eq!(code, 1, "{case}: exit code, stderr: {err}");
    assert!(
        err.contains(needle),
        "{case}: stderr does not name `{needle}`: {err}"
    );
    assert_eq!(
        err.trim().lines().count(),
        1,
        "{case}: message is not one line: {err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_tensor_is_named() {
    expect_error(
        "missing",
        |t| drop(t.remove("pt_last.sa1.v_conv.bias")),
        "pt_last.sa1.v_conv.bias",
    );
}

#[test]
fn misshaped_tensor_is_named() {
    expect_error(
        "shape",
        |t| {
            let e = t.get_mut("gather_local_0.conv2.weight").unwrap();
            e.1 = vec![e.1[0], e.1[1] - 1];
            e.2.truncate(e.1.iter().product::<usize>() * 4);
        },
        "gather_local_0.conv2.weight",
    );
}

#[test]
fn k_conv_differing_from_q_conv_is_an_error() {
    expect_error(
        "kq",
        |t| {
            let e = t.get_mut("pt_last.sa2.k_conv.weight").unwrap();
            e.2[0] ^= 0x40;
        },
        "pt_last.sa2.k_conv.weight",
    );
}

#[test]
fn nan_weight_is_named() {
    expect_error(
        "nan",
        |t| {
            let e = t.get_mut("conv_fuse.0.weight").unwrap();
            e.2[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
        },
        "conv_fuse.0.weight",
    );
}

#[test]
fn wrong_dtype_is_named() {
    expect_error(
        "dtype",
        |t| {
            let e = t.get_mut("bn1.weight").unwrap();
            e.0 = Dtype::I32;
        },
        "bn1.weight",
    );
}

#[test]
fn truncated_and_garbage_files_fail_cleanly() {
    let dir = tmpdir("trunc");
    let bytes = std::fs::read(root().join("tests/fixtures/ckpt/small.safetensors")).unwrap();
    let ck = dir.join("ck.safetensors");
    for cut in [0, 4, 8, 100, bytes.len() / 2, bytes.len() - 1] {
        std::fs::write(&ck, &bytes[..cut]).unwrap();
        let (code, err) = convert(&dir, &ck);
        assert_eq!(code, 1, "cut at {cut}: {err}");
    }
    std::fs::write(&ck, b"\xff\xff\xff\xff\xff\xff\xff\x7f{").unwrap();
    assert_eq!(convert(&dir, &ck).0, 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn unused_tensors_are_warned_and_output_replaced_atomically() {
    let dir = tmpdir("ok");
    let out = dir.join("out.bpt");
    std::fs::write(&out, b"old").unwrap();
    let ck = root().join("tests/fixtures/ckpt/small.safetensors");
    let o = bin()
        .arg("convert")
        .arg(&ck)
        .arg("-o")
        .arg(&out)
        .args(SMALL)
        .output()
        .unwrap();
    assert!(o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("warning") && err.contains("linear1.weight"),
        "{err}"
    );
    assert!(bpt_rt::Model::from_bytes(
        bpt_convert::blobfile::AlignedBytes::read(&out)
            .unwrap()
            .bytes()
    )
    .is_ok());

    // describe --json: one line per cloud with the path as given.
    let cloud = "tests/fixtures/clouds/small_uniform_256.npy";
    let o = bin()
        .current_dir(root())
        .arg("describe")
        .arg(&out)
        .arg(cloud)
        .arg(cloud)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2);
    let v: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
    assert_eq!(v["cloud"], cloud);
    assert_eq!(v["descriptor"].as_array().unwrap().len(), 80);

    // A cloud with too few points, a missing file: exit 1 with a message.
    let o = bin()
        .current_dir(root())
        .arg("describe")
        .arg(&out)
        .arg("tests/fixtures/clouds/nope.npy")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let short = dir.join("short.npy");
    bpt_convert::cloud::write_npy(&short, &[[0.0, 0.0, 0.0]; 10]).unwrap();
    let o = bin()
        .arg("describe")
        .arg(&out)
        .arg(&short)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("needs at least 64"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn folding_overflow_is_named() {
    // Found by the checkpoint fuzzer: a tiny BatchNorm variance folds to inf.
    let dir = tmpdir("fold");
    let ck =
        root().join("fuzz/artifacts-found/checkpoint_convert-fp-fold-overflow-min.safetensors");
    let out = dir.join("out.bpt");
    let o = bin()
        .arg("convert")
        .arg(&ck)
        .arg("-o")
        .arg(&out)
        .args(["--precision", "fp"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("pt_last.sa1.trans_conv.weight") && err.contains("does not fit f32"),
        "{err}"
    );
    assert!(!out.exists());
    let ck = root().join("fuzz/artifacts-found/checkpoint_convert-f16-overflow-min.safetensors");
    let o = bin()
        .arg("convert")
        .arg(&ck)
        .arg("-o")
        .arg(&out)
        .args(["--real-weights", "f16"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("does not fit f16"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `convert --attn-threshold` reaches the blob, and `report` shows both
/// the default and the given attention threshold.
#[test]
fn attention_threshold_option_reaches_the_report() {
    let dir = tmpdir("attn");
    let ck = root().join("tests/fixtures/ckpt/small.safetensors");
    for (extra, want) in [(None, 0.5), (Some("0.1"), 0.1)] {
        let out = dir.join("out.bpt");
        let mut cmd = bin();
        cmd.arg("convert").arg(&ck).arg("-o").arg(&out).args(SMALL);
        if let Some(t) = extra {
            cmd.args(["--attn-threshold", t]);
        }
        assert!(cmd.output().unwrap().status.success());
        let o = bin()
            .arg("report")
            .arg(&out)
            .args(["--points", "256", "--json"])
            .output()
            .unwrap();
        assert!(o.status.success());
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(
            v["config"]["attention_threshold"].as_f64(),
            Some(want),
            "{extra:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `bpt-convert report X | head` must not panic when `head` has gone: the
/// pipe's read end is closed before the command starts, so every write to
/// its stdout fails with `BrokenPipe`; it ends quietly with status 0.
#[test]
fn closed_stdout_ends_quietly() {
    let dir = tmpdir("pipe");
    let ck = root().join("tests/fixtures/ckpt/small.safetensors");
    let blob = dir.join("small.bpt");
    let o = bin()
        .arg("convert")
        .arg(&ck)
        .arg("-o")
        .arg(&blob)
        .args(SMALL)
        .output()
        .unwrap();
    assert!(o.status.success());
    for json in [false, true] {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let mut cmd = bin();
        cmd.arg("report").arg(&blob).args(["--points", "256"]);
        if json {
            cmd.arg("--json");
        }
        let o = cmd
            .stdout(writer)
            .stderr(std::process::Stdio::piped())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!err.contains("panicked"), "json {json}: {err}");
        assert_eq!(o.status.code(), Some(0), "json {json}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
