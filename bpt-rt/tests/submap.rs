//! Submap builder tests: NumPy reference fixtures (`models/submap_ref.py`),
//! determinism (chunking, point order, reuse), edge cases, memory and
//! robustness.

#[path = "support/submap_case.rs"]
mod submap_case;

use bpt_rt::submap::{
    submap_from_points, submap_scratch_bytes, GroundMode, OutOfBox, Reduce, ScaleMode,
    SubmapBuilder, SubmapConfig, SubmapError, SubmapStats, SCRATCH_ALIGN,
};
use std::collections::HashMap;
use std::path::PathBuf;
use submap_case::{assert_same_points, bits, check_stats, load_case_file};

// ---------------------------------------------------------------- helpers

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/submap")
}

fn read_points(name: &str) -> Vec<[f32; 3]> {
    submap_case::read_points(&fixture_dir().join(name))
}

struct Case {
    cfg: SubmapConfig,
    scan: String,
    expect: HashMap<String, String>,
}

fn load_case(name: &str) -> Case {
    let c = load_case_file(&fixture_dir().join(format!("{name}.cfg")));
    Case {
        cfg: c.cfg,
        scan: c.kv["scan"].clone(),
        expect: c.expect,
    }
}

/// Runs the builder pushing `points` in chunks of `chunk` (0 = all at once).
fn run(
    cfg: &SubmapConfig,
    points: &[[f32; 3]],
    chunk: usize,
) -> Result<(Vec<[f32; 3]>, SubmapStats), SubmapError> {
    let mut scratch = vec![0u8; submap_scratch_bytes(cfg)];
    let mut b = SubmapBuilder::new(*cfg, &mut scratch)?;
    if chunk == 0 {
        b.push(points)?;
    } else {
        for c in points.chunks(chunk) {
            b.push(c)?;
        }
    }
    let mut out = vec![[0.0f32; 3]; cfg.n_points];
    let st = b.finish(&mut out)?;
    Ok((out, st))
}

fn check_fixture(name: &str) {
    let case = load_case(name);
    let scan = read_points(&format!("{}.bin", case.scan));
    let want = read_points(&format!("{name}.out.bin"));
    // The reference is chunk-free; push in driver-sized chunks here.
    let (out, st) = run(&case.cfg, &scan, 1000).expect("submap");
    assert_eq!(out.len(), case.cfg.n_points);
    check_stats(&st, &case.expect, name);
    assert_same_points(&out, &want, name);
}

/// Deterministic permutation (64-bit LCG Fisher–Yates).
fn shuffled<T: Copy>(v: &[T], seed: u64) -> Vec<T> {
    let mut v = v.to_vec();
    let mut s = seed;
    for i in (1..v.len()).rev() {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let j = ((s >> 33) as usize) % (i + 1);
        v.swap(i, j);
    }
    v
}

fn scan_a() -> Vec<[f32; 3]> {
    read_points("scan_a.bin")
}

fn small_cfg() -> SubmapConfig {
    SubmapConfig {
        n_points: 64,
        max_voxels: 512,
        ..SubmapConfig::DEFAULT
    }
}

/// A 20 m × 20 m flat floor 1.8 m below the sensor, 0.1 m spacing.
fn flat_floor() -> Vec<[f32; 3]> {
    let mut v = Vec::new();
    for i in 0..200 {
        for j in 0..200 {
            v.push([i as f32 * 0.1 - 10.0, j as f32 * 0.1 - 10.0, -1.8]);
        }
    }
    v
}

// ------------------------------------------------- reference comparisons

#[test]
fn reference_default() {
    check_fixture("default");
}

#[test]
fn reference_height_stride_maxabs() {
    check_fixture("height_stride_maxabs");
}

#[test]
fn reference_overflow_clamp() {
    check_fixture("overflow_clamp");
}

#[test]
fn reference_few_points_duplicated() {
    check_fixture("few_dup");
}

#[test]
fn reference_no_ground_refill() {
    check_fixture("none_refill");
}

#[test]
fn fixtures_exercise_every_path() {
    let st = |n: &str| {
        let c = load_case(n);
        c.expect
    };
    let d = st("default");
    assert!(d["cells"] != "0" && d["padded"] != "0" && d["refilled"] != "0");
    assert!(d["coarsenings"] != "0" && d["ground_voxels"] != "0" && d["non_finite"] != "0");
    let o = st("overflow_clamp");
    assert!(o["coarsenings"].parse::<u32>().unwrap() >= 3 && o["clamped"] != "0");
    assert!(st("few_dup")["duplicated"] != "0");
    assert!(st("none_refill")["refilled"] != "0");
}

