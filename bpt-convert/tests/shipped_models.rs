//! Properties of the shipped trained models (`models/default.bpt`, binary, and
//! `models/default-fp.bpt`), checked through the runtime.
//!
//! Both were trained with the twin-channel weight structure of
//! `models/bpt_torch.py` (`make_flip_equivariant`): every layer commutes with
//! the rotation of the submap by 180 degrees about z, so a place seen while
//! driving the other way gets the same descriptor up to float summation order
//! (models/MODEL_CARD.md). Nothing in the runtime knows about that structure:
//! this test checks that the shipped weights carry it.

mod common;

use bpt_convert::blobfile::AlignedBytes;
use bpt_convert::demo;
use bpt_rt::Model;
use common::{describe, rel_l2, root};

/// Descriptor of the 180-degree-rotated submap vs the submap, on the first
/// frames of the shipped sample sequence; returns the worst relative L2
/// difference and the median distance between different frames (relative).
fn yaw_flip_gap(blob: &str) -> (f64, f64) {
    let bytes = AlignedBytes::read(&root().join(blob)).expect("shipped model");
    let model = Model::from_bytes(bytes.bytes()).expect("valid blob");
    let seq = demo::load_sequence(&root().join("models/samples/sequence")).expect("sequence");
    let mut worst = 0f64;
    let mut descs = Vec::new();
    for sub in seq.submaps.iter().step_by(29).take(8) {
        let d = describe(&model, sub);
        let flipped: Vec<[f32; 3]> = sub.iter().map(|p| [-p[0], -p[1], p[2]]).collect();
        let df = describe(&model, &flipped);
        worst = worst.max(rel_l2(&d, &df));
        descs.push(d);
    }
    let mut between: Vec<f64> = Vec::new();
    for i in 0..descs.len() {
        for j in i + 1..descs.len() {
            between.push(rel_l2(&descs[i], &descs[j]));
        }
    }
    between.sort_by(f64::total_cmp);
    (worst, between[between.len() / 2])
}

#[test]
fn shipped_models_are_invariant_to_a_180_degree_yaw() {
    for (blob, tol) in [
        ("models/default-fp.bpt", 1e-4),
        ("models/default.bpt", 1e-3),
    ] {
        let (worst, between) = yaw_flip_gap(blob);
        eprintln!(
            "{blob}: rotated vs original rel L2 worst {worst:.2e}; different places median {between:.3}"
        );
        assert!(
            worst <= tol,
            "{blob}: rotating the submap by 180 degrees moves its descriptor by {worst:.3e} (> {tol:e})"
        );
        assert!(
            between > 100.0 * worst.max(1e-6),
            "{blob}: places not separated"
        );
    }
}
