//! Real LiDAR places: does the shipped model tell frames of one recording
//! from frames of other recordings?
//!
//! Every real scan of `tests/fixtures/real/` (made by `models/real_scans.py
//! extract`; test data only, never for training or tuning) goes through the
//! device pipeline: the streaming submap builder (`bpt_rt::submap`, the
//! default configuration of `bpt-convert describe --raw`), then
//! `bpt_rt::Model::describe` with the blob `models/default.bpt`, read at run
//! time (`BPT_REAL_PLACES_MODEL=PATH` picks another blob; a relative path is
//! taken from the repository root). The L2 distance
//! matrix of the descriptors is printed with, per recording of several
//! frames, the nearest other frame of each frame and the ratio
//! (max same-recording distance) / (min cross-recording distance).
//!
//! The assertion: recall@1 = 100 % on same-recording retrieval, i.e. for
//! every frame of a recording with several frames, its nearest other frame
//! (over all frames of all recordings) is from the same recording. A tie
//! with a frame of another recording counts as a miss.
//!
//! ```text
//! cargo test -p bpt-convert --test real_places -- --nocapture
//! ```

use bpt_convert::accumulate::{read_scan, ScanFormat};
use bpt_convert::blobfile::AlignedBytes;
use bpt_rt::submap::{submap_scratch_bytes, SubmapBuilder, SubmapConfig, SubmapStats};
use bpt_rt::Model;
use std::path::PathBuf;

/// The recordings and their frames (files of `tests/fixtures/real/`, named
/// in its `LICENSE-NOTICE.md`). Frames of one recording are consecutive
/// frames of one sensor (0.1 s apart; `os1_128`: about 0.25 m apart).
const RECORDINGS: &[(&str, &[&str])] = &[
    // several frames
    (
        "os1_128",
        &["os1_128_f0.npy", "os1_128_f1.npy", "os1_128_f2.npy"],
    ),
    (
        "os0_128_v301",
        &["os0_128_v301_f0.npy", "os0_128_v301_f1.npy"],
    ),
    ("os0_8", &["os0_8_f0.npy", "os0_8_f1.npy", "os0_8_f2.npy"]),
    // one frame
    ("os1_32_g", &["os1_32_g.npy"]),
    ("vlp16_pcdrs", &["vlp16_pcdrs.pcd"]),
    ("os0_128_pd1", &["os0_128_pd1.npy"]),
    ("os1_128_pd2", &["os1_128_pd2.npy"]),
    ("os0_128_u1", &["os0_128_u1.npy"]),
    ("os0_32_u1", &["os0_32_u1.npy"]),
    ("os1_64", &["os1_64.npy"]),
    ("os2_128_u1", &["os2_128_u1.npy"]),
    ("os2_32_u0", &["os2_32_u0.npy"]),
];

/// Points handed to the builder per `push`, as a driver delivers them.
const CHUNK: usize = 1024;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn real_dir() -> PathBuf {
    root().join("tests/fixtures/real")
}

fn model_path() -> PathBuf {
    match std::env::var_os("BPT_REAL_PLACES_MODEL") {
        // Relative to the repository root (cargo runs tests in the crate's directory).
        Some(p) => root().join(p),
        None => root().join("models/default.bpt"),
    }
}

/// Points per submap, as `describe --raw`: 4096, or the model's `s1_points`
/// if larger.
fn submap_points(model: &Model) -> usize {
    (model.config().s1_points as usize).max(4096)
}

struct Frame {
    name: &'static str,
    recording: usize,
    descriptor: Vec<f32>,
    stats: SubmapStats,
}

/// Submap (streaming builder, `describe --raw` configuration) and
/// descriptor of every frame.
fn describe_all(model: &Model) -> Vec<Frame> {
    let cfg = SubmapConfig {
        n_points: submap_points(model),
        ..SubmapConfig::DEFAULT
    };
    let mut scratch = vec![0u8; submap_scratch_bytes(&cfg)];
    let mut submap = vec![[0f32; 3]; cfg.n_points];
    let mut arena = vec![0u8; model.arena_bytes(cfg.n_points)];
    let mut frames = Vec::new();
    for (r, (_, files)) in RECORDINGS.iter().enumerate() {
        for &name in files.iter() {
            let scan = read_scan(&real_dir().join(name), ScanFormat::Auto)
                .unwrap_or_else(|e| panic!("{name}: {e:#}"));
            let mut b = SubmapBuilder::new(cfg, &mut scratch).expect("builder");
            for chunk in scan.chunks(CHUNK) {
                b.push(chunk).expect("push");
            }
            let stats = b
                .finish(&mut submap)
                .unwrap_or_else(|e| panic!("{name}: submap: {e}"));
            let mut descriptor = vec![0f32; model.d_out()];
            model
                .describe(&submap, &mut arena, &mut descriptor)
                .unwrap_or_else(|e| panic!("{name}: describe: {e}"));
            assert!(
                descriptor.iter().all(|v| v.is_finite()),
                "{name}: non-finite descriptor"
            );
            frames.push(Frame {
                name,
                recording: r,
                descriptor,
                stats,
            });
        }
    }
    frames
}