// ------------------------------------------------------------ determinism

#[test]
fn chunking_does_not_change_the_result() {
    let cfg = load_case("default").cfg;
    let scan = scan_a();
    let (base, base_st) = run(&cfg, &scan, 0).unwrap();
    for chunk in [1, 3, 64, 999, 4096, 30000] {
        let (out, st) = run(&cfg, &scan, chunk).unwrap();
        assert_eq!(bits(&out), bits(&base), "chunk {chunk}");
        assert_eq!(st, base_st, "chunk {chunk}");
    }
    // Uneven chunks, including empty ones.
    let mut scratch = vec![0u8; submap_scratch_bytes(&cfg)];
    let mut b = SubmapBuilder::new(cfg, &mut scratch).unwrap();
    let mut rest = &scan[..];
    let mut k = 0usize;
    while !rest.is_empty() {
        let n = (k * 37 % 1500).min(rest.len());
        b.push(&rest[..n]).unwrap();
        rest = &rest[n..];
        k += 1;
    }
    let mut out = vec![[0.0; 3]; cfg.n_points];
    assert_eq!(b.finish(&mut out).unwrap(), base_st);
    assert_eq!(bits(&out), bits(&base));
}

#[test]
fn point_order_does_not_change_the_result() {
    for name in ["default", "overflow_clamp", "height_stride_maxabs"] {
        let cfg = load_case(name).cfg;
        let scan = scan_a();
        let (base, base_st) = run(&cfg, &scan, 0).unwrap();
        for seed in [1, 2] {
            let (out, st) = run(&cfg, &shuffled(&scan, seed), 777).unwrap();
            assert_eq!(bits(&out), bits(&base), "{name} seed {seed}");
            assert_eq!(st, base_st, "{name} seed {seed}");
        }
        let rev: Vec<_> = scan.iter().rev().copied().collect();
        assert_eq!(
            bits(&run(&cfg, &rev, 0).unwrap().0),
            bits(&base),
            "{name} reversed"
        );
    }
}

#[test]
fn builder_is_reusable_and_reset_discards() {
    let cfg = load_case("default").cfg;
    let scan = scan_a();
    let (want, want_st) = run(&cfg, &scan, 0).unwrap();
    let mut scratch = vec![0xA5u8; submap_scratch_bytes(&cfg)];
    let mut b = SubmapBuilder::new(cfg, &mut scratch).unwrap();
    let mut out = vec![[0.0; 3]; cfg.n_points];
    for _ in 0..2 {
        b.push(&scan).unwrap();
        assert_eq!(b.finish(&mut out).unwrap(), want_st);
        assert_eq!(bits(&out), bits(&want));
        assert_eq!(b.points_pushed(), 0);
    }
    b.push(&flat_floor()).unwrap();
    b.reset();
    assert_eq!((b.points_pushed(), b.voxels_held()), (0, 0));
    b.push(&scan).unwrap();
    assert_eq!(b.finish(&mut out).unwrap(), want_st);
    assert_eq!(bits(&out), bits(&want));
}

#[test]
fn convenience_matches_builder() {
    let cfg = small_cfg();
    let scan = scan_a();
    let (want, want_st) = run(&cfg, &scan, 100).unwrap();
    let mut scratch = vec![0u8; submap_scratch_bytes(&cfg)];
    let mut out = vec![[0.0; 3]; cfg.n_points];
    let st = submap_from_points(&cfg, &mut scratch, &scan, &mut out).unwrap();
    assert_eq!(st, want_st);
    assert_eq!(bits(&out), bits(&want));
}

#[test]
fn seed_selects_the_plane_sample_sequence() {
    let scan = scan_a();
    let with_seed = |seed| SubmapConfig {
        ground: GroundMode::Plane {
            iterations: 5,
            inlier_dist: 0.5,
            min_normal_z: 0.9,
            max_height: 0.0,
            seed,
        },
        ..small_cfg()
    };
    let a = run(&with_seed(1), &scan, 0).unwrap();
    assert_eq!(bits(&run(&with_seed(1), &scan, 0).unwrap().0), bits(&a.0));
    let planes: Vec<_> = (1..6)
        .map(|s| run(&with_seed(s), &scan, 0).unwrap().1.plane)
        .collect();
    assert!(planes.iter().any(|p| *p != planes[0]), "{planes:?}");
}

