//! The runtime against golden descriptors from the independent NumPy
//! reference of the model contract (`models/reference.py`, fixtures made by
//! `models/make_fixtures.py`), and against the Rust float reference.

mod common;
use bpt_convert::reference;
use bpt_core::Precision;
use common::*;

/// The acceptance bound is 1e-3; the implementations agree far better.
const GOLDEN_TOL: f64 = 1e-4;
/// Runtime against the Rust float reference of the same blob.
const REFERENCE_TOL: f64 = 1e-5;

fn check(ckpt: &str, golden_file: &str, opts: bpt_convert::convert::Options) {
    let bytes = blob(ckpt, &opts);
    let model = bpt_rt::Model::from_bytes(bytes.bytes()).unwrap();
    let cases = golden(golden_file);
    assert!(!cases.is_empty());
    for (path, want) in cases {
        let points = cloud(&path);
        let got = describe(&model, &points);
        let err = rel_l2(&got, &want);
        assert!(
            err <= GOLDEN_TOL,
            "{ckpt} {path}: rel L2 {err:e} against the NumPy reference"
        );
        let r = reference::describe(model.blob(), &points);
        let err_ref = rel_l2(&got, &r);
        assert!(
            err_ref <= REFERENCE_TOL,
            "{ckpt} {path}: rel L2 {err_ref:e} against the float reference"
        );
        // Descriptors must not be trivially equal across clouds (a dead model would pass otherwise).
        assert!(want.iter().any(|v| *v != want[0]));
    }
}

#[test]
fn small_binary() {
    check(
        "small.safetensors",
        "small.binary.jsonl",
        small_opts(Precision::Binary),
    );
}

#[test]
fn small_fp() {
    check(
        "small.safetensors",
        "small.fp.jsonl",
        small_opts(Precision::Fp),
    );
}

#[test]
fn small_bf16_binary() {
    check(
        "small_bf16.safetensors",
        "small_bf16.binary.jsonl",
        small_opts(Precision::Binary),
    );
}

#[test]
fn small_f64_binary() {
    check(
        "small_f64.safetensors",
        "small_f64.binary.jsonl",
        small_opts(Precision::Binary),
    );
}

#[test]
fn default_binary() {
    check(
        "default.safetensors",
        "default.binary.jsonl",
        default_opts(Precision::Binary),
    );
}

#[test]
fn default_fp() {
    check(
        "default.safetensors",
        "default.fp.jsonl",
        default_opts(Precision::Fp),
    );
}

#[test]
fn different_clouds_give_different_descriptors() {
    let bytes = blob("small.safetensors", &small_opts(Precision::Binary));
    let model = bpt_rt::Model::from_bytes(bytes.bytes()).unwrap();
    let a = describe(
        &model,
        &cloud("tests/fixtures/clouds/small_uniform_256.npy"),
    );
    let b = describe(&model, &cloud("tests/fixtures/clouds/small_scene_256.npy"));
    assert!(
        rel_l2(&a, &b) > 0.05,
        "descriptors of different clouds nearly equal"
    );
}

/// A checkpoint calibrated for the fp network (softmax rows not one-hot).
#[test]
fn small_fp_calibrated() {
    check(
        "small_fp.safetensors",
        "small_fp.fp.jsonl",
        small_opts(Precision::Fp),
    );
}

/// The attention map with its own threshold (`--attn-threshold 0.1`,
/// docs/MODEL-READING.md item 5): the header carries it, every binary layer
/// keeps `--act-threshold`, and the runtime matches the NumPy reference run
/// with `attn_threshold = 0.1`, whose descriptors differ from the default's.
#[test]
fn small_binary_attention_threshold() {
    let opts = bpt_convert::convert::Options {
        attn_threshold: Some(0.1),
        ..small_opts(Precision::Binary)
    };
    let bytes = blob("small.safetensors", &opts);
    let model = bpt_rt::Model::from_bytes(bytes.bytes()).unwrap();
    assert_eq!(model.config().act_threshold, 0.1);
    let bpt_core::format::Transformer::Binary(t) = model.blob().transformer else {
        panic!("binary blob expected")
    };
    let mut steps = vec![t.pt[0], t.pt[1], t.fuse];
    for sa in t.sa.iter().take(model.config().n_sa as usize) {
        steps.extend([sa.q, sa.v]);
    }
    for (i, l) in steps.iter().enumerate() {
        assert_eq!(l.threshold, 0.5, "step layer {i}");
    }
    check("small.safetensors", "small.binary_attn0.1.jsonl", opts);
    assert_ne!(
        golden("small.binary_attn0.1.jsonl"),
        golden("small.binary.jsonl")
    );
}
