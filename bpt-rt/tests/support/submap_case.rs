//! Submap test support shared by `bpt-rt/tests/submap.rs` (synthetic
//! fixtures, `models/submap_ref.py`) and `bpt-convert/tests/submap_host.rs`
//! (real scans, `models/real_scans.py`), which include this file with
//! `#[path = ...] mod submap_case;`: the `.cfg` reference cases both scripts
//! write, the point files, and the bit-exact comparisons against them.

use bpt_rt::submap::{GroundMode, OutOfBox, Reduce, ScaleMode, SubmapConfig, SubmapStats};
use std::collections::HashMap;
use std::path::Path;

/// A reference case: a `.cfg` file of `key value` lines (`#` comments).
pub struct CaseFile {
    /// The builder configuration the reference ran with.
    pub cfg: SubmapConfig,
    /// Every `key value` pair of the file (`scan`, `poses`, ...).
    pub kv: HashMap<String, String>,
    /// The expected results: the `expect.*` values, keyed without the prefix.
    pub expect: HashMap<String, String>,
}

/// Reads a `.cfg` reference case.
pub fn load_case_file(path: &Path) -> CaseFile {
    let text = std::fs::read_to_string(path).expect("cfg");
    let mut kv = HashMap::new();
    for line in text.lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (k, v) = line.split_once(' ').expect("key value");
        kv.insert(k.to_string(), v.trim().to_string());
    }
    let f = |k: &str| -> f32 { kv[k].parse().unwrap_or_else(|_| panic!("{k}")) };
    let u = |k: &str| -> usize { kv[k].parse().unwrap_or_else(|_| panic!("{k}")) };
    let ground = match kv["ground"].as_str() {
        "none" => GroundMode::None,
        "height" => GroundMode::Height { z: f("ground_z") },
        "plane" => GroundMode::Plane {
            iterations: u("plane_iterations") as u32,
            inlier_dist: f("plane_inlier_dist"),
            min_normal_z: f("plane_min_normal_z"),
            max_height: f("plane_max_height"),
            seed: kv["plane_seed"].parse().expect("seed"),
        },
        g => panic!("ground {g}"),
    };
    let scale = match kv["scale"].as_str() {
        "mean_distance" => ScaleMode::MeanDistance {
            target: f("scale_value"),
        },
        "max_abs" => ScaleMode::MaxAbs,
        "half_extent" => ScaleMode::HalfExtent {
            half_extent: f("scale_value"),
        },
        s => panic!("scale {s}"),
    };
    let flip: Vec<bool> = kv["flip"].split_whitespace().map(|b| b == "1").collect();
    let cfg = SubmapConfig {
        n_points: u("n_points"),
        range_min: f("range_min"),
        range_max: f("range_max"),
        z_min: f("z_min"),
        z_max: f("z_max"),
        ground,
        voxel_size: f("voxel_size"),
        max_voxels: u("max_voxels"),
        reduce: match kv["reduce"].as_str() {
            "grid" => Reduce::GridSearch,
            "stride" => Reduce::Stride,
            r => panic!("reduce {r}"),
        },
        scale,
        out_of_box: match kv["out_of_box"].as_str() {
            "refill" => OutOfBox::Refill,
            "clamp" => OutOfBox::Clamp,
            "keep" => OutOfBox::Keep,
            o => panic!("out_of_box {o}"),
        },
        flip: [flip[0], flip[1], flip[2]],
    };
    let expect = kv
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix("expect.")
                .map(|k| (k.to_string(), v.clone()))
        })
        .collect();
    CaseFile { cfg, kv, expect }
}

/// Reads little-endian float32 xyz triples (the scans and outputs of the
/// reference scripts).
pub fn read_points(path: &Path) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(path).expect("fixture");
    assert_eq!(
        bytes.len() % 12,
        0,
        "{}: not xyz float32 triples",
        path.display()
    );
    bytes
        .chunks_exact(12)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8)]
        })
        .collect()
}

/// The bit patterns of the coordinates.
pub fn bits(v: &[[f32; 3]]) -> Vec<u32> {
    v.iter().flatten().map(|x| x.to_bits()).collect()
}

/// Asserts that `got` equals `want` bit for bit.
pub fn assert_same_points(got: &[[f32; 3]], want: &[[f32; 3]], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut max = 0.0f32;
    let mut first = None;
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        for a in 0..3 {
            if g[a].to_bits() != w[a].to_bits() {
                max = max.max((g[a] - w[a]).abs());
                first.get_or_insert((i, *g, *w));
            }
        }
    }
    if let Some((i, g, w)) = first {
        panic!("{what}: differs from reference (first at point {i}: {g:?} vs {w:?}; max |diff| {max:e})");
    }
}

/// Asserts that the builder's statistics are the reference's `expect.*`
/// values: the counts exactly, the floats bit for bit.
pub fn check_stats(st: &SubmapStats, expect: &HashMap<String, String>, what: &str) {
    let int = |k: &str| -> u64 { expect[k].parse().unwrap_or_else(|_| panic!("{k}")) };
    let checks: [(&str, u64); 16] = [
        ("points_pushed", st.points_pushed),
        ("non_finite", st.non_finite),
        ("cropped", st.cropped),
        ("binned_points", st.binned_points),
        ("dropped_overflow", st.dropped_overflow),
        ("coarsenings", u64::from(st.coarsenings)),
        ("voxels", st.voxels as u64),
        ("ground_voxels", st.ground_voxels as u64),
        ("ground_points", st.ground_points),
        ("kept_voxels", st.kept_voxels as u64),
        ("cells", st.cells as u64),
        ("padded", st.padded as u64),
        ("duplicated", st.duplicated as u64),
        ("out_of_box", st.out_of_box as u64),
        ("refilled", st.refilled as u64),
        ("clamped", st.clamped as u64),
    ];
    for (k, v) in checks {
        assert_eq!(v, int(k), "{what}: stats.{k}");
    }
    let f32v = |k: &str| -> f32 { expect[k].parse::<f64>().expect(k) as f32 };
    assert_eq!(
        st.voxel_size.to_bits(),
        f32v("voxel_size").to_bits(),
        "{what}: voxel_size"
    );
    assert_eq!(
        st.grid_size.to_bits(),
        f32v("grid_size").to_bits(),
        "{what}: grid_size"
    );
    let f64s = |k: &str| -> Vec<f64> {
        expect[k]
            .split_whitespace()
            .map(|x| x.parse().expect(k))
            .collect()
    };
    assert_eq!(st.centroid.to_vec(), f64s("centroid"), "{what}: centroid");
    assert_eq!(
        st.scale_divisor.to_bits(),
        f64s("scale_divisor")[0].to_bits(),
        "{what}: scale_divisor"
    );
    match (st.plane, expect["plane"].as_str()) {
        (None, "none") => {}
        (Some(p), s) if s != "none" => {
            let want: Vec<f32> = f64s("plane").iter().map(|&x| x as f32).collect();
            assert_eq!(p.to_vec(), want, "{what}: plane");
        }
        (p, s) => panic!("{what}: plane {p:?} vs {s}"),
    }
}