// ------------------------------------------------------------- edge cases

#[test]
fn empty_scan_is_no_points() {
    let cfg = small_cfg();
    assert_eq!(run(&cfg, &[], 0).unwrap_err(), SubmapError::NoPoints);
    // The builder is reset after NoPoints and works for the next scan.
    let mut scratch = vec![0u8; submap_scratch_bytes(&cfg)];
    let mut b = SubmapBuilder::new(cfg, &mut scratch).unwrap();
    let mut out = vec![[0.0; 3]; cfg.n_points];
    assert_eq!(b.finish(&mut out), Err(SubmapError::NoPoints));
    b.push(&scan_a()).unwrap();
    let st = b.finish(&mut out).unwrap();
    assert_eq!(st, run(&cfg, &scan_a(), 0).unwrap().1);
}

#[test]
fn all_invalid_returns_is_no_points() {
    let cfg = small_cfg();
    let pts = [
        [f32::NAN; 3],
        [1.0, f32::NAN, 2.0],
        [f32::INFINITY, 0.0, 0.0],
        [0.0, 0.0, f32::NEG_INFINITY],
        [0.1, 0.0, 0.0],   // closer than range_min
        [100.0, 0.0, 0.0], // farther than range_max
        [3.0, 0.0, -20.0], // below z_min
    ];
    let mut scratch = vec![0u8; submap_scratch_bytes(&cfg)];
    let mut b = SubmapBuilder::new(cfg, &mut scratch).unwrap();
    b.push(&pts).unwrap();
    assert_eq!(b.points_pushed(), 7);
    assert_eq!(b.voxels_held(), 0);
    let mut out = vec![[0.0; 3]; cfg.n_points];
    assert_eq!(b.finish(&mut out), Err(SubmapError::NoPoints));
}

#[test]
fn all_points_on_the_ground_is_no_points() {
    let floor = flat_floor();
    let plane = small_cfg();
    assert_eq!(run(&plane, &floor, 500).unwrap_err(), SubmapError::NoPoints);
    let height = SubmapConfig {
        ground: GroundMode::Height { z: -1.5 },
        ..small_cfg()
    };
    assert_eq!(
        run(&height, &floor, 500).unwrap_err(),
        SubmapError::NoPoints
    );
    // Without ground removal the same floor is a valid (flat) submap.
    let none = SubmapConfig {
        ground: GroundMode::None,
        ..small_cfg()
    };
    let (out, st) = run(&none, &floor, 500).unwrap();
    assert_eq!(st.kept_voxels, st.voxels);
    assert!(out.iter().all(|p| p[2] == 0.0));
}

#[test]
fn plane_removal_keeps_objects_above_the_floor() {
    let mut pts = flat_floor();
    // A 2 m high, 6 m wide wall 8 m ahead.
    for i in 0..60 {
        for k in 0..20 {
            pts.push([8.0, i as f32 * 0.1 - 3.0, k as f32 * 0.1 - 0.9]);
        }
    }
    let cfg = SubmapConfig {
        n_points: 256,
        max_voxels: 4096,
        ..SubmapConfig::DEFAULT
    };
    let (out, st) = run(&cfg, &pts, 0).unwrap();
    let p = st.plane.expect("plane");
    assert!(p[2] > 0.999 && (p[3] - 1.8).abs() < 0.05, "{p:?}");
    assert!(st.ground_voxels > 0 && st.kept_voxels > 0);
    // Everything left is wall: same x before scaling (x spread ~ 0).
    let xs: Vec<f32> = out.iter().map(|q| q[0]).collect();
    let spread =
        xs.iter().cloned().fold(f32::MIN, f32::max) - xs.iter().cloned().fold(f32::MAX, f32::min);
    assert!(spread < 0.05, "spread {spread}");
}

