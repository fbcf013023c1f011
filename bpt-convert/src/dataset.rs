//! `bpt-convert dataset --kitti SEQUENCE_DIR -o DIR`: a KITTI odometry
//! sequence written in the PointNetVLAD benchmark layout.
//!
//! ```text
//! SEQUENCE_DIR/velodyne/000000.bin ...   float32 x, y, z, intensity
//! SEQUENCE_DIR/poses.txt                 3x4 camera-0 poses (or ../../poses/NN.txt, or --poses)
//! SEQUENCE_DIR/calib.txt                 Tr: velodyne -> camera-0 (optional)
//! SEQUENCE_DIR/times.txt                 seconds (optional)
//!
//! DIR/RUN/pointcloud_20m/TIMESTAMP.bin   N x float64 x, y, z submaps
//! DIR/RUN/pointcloud_locations_20m.csv   timestamp,northing,easting
//! DIR/RUN/bpt_submap.json                how the submaps were made
//! ```
//!
//! Submap centres are placed along the trajectory every `--spacing` metres
//! of travelled distance; each submap merges the scans within
//! `--distance / 2` of its centre (travelled distance), in the LiDAR frame of
//! the centre scan, through the same [`bpt_rt::submap`] steps as on the
//! device. `docs/SUBMAP.md` ("Host side") has the details.

use crate::accumulate::{
    build_accumulated, lidar_poses, read_poses, read_times, travelled, Mat4, PosedScan, ScanFormat,
};
use crate::blobfile::write_atomic;
use crate::submap_cmd::{pnv_bin_bytes, resolve_calib, SubmapOpts};
use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

/// Directory of the submaps inside a run (PointNetVLAD's name, whatever `--distance`).
pub const SUBMAP_DIR: &str = "pointcloud_20m";
/// Locations file inside a run.
pub const LOCATIONS_CSV: &str = "pointcloud_locations_20m.csv";

/// `bpt-convert dataset` arguments.
#[derive(Args, Clone, Debug)]
pub struct DatasetArgs {
    /// KITTI odometry sequence directory (velodyne/*.bin, poses.txt, calib.txt, times.txt).
    #[arg(long, value_name = "SEQUENCE_DIR")]
    pub kitti: PathBuf,
    /// Output dataset root; the run goes to DIR/RUN.
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// Run name (default: the sequence directory's name).
    #[arg(long)]
    pub run: Option<String>,
    /// Travelled distance merged into one submap (m); 0 = single scans.
    #[arg(long, default_value_t = 20.0)]
    pub distance: f64,
    /// Travelled distance between submap centres (m); 0 = every scan.
    #[arg(long, default_value_t = 10.0)]
    pub spacing: f64,
    /// Poses file (default: SEQUENCE_DIR/poses.txt, or the KITTI layout's
    /// poses/NN.txt two levels up).
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// KITTI calib.txt (default: SEQUENCE_DIR/calib.txt if present).
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Take the poses as LiDAR poses (ignore calib.txt).
    #[arg(long)]
    pub no_calib: bool,
    /// Write at most this many submaps (0 = all).
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
    /// Replace an existing run.
    #[arg(long)]
    pub force: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    #[command(flatten)]
    pub opts: SubmapOpts,
}

/// A progress bar on stderr (hidden when stderr is not a terminal or when
/// `show` is false).
pub fn progress(len: u64, what: &str, show: bool) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    let tpl = format!("{{elapsed_precise}} [{{wide_bar}}] {{pos}}/{{len}} {what} (eta {{eta}})");
    if let Ok(style) = ProgressStyle::with_template(&tpl) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// One submap of a sequence: scans `start..end`, centred on scan `centre`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// First scan (inclusive).
    pub start: usize,
    /// Last scan (exclusive).
    pub end: usize,
    /// Centre scan (`start <= centre < end`).
    pub centre: usize,
}

/// The submap windows of a trajectory with cumulative distances `dist`
/// (non-decreasing): centres every `spacing` metres from the first scan at
/// least `distance / 2` from the start, up to the last one at least
/// `distance / 2` from the end; each window holds the scans within
/// `distance / 2` of its centre. A trajectory shorter than `distance` gives
/// one window of all scans centred at the middle (see
/// [`crate::accumulate::centre_index`]).
pub fn windows(dist: &[f64], distance: f64, spacing: f64) -> Vec<Window> {
    let n = dist.len();
    if n == 0 {
        return Vec::new();
    }
    let half = distance.max(0.0) * 0.5;
    let (first, last) = (dist[0], dist[n - 1]);
    let mut out = Vec::new();
    let mut next = f64::NEG_INFINITY;
    for c in 0..n {
        let d = dist[c];
        if d < first + half || d > last - half || d < next {
            continue;
        }
        let (start, end) = if half > 0.0 {
            (
                dist.partition_point(|&x| x < d - half),
                dist.partition_point(|&x| x <= d + half),
            )
        } else {
            (c, c + 1)
        };
        out.push(Window {
            start,
            end,
            centre: c,
        });
        next = d + spacing.max(0.0);
        if spacing <= 0.0 {
            next = f64::NEG_INFINITY;
        }
    }
    if out.is_empty() {
        out.push(Window {
            start: 0,
            end: n,
            centre: crate::accumulate::centre_index(dist),
        });
    }
    out
}