fn l2(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = f64::from(*x) - f64::from(*y);
            d * d
        })
        .sum::<f64>()
        .sqrt()
}

#[test]
fn frames_of_one_recording_are_nearest_to_each_other() {
    let path = model_path();
    let blob = AlignedBytes::read(&path).unwrap_or_else(|e| panic!("{e:#}"));
    let model =
        Model::from_bytes(blob.bytes()).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let frames = describe_all(&model);
    let n = frames.len();
    let dist: Vec<Vec<f64>> = frames
        .iter()
        .map(|a| {
            frames
                .iter()
                .map(|b| l2(&a.descriptor, &b.descriptor))
                .collect()
        })
        .collect();

    eprintln!(
        "model {} ({} bytes, d_out {}), {} frames of {} recordings, submaps of {} points",
        path.display(),
        blob.bytes().len(),
        model.d_out(),
        n,
        RECORDINGS.len(),
        submap_points(&model),
    );
    eprintln!("\n  # frame                  returns  voxels  kept  dupl.");
    for (i, f) in frames.iter().enumerate() {
        let s = &f.stats;
        eprintln!(
            "{i:>3} {:<22} {:>8} {:>7} {:>5} {:>6}",
            f.name,
            s.points_pushed - s.non_finite,
            s.voxels,
            s.kept_voxels,
            s.duplicated
        );
    }
    eprintln!("\nL2 distance matrix (rows and columns: the frames above)");
    let mut head = String::from("   ");
    for j in 0..n {
        head += &format!(" {j:>6}");
    }
    eprintln!("{head}");
    for (i, row) in dist.iter().enumerate() {
        let mut line = format!("{i:>3}");
        for v in row {
            line += &format!(" {v:>6.3}");
        }
        eprintln!("{line}");
    }

    eprintln!("\nsame-recording retrieval (nearest other frame of each frame)");
    let mut queries = 0;
    let mut hits = 0;
    let mut misses = Vec::new();
    for (r, (rec, files)) in RECORDINGS.iter().enumerate() {
        if files.len() < 2 {
            continue;
        }
        let members: Vec<usize> = (0..n).filter(|&i| frames[i].recording == r).collect();
        let mut max_same = 0f64;
        let mut min_cross = f64::INFINITY;
        for &i in &members {
            let same = members
                .iter()
                .filter(|&&j| j != i)
                .map(|&j| dist[i][j])
                .fold(f64::INFINITY, f64::min);
            let (nn_cross, cross) = (0..n)
                .filter(|&j| frames[j].recording != r)
                .map(|j| (j, dist[i][j]))
                .fold(
                    (usize::MAX, f64::INFINITY),
                    |a, b| if b.1 < a.1 { b } else { a },
                );
            for &j in &members {
                max_same = max_same.max(dist[i][j]);
            }
            min_cross = min_cross.min(cross);
            queries += 1;
            let ok = same < cross;
            if ok {
                hits += 1;
            } else {
                misses.push(format!(
                    "{}: nearest other frame {} ({cross:.4}), nearest of its own recording {same:.4}",
                    frames[i].name, frames[nn_cross].name
                ));
            }
            eprintln!(
                "  {:<22} same {same:>8.4}  other {cross:>8.4} ({})  {}",
                frames[i].name,
                frames[nn_cross].name,
                if ok { "ok" } else { "MISS" }
            );
        }
        eprintln!(
            "  {rec}: max same-recording / min cross-recording distance = {max_same:.4} / {min_cross:.4} = {:.3}",
            max_same / min_cross
        );
    }
    eprintln!(
        "recall@1 (same recording): {hits}/{queries} = {:.1} %",
        100.0 * hits as f64 / queries as f64
    );
    assert!(
        queries >= 8,
        "expected at least 8 frames of multi-frame recordings"
    );
    assert!(
        misses.is_empty(),
        "{} of {queries} frames have a frame of another recording as nearest neighbour:\n{}",
        misses.len(),
        misses.join("\n")
    );
}

#[test]
fn every_real_scan_is_listed_and_licensed() {
    let notice = std::fs::read_to_string(real_dir().join("LICENSE-NOTICE.md")).unwrap();
    let listed: Vec<&str> = RECORDINGS
        .iter()
        .flat_map(|(_, f)| f.iter().copied())
        .collect();
    let mut on_disk = Vec::new();
    for e in std::fs::read_dir(real_dir()).unwrap() {
        let name = e.unwrap().file_name().into_string().unwrap();
        if name.ends_with(".npy") || name.ends_with(".pcd") {
            on_disk.push(name);
        }
    }
    on_disk.sort();
    let mut want: Vec<String> = listed.iter().map(|s| s.to_string()).collect();
    want.sort();
    assert_eq!(on_disk, want, "scan files on disk vs RECORDINGS");
    for f in listed {
        assert!(notice.contains(f), "LICENSE-NOTICE.md does not name {f}");
        let scan = read_scan(&real_dir().join(f), ScanFormat::Auto).unwrap();
        assert!(scan.len() <= 32768, "{f}: {} points", scan.len());
    }
}