#[test]
fn fewer_points_than_n_are_duplicated_in_order() {
    // 40 well separated points on a ring.
    let pts: Vec<[f32; 3]> = (0..40)
        .map(|i| {
            let a = i as f32 * core::f32::consts::TAU / 40.0;
            [10.0 * a.cos(), 10.0 * a.sin(), (i % 5) as f32]
        })
        .collect();
    let cfg = SubmapConfig {
        ground: GroundMode::None,
        scale: ScaleMode::HalfExtent { half_extent: 20.0 },
        ..small_cfg()
    };
    let (out, st) = run(&cfg, &pts, 7).unwrap();
    assert_eq!(out.len(), 64);
    assert_eq!((st.kept_voxels, st.duplicated), (40, 24));
    for i in 40..64 {
        assert_eq!(out[i], out[i - 40]);
    }
    let distinct: std::collections::HashSet<_> = out.iter().map(|p| p.map(f32::to_bits)).collect();
    assert_eq!(distinct.len(), 40);
    // Single point: everything collapses onto the centroid (scale guard).
    let (one, st) = run(&cfg, &[[5.0, 5.0, 1.0]], 0).unwrap();
    assert_eq!(st.duplicated, 63);
    assert!(one.iter().all(|p| *p == [0.0, 0.0, 0.0]));
    let mean = SubmapConfig {
        scale: ScaleMode::MeanDistance { target: 0.5 },
        ..cfg
    };
    let (one, st) = run(&mean, &[[5.0, 5.0, 1.0]; 3], 0).unwrap();
    assert_eq!(st.scale_divisor, 1.0);
    assert!(one.iter().all(|p| *p == [0.0, 0.0, 0.0]));
}

#[test]
fn nan_returns_are_dropped_not_an_error() {
    let cfg = load_case("default").cfg;
    let scan = scan_a();
    let clean: Vec<_> = scan
        .iter()
        .copied()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    let (a, sa) = run(&cfg, &scan, 500).unwrap();
    let (b, sb) = run(&cfg, &clean, 500).unwrap();
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(sa.non_finite as usize, scan.len() - clean.len());
    assert!(sa.non_finite > 1000);
    assert_eq!(sb.non_finite, 0);
    let mut sa2 = sa;
    sa2.points_pushed = sb.points_pushed;
    sa2.non_finite = 0;
    assert_eq!(sa2, sb);
}

#[test]
fn output_length_is_checked_and_keeps_the_scan() {
    let cfg = small_cfg();
    let scan = scan_a();
    let (want, _) = run(&cfg, &scan, 0).unwrap();
    let mut scratch = vec![0u8; submap_scratch_bytes(&cfg)];
    let mut b = SubmapBuilder::new(cfg, &mut scratch).unwrap();
    b.push(&scan).unwrap();
    let mut short = vec![[0.0; 3]; 63];
    assert_eq!(
        b.finish(&mut short),
        Err(SubmapError::OutputLength {
            expected: 64,
            got: 63
        })
    );
    let mut out = vec![[0.0; 3]; 64];
    b.finish(&mut out).unwrap();
    assert_eq!(bits(&out), bits(&want));
}

#[test]
fn output_is_in_the_unit_box() {
    for name in [
        "default",
        "overflow_clamp",
        "height_stride_maxabs",
        "none_refill",
    ] {
        let c = load_case(name);
        let (out, st) = run(&c.cfg, &read_points(&format!("{}.bin", c.scan)), 0).unwrap();
        assert!(
            out.iter().flatten().all(|v| (-1.0..=1.0).contains(v)),
            "{name}"
        );
        assert_eq!(st.out_of_box, st.refilled + st.clamped, "{name}");
    }
    // Mean-distance scaling: zero mean and mean distance 0.5 before refill.
    let c = load_case("default");
    let cfg = SubmapConfig {
        out_of_box: OutOfBox::Keep,
        ..c.cfg
    };
    let (out, _) = run(&cfg, &scan_a(), 0).unwrap();
    let n = out.len() as f64;
    let mean: Vec<f64> = (0..3)
        .map(|a| out.iter().map(|p| p[a] as f64).sum::<f64>() / n)
        .collect();
    assert!(mean.iter().all(|m| m.abs() < 1e-6), "{mean:?}");
    let md = out
        .iter()
        .map(|p| ((p[0] as f64).powi(2) + (p[1] as f64).powi(2) + (p[2] as f64).powi(2)).sqrt())
        .sum::<f64>()
        / n;
    assert!((md - 0.5).abs() < 1e-6, "{md}");
}

