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

/// How far the 180-degree-rotated submap's descriptor is from the submap's,
/// on the first frames of the shipped sample sequence (printed).
struct FlipGap {
    /// Relative L2 difference per frame, through the runtime.
    runtime: Vec<f64>,
    /// The same through the float reference (`bpt_convert::reference`).
    reference: Vec<f64>,
    /// Median relative L2 distance between different frames (runtime).
    between: f64,
}

fn yaw_flip_gap(blob: &str) -> FlipGap {
    let bytes = AlignedBytes::read(&root().join(blob)).expect("shipped model");
    let model = Model::from_bytes(bytes.bytes()).expect("valid blob");
    let seq = demo::load_sequence(&root().join("models/samples/sequence")).expect("sequence");
    let (mut runtime, mut reference, mut descs) = (Vec::new(), Vec::new(), Vec::new());
    for sub in seq.submaps.iter().step_by(29).take(8) {
        let flipped: Vec<[f32; 3]> = sub.iter().map(|p| [-p[0], -p[1], p[2]]).collect();
        let d = describe(&model, sub);
        runtime.push(rel_l2(&d, &describe(&model, &flipped)));
        let r = bpt_convert::reference::describe(model.blob(), sub);
        let rf = bpt_convert::reference::describe(model.blob(), &flipped);
        reference.push(rel_l2(&r, &rf));
        descs.push(d);
    }
    let mut between: Vec<f64> = Vec::new();
    for i in 0..descs.len() {
        for j in i + 1..descs.len() {
            between.push(rel_l2(&descs[i], &descs[j]));
        }
    }
    between.sort_by(f64::total_cmp);
    let g = FlipGap {
        runtime,
        reference,
        between: between[between.len() / 2],
    };
    eprintln!(
        "{blob}: rotated vs original rel L2 runtime {}, reference {}; different places median {:.3}",
        fmt(&g.runtime),
        fmt(&g.reference),
        g.between
    );
    g
}

fn fmt(v: &[f64]) -> String {
    v.iter()
        .map(|r| format!("{r:.1e}"))
        .collect::<Vec<_>>()
        .join(" ")
}

fn worst(v: &[f64]) -> f64 {
    v.iter().copied().fold(0.0, f64::max)
}

/// The FP model: every frame within float summation order, on both paths.
#[test]
fn shipped_fp_model_is_invariant_to_a_180_degree_yaw() {
    let blob = "models/default-fp.bpt";
    let g = yaw_flip_gap(blob);
    for (path, v) in [("runtime", &g.runtime), ("reference", &g.reference)] {
        assert!(
            worst(v) <= 1e-4,
            "{blob} ({path}): rotating the submap by 180 degrees moves its descriptor by {:.3e} (> 1e-4)",
            worst(v)
        );
    }
    assert!(
        g.between > 100.0 * worst(&g.runtime).max(1e-6),
        "{blob}: places not separated"
    );
}

/// The binary model. Its twin-channel weights commute with the rotation
/// exactly, but the real layers before a binarizer sum twin channels in
/// another order for the rotated cloud, so a value that lies within float
/// rounding of its binarizer's threshold can take the other bit. One such
/// bit moves the descriptor by about 2e-3 (v10, frame 174 through the
/// runtime: 2.2e-3, through the reference: 0); a model without the structure
/// moves it by about the distance between places (~0.2). So: every frame
/// within 1e-3 on the reference; through the runtime, all but one frame
/// within 1e-3 and every frame within 1e-2, 20 times below the distance
/// between places.
#[test]
fn shipped_binary_model_is_invariant_to_a_180_degree_yaw() {
    let blob = "models/default.bpt";
    let g = yaw_flip_gap(blob);
    assert!(
        worst(&g.reference) <= 1e-3,
        "{blob} (reference): rotating the submap by 180 degrees moves its descriptor by {:.3e} (> 1e-3)",
        worst(&g.reference)
    );
    let beyond = g.runtime.iter().filter(|&&r| r > 1e-3).count();
    assert!(
        beyond <= 1 && worst(&g.runtime) <= 1e-2,
        "{blob} (runtime): rotating the submap by 180 degrees moves its descriptor by more than 1e-3 \
         on {beyond} of {} frames, at most {:.3e}",
        g.runtime.len(),
        worst(&g.runtime)
    );
    assert!(
        g.between > 20.0 * worst(&g.runtime).max(1e-6),
        "{blob}: places not separated"
    );
}
