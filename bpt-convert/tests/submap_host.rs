//! Host-side submaps: the Rust builder (and the accumulation) against the
//! NumPy reference on real scans (`tests/fixtures/real/`, made by
//! `models/real_scans.py`), determinism across chunkings and point orders on
//! real scans, the `submap` / `dataset` / `describe --raw` CLI with its edge
//! cases, and accumulation on a synthetic posed sequence of a static scene.

mod common;
#[path = "../../bpt-rt/tests/support/submap_case.rs"]
mod submap_case;

use bpt_convert::accumulate::{
    self, centre_index, lidar_poses, mat_mul, merged_cloud, parse_kitti_calib, read_poses,
    read_scan, rigid_inverse, transform_point, travelled, Accumulator, Mat4, ScanFormat, IDENTITY,
};
use bpt_convert::cloud::{self, CloudFormat};
use bpt_rt::submap::{submap_scratch_bytes, SubmapBuilder, SubmapConfig, SubmapStats};
use common::{bin, root, run_err, run_ok};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Output;
use submap_case::{assert_same_points, bits, check_stats, load_case_file, read_points};

type P = [f32; 3];

// ---------------------------------------------------------------- helpers

fn real_dir() -> PathBuf {
    root().join("tests/fixtures/real")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bpt-submap-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A PointNetVLAD float64 `.bin`, checked to be exactly representable in f32.
fn read_pnv(path: &Path) -> Vec<P> {
    let b = std::fs::read(path).unwrap();
    assert_eq!(b.len() % 24, 0);
    b.chunks_exact(8)
        .map(|c| {
            let v = f64::from_le_bytes(c.try_into().unwrap());
            assert_eq!(f64::from(v as f32), v, "not an f32 value");
            v as f32
        })
        .collect::<Vec<f32>>()
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect()
}

fn write_kitti_bin(path: &Path, pts: &[P]) {
    let mut b = Vec::with_capacity(pts.len() * 16);
    for p in pts {
        for v in [p[0], p[1], p[2], 0.5] {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::write(path, b).unwrap();
}

fn stats_of(o: &Output) -> serde_json::Value {
    let s = String::from_utf8_lossy(&o.stdout);
    serde_json::from_str(s.lines().last().expect("json line")).expect("json")
}

// ------------------------------------------------- reference cases (real)

struct Case {
    cfg: SubmapConfig,
    scans: Vec<String>,
    poses: Option<String>,
    expect: HashMap<String, String>,
}

fn load_case(name: &str) -> Case {
    let c = load_case_file(&real_dir().join(format!("{name}.cfg")));
    Case {
        cfg: c.cfg,
        scans: c.kv["scan"].split_whitespace().map(String::from).collect(),
        poses: c.kv.get("poses").cloned(),
        expect: c.expect,
    }
}

const REAL_CASES: [&str; 7] = [
    "vlp16_default",
    "vlp16_height_stride",
    "os1_32_default",
    "os1_32_coarse_clamp",
    "os1_128_f0_default",
    "os1_128_f2_none_keep",
    "os1_128_accum3",
];

fn load_scans(c: &Case) -> Vec<Vec<P>> {
    c.scans
        .iter()
        .map(|s| read_scan(&real_dir().join(s), ScanFormat::Auto).expect("real scan"))
        .collect()
}

/// Builds a case with the host code path (accumulating when it has poses).
fn build_case(c: &Case, scans: &[Vec<P>]) -> (Vec<P>, SubmapStats) {
    let mut out = vec![[0f32; 3]; c.cfg.n_points];
    let mut scratch = vec![0u8; submap_scratch_bytes(&c.cfg)];
    let st = match &c.poses {
        None => {
            assert_eq!(scans.len(), 1);
            let mut b = SubmapBuilder::new(c.cfg, &mut scratch).unwrap();
            b.push(&scans[0]).unwrap();
            b.finish(&mut out).unwrap()
        }
        Some(p) => {
            let track = read_poses(&real_dir().join(p)).unwrap();
            let poses = lidar_poses(&track, None);
            assert_eq!(poses.len(), scans.len());
            let centre = centre_index(&travelled(&poses));
            let mut acc = Accumulator::new(c.cfg, &mut scratch, &poses[centre]).unwrap();
            for (i, s) in scans.iter().enumerate() {
                acc.push_scan(s, (i != centre).then_some(&poses[i]));
            }
            acc.finish(&mut out).unwrap()
        }
    };
    (out, st)
}

#[test]
fn real_scans_match_the_numpy_reference_bit_for_bit() {
    for name in REAL_CASES {
        let c = load_case(name);
        let scans = load_scans(&c);
        let (out, st) = build_case(&c, &scans);
        let want = read_points(&real_dir().join(format!("{name}.out.bin")));
        assert_same_points(&out, &want, name);
        check_stats(&st, &c.expect, name);
        assert!(out.iter().flatten().all(|v| v.is_finite()), "{name}");
    }
}

#[test]
fn real_scans_are_what_the_notice_says() {
    // Organised clouds: NaN where the sensor had no return (dropped, counted).
    let os = read_scan(&real_dir().join("os1_128_f0.npy"), ScanFormat::Auto).unwrap();
    assert_eq!(os.len(), 64 * 512);
    let nan = os.iter().filter(|p| p.iter().any(|v| v.is_nan())).count();
    assert!(nan > 1000 && nan < os.len() / 2, "{nan} no-return beams");
    // The strict reader rejects the NaN rows; the raw-scan reader keeps them.
    assert!(cloud::read_cloud(&real_dir().join("os1_128_f0.npy"), CloudFormat::Auto).is_err());
    let v = read_scan(&real_dir().join("vlp16_pcdrs.pcd"), ScanFormat::Auto).unwrap();
    assert_eq!(v.len(), 1809 * 16);
    assert_eq!(
        v,
        cloud::read_cloud(&real_dir().join("vlp16_pcdrs.pcd"), CloudFormat::Pcd).unwrap()
    );
    let notice = std::fs::read_to_string(real_dir().join("LICENSE-NOTICE.md")).unwrap();
    for f in [
        "vlp16_pcdrs.pcd",
        "os1_128_f0.npy",
        "os1_32_g.npy",
        "os1_128_poses.txt",
    ] {
        assert!(notice.contains(f), "LICENSE-NOTICE.md does not name {f}");
    }
}

/// A deterministic permutation (xorshift Fisher-Yates).
fn shuffled<T: Clone>(v: &[T], seed: u64) -> Vec<T> {
    let mut v = v.to_vec();
    let mut s = seed | 1;
    for i in (1..v.len()).rev() {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        v.swap(i, (s % (i as u64 + 1)) as usize);
    }
    v
}

#[test]
fn real_scans_do_not_depend_on_chunking_or_order() {
    for name in ["vlp16_default", "os1_32_coarse_clamp", "os1_128_f0_default"] {
        let c = load_case(name);
        let scan = load_scans(&c).remove(0);
        let want = read_points(&real_dir().join(format!("{name}.out.bin")));
        let mut scratch = vec![0u8; submap_scratch_bytes(&c.cfg)];
        let mut b = SubmapBuilder::new(c.cfg, &mut scratch).unwrap();
        let mut out = vec![[0f32; 3]; c.cfg.n_points];
        let mut reference_stats = None;
        let orders = [
            ("as read", scan.clone()),
            ("reversed", scan.iter().rev().copied().collect()),
            ("shuffled", shuffled(&scan, 0x5EED)),
        ];
        for (what, pts) in &orders {
            for chunk in [1usize, 7, 100, 1024, 4096, pts.len()] {
                for ch in pts.chunks(chunk) {
                    b.push(ch).unwrap();
                }
                let st = b.finish(&mut out).unwrap();
                assert_same_points(&out, &want, &format!("{name} {what} chunk {chunk}"));
                assert_eq!(
                    *reference_stats.get_or_insert(st),
                    st,
                    "{name} {what} {chunk}"
                );
            }
        }
    }
    // The accumulated case too: scans in any order, shuffled inside.
    let c = load_case("os1_128_accum3");
    let scans = load_scans(&c);
    let want = read_points(&real_dir().join("os1_128_accum3.out.bin"));
    let track = read_poses(&real_dir().join("os1_128_poses.txt")).unwrap();
    let poses = lidar_poses(&track, None);
    let mut scratch = vec![0u8; submap_scratch_bytes(&c.cfg)];
    for order in [[0usize, 1, 2], [2, 1, 0], [1, 2, 0]] {
        let mut acc = Accumulator::new(c.cfg, &mut scratch, &poses[1]).unwrap();
        for &i in &order {
            let s = shuffled(&scans[i], i as u64 + 3);
            for ch in s.chunks(999) {
                acc.push_scan(ch, (i != 1).then_some(&poses[i]));
            }
        }
        let mut out = vec![[0f32; 3]; c.cfg.n_points];
        acc.finish(&mut out).unwrap();
        assert_same_points(&out, &want, &format!("accum3 order {order:?}"));
    }
}

// ------------------------------------------------------- CLI on real scans

#[test]
fn cli_submap_of_real_scans_equals_the_reference() {
    let d = tmpdir("real");
    // .pcd in, float64 .bin out
    let out = d.join("vlp16.bin");
    let o = run_ok(
        bin()
            .arg("submap")
            .arg(real_dir().join("vlp16_pcdrs.pcd"))
            .arg("-o")
            .arg(&out)
            .arg("--json"),
    );
    assert_eq!(std::fs::metadata(&out).unwrap().len(), 4096 * 24);
    let want = read_points(&real_dir().join("vlp16_default.out.bin"));
    assert_same_points(&read_pnv(&out), &want, "cli vlp16");
    let js = stats_of(&o);
    assert_eq!(js["duplicated"], 33);
    // .npy with NaN rows in, .npy out, non-default options
    let out = d.join("os1_32.npy");
    run_ok(
        bin()
            .arg("submap")
            .arg(real_dir().join("os1_32_g.npy"))
            .args(["--n", "512", "--voxel-size", "0.05", "--max-voxels", "1024"])
            .args([
                "--plane-iterations",
                "64",
                "--out-of-box",
                "clamp",
                "--flip",
                "x",
            ])
            .arg("-o")
            .arg(&out),
    );
    // plane seed differs from the reference case (3): same options otherwise
    let got = cloud::read_cloud(&out, CloudFormat::Npy).unwrap();
    assert_eq!(got.len(), 512);
    assert!(got.iter().flatten().all(|v| (-1.0..=1.0).contains(v)));
    // accumulated: three scans + KITTI-format LiDAR poses (matched in order)
    let out = d.join("accum.bin");
    let o = run_ok(
        bin()
            .arg("submap")
            .args(
                ["os1_128_f2.npy", "os1_128_f0.npy", "os1_128_f1.npy"].map(|s| real_dir().join(s)),
            )
            .arg("--poses")
            .arg(real_dir().join("os1_128_poses.txt"))
            .arg("-o")
            .arg(&out)
            .arg("--json"),
    );
    // Given out of order, the scans are matched to pose lines in the order
    // given, so this is a different (but valid) merge: check against the
    // in-order run instead.
    assert_eq!(stats_of(&o)["scans"], 3);
    let out2 = d.join("accum2.bin");
    run_ok(
        bin()
            .arg("submap")
            .args(
                ["os1_128_f0.npy", "os1_128_f1.npy", "os1_128_f2.npy"].map(|s| real_dir().join(s)),
            )
            .arg("--poses")
            .arg(real_dir().join("os1_128_poses.txt"))
            .arg("-o")
            .arg(&out2),
    );
    let want = read_points(&real_dir().join("os1_128_accum3.out.bin"));
    assert_same_points(&read_pnv(&out2), &want, "cli accum3");
    let _ = std::fs::remove_dir_all(&d);
}

// ------------------------------------------------------- CLI edge cases

#[test]
fn cli_edge_cases() {
    let d = tmpdir("edge");
    let out = d.join("out.bin");
    let submap = |scan: &Path| {
        let mut c = bin();
        c.arg("submap").arg(scan).arg("-o").arg(&out);
        c
    };
    // max-abs scaling keeps every point in the box (no refill): the cyclic
    // duplication stays visible
    let submap_few = |scan: &Path| {
        let mut c = submap(scan);
        c.args(["--scale", "max-abs"]);
        c
    };
    // empty scan: an error, no output
    let empty = d.join("empty.bin");
    std::fs::write(&empty, b"").unwrap();
    let e = run_err(&mut submap(&empty));
    assert!(e.contains("no usable points"), "{e}");
    assert!(!out.exists());
    // only no-echo returns
    let nan = d.join("nan.bin");
    write_kitti_bin(&nan, &[[f32::NAN; 3]; 100]);
    let e = run_err(&mut submap(&nan));
    assert!(e.contains("100 non-finite"), "{e}");
    assert!(!out.exists());
    // everything on the ground (a flat plane 1.7 m below the sensor)
    let flat: Vec<P> = (0..200)
        .flat_map(|i| (0..200).map(move |j| [i as f32 * 0.2 - 20.0, j as f32 * 0.2 - 20.0, -1.7]))
        .collect();
    let ground = d.join("ground.bin");
    write_kitti_bin(&ground, &flat);
    let e = run_err(&mut submap(&ground));
    assert!(e.contains("no usable points"), "{e}");
    assert!(!out.exists());
    // ... and the same in height mode
    let e = run_err(submap(&ground).args(["--ground", "height", "--ground-z", "-1.0"]));
    assert!(e.contains("no usable points"), "{e}");
    // fewer than N points: cyclic duplication, exactly N written
    let wall: Vec<P> = (0..10)
        .flat_map(|i| (0..20).map(move |j| [8.0, j as f32 * 0.3 - 3.0, i as f32 * 0.3 - 1.0]))
        .collect();
    let few = d.join("few.bin");
    write_kitti_bin(&few, &wall);
    let o = run_ok(submap_few(&few).arg("--json"));
    let js = stats_of(&o);
    assert_eq!(js["kept_voxels"], 200);
    assert_eq!(js["duplicated"], 4096 - 200);
    let got = read_pnv(&out);
    assert_eq!(got.len(), 4096);
    assert_eq!(bits(&got[..200]), bits(&got[200..400]));
    // NaN / inf returns among valid ones: dropped and counted, not an error
    let mut mixed = wall.clone();
    mixed.extend([
        [f32::NAN, 0.0, 0.0],
        [1.0, f32::INFINITY, 0.0],
        [f32::NAN; 3],
    ]);
    let mixed_bin = d.join("mixed.bin");
    write_kitti_bin(&mixed_bin, &mixed);
    let o = run_ok(submap_few(&mixed_bin).arg("--json"));
    assert_eq!(stats_of(&o)["non_finite"], 3);
    assert_eq!(bits(&read_pnv(&out)), bits(&got), "NaN changed the submap");
    // the same through .npy and .pcd (ascii and binary_compressed would go the
    // same way): NaN is kept by the raw reader
    let npy = d.join("mixed.npy");
    cloud::write_npy(&npy, &mixed).unwrap();
    let o = run_ok(submap_few(&npy).arg("--json"));
    assert_eq!(stats_of(&o)["non_finite"], 3);
    assert_eq!(bits(&read_pnv(&out)), bits(&got));
    let mut pcd = format!(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {}\nHEIGHT 1\nPOINTS {}\nDATA ascii\n",
        mixed.len(),
        mixed.len()
    );
    for p in &mixed {
        pcd.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
    }
    let pcd_path = d.join("mixed.pcd");
    std::fs::write(&pcd_path, pcd).unwrap();
    let o = run_ok(submap_few(&pcd_path).arg("--json"));
    assert_eq!(stats_of(&o)["non_finite"], 3);
    assert_eq!(bits(&read_pnv(&out)), bits(&got));
    // several scans need poses (or --same-frame)
    let e = run_err(bin().arg("submap").arg(&few).arg(&few).arg("-o").arg(&out));
    assert!(e.contains("--poses"), "{e}");
    let o = run_ok(
        bin()
            .arg("submap")
            .arg(&few)
            .arg(&mixed_bin)
            .arg("--same-frame")
            .arg("-o")
            .arg(&out)
            .arg("--json"),
    );
    assert_eq!(stats_of(&o)["points_pushed"], 403);
    // bad output extension, bad options, malformed scan: errors, no output
    std::fs::remove_file(&out).unwrap();
    let e = run_err(bin().arg("submap").arg(&few).arg("-o").arg(d.join("x.txt")));
    assert!(e.contains(".bin") && e.contains(".npy"), "{e}");
    let e = run_err(submap(&few).args(["--n", "4"]));
    assert!(e.contains("n_points"), "{e}");
    let bad = d.join("bad.bin");
    std::fs::write(&bad, [0u8; 15]).unwrap();
    let e = run_err(&mut submap(&bad));
    assert!(e.contains("multiple"), "{e}");
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn raw_to_submap_is_the_default_builder() {
    let scan = read_scan(&real_dir().join("os1_128_f0.npy"), ScanFormat::Auto).unwrap();
    let got = accumulate::raw_to_submap(&scan).unwrap();
    let want = read_points(&real_dir().join("os1_128_f0_default.out.bin"));
    assert_same_points(&got, &want, "raw_to_submap");
    assert!(accumulate::raw_to_submap(&[]).is_err());
    assert_eq!(
        accumulate::raw_to_submap_n(&scan, 1024).unwrap().len(),
        1024
    );
}

#[test]
fn cli_describe_raw_equals_describe_of_the_submap() {
    let d = tmpdir("describe");
    let model = d.join("small.bpt");
    run_ok(
        bin()
            .arg("convert")
            .arg(root().join("tests/fixtures/ckpt/small.safetensors"))
            .arg("-o")
            .arg(&model)
            .args([
                "--s1-points",
                "64",
                "--s1-k",
                "8",
                "--s2-points",
                "32",
                "--s2-k",
                "8",
            ]),
    );
    let raw = real_dir().join("vlp16_pcdrs.pcd");
    let sub = d.join("sub.npy");
    run_ok(bin().arg("submap").arg(&raw).arg("-o").arg(&sub));
    let desc = |cloud: &Path, raw: bool| -> serde_json::Value {
        let mut c = bin();
        c.arg("describe").arg(&model).arg(cloud).arg("--json");
        if raw {
            c.arg("--raw");
        }
        let o = run_ok(&mut c);
        stats_of(&o)["descriptor"].clone()
    };
    let a = desc(&raw, true);
    assert_eq!(a, desc(&sub, false));
    assert!(a.as_array().is_some_and(|v| !v.is_empty()));
    // a raw KITTI .bin with NaN returns
    let scan = read_scan(&real_dir().join("os1_32_g.npy"), ScanFormat::Auto).unwrap();
    let kb = d.join("000000.bin");
    write_kitti_bin(&kb, &scan);
    let sub2 = d.join("sub2.bin");
    run_ok(bin().arg("submap").arg(&kb).arg("-o").arg(&sub2));
    assert_eq!(desc(&kb, true), desc(&sub2, false));
    // without --raw the NaN scan is rejected by the strict reader
    let o = bin()
        .arg("describe")
        .arg(&model)
        .arg(real_dir().join("os1_32_g.npy"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    // an empty raw scan is an error naming the file
    let empty = d.join("empty.bin");
    std::fs::write(&empty, b"").unwrap();
    let o = bin()
        .arg("describe")
        .arg(&model)
        .arg(&empty)
        .arg("--raw")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("empty.bin"));
    let _ = std::fs::remove_dir_all(&d);
}

// ------------------------------------------ synthetic posed sequence (static scene)

const LATTICE: f64 = 0.05;

/// A static world (z up) whose every point lies on a 5 cm lattice: ground
/// (0.25 m grid), a 2 x 2 x 2 m box, a wall, poles.
fn world() -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let g = |i: i32| f64::from(i) * LATTICE;
    let mut w = Vec::new();
    for i in (-400..=800).step_by(5) {
        for j in (-300..=300).step_by(5) {
            w.push([g(i), g(j), 0.0]);
        }
    }
    let mut bx = Vec::new();
    // box [8, 10] x [-4, -2] x [0, 2]: its five visible faces
    for a in 0..=40 {
        for b in 0..=40 {
            let (u, v) = (g(a), g(b));
            bx.push([8.0, -4.0 + u, v]);
            bx.push([10.0, -4.0 + u, v]);
            bx.push([8.0 + u, -4.0, v]);
            bx.push([8.0 + u, -2.0, v]);
            bx.push([8.0 + u, -4.0 + v, 2.0]);
        }
    }
    w.extend(&bx);
    // wall y = 7, x in [-10, 40], z in [0, 3] (10 cm)
    for i in (-200..=800).step_by(2) {
        for k in (0..=60).step_by(2) {
            w.push([g(i), 7.0, g(k)]);
        }
    }
    // poles
    for (px, py) in [(3.0, 3.0), (14.0, -6.0), (20.0, 4.0)] {
        for k in 0..=80 {
            for (dx, dy) in [(0.0, 0.0), (LATTICE, 0.0), (0.0, LATTICE)] {
                w.push([px + dx, py + dy, g(k)]);
            }
        }
    }
    (w, bx)
}

/// The true LiDAR poses `V_i` (world z up): 21 poses 0.5 m apart along x,
/// sensor 1.75 m high, a small weave in y and heading.
fn trajectory() -> Vec<Mat4> {
    (0..21)
        .map(|i| {
            let s = f64::from(i) * 0.5;
            let yaw = 0.15 * (s * 0.4).sin();
            let (c, sn) = (yaw.cos(), yaw.sin());
            [
                [c, -sn, 0.0, s],
                [sn, c, 0.0, 0.3 * (s * 0.3).sin()],
                [0.0, 0.0, 1.0, 1.75],
                [0.0, 0.0, 0.0, 1.0],
            ]
        })
        .collect()
}

/// The scan from pose `v`: world points within 25 m, in the sensor frame,
/// f32; plus no-return rows (NaN) and zeros as drivers emit them.
fn scan_from(world: &[[f64; 3]], v: &Mat4) -> Vec<P> {
    let inv = rigid_inverse(v);
    let mut out = Vec::new();
    for (k, p) in world.iter().enumerate() {
        let q = [0, 1, 2]
            .map(|r| ((inv[r][0] * p[0] + inv[r][1] * p[1]) + inv[r][2] * p[2]) + inv[r][3]);
        if (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() > 25.0 {
            continue;
        }
        out.push(q.map(|x| x as f32));
        if k % 97 == 0 {
            out.push([f32::NAN; 3]);
        }
        if k % 89 == 0 {
            out.push([0.0; 3]);
        }
    }
    out
}

fn dist_to_lattice(x: f64) -> f64 {
    (x / LATTICE - (x / LATTICE).round()).abs() * LATTICE
}

#[test]
fn accumulated_static_scene_is_aligned() {
    let (w, bx) = world();
    let v = trajectory();
    let scans: Vec<Vec<P>> = v.iter().map(|p| scan_from(&w, p)).collect();
    let centre = centre_index(&travelled(&v));
    assert_eq!(centre, 10);
    let merged = merged_cloud(&scans, &v, centre, (0.5, 80.0));
    // back in the world frame, every merged point lies on the lattice (the
    // scans were taken of lattice points): the scans are aligned
    let mut worst = 0.0f64;
    for p in &merged {
        let q = [0, 1, 2].map(|r| {
            let m = &v[centre];
            ((m[r][0] * f64::from(p[0]) + m[r][1] * f64::from(p[1])) + m[r][2] * f64::from(p[2]))
                + m[r][3]
        });
        worst = q.iter().map(|&x| dist_to_lattice(x)).fold(worst, f64::max);
    }
    assert!(worst < 1e-4, "misaligned by {worst} m");
    // no-return zeros and NaN rows are gone (no points at the sensor positions)
    let inv = rigid_inverse(&v[centre]);
    for p in &v {
        let t = transform_point(&mat_mul(&inv, p), [0.0; 3]);
        assert!(merged.iter().all(|q| {
            let d = (0..3).map(|a| (q[a] - t[a]).powi(2)).sum::<f32>();
            d > 0.25
        }));
    }
    // the box: in the centre frame its points sit where the box is
    let box_c: Vec<P> = merged
        .iter()
        .copied()
        .filter(|p| {
            let q = transform_point(&v[centre], *p);
            (7.99..=10.01).contains(&q[0]) && (-4.01..=-1.99).contains(&q[1]) && q[2] > 0.01
        })
        .collect();
    let seen: usize = scans
        .iter()
        .zip(&v)
        .map(|(s, p)| {
            s.iter()
                .filter(|q| q.iter().all(|x| x.is_finite()))
                .map(|q| transform_point(p, *q))
                .filter(|q| {
                    (7.99..=10.01).contains(&q[0]) && (-4.01..=-1.99).contains(&q[1]) && q[2] > 0.01
                })
                .count()
        })
        .sum();
    assert_eq!(box_c.len(), seen);
    // the same box points, mapped back: one world box corner set
    let want = transform_point(&inv, [9.0, -3.0, 1.0]);
    let mean = (0..3)
        .map(|a| box_c.iter().map(|p| f64::from(p[a])).sum::<f64>() / box_c.len() as f64)
        .collect::<Vec<_>>();
    for a in 0..2 {
        assert!(
            (mean[a] - f64::from(want[a])).abs() < 0.5,
            "box mean {mean:?} vs {want:?}"
        );
    }
    assert!(bx.len() > 1000);
    // a wrong pose convention would not align: the inverse poses
    let wrong: Vec<Mat4> = v.iter().map(rigid_inverse).collect();
    let bad = merged_cloud(&scans, &wrong, centre, (0.5, 80.0));
    let off = bad
        .iter()
        .map(|p| {
            let q = transform_point(&v[centre], *p);
            q.iter()
                .map(|&x| dist_to_lattice(f64::from(x)))
                .fold(0.0, f64::max)
        })
        .filter(|&d| d > 1e-3)
        .count();
    assert!(
        off > bad.len() / 2,
        "the check cannot tell a wrong convention"
    );
}

/// KITTI's velodyne-to-camera calibration of sequences 00-02.
const TR: &str = "Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01\n";

fn row12(m: &Mat4) -> String {
    (0..3)
        .flat_map(|r| (0..4).map(move |c| format!("{:.15e}", m[r][c])))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Writes a KITTI-like sequence: velodyne/*.bin, poses.txt (camera-0),
/// calib.txt, times.txt. Returns (camera-frame LiDAR poses, times).
fn write_sequence(dir: &Path) -> (Vec<Mat4>, Vec<f64>) {
    let (w, _) = world();
    let v = trajectory();
    let tr = parse_kitti_calib(TR).unwrap();
    let tr_inv = rigid_inverse(&tr);
    std::fs::create_dir_all(dir.join("velodyne")).unwrap();
    let mut poses = String::new();
    let mut times = String::new();
    let mut t = Vec::new();
    let mut lidar_cam = Vec::new();
    for (i, vi) in v.iter().enumerate() {
        write_kitti_bin(
            &dir.join(format!("velodyne/{i:06}.bin")),
            &scan_from(&w, vi),
        );
        // camera-0 poses: P_i = Tr · V_i · Tr⁻¹ (world = camera-0 at frame 0 after V_0's offset)
        let p = mat_mul(&mat_mul(&tr, vi), &tr_inv);
        poses.push_str(&row12(&p));
        poses.push('\n');
        let ti = 0.1037 * i as f64 + 0.00042;
        times.push_str(&format!("{ti:.6e}\n"));
        t.push(ti);
        lidar_cam.push(mat_mul(&tr, vi));
    }
    std::fs::write(dir.join("poses.txt"), poses).unwrap();
    std::fs::write(
        dir.join("calib.txt"),
        format!("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n{TR}"),
    )
    .unwrap();
    std::fs::write(dir.join("times.txt"), times).unwrap();
    (lidar_cam, t)
}

#[test]
fn pose_file_formats_agree() {
    let d = tmpdir("poses");
    let (lidar_cam, _) = write_sequence(&d.join("seq"));
    let v = trajectory();
    // KITTI camera poses + calib -> LiDAR poses Tr · V_i
    let track = read_poses(&d.join("seq/poses.txt")).unwrap();
    let tr = accumulate::read_kitti_calib(&d.join("seq/calib.txt")).unwrap();
    let l = lidar_poses(&track, Some(&tr));
    // the same trajectory as 4x4 LiDAR poses and as quaternion CSV
    let mut m4 = String::new();
    let mut csv = String::from("timestamp,x,y,z,qx,qy,qz,qw\n");
    for (i, p) in v.iter().enumerate() {
        for row in p {
            m4.push_str(&format!(
                "{:.17e} {:.17e} {:.17e} {:.17e}\n",
                row[0], row[1], row[2], row[3]
            ));
        }
        m4.push('\n');
        let yaw = p[1][0].atan2(p[0][0]);
        csv.push_str(&format!(
            "{}.5,{:.17e},{:.17e},{:.17e},0,0,{:.17e},{:.17e}\n",
            1000 + i,
            p[0][3],
            p[1][3],
            p[2][3],
            (yaw * 0.5).sin(),
            (yaw * 0.5).cos()
        ));
    }
    std::fs::write(d.join("m4.txt"), m4).unwrap();
    std::fs::write(d.join("poses.csv"), csv).unwrap();
    let m = lidar_poses(&read_poses(&d.join("m4.txt")).unwrap(), None);
    let q = read_poses(&d.join("poses.csv")).unwrap();
    assert_eq!(q.timestamps.as_ref().unwrap()[3], 1003.5);
    let q = lidar_poses(&q, None);
    let inv0 = rigid_inverse(&l[0]);
    for i in 0..v.len() {
        // relative motion is frame-independent: compare V_0⁻¹ V_i
        let a = mat_mul(&inv0, &l[i]);
        let b = mat_mul(&rigid_inverse(&m[0]), &m[i]);
        let c = mat_mul(&rigid_inverse(&q[0]), &q[i]);
        for r in 0..3 {
            for k in 0..4 {
                // KITTI's Tr is orthonormal to ~1e-7 only (12 digits), so the
                // rigid inverse through it is that close.
                assert!((a[r][k] - b[r][k]).abs() < 1e-5, "kitti vs 4x4 pose {i}");
                assert!((b[r][k] - c[r][k]).abs() < 1e-9, "4x4 vs csv pose {i}");
                assert!(
                    (l[i][r][k] - lidar_cam[i][r][k]).abs() < 1e-5,
                    "calib pose {i}"
                );
            }
        }
    }
    // the CLI gives the same submap with either pose file, to float rounding
    let scans: Vec<PathBuf> = (8..13)
        .map(|i| d.join(format!("seq/velodyne/{i:06}.bin")))
        .collect();
    let run = |poses: &Path, out: &str| -> Vec<P> {
        let o = d.join(out);
        run_ok(
            bin()
                .arg("submap")
                .args(&scans)
                .arg("--poses")
                .arg(poses)
                .arg("-o")
                .arg(&o),
        );
        read_pnv(&o)
    };
    let a = run(&d.join("seq/poses.txt"), "a.bin"); // calib.txt next to it is used
    let b = run(&d.join("m4.txt"), "b.bin");
    let csv_scans: Vec<PathBuf> = (8..13)
        .map(|i| {
            let p = d.join(format!("{}.5.bin", 1000 + i));
            std::fs::copy(&scans[i - 8], &p).unwrap();
            p
        })
        .collect();
    let o = d.join("c.bin");
    run_ok(
        bin()
            .arg("submap")
            .args(&csv_scans)
            .arg("--poses")
            .arg(d.join("poses.csv"))
            .arg("-o")
            .arg(&o),
    );
    let c = read_pnv(&o);
    // Different pose files round differently in the last bits, which can move
    // single points across voxel boundaries: compare as point sets.
    let close = |x: &[P], y: &[P]| {
        let near = x
            .iter()
            .filter(|p| y.iter().any(|q| (0..3).all(|a| (p[a] - q[a]).abs() < 1e-3)))
            .count();
        near >= x.len() * 99 / 100
    };
    assert!(close(&a, &b), "kitti+calib vs 4x4");
    assert!(close(&b, &c), "4x4 vs csv");
    // without the calibration the KITTI poses are wrong for the LiDAR: differs
    let o = d.join("nocalib.bin");
    run_ok(
        bin()
            .arg("submap")
            .args(&scans)
            .arg("--poses")
            .arg(d.join("seq/poses.txt"))
            .arg("--no-calib")
            .arg("-o")
            .arg(&o),
    );
    assert!(!close(&read_pnv(&o), &a));
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn cli_dataset_writes_the_pointnetvlad_layout() {
    let d = tmpdir("dataset");
    let seq = d.join("07");
    let (lidar_cam, times) = write_sequence(&seq);
    let out = d.join("pnv");
    let dataset = || {
        let mut c = bin();
        c.arg("dataset")
            .arg("--kitti")
            .arg(&seq)
            .arg("-o")
            .arg(&out)
            .args(["--distance", "4.2", "--spacing", "2"]);
        c
    };
    run_ok(&mut dataset());
    let run_dir = out.join("07");
    let csv = std::fs::read_to_string(run_dir.join("pointcloud_locations_20m.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("timestamp,northing,easting"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // 10 m of trajectory, 0.5 m steps: centres at 2.5, 4.5, 6.5 m (frames 5, 9, 13)
    // (the last centre must be 2.1 m from the end: 6.5 <= 7.9; 8.5 is not)
    let centres = [5usize, 9, 13];
    assert_eq!(rows.len(), centres.len(), "{csv}");
    for (row, &c) in rows.iter().zip(&centres) {
        let ts: i64 = row[0].parse().unwrap();
        assert_eq!(ts, (times[c] * 1e6).round() as i64);
        let north: f64 = row[1].parse().unwrap();
        let east: f64 = row[2].parse().unwrap();
        // KITTI camera-0 world: easting = x, northing = z
        assert!((east - lidar_cam[c][0][3]).abs() < 1e-9, "easting {east}");
        assert!(
            (north - lidar_cam[c][2][3]).abs() < 1e-9,
            "northing {north}"
        );
        let sub = read_pnv(&run_dir.join(format!("pointcloud_20m/{ts}.bin")));
        assert_eq!(sub.len(), 4096);
        assert!(sub.iter().flatten().all(|v| (-1.0..=1.0).contains(v)));
    }
    let n_files = std::fs::read_dir(run_dir.join("pointcloud_20m"))
        .unwrap()
        .count();
    assert_eq!(n_files, centres.len());
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("bpt_submap.json")).unwrap())
            .unwrap();
    assert_eq!(meta["submaps"], 3);
    // the submap of a window equals `submap` on the window's scans
    // (frames 5..=13, centred at frame 9, with poses.txt + calib.txt)
    let ts9 = rows[1][0];
    let scans: Vec<PathBuf> = (5..=13)
        .map(|i| seq.join(format!("velodyne/{i:06}.bin")))
        .collect();
    let one = d.join("one.bin");
    run_ok(
        bin()
            .arg("submap")
            .args(&scans)
            .arg("--poses")
            .arg(seq.join("poses.txt"))
            .arg("-o")
            .arg(&one),
    );
    assert_eq!(
        std::fs::read(&one).unwrap(),
        std::fs::read(run_dir.join(format!("pointcloud_20m/{ts9}.bin"))).unwrap()
    );
    // an existing run is not overwritten without --force; with it, the same bytes
    let before = std::fs::read(run_dir.join(format!("pointcloud_20m/{ts9}.bin"))).unwrap();
    let e = run_err(&mut dataset());
    assert!(e.contains("--force"), "{e}");
    run_ok(dataset().arg("--force"));
    assert_eq!(
        before,
        std::fs::read(run_dir.join(format!("pointcloud_20m/{ts9}.bin"))).unwrap()
    );
    assert_eq!(
        csv,
        std::fs::read_to_string(run_dir.join("pointcloud_locations_20m.csv")).unwrap()
    );
    // single scans every 3 m, another run name
    run_ok(
        bin()
            .arg("dataset")
            .arg("--kitti")
            .arg(&seq)
            .arg("-o")
            .arg(&out)
            .args([
                "--distance",
                "0",
                "--spacing",
                "3",
                "--run",
                "single",
                "--n",
                "1024",
            ]),
    );
    let csv = std::fs::read_to_string(out.join("single/pointcloud_locations_20m.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 4); // 0, 3, 6, 9 m
    let first: i64 = csv
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let sub = read_pnv(&out.join(format!("single/pointcloud_20m/{first}.bin")));
    assert_eq!(sub.len(), 1024);
    // without poses: a clear error
    std::fs::rename(seq.join("poses.txt"), seq.join("poses.bak")).unwrap();
    let e = run_err(
        bin()
            .arg("dataset")
            .arg("--kitti")
            .arg(&seq)
            .arg("-o")
            .arg(d.join("x")),
    );
    assert!(e.contains("poses.txt"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn accumulator_centre_scan_is_untouched() {
    // With only the centre scan, accumulation = the builder on the scan
    // (after the per-scan range crop, which the builder repeats).
    let scan = read_scan(&real_dir().join("os1_128_f1.npy"), ScanFormat::Auto).unwrap();
    let cfg = SubmapConfig::DEFAULT;
    let mut s1 = vec![0u8; submap_scratch_bytes(&cfg)];
    let mut acc = Accumulator::new(cfg, &mut s1, &IDENTITY).unwrap();
    acc.push_scan(&scan, None);
    let mut a = vec![[0f32; 3]; cfg.n_points];
    acc.finish(&mut a).unwrap();
    let b = accumulate::raw_to_submap(&scan).unwrap();
    assert_same_points(&a, &b, "centre only");
}