#[test]
fn overflow_coarsens_and_is_reported() {
    let scan = scan_a();
    let cfg = SubmapConfig {
        max_voxels: 64,
        n_points: 32,
        voxel_size: 0.05,
        ..SubmapConfig::DEFAULT
    };
    let mut scratch = vec![0u8; submap_scratch_bytes(&cfg)];
    let mut b = SubmapBuilder::new(cfg, &mut scratch).unwrap();
    for c in scan.chunks(256) {
        b.push(c).unwrap();
        assert!(b.voxels_held() <= 64);
    }
    let mut out = vec![[0.0; 3]; 32];
    let st = b.finish(&mut out).unwrap();
    assert!(st.coarsenings >= 8, "{st:?}");
    assert_eq!(
        st.voxel_size,
        (0.05f32 * 65536.0 + 0.5).floor() * (1u32 << st.coarsenings) as f32 / 65536.0
    );
    assert_eq!(
        st.binned_points + st.non_finite + st.cropped,
        scan.len() as u64
    );
    assert_eq!(st.dropped_overflow, 0);
}

// ------------------------------------------------------ memory and config

#[test]
fn memory_need_is_exact_and_alignment_independent() {
    const DEFAULT_BYTES: usize = submap_scratch_bytes(&SubmapConfig::DEFAULT);
    assert_eq!(DEFAULT_BYTES, 786_439);
    assert_eq!(DEFAULT_BYTES, 7 + 40 * 16384 + 4 * 32768);
    assert_eq!(SubmapConfig::DEFAULT.scratch_bytes(), DEFAULT_BYTES);
    let cfg = small_cfg();
    let need = submap_scratch_bytes(&cfg);
    assert_eq!(need, SCRATCH_ALIGN - 1 + 40 * 512 + 4 * 1024);
    let mut buf = vec![0u8; need + 16];
    for off in 0..8 {
        assert!(
            SubmapBuilder::new(cfg, &mut buf[off..off + need]).is_ok(),
            "offset {off}"
        );
    }
    // One byte less fails at least at the worst alignment, reporting the need.
    let fails = (0..8)
        .filter(
            |&off| match SubmapBuilder::new(cfg, &mut buf[off..off + need - 1]) {
                Err(SubmapError::ScratchTooSmall { needed, got }) => {
                    assert_eq!((needed, got), (need, need - 1));
                    true
                }
                Ok(_) => false,
                Err(e) => panic!("{e}"),
            },
        )
        .count();
    assert_eq!(fails, 1);
    assert_eq!(
        SubmapBuilder::new(cfg, &mut [0u8; 100]).unwrap_err(),
        SubmapError::ScratchTooSmall {
            needed: need,
            got: 100
        }
    );
    // The need does not depend on n_points or on the scan size.
    let more = SubmapConfig {
        n_points: 400,
        ..cfg
    };
    assert_eq!(submap_scratch_bytes(&more), need);
}

#[test]
fn invalid_configs_are_rejected() {
    let d = SubmapConfig::DEFAULT;
    let plane = |f: fn(&mut u32, &mut f32, &mut f32, &mut f32)| {
        let (mut it, mut dist, mut nz, mut h) = (200, 0.5, 0.9, 0.0);
        f(&mut it, &mut dist, &mut nz, &mut h);
        SubmapConfig {
            ground: GroundMode::Plane {
                iterations: it,
                inlier_dist: dist,
                min_normal_z: nz,
                max_height: h,
                seed: 1,
            },
            ..d
        }
    };
    let bad = [
        SubmapConfig { n_points: 0, ..d },
        SubmapConfig { n_points: 7, ..d },
        SubmapConfig {
            range_min: -1.0,
            ..d
        },
        SubmapConfig {
            range_max: 0.2,
            ..d
        },
        SubmapConfig {
            range_max: f32::NAN,
            ..d
        },
        SubmapConfig {
            range_max: 1e6,
            ..d
        },
        SubmapConfig { z_min: 20.0, ..d },
        SubmapConfig {
            z_max: f32::INFINITY,
            ..d
        },
        SubmapConfig {
            voxel_size: 0.0,
            ..d
        },
        SubmapConfig {
            voxel_size: f32::NAN,
            ..d
        },
        SubmapConfig { max_voxels: 4, ..d },
        SubmapConfig {
            max_voxels: usize::MAX,
            ..d
        },
        SubmapConfig {
            ground: GroundMode::Height { z: f32::NAN },
            ..d
        },
        plane(|_, dist, _, _| *dist = 0.0),
        plane(|_, _, nz, _| *nz = 0.0),
        plane(|_, _, nz, _| *nz = 1.5),
        plane(|_, _, _, h| *h = f32::NAN),
        plane(|it, _, _, _| *it = u32::MAX),
        SubmapConfig {
            scale: ScaleMode::MeanDistance { target: 0.0 },
            ..d
        },
        SubmapConfig {
            scale: ScaleMode::HalfExtent {
                half_extent: f32::NEG_INFINITY,
            },
            ..d
        },
    ];
    let mut scratch = vec![0u8; submap_scratch_bytes(&d)];
    for (i, cfg) in bad.iter().enumerate() {
        match SubmapBuilder::new(*cfg, &mut scratch) {
            Err(e @ SubmapError::InvalidConfig { .. }) => assert!(!e.to_string().is_empty()),
            other => panic!("case {i}: {other:?}"),
        }
        assert!(cfg.validate().is_err(), "case {i}");
    }
    assert!(d.validate().is_ok());
    assert_eq!(SubmapConfig::default(), d);
}

