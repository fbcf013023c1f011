//! Determinism record: the exact f32 bit patterns of the descriptors of the
//! fixture models (small and default checkpoints, binary and fp) on the
//! fixture clouds, compared with the values committed in
//! `tests/fixtures/determinism.json`.
//!
//! **Bound: 0 ulp.** Every descriptor value must have the same bit pattern
//! on every kernel path: scalar (`--features bpt-core/force-scalar`), x86_64
//! POPCNT / AVX2, aarch64 NEON (run under qemu-aarch64 with
//! `--target aarch64-unknown-linux-gnu`) and Cortex-M. The claim behind it:
//! binary dot products are integers, identical everywhere; every f32 kernel
//! computes `bias + x[0]*w[0] + x[1]*w[1] + ...` in ascending input order
//! with one rounding per multiply and per add (no FMA, SIMD lanes across
//! outputs, never across the sum), and `libm`'s `expf` is used on every
//! target; so the floats, and the bits binarized from them, are identical.
//! The record also holds the CRC-32 of each converted blob, so a change in
//! the converter is told apart from a change in the runtime.
//!
//! The record was generated on x86_64 (AVX2). To rewrite it after an
//! intended change of the numerics: `BPT_BLESS=1 cargo test -p bpt-convert
//! --test determinism` (and say why in the commit).
//!
//! Under qemu the default models take minutes (about 8 on this machine);
//! `BPT_DETERMINISM_MODELS=small.binary,small.fp` restricts the check to
//! the models named (`small.binary`, `small.fp`, `default.binary`,
//! `default.fp`, and the binary ones with f16 / i8 real layers,
//! `small.binary.f16`, `small.binary.i8`, `default.binary.f16`,
//! `default.binary.i8`).

mod common;

use bpt_convert::convert::Options;
use bpt_core::{Precision, RealDtype};
use common::*;
use serde_json::{json, Map, Value};

const RECORD: &str = "tests/fixtures/determinism.json";

const SMALL_CLOUDS: [&str; 5] = [
    "tests/fixtures/clouds/small_uniform_256.npy",
    "tests/fixtures/clouds/small_scene_256.npy",
    "tests/fixtures/clouds/small_sphere_256.npy",
    "tests/fixtures/clouds/small_dupes_256.npy",
    "tests/fixtures/clouds/small_exact_64.npy",
];
const DEFAULT_CLOUDS: [&str; 3] = [
    "tests/fixtures/clouds/uniform_4096.npy",
    "tests/fixtures/clouds/scene_4096.npy",
    "tests/fixtures/clouds/blobs_5000.npy",
];