/// Finds the poses file of a KITTI sequence directory.
fn find_poses(seq: &Path) -> Option<PathBuf> {
    let here = seq.join("poses.txt");
    if here.is_file() {
        return Some(here);
    }
    // dataset/sequences/NN  ->  dataset/poses/NN.txt
    let name = seq.file_name()?.to_str()?;
    let p = seq
        .parent()?
        .parent()?
        .join("poses")
        .join(format!("{name}.txt"));
    p.is_file().then_some(p)
}

/// What [`run`] wrote.
#[derive(Clone, Debug, Default)]
pub struct DatasetSummary {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Submaps written.
    pub written: usize,
    /// Windows skipped because no point survived (warned).
    pub skipped: usize,
    /// Scans in the sequence.
    pub scans: usize,
    /// Trajectory length (m).
    pub length_m: f64,
}

/// Runs `bpt-convert dataset`.
pub fn run(args: &DatasetArgs) -> Result<()> {
    let s = convert_sequence(args)?;
    eprintln!(
        "wrote {} submaps to {} ({} scans, {:.1} m of trajectory{})",
        s.written,
        s.run_dir.display(),
        s.scans,
        s.length_m,
        if s.skipped > 0 {
            format!(", {} windows skipped: no usable points", s.skipped)
        } else {
            String::new()
        }
    );
    Ok(())
}