#[test]
fn errors_display_and_are_errors() {
    let errs: [SubmapError; 4] = [
        SubmapError::ScratchTooSmall { needed: 2, got: 1 },
        SubmapError::OutputLength {
            expected: 2,
            got: 1,
        },
        SubmapError::NoPoints,
        SubmapError::InvalidConfig { reason: "x" },
    ];
    for e in errs {
        let dyn_err: &dyn std::error::Error = &e;
        assert!(!dyn_err.to_string().is_empty());
    }
    assert_eq!(
        SubmapError::NoPoints.to_string(),
        "no points left after filtering"
    );
}

// --------------------------------------------------------------- robustness

#[test]
fn never_panics_on_arbitrary_input() {
    let mut s = 0x1234_5678_9ABC_DEF0u64;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    let configs = [
        SubmapConfig {
            n_points: 8,
            max_voxels: 8,
            voxel_size: 0.001,
            ..SubmapConfig::DEFAULT
        },
        SubmapConfig {
            n_points: 16,
            max_voxels: 9,
            range_max: 16000.0,
            z_min: -16000.0,
            z_max: 16000.0,
            ground: GroundMode::None,
            scale: ScaleMode::MaxAbs,
            ..SubmapConfig::DEFAULT
        },
        SubmapConfig {
            n_points: 100,
            max_voxels: 300,
            range_min: 0.0,
            range_max: 16000.0,
            z_min: -16000.0,
            z_max: 16000.0,
            voxel_size: 100.0,
            reduce: Reduce::Stride,
            out_of_box: OutOfBox::Clamp,
            ..SubmapConfig::DEFAULT
        },
        SubmapConfig {
            n_points: 50,
            max_voxels: 200,
            range_min: 0.0,
            range_max: 16000.0,
            z_min: -16000.0,
            z_max: 16000.0,
            ground: GroundMode::Plane {
                iterations: 1000,
                inlier_dist: 1000.0,
                min_normal_z: 1.0,
                max_height: 16000.0,
                seed: 0,
            },
            scale: ScaleMode::HalfExtent { half_extent: 1e-30 },
            ..SubmapConfig::DEFAULT
        },
    ];
    for cfg in configs {
        for round in 0..6 {
            let pts: Vec<[f32; 3]> = (0..3000)
                .map(|_| {
                    let mut p = [0.0f32; 3];
                    for v in &mut p {
                        let r = next();
                        *v = match (r >> 60) % 4 {
                            0 => f32::from_bits(r as u32),
                            1 => ((r as u32) as f32 / u32::MAX as f32 - 0.5) * 32000.0,
                            2 => ((r >> 8) % 7) as f32 - 3.0,
                            _ => ((r as u32) as f32 / u32::MAX as f32 - 0.5) * 0.01,
                        };
                    }
                    p
                })
                .collect();
            match run(&cfg, &pts, 1 + round * 300) {
                Ok((out, _)) => assert_eq!(out.len(), cfg.n_points),
                Err(SubmapError::NoPoints) => {}
                Err(e) => panic!("{e}"),
            }
        }
    }
}