/// FNV-1a (64 bit) over the little-endian bytes of the f32 bit patterns.
fn fnv1a(values: &[f32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in values.iter().flat_map(|v| v.to_bits().to_le_bytes()) {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn hex_bits(values: &[f32]) -> String {
    values
        .iter()
        .map(|v| format!("{:08x}", v.to_bits()))
        .collect()
}

fn parse_bits(s: &str) -> Vec<u32> {
    (0..s.len() / 8)
        .map(|i| u32::from_str_radix(&s[8 * i..8 * i + 8], 16).expect("hex"))
        .collect()
}

/// Distance in units in the last place between two finite f32 (as ordered integers).
fn ulps(a: u32, b: u32) -> u64 {
    let key = |x: u32| -> i64 {
        if x & 0x8000_0000 != 0 {
            -((x & 0x7FFF_FFFF) as i64)
        } else {
            x as i64
        }
    };
    (key(a) - key(b)).unsigned_abs()
}

/// Converts the model (its real layers stored as `real`) and describes its
/// clouds: the record of one model.
fn compute(ckpt: &str, precision: Precision, real: RealDtype, clouds: &[&str]) -> Value {
    let base = if ckpt.starts_with("small") {
        small_opts(precision)
    } else {
        default_opts(precision)
    };
    let opts = Options {
        real_dtype: real,
        ..base
    };
    let bytes = blob(ckpt, &opts);
    let model = bpt_rt::Model::from_bytes(bytes.bytes()).expect("fixture blob loads");
    let mut descriptors = Map::new();
    for c in clouds {
        let d = describe(&model, &cloud(c));
        descriptors.insert(
            (*c).to_string(),
            json!({ "fnv1a64": format!("{:016x}", fnv1a(&d)), "bits": hex_bits(&d) }),
        );
    }
    json!({
        "checkpoint": format!("tests/fixtures/ckpt/{ckpt}"),
        "precision": format!("{precision:?}").to_lowercase(),
        "blob_len": bytes.bytes().len(),
        "blob_crc32": format!("{:08x}", bpt_core::crc32::crc32(bytes.bytes())),
        "descriptors": descriptors,
    })
}

/// The recorded models: name, checkpoint, precision, storage of the real
/// layers (f16 / i8 since 2026-12-22: their widening differs per path),
/// clouds.
type RecordedModel = (
    &'static str,
    &'static str,
    Precision,
    RealDtype,
    &'static [&'static str],
);

fn models() -> [RecordedModel; 8] {
    use Precision::{Binary, Fp};
    use RealDtype::{F16, F32, I8};
    [
        (
            "small.binary",
            "small.safetensors",
            Binary,
            F32,
            &SMALL_CLOUDS,
        ),
        ("small.fp", "small.safetensors", Fp, F32, &SMALL_CLOUDS),
        (
            "default.binary",
            "default.safetensors",
            Binary,
            F32,
            &DEFAULT_CLOUDS,
        ),
        (
            "default.fp",
            "default.safetensors",
            Fp,
            F32,
            &DEFAULT_CLOUDS,
        ),
        (
            "small.binary.f16",
            "small.safetensors",
            Binary,
            F16,
            &SMALL_CLOUDS,
        ),
        (
            "small.binary.i8",
            "small.safetensors",
            Binary,
            I8,
            &SMALL_CLOUDS,
        ),
        (
            "default.binary.f16",
            "default.safetensors",
            Binary,
            F16,
            &DEFAULT_CLOUDS,
        ),
        (
            "default.binary.i8",
            "default.safetensors",
            Binary,
            I8,
            &DEFAULT_CLOUDS,
        ),
    ]
}

/// Compares one model's record with the committed one; returns the differences.
fn diff(name: &str, got: &Value, want: &Value) -> Vec<String> {
    let mut out = Vec::new();
    for key in ["blob_len", "blob_crc32"] {
        if got[key] != want[key] {
            out.push(format!(
                "{name}: {key} {} (recorded {}): the converter's output changed",
                got[key], want[key]
            ));
        }
    }
    let empty = Map::new();
    let want_d = want["descriptors"].as_object().unwrap_or(&empty);
    for (cloud, g) in got["descriptors"].as_object().unwrap_or(&empty) {
        let Some(w) = want_d.get(cloud) else {
            out.push(format!("{name} {cloud}: not in the record"));
            continue;
        };
        if g["fnv1a64"] == w["fnv1a64"] && g["bits"] == w["bits"] {
            continue;
        }
        let (gb, wb) = (
            parse_bits(g["bits"].as_str().unwrap_or("")),
            parse_bits(w["bits"].as_str().unwrap_or("")),
        );
        if gb.len() != wb.len() {
            out.push(format!(
                "{name} {cloud}: {} values, recorded {}",
                gb.len(),
                wb.len()
            ));
            continue;
        }
        let differing: Vec<usize> = (0..gb.len()).filter(|&i| gb[i] != wb[i]).collect();
        let max_ulp = differing
            .iter()
            .map(|&i| ulps(gb[i], wb[i]))
            .max()
            .unwrap_or(0);
        let first = differing.first().copied().unwrap_or(0);
        out.push(format!(
            "{name} {cloud}: {} of {} values differ, up to {max_ulp} ulp (first: [{first}] = {} , recorded {})",
            differing.len(),
            gb.len(),
            f32::from_bits(gb[first]),
            f32::from_bits(wb[first]),
        ));
    }
    out
}

#[test]
fn descriptors_are_bit_identical_to_the_record() {
    let path = root().join(RECORD);
    let bless = std::env::var("BPT_BLESS").is_ok_and(|v| v == "1");
    let kernels = bpt_core::kernels::active().path.name();
    let target = format!("{}-{}", std::env::consts::ARCH, std::env::consts::OS);
    let only = std::env::var("BPT_DETERMINISM_MODELS").ok();
    let wanted = |name: &str| {
        only.as_deref()
            .is_none_or(|o| o.split(',').any(|n| n.trim() == name))
    };
    let mut all = Map::new();
    for (name, ckpt, precision, real, clouds) in models() {
        if bless || wanted(name) {
            all.insert(name.to_string(), compute(ckpt, precision, real, clouds));
        }
    }
    assert!(
        !all.is_empty(),
        "BPT_DETERMINISM_MODELS={only:?} names no model"
    );
    if bless {
        let record = json!({
            "about": "Exact f32 bit patterns of the fixture descriptors (bpt-convert/tests/determinism.rs). \
                      Bound: 0 ulp on every kernel path. Rewrite only for an intended change of the numerics: \
                      BPT_BLESS=1 cargo test -p bpt-convert --test determinism",
            "generated_on": format!("{target}, kernel path {kernels}"),
            "models": all,
        });
        let text = serde_json::to_string_pretty(&record).unwrap() + "\n";
        std::fs::write(&path, text).expect("writing the record");
        eprintln!(
            "determinism: wrote {} ({target}, kernel path {kernels})",
            path.display()
        );
        return;
    }
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (generate it with BPT_BLESS=1)", path.display()));
    let record: Value = serde_json::from_str(&text).expect("record is JSON");
    let mut problems = Vec::new();
    let mut checked = 0;
    for (name, got) in &all {
        match record["models"].get(name) {
            Some(want) => problems.extend(diff(name, got, want)),
            None => problems.push(format!("{name}: not in the record")),
        }
        checked += got["descriptors"].as_object().map_or(0, |m| m.len());
    }
    eprintln!(
        "determinism: {target}, kernel path {kernels}: {checked} descriptors compared with {} (recorded on {})",
        RECORD, record["generated_on"]
    );
    assert!(
        problems.is_empty(),
        "descriptors differ from the record (bound: 0 ulp), on {target} with kernel path {kernels}:\n{}",
        problems.join("\n")
    );
}