/// Converts the sequence (see the module documentation).
pub fn convert_sequence(args: &DatasetArgs) -> Result<DatasetSummary> {
    let cfg = args.opts.config()?;
    if !(args.distance.is_finite() && args.distance >= 0.0) {
        bail!("--distance must be >= 0");
    }
    if !(args.spacing.is_finite() && args.spacing >= 0.0) {
        bail!("--spacing must be >= 0");
    }
    let seq = &args.kitti;
    let vdir = seq.join("velodyne");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&vdir)
        .with_context(|| format!("cannot list {}", vdir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("bin")))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("no .bin scans in {}", vdir.display());
    }
    // Frame number of every scan (KITTI: 000123.bin), else its position.
    let frames: Vec<usize> = match files
        .iter()
        .map(|p| p.file_stem()?.to_str()?.parse::<usize>().ok())
        .collect::<Option<Vec<_>>>()
    {
        Some(v) => v,
        None => (0..files.len()).collect(),
    };
    let max_frame = frames.iter().copied().max().unwrap_or(0);

    let poses_path = match &args.poses {
        Some(p) => p.clone(),
        None => find_poses(seq).with_context(|| {
            format!(
                "no poses.txt in {} (KITTI test sequences 11-21 have no ground-truth poses; \
                 pass --poses with estimated ones)",
                seq.display()
            )
        })?,
    };
    let track = read_poses(&poses_path)?;
    if track.poses.len() <= max_frame {
        bail!(
            "{} has {} poses but the scans go up to frame {max_frame}",
            poses_path.display(),
            track.poses.len()
        );
    }
    let calib_path = args.calib.clone().or_else(|| {
        let c = seq.join("calib.txt");
        c.is_file().then_some(c)
    });
    let calib = resolve_calib(&poses_path, &track, calib_path.as_deref(), args.no_calib)?;
    let lidar_all = lidar_poses(&track, calib.as_ref());
    let lidar: Vec<Mat4> = frames.iter().map(|&f| lidar_all[f]).collect();

    let times_path = seq.join("times.txt");
    let stamps: Vec<i64> = if times_path.is_file() {
        let t = read_times(&times_path)?;
        if t.len() <= max_frame {
            bail!(
                "{} has {} times but the scans go up to frame {max_frame}",
                times_path.display(),
                t.len()
            );
        }
        frames
            .iter()
            .map(|&f| (t[f] * 1e6).round() as i64)
            .collect()
    } else {
        eprintln!("note: no times.txt; timestamps are frame * 100000 us (10 Hz)");
        frames.iter().map(|&f| f as i64 * 100_000).collect()
    };

    let run_name = match &args.run {
        Some(r) => r.clone(),
        None => seq
            .canonicalize()
            .ok()
            .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "run".into()),
    };
    if run_name.is_empty() || run_name.contains(['/', '\\']) || run_name == ".." {
        bail!("bad run name {run_name:?}");
    }
    let run_dir = args.output.join(&run_name);
    let csv_path = run_dir.join(LOCATIONS_CSV);
    if csv_path.exists() && !args.force {
        bail!(
            "{} exists; pass --force to replace the run",
            csv_path.display()
        );
    }
    let sub_dir = run_dir.join(SUBMAP_DIR);
    if args.force && sub_dir.is_dir() {
        std::fs::remove_dir_all(&sub_dir)
            .with_context(|| format!("cannot clear {}", sub_dir.display()))?;
    }
    std::fs::create_dir_all(&sub_dir)
        .with_context(|| format!("cannot create {}", sub_dir.display()))?;

    let dist = travelled(&lidar);
    let mut wins = windows(&dist, args.distance, args.spacing);
    let length = dist.last().copied().unwrap_or(0.0);
    if length < args.distance {
        eprintln!(
            "warning: the trajectory is {length:.1} m, shorter than --distance {}: one submap of \
             all scans",
            args.distance
        );
    }
    if args.limit > 0 {
        wins.truncate(args.limit);
    }
    // With a calibration the poses are KITTI camera-0 poses (x right, y down,
    // z forward): the ground plane is x-z, so easting = x, northing = z.
    // Without one they are LiDAR poses in a z-up world: easting = x,
    // northing = y.
    let north_axis = if calib.is_some() { 2 } else { 1 };

    let bar = progress(wins.len() as u64, "submaps", !args.quiet);
    let mut csv = String::from("timestamp,northing,easting\n");
    let mut summary = DatasetSummary {
        run_dir: run_dir.clone(),
        scans: files.len(),
        length_m: length,
        ..Default::default()
    };
    for w in &wins {
        let scans: Vec<PosedScan> = (w.start..w.end)
            .map(|i| PosedScan {
                path: files[i].clone(),
                pose: lidar[i],
            })
            .collect();
        let res = build_accumulated(&cfg, &scans, w.centre - w.start, ScanFormat::Kitti, || {});
        bar.inc(1);
        let ts = stamps[w.centre];
        match res {
            Ok((out, _, _)) => {
                let path = sub_dir.join(format!("{ts}.bin"));
                write_atomic(&path, &pnv_bin_bytes(&out))?;
                let p = lidar[w.centre];
                csv.push_str(&format!("{ts},{},{}\n", p[north_axis][3], p[0][3]));
                summary.written += 1;
            }
            Err(e) if e.to_string().starts_with("no usable points") => {
                bar.suspend(|| {
                    eprintln!(
                        "warning: submap at {} skipped: {e}",
                        files[w.centre].display()
                    )
                });
                summary.skipped += 1;
            }
            Err(e) => {
                bar.abandon();
                return Err(e.context(format!("submap at {}", files[w.centre].display())));
            }
        }
    }
    bar.finish_and_clear();
    write_atomic(&csv_path, csv.as_bytes())?;
    let meta = serde_json::json!({
        "source": seq.to_string_lossy(),
        "poses": poses_path.to_string_lossy(),
        "calib": calib.is_some(),
        "distance_m": args.distance,
        "spacing_m": args.spacing,
        "submaps": summary.written,
        "skipped": summary.skipped,
        "scans": files.len(),
        "trajectory_m": length,
        "frame": "LiDAR frame of the centre scan of each window",
        "locations": if north_axis == 2 { "KITTI camera-0 world: northing = z, easting = x (m)" } else { "northing = y, easting = x (m)" },
        "timestamps": if times_path.is_file() { "round(times.txt * 1e6) microseconds" } else { "frame * 100000 microseconds" },
        "config": format!("{cfg:?}"),
    });
    write_atomic(
        &run_dir.join("bpt_submap.json"),
        serde_json::to_string_pretty(&meta)?.as_bytes(),
    )?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_placement() {
        let d: Vec<f64> = (0..11).map(|i| i as f64).collect(); // 0..10 m, 1 m steps
        let w = windows(&d, 4.0, 3.0);
        assert_eq!(
            w,
            vec![
                Window {
                    start: 0,
                    end: 5,
                    centre: 2
                },
                Window {
                    start: 3,
                    end: 8,
                    centre: 5
                },
                Window {
                    start: 6,
                    end: 11,
                    centre: 8
                },
            ]
        );
        // single scans every 5 m
        let w = windows(&d, 0.0, 5.0);
        assert_eq!(w.iter().map(|w| w.centre).collect::<Vec<_>>(), [0, 5, 10]);
        assert!(w.iter().all(|w| w.end == w.start + 1));
        // too short: one window of everything
        let w = windows(&d, 40.0, 10.0);
        assert_eq!(
            w,
            vec![Window {
                start: 0,
                end: 11,
                centre: 5
            }]
        );
        // stationary sensor: every scan within the window
        let w = windows(&[0.0; 4], 0.0, 0.0);
        assert_eq!(w.len(), 4);
    }
}
