//! Shared helpers of the converter's integration tests.
#![allow(dead_code)]

use bpt_convert::blobfile::AlignedBytes;
use bpt_convert::checkpoint::Checkpoint;
use bpt_convert::convert::{convert, Options};
use bpt_core::Precision;
use std::path::PathBuf;
use std::process::{Command, Output};

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The `bpt-convert` executable.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bpt-convert"))
}

/// Runs `cmd`, asserting that it succeeds (the failure shows its stderr).
pub fn run_ok(cmd: &mut Command) -> Output {
    let o = cmd.output().expect("run bpt-convert");
    assert!(
        o.status.success(),
        "command failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// Runs `cmd`, asserting that it exits with code 1; returns its stderr.
pub fn run_err(cmd: &mut Command) -> String {
    let o = cmd.output().expect("run bpt-convert");
    assert_eq!(o.status.code(), Some(1), "expected exit 1");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Options of the small fixture configuration.
pub fn small_opts(precision: Precision) -> Options {
    Options {
        precision,
        s1_points: 64,
        s1_k: 8,
        s2_points: 32,
        s2_k: 8,
        ..Options::default()
    }
}

/// Options of the default configuration.
pub fn default_opts(precision: Precision) -> Options {
    Options {
        precision,
        ..Options::default()
    }
}

/// Three (checkpoint, options, cloud) cases covering the small binary, the
/// small fp and the default binary model, for tests that compare two ways
/// of computing the same descriptor.
pub fn three_models() -> [(&'static str, Options, &'static str); 3] {
    [
        (
            "small.safetensors",
            small_opts(Precision::Binary),
            "tests/fixtures/clouds/small_dupes_256.npy",
        ),
        (
            "small.safetensors",
            small_opts(Precision::Fp),
            "tests/fixtures/clouds/small_scene_256.npy",
        ),
        (
            "default.safetensors",
            default_opts(Precision::Binary),
            "tests/fixtures/clouds/blobs_5000.npy",
        ),
    ]
}

/// Converts a fixture checkpoint in memory.
pub fn blob(ckpt: &str, opts: &Options) -> AlignedBytes {
    let ck = Checkpoint::load(&root().join("tests/fixtures/ckpt").join(ckpt))
        .expect("fixture checkpoint");
    AlignedBytes::new(&convert(&ck, opts).expect("conversion").blob)
}

/// Reads a fixture cloud.
pub fn cloud(rel: &str) -> Vec<[f32; 3]> {
    bpt_convert::cloud::read_cloud(&root().join(rel), bpt_convert::cloud::CloudFormat::Auto)
        .expect("fixture cloud")
}

/// Relative L2 error of `a` against `b`.
pub fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den.max(1e-30)).sqrt()
}

/// Runs the runtime on `points`.
pub fn describe(model: &bpt_rt::Model<'_>, points: &[[f32; 3]]) -> Vec<f32> {
    let mut arena = vec![0u8; model.arena_bytes(points.len())];
    let mut out = vec![0f32; model.d_out()];
    model
        .describe(points, &mut arena, &mut out)
        .expect("describe");
    out
}

/// The `"descriptor"` of one `describe --json` line, as f32 (exact: the
/// CLI prints each f32's shortest round-trip form).
pub fn json_descriptor(v: &serde_json::Value) -> Vec<f32> {
    v["descriptor"]
        .as_array()
        .expect("descriptor array")
        .iter()
        .map(|x| x.as_f64().expect("descriptor value") as f32)
        .collect()
}

/// Golden descriptors `(cloud path, descriptor)` of a `.jsonl` fixture.
pub fn golden(name: &str) -> Vec<(String, Vec<f32>)> {
    let text = std::fs::read_to_string(root().join("tests/fixtures/golden").join(name))
        .expect("golden file");
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("json");
            (
                v["cloud"].as_str().unwrap().to_string(),
                json_descriptor(&v),
            )
        })
        .collect()
}
