//! `eval` protocol, the handcrafted baselines and the loop-closure demo.

mod common;

use bpt_convert::baseline::{m2dp, ScanContext};
use bpt_convert::blobfile::AlignedBytes;
use bpt_convert::demo::{self, DemoConfig, Threshold};
use bpt_convert::eval::{self, DbMode, LayoutOptions, RunPositions, TestRule};
use bpt_convert::views::Views;
use bpt_core::Precision;
use common::{bin, root, run_err, run_ok, small_opts};
use std::path::{Path, PathBuf};

/// The random-weight small fixture model (64 / 32 centroids, d_out 80).
fn small_blob() -> AlignedBytes {
    common::blob("small.safetensors", &small_opts(Precision::Binary))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bpt-eval-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// xorshift64* in [0, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A synthetic town: random boxes (walls) and poles as dense surface points.
fn world(seed: u64) -> Vec<[f64; 3]> {
    let mut r = Rng(seed);
    let mut pts = Vec::new();
    for _ in 0..2500 {
        let (cx, cy) = (r.next() * 500.0 - 50.0, r.next() * 500.0 - 50.0);
        if r.next() < 0.5 {
            // a wall segment
            let (len, h, a) = (
                4.0 + 14.0 * r.next(),
                2.0 + 12.0 * r.next(),
                r.next() * std::f64::consts::PI,
            );
            for k in 0..60 {
                let t = k as f64 / 59.0 - 0.5;
                let z = r.next() * h;
                pts.push([cx + t * len * a.cos(), cy + t * len * a.sin(), z]);
            }
        } else {
            // a pole
            let h = 3.0 + 6.0 * r.next();
            for k in 0..20 {
                pts.push([cx, cy, h * k as f64 / 19.0]);
            }
        }
    }
    pts
}

/// A PointNetVLAD-style submap of `world` at `(x, y)` seen with `heading`:
/// points within 20 m, in the vehicle frame, zero mean, / 25, exactly `n`
/// points, plus `noise` (in submap units).
fn submap(
    world: &[[f64; 3]],
    x: f64,
    y: f64,
    heading: f64,
    n: usize,
    noise: f64,
    seed: u64,
) -> Vec<[f32; 3]> {
    let (c, s) = (heading.cos(), heading.sin());
    let local: Vec<[f64; 3]> = world
        .iter()
        .filter_map(|p| {
            let (dx, dy) = (p[0] - x, p[1] - y);
            let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
            (lx.abs() <= 20.0 && ly.abs() <= 20.0).then_some([lx, ly, p[2]])
        })
        .collect();
    assert!(!local.is_empty(), "empty submap at {x}, {y}");
    let mut r = Rng(seed | 1);
    let pick: Vec<[f64; 3]> = (0..n)
        .map(|i| local[(i * 7919 + (r.next() * 3.0) as usize) % local.len()])
        .collect();
    let mut mean = [0f64; 3];
    for p in &pick {
        for a in 0..3 {
            mean[a] += p[a] / n as f64;
        }
    }
    pick.iter()
        .map(|p| {
            let mut q = [0f32; 3];
            for a in 0..3 {
                q[a] =
                    (((p[a] - mean[a]) / 25.0 + noise * (r.next() - 0.5)).clamp(-1.0, 1.0)) as f32;
            }
            q
        })
        .collect()
}

// ---------------------------------------------------------------------------
// Protocol

#[test]
fn protocol_known_descriptors_give_known_recall() {
    // Two runs along a street (northing), 1-d descriptors; see the comments
    // for the ranking of each query.
    let runs = vec![
        RunPositions {
            db: vec![[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]],
            queries: vec![[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]],
        },
        RunPositions {
            db: vec![[5.0, 0.0], [105.0, 0.0], [205.0, 0.0], [1000.0, 0.0]],
            queries: vec![[5.0, 0.0], [105.0, 0.0], [205.0, 0.0], [1000.0, 0.0]],
        },
    ];
    let db = vec![
        vec![vec![0.0], vec![10.0], vec![20.0], vec![30.0]],
        vec![vec![0.5], vec![10.5], vec![20.5], vec![100.0]],
    ];
    let q = vec![
        // queries of run 0 against database run 1: ranks 0, 0, 1 (75 is
        // nearest to 100, the entry at 1000 m), the one at 300 m has no positive
        vec![vec![0.3], vec![10.2], vec![75.0], vec![31.0]],
        // queries of run 1 against database run 0: ranks 0, 2 (24 -> 20, 30,
        // 10), 0; the one at 1000 m has no positive
        vec![vec![0.4], vec![24.0], vec![20.6], vec![30.0]],
    ];
    for threads in [1, 3] {
        let r = eval::evaluate_descriptors(&runs, &db, &q, 25.0, threads);
        assert_eq!(r.n_pairs, 2);
        assert_eq!(r.n_pairs_empty, 0);
        assert_eq!(r.n_queries, 6);
        assert_eq!(r.n_queries_skipped, 2);
        assert_eq!(r.recall_at_n.len(), 25);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
        assert!(close(r.at_1(), 200.0 / 3.0), "{r:?}");
        assert!(
            close(r.recall_at_n[1], (100.0 + 200.0 / 3.0) / 2.0),
            "{r:?}"
        );
        for k in 2..25 {
            assert!(close(r.recall_at_n[k], 100.0), "{r:?}");
        }
        // |db| = 4: 1 % is max(1, round(0.04)) = 1 candidate, i.e. recall@1.
        assert!(close(r.one_percent_n, 1.0));
        assert!(close(r.recall_at_1pct, r.at_1()));
        assert!(close(r.mean_positives, 1.0));
    }
}

#[test]
fn protocol_one_percent_uses_rounded_database_size() {
    // Python 3 rounding (ties to even), as PointNetVLAD's evaluate.py.
    for (n, k) in [
        (1, 1),
        (149, 1),
        (150, 2),
        (250, 2),
        (251, 3),
        (350, 4),
        (2600, 26),
    ] {
        assert_eq!(eval::one_percent_count(n), k, "n = {n}");
    }
    // One query, database of 250 entries: 1 % = 2 candidates.
    let db_pos: Vec<[f64; 2]> = (0..250).map(|i| [i as f64 * 100.0, 0.0]).collect();
    let runs = vec![
        RunPositions {
            db: db_pos,
            queries: vec![],
        },
        RunPositions {
            db: vec![[0.0, 0.0]],
            queries: vec![[0.0, 0.0]],
        },
    ];
    // The only positive is entry 0; the query ranks entries 5, 6, 0, ...
    let rank_of = |d: usize| match d {
        5 => 0.1,
        6 => 0.2,
        0 => 0.3,
        _ => 1.0 + d as f32,
    };
    let r = eval::evaluate(
        &runs,
        |_, _, dr, d| if dr == 0 { rank_of(d) } else { 0.0 },
        25.0,
        1,
    );
    // Pair (db 1, queries of run 0) has no query: left out.
    assert_eq!(r.n_pairs, 1);
    assert_eq!(r.n_pairs_empty, 1);
    assert_eq!(r.at_1(), 0.0);
    assert_eq!(r.recall_at_n[1], 0.0);
    assert_eq!(r.recall_at_n[2], 100.0);
    assert_eq!(r.one_percent_n, 2.0);
    assert_eq!(r.recall_at_1pct, 0.0);
}

#[test]
fn pointnetvlad_test_regions() {
    let r = TestRule::parse("oxford", 150.0).unwrap();
    assert_eq!(r.centres.len(), 4);
    // Strictly inside p1's square, and its boundary (excluded, as `<`).
    assert!(r.contains(5735712.768124 + 149.0, 620084.402381 - 149.0));
    assert!(!r.contains(5735712.768124 + 150.0, 620084.402381));
    assert!(!r.contains(5735000.0, 620300.0));
    assert!(r.contains(5734749.303802, 619932.693364));
    let c = TestRule::parse("10,20; 500,600", 5.0).unwrap();
    assert!(c.contains(12.0, 24.0) && c.contains(500.0, 600.0) && !c.contains(16.0, 20.0));
    assert!(TestRule::parse("business", 150.0)
        .unwrap()
        .contains(0.0, 0.0));
    assert!(TestRule::parse("1,2,3", 150.0).is_err());
    assert!(TestRule::parse("", 150.0).is_err());
}

/// Writes `run/pointcloud_locations_20m.csv` and the `.bin` files.
fn write_pnv_run(dir: &Path, run: &str, rows: &[(u64, f64, f64, Vec<[f32; 3]>)]) {
    let rd = dir.join(run);
    std::fs::create_dir_all(rd.join("pointcloud_20m")).unwrap();
    let mut csv = String::from("timestamp,northing,easting\n");
    for (ts, n, e, pts) in rows {
        csv += &format!("{ts},{n},{e}\n");
        let bytes: Vec<u8> = pts
            .iter()
            .flat_map(|p| p.iter().flat_map(|v| (*v as f64).to_le_bytes()))
            .collect();
        std::fs::write(rd.join("pointcloud_20m").join(format!("{ts}.bin")), bytes).unwrap();
    }
    std::fs::write(rd.join("pointcloud_locations_20m.csv"), csv).unwrap();
}

#[test]
fn csv_layout_with_a_test_region() {
    let dir = tmpdir("csv");
    let pts = vec![[0.0f32, 0.0, 0.0]; 4];
    for (k, run) in ["run_a", "run_b", "run_c"].iter().enumerate() {
        let rows: Vec<_> = (0..6)
            .map(|i| (1000 * k as u64 + i, 50.0 * i as f64, 7.0, pts.clone()))
            .collect();
        write_pnv_run(&dir, run, &rows);
    }
    std::fs::create_dir_all(dir.join("not_a_run")).unwrap();
    // Squares of half-width 60 m around northing 100: 50, 100, 150 are inside.
    let opts = LayoutOptions {
        test_region: Some("100,7".into()),
        region_width: 60.0,
        runs: None,
        database: None,
    };
    let ds = eval::load_dataset(&dir, &opts).unwrap();
    assert_eq!(ds.layout, "pointnetvlad-csv");
    assert_eq!(ds.database, DbMode::All);
    assert_eq!(ds.runs.len(), 3);
    assert_eq!(ds.runs[0].database.len(), 6);
    assert_eq!(ds.runs[0].queries, vec![1, 2, 3]);
    assert!(ds.runs[1].database[0]
        .path
        .ends_with("run_b/pointcloud_20m/1000.bin"));
    let test_only = LayoutOptions {
        database: Some(DbMode::Test),
        runs: Some("run_a,run_c".into()),
        ..opts.clone()
    };
    let ds = eval::load_dataset(&dir, &test_only).unwrap();
    assert_eq!(ds.runs.len(), 2);
    assert_eq!(ds.runs[1].name, "run_c");
    assert_eq!(ds.runs[1].database.len(), 3);
    assert_eq!(ds.runs[1].queries, vec![0, 1, 2]);
    // PointNetVLAD's run indices need its 45 Oxford folders.
    let pnv = LayoutOptions {
        test_region: Some("oxford".into()),
        region_width: 150.0,
        runs: Some("pnv".into()),
        database: None,
    };
    assert!(eval::load_dataset(&dir, &pnv).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A tiny bpt benchmark: 3 runs over the same 8 places (run 1 reversed,
/// run 2 with noise; the same points of a place in every run), 6 test
/// places + 2 training places per run.
fn write_bpt_benchmark(dir: &Path) {
    let w = world(7);
    let mut runs_meta = Vec::new();
    for r in 0..3u64 {
        let name = format!("2024-01-0{}-00-00-00", r + 1);
        let mut rows = Vec::new();
        let mut test_ts = Vec::new();
        for k in 0..8u64 {
            let (x, y) = (60.0 + 45.0 * k as f64, 200.0 + 0.01 * r as f64);
            let heading = if r == 1 { std::f64::consts::PI } else { 0.0 };
            let noise = if r == 2 { 2e-3 } else { 0.0 };
            let ts = 1_700_000_000_000_000 + r * 1_000_000_000 + k * 1_000_000;
            rows.push((ts, y, x, submap(&w, x, y, heading, 256, noise, 1 + k)));
            if k < 6 {
                test_ts.push(ts);
            }
        }
        write_pnv_run(dir, &name, &rows);
        runs_meta.push(serde_json::json!({
            "name": name, "train": true, "test": true,
            "test_timestamps": test_ts,
            "train_timestamps": rows.iter().map(|r| r.0).filter(|t| !test_ts.contains(t)).collect::<Vec<_>>(),
        }));
    }
    let names: Vec<_> = runs_meta.iter().map(|r| r["name"].clone()).collect();
    let meta = serde_json::json!({
        "name": "tiny", "layout": {"submap_dir": "pointcloud_20m", "locations_csv": "pointcloud_locations_20m.csv"},
        "runs": runs_meta, "test_runs": names, "train_runs": names,
        "test": {"positive_radius_m": 25.0},
    });
    std::fs::write(dir.join("benchmark.json"), meta.to_string()).unwrap();
}

#[test]
fn bpt_layout_and_cli_eval() {
    let dir = tmpdir("bpt");
    let data = dir.join("bench");
    write_bpt_benchmark(&data);
    let ds = eval::load_dataset(&data, &LayoutOptions::default()).unwrap();
    assert_eq!(ds.layout, "bpt-benchmark");
    assert_eq!(ds.database, DbMode::Test);
    assert_eq!(ds.runs.len(), 3);
    assert!(ds
        .runs
        .iter()
        .all(|r| r.database.len() == 6 && r.queries == (0..6).collect::<Vec<_>>()));

    let model = dir.join("small.bpt");
    std::fs::write(&model, small_blob().bytes()).unwrap();
    let png = dir.join("recall.png");
    // `bpt-convert eval <model> --dataset <dataset>`; each call adds the rest.
    let eval_cli = |dataset: &Path| {
        let mut c = bin();
        c.args([
            "eval",
            model.to_str().unwrap(),
            "--dataset",
            dataset.to_str().unwrap(),
        ]);
        c
    };
    let out = run_ok(
        eval_cli(&data)
            .args(["--json", "--threads", "2", "--plot"])
            .arg(&png),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(v["recall_at_n"].as_array().unwrap().len(), 25);
    assert!(v["recall_at_1"].as_f64().is_some() && v["recall_at_1pct"].as_f64().is_some());
    // 3 runs: 6 ordered pairs, every query has a positive.
    assert_eq!(v["n_pairs"], 6);
    assert_eq!(v["n_queries"], 36);
    assert_eq!(v["n_submaps_described"], 18);
    assert_eq!(v["baseline"]["name"], "scan-context");
    // Places 45 m apart: Scan Context (rotation invariant) finds them all,
    // also in the reversed run.
    assert!(
        v["baseline"]["recall_at_1"].as_f64().unwrap() >= 90.0,
        "{v}"
    );
    assert!(v["ms_per_descriptor"].as_f64().unwrap() > 0.0);
    let png_bytes = std::fs::read(&png).unwrap();
    assert_eq!(&png_bytes[..8], b"\x89PNG\r\n\x1a\n");

    // Text mode, M2DP baseline.
    let out = run_ok(eval_cli(&data).args(["--baseline", "m2dp"]));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("BPT") && text.contains("m2dp") && text.contains("recall@1%"),
        "{text}"
    );

    // Not a dataset: exit 1 with a message.
    assert!(run_err(&mut eval_cli(&dir)).contains("error:"));
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------
// Baselines

fn rotate_z(pts: &[[f32; 3]], a: f64) -> Vec<[f32; 3]> {
    let (c, s) = (a.cos(), a.sin());
    pts.iter()
        .map(|p| {
            let (x, y) = (p[0] as f64, p[1] as f64);
            [(c * x - s * y) as f32, (s * x + c * y) as f32, p[2]]
        })
        .collect()
}

#[test]
fn scan_context_is_rotation_invariant() {
    let w = world(11);
    let a = submap(&w, 120.0, 140.0, 0.3, 4096, 0.0, 1);
    let b = submap(&w, 300.0, 90.0, 0.3, 4096, 0.0, 2);
    let sa = ScanContext::new(&a);
    assert_eq!(sa.grid.len(), 20 * 60);
    assert_eq!(sa.ring_key.len(), 20);
    assert!(sa.distance(&sa).0.abs() < 1e-5);
    let other = sa.distance(&ScanContext::new(&b)).0;
    // Multiples of the sector width: an exact column shift.
    for (deg, shift) in [(90.0f64, 15usize), (180.0, 30), (-48.0, 52)] {
        let r = ScanContext::new(&rotate_z(&a, deg.to_radians()));
        let (d, s) = sa.distance(&r);
        assert!(d < 0.02, "rotation {deg}: distance {d}");
        assert_eq!(s, shift, "rotation {deg}");
        let (df, sf) = sa.distance_fast(&r);
        assert!(df >= d && df < 0.02 && sf == shift, "fast: {df} {sf}");
        assert!((sa.ring_key_distance(&r)).abs() < 1e-3);
    }
    // Any angle: close to zero, far below another place.
    for deg in [13.0f64, 137.0, 251.0] {
        let d = sa
            .distance(&ScanContext::new(&rotate_z(&a, deg.to_radians())))
            .0;
        assert!(
            d < 0.1 && d < 0.5 * other,
            "rotation {deg}: {d} vs other place {other}"
        );
    }
}

#[test]
fn m2dp_is_rotation_invariant() {
    let w = world(13);
    let a = submap(&w, 200.0, 200.0, 0.0, 4096, 0.0, 3);
    let b = submap(&w, 80.0, 330.0, 0.0, 4096, 0.0, 4);
    let da = m2dp(&a);
    assert_eq!(da.len(), 192);
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    let l2 = |x: &[f32], y: &[f32]| eval::l2_sq(x, y).sqrt();
    assert!(da.iter().all(|v| v.is_finite() && *v >= -1e-6));
    assert!((norm(&da[..64]) - 1.0).abs() < 1e-4 && (norm(&da[64..]) - 1.0).abs() < 1e-4);
    let other = l2(&da, &m2dp(&b));
    for deg in [90.0f64, 33.0, 200.0] {
        let d = l2(&da, &m2dp(&rotate_z(&a, deg.to_radians())));
        assert!(
            d < 0.05 && d < 0.3 * other,
            "rotation {deg}: {d} vs other place {other}"
        );
    }
}

// ---------------------------------------------------------------------------
// Demo

/// A tiny sequence: 16 places along a street, driven out (frames 0..16)
/// and again over the first 10 in the same direction (frames 16..26), with
/// small noise (the same places give nearly the same clouds); submaps of
/// 256 points.
fn write_sequence(dir: &Path) -> usize {
    let w = world(5);
    std::fs::create_dir_all(dir).unwrap();
    let mut pts = Vec::new();
    let mut poses = String::from("index,timestamp,easting,northing,heading\n");
    let mut k = 0;
    for lap in 0..2 {
        let n = if lap == 0 { 16 } else { 10 };
        for i in 0..n {
            let (x, y) = (40.0 + 25.0 * i as f64, 150.0 + 0.01 * lap as f64);
            pts.extend(submap(&w, x, y, 0.0, 256, 1e-3, 100 + i as u64));
            poses += &format!("{k},{},{x},{y},0.0\n", 1_000_000 * k as u64);
            k += 1;
        }
    }
    bpt_convert::cloud::write_npy(&dir.join("submaps.npy"), &pts).unwrap();
    std::fs::write(dir.join("poses.csv"), poses).unwrap();
    std::fs::write(
        dir.join("sequence.json"),
        serde_json::json!({"count": k, "points_per_submap": 256}).to_string(),
    )
    .unwrap();
    k
}

#[test]
fn demo_on_a_tiny_sequence() {
    let dir = tmpdir("demo");
    let seq_dir = dir.join("seq");
    let n = write_sequence(&seq_dir);
    let seq = demo::load_sequence(&seq_dir).unwrap();
    assert_eq!(seq.submaps.len(), n);
    assert_eq!(seq.poses.len(), n);
    assert!(seq.submaps.iter().all(|s| s.len() == 256));
    let blob = small_blob();
    let model = bpt_rt::Model::from_bytes(blob.bytes()).unwrap();
    let cfg = DemoConfig {
        exclude: 4,
        threshold: Threshold::Ratio(0.5),
        gt_radius: 10.0,
        views: Views::default(),
    };
    let rep = demo::run_loop_closure(&model, &seq, &cfg).unwrap();
    // Frames 16..26 revisit places 0..10; nothing else is
    // within 10 m of an eligible frame (places are 25 m apart).
    let revisits: Vec<usize> = rep
        .frames
        .iter()
        .filter(|f| f.revisit)
        .map(|f| f.frame)
        .collect();
    assert_eq!(revisits, (16..26).collect::<Vec<_>>());
    assert_eq!(rep.n_revisits, 10);
    assert_eq!(rep.placedb_type, "PlaceDb<512, 128, 4>");
    assert!(rep.placedb_bytes >= 512 * 128 * 4);
    assert_eq!(rep.arena_bytes, model.arena_bytes(256));
    // The first frames (nothing eligible yet) have no candidate.
    assert!(rep.frames[..=cfg.exclude].iter().all(|f| f.best.is_none()));
    // Near-identical clouds: even random weights find most revisits.
    assert!(rep.n_true >= 7, "{:?}\n{:?}", rep.closures, rep.frames);
    assert!(rep.precision() >= 0.7, "{:?}", rep.closures);
    for c in &rep.closures {
        assert!(c.frame > c.matched + cfg.exclude);
        assert_eq!(c.correct, c.gt_distance_m <= 10.0);
    }
    // An absolute threshold of 0 accepts nothing.
    let none = demo::run_loop_closure(
        &model,
        &seq,
        &DemoConfig {
            threshold: Threshold::Absolute(-1.0),
            ..cfg.clone()
        },
    )
    .unwrap();
    assert!(none.closures.is_empty());
    // The sweep ends at the recall of "accept every nearest match".
    let sw = demo::sweep(&rep, true);
    let all_correct = rep.frames.iter().filter(|f| f.best_correct).count();
    assert!((sw.last().unwrap().1 - all_correct as f64 / 10.0).abs() < 1e-12);

    // Yaw views: the view 0 alone is the single-view run, bit for bit.
    let one = demo::run_loop_closure(
        &model,
        &seq,
        &DemoConfig {
            views: Views::radians(&[0.0]),
            ..cfg.clone()
        },
    )
    .unwrap();
    assert_eq!(one.frames, rep.frames);
    assert_eq!(one.arena_bytes, model.arena_bytes_views(256));
    // Three views: every frame's nearest eligible entry is the brute-force
    // nearest over descriptors computed with describe_views directly.
    let yaws = [0.0f32, 10f32.to_radians(), -10f32.to_radians()];
    let views = demo::run_loop_closure(
        &model,
        &seq,
        &DemoConfig {
            views: Views::radians(&yaws),
            ..cfg.clone()
        },
    )
    .unwrap();
    let mut arena = vec![0u8; model.arena_bytes_views(256)];
    let descs: Vec<Vec<f32>> = seq
        .submaps
        .iter()
        .map(|p| {
            let mut d = vec![0f32; model.d_out()];
            model.describe_views(p, &yaws, &mut arena, &mut d).unwrap();
            d
        })
        .collect();
    let l2 = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y) * (x - y))
            .sum::<f32>()
            .sqrt()
    };
    for f in &views.frames {
        let want = (0..(f.frame.saturating_sub(cfg.exclude)))
            .map(|j| (j, l2(&descs[f.frame], &descs[j])))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match (f.best, want) {
            (None, None) => {}
            (Some((j, d, _)), Some((wj, wd))) => {
                assert_eq!(j, wj, "frame {}", f.frame);
                assert!(
                    (d - wd).abs() <= 1e-4 * wd.max(1.0),
                    "frame {}: {d} vs {wd}",
                    f.frame
                );
            }
            (got, want) => panic!("frame {}: {got:?} vs {want:?}", f.frame),
        }
    }
    assert_ne!(views.frames, rep.frames, "the views changed nothing");

    // The CLI draws the PNG and prints the summary.
    let model_path = dir.join("small.bpt");
    std::fs::write(&model_path, blob.bytes()).unwrap();
    let png = dir.join("demo.png");
    let demo_args = [
        "--model",
        model_path.to_str().unwrap(),
        "--sequence",
        seq_dir.to_str().unwrap(),
        "--exclude",
        "4",
        "--png",
        png.to_str().unwrap(),
    ];
    let out = run_ok(bin().arg("demo").args(demo_args));
    let text = String::from_utf8_lossy(&out.stdout);
    for want in [
        "recall",
        "precision",
        "ms per descriptor",
        "arena",
        "PlaceDb<512, 128, 4>",
        "blob",
    ] {
        assert!(text.contains(want), "missing '{want}' in:\n{text}");
    }
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
    // JSON mode.
    let out = run_ok(bin().args(["demo", "--json"]).args(demo_args));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"], 26);
    assert_eq!(v["revisiting_frames"], 10);
    assert!(v["yaw_views_deg"].is_null());
    let out = run_ok(
        bin()
            .args(["demo", "--json", "--yaw-views", "0,10,-10"])
            .args(demo_args),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["yaw_views_deg"], serde_json::json!([0.0, 10.0, -10.0]));
    assert_eq!(v["arena_bytes"], model.arena_bytes_views(256));
    let out = run_ok(bin().args(["demo", "--yaw-views", "0,10"]).args(demo_args));
    assert!(String::from_utf8_lossy(&out.stdout).contains("yaw views [0.0, 10.0] degrees"));
    // A missing model is a clear error.
    let e = run_err(bin().args([
        "demo",
        "--model",
        dir.join("nope.bpt").to_str().unwrap(),
        "--sequence",
        seq_dir.to_str().unwrap(),
    ]));
    assert!(e.contains("not found"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn shipped_sample_sequence_loads() {
    let dir = root().join("models/samples/sequence");
    if !dir.join("submaps.npy").is_file() {
        eprintln!("no shipped sample sequence; skipped");
        return;
    }
    let seq = demo::load_sequence(&dir).unwrap();
    assert!(seq.submaps.len() >= 150, "{} submaps", seq.submaps.len());
    assert!(seq.submaps.iter().all(|s| s.len() == 4096));
    assert!(seq
        .submaps
        .iter()
        .flatten()
        .all(|p| p.iter().all(|v| v.is_finite() && v.abs() <= 1.0)));
}
