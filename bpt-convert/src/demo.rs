//! `bpt-convert demo`: loop closure on a recorded sequence through
//! [`bpt_rt::placedb::PlaceDb`], checked against the ground-truth poses.
//!
//! For every submap of the sequence, in order:
//!
//! 1. describe it with the runtime ([`bpt_rt::Model::describe`], one arena);
//! 2. query the place database for the nearest stored descriptor (L2),
//!    excluding the `--exclude` most recent frames (consecutive submaps
//!    overlap and would trivially match);
//! 3. report a loop closure when that nearest descriptor is close enough
//!    (the threshold below);
//! 4. add the descriptor (ring-buffer mode: the oldest entry is evicted
//!    when the database is full).
//!
//! **Ground truth** comes from the poses: frame `i` *revisits* a place when
//! some frame `j` that is eligible for the query (in the database and older
//! than the exclusion window) lies within `--gt-radius` metres (25 m, the
//! positive radius of the PointNetVLAD protocol that `eval` uses). A
//! detected closure `i -> j` is *true* when frame `j` lies within
//! `--gt-radius` of frame `i`. Recall = true closures / revisiting frames;
//! precision = true closures / detected closures.
//!
//! **Threshold.** The descriptor is not normalised (MODEL-READING.md), so
//! an absolute distance depends on the model. The default is relative and
//! uses only what the device has at query time: the nearest distance `d1`
//! is accepted when `d1 <= ratio * median(d)`, `median(d)` the median
//! distance from the query to every eligible stored descriptor (`--ratio`,
//! default 0.55: the largest ratio whose precision is at least 90 % on the
//! benchmark's training split for the shipped model,
//! `models/calibrate_demo.py`; models/MODEL_CARD.md). `--threshold T` sets
//! an absolute L2 distance instead.
//! The demo also prints the precision/recall trade-off over all thresholds
//! of the chosen kind, so another operating point can be picked knowingly.
//!
//! The sequence folder (`models/samples/sequence`, written by
//! `models/make_sample_sequence.py`) holds `submaps.npy` (`(M * P, 3)`,
//! float16 or float32: submap `k` is rows `k*P .. (k+1)*P`), `poses.csv`
//! (`index,timestamp,easting,northing,heading`) and `sequence.json`
//! (`points_per_submap` = `P`).

use crate::cloud::{self, CloudFormat};
use crate::views::Views;
use anyhow::{anyhow, bail, Context, Result};
use bpt_rt::placedb::{Match, PlaceDb};
use bpt_rt::Model;
use clap::Args;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Capacity of the demo's place database (ring buffer).
pub const DEMO_CAPACITY: usize = 512;

/// Default `--ratio`, calibrated for the shipped model
/// (`models/calibrate_demo.py`, models/MODEL_CARD.md). The firmware's
/// `tests/firmware/run.sh` reads this line, so that `placedb-m4` runs at the
/// demo's operating point: keep it one literal on one line.
pub const DEMO_RATIO: f32 = 0.55;

/// Arguments of `bpt-convert demo`.
#[derive(Args, Debug, Clone)]
pub struct DemoArgs {
    /// Model blob.
    #[arg(long, default_value = "models/default.bpt")]
    pub model: PathBuf,
    /// Sequence folder (submaps.npy, poses.csv, sequence.json).
    #[arg(long, default_value = "models/samples/sequence")]
    pub sequence: PathBuf,
    /// Output PNG: the trajectory with the detected loop closures.
    #[arg(long, default_value = "demo.png")]
    pub png: PathBuf,
    /// Most recent frames excluded from a query (not loop candidates).
    #[arg(long, default_value_t = 20)]
    pub exclude: usize,
    /// Relative threshold: accept the nearest match when its distance is at
    /// most RATIO x the median distance to the eligible stored descriptors.
    #[arg(long, default_value_t = DEMO_RATIO)]
    pub ratio: f32,
    /// Absolute threshold on the L2 descriptor distance (overrides --ratio).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Ground truth: a revisit / a true closure is within this many metres.
    #[arg(long, default_value_t = 25.0)]
    pub gt_radius: f64,
    /// Print one JSON object (the summary and every closure) instead of text.
    #[arg(long)]
    pub json: bool,
    /// Describe every submap as the mean of its descriptors turned by these
    /// yaw angles (degrees, comma-separated, e.g. `0,10,-10`;
    /// `Model::describe_views`, outside the model contract; one describe per
    /// view). Default: one view, the contract's descriptor.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub yaw_views: Option<Vec<f32>>,
}

/// One ground-truth pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Timestamp (microseconds).
    pub timestamp: u64,
    /// Easting (world x), metres.
    pub x: f64,
    /// Northing (world y), metres.
    pub y: f64,
    /// Heading, radians.
    pub heading: f64,
}

/// A loaded sequence.
#[derive(Clone, Debug)]
pub struct Sequence {
    /// Submaps in driving order.
    pub submaps: Vec<Vec<[f32; 3]>>,
    /// Their poses.
    pub poses: Vec<Pose>,
}

/// Reads a sequence folder.
pub fn load_sequence(dir: &Path) -> Result<Sequence> {
    let meta_path = dir.join("sequence.json");
    let meta: serde_json::Value = if meta_path.is_file() {
        serde_json::from_str(&std::fs::read_to_string(&meta_path)?)
            .with_context(|| format!("{}: not JSON", meta_path.display()))?
    } else {
        json!({})
    };
    let per = meta["points_per_submap"].as_u64().unwrap_or(4096) as usize;
    let sub_name = meta["files"]["submaps"].as_str().unwrap_or("submaps.npy");
    let pose_name = meta["files"]["poses"].as_str().unwrap_or("poses.csv");
    let table = crate::csv::Table::read(&dir.join(pose_name))?;
    let (ct, cx, cy) = (
        table.col("timestamp")?,
        table.col("easting")?,
        table.col("northing")?,
    );
    let ch = table.opt_col("heading");
    let poses = table
        .rows()
        .map(|r| {
            Ok(Pose {
                timestamp: r.num(ct)? as u64,
                x: r.num(cx)?,
                y: r.num(cy)?,
                heading: match ch {
                    Some(c) => r.num(c)?,
                    None => 0.0,
                },
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let sp = dir.join(sub_name);
    let pts = cloud::read_cloud(&sp, CloudFormat::Auto)
        .with_context(|| format!("reading {}", sp.display()))?;
    if per == 0 || pts.len() != per * poses.len() {
        bail!(
            "{}: {} points, expected {} submaps x {per} points (poses.csv / sequence.json)",
            sp.display(),
            pts.len(),
            poses.len()
        );
    }
    let submaps = pts.chunks(per).map(|c| c.to_vec()).collect();
    Ok(Sequence { submaps, poses })
}

/// One detected loop closure.
#[derive(Clone, Debug, PartialEq)]
pub struct Closure {
    /// The querying frame.
    pub frame: usize,
    /// The matched (older) frame.
    pub matched: usize,
    /// L2 distance between the descriptors.
    pub distance: f32,
    /// Ratio of `distance` to the median distance over the eligible entries.
    pub ratio: f32,
    /// Metres between the two poses.
    pub gt_distance_m: f64,
    /// Within the ground-truth radius.
    pub correct: bool,
}

/// Per-frame query outcome (for the threshold sweep).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameResult {
    /// Frame index.
    pub frame: usize,
    /// Nearest eligible entry: (frame, L2 distance, ratio to the median), if any.
    pub best: Option<(usize, f32, f32)>,
    /// A true revisit exists among the eligible entries.
    pub revisit: bool,
    /// The nearest entry is within the ground-truth radius.
    pub best_correct: bool,
}

/// Loop-closure outcome.
#[derive(Clone, Debug)]
pub struct DemoReport {
    /// Every frame's query.
    pub frames: Vec<FrameResult>,
    /// Detected closures at the chosen threshold.
    pub closures: Vec<Closure>,
    /// Frames with a true revisit.
    pub n_revisits: usize,
    /// True closures.
    pub n_true: usize,
    /// False closures.
    pub n_false: usize,
    /// Time inside `Model::describe`, summed.
    pub describe_time: Duration,
    /// Time inside `PlaceDb` queries and adds, summed.
    pub placedb_time: Duration,
    /// Arena bytes for one submap.
    pub arena_bytes: usize,
    /// `size_of` the place database.
    pub placedb_bytes: usize,
    /// Database type, e.g. `PlaceDb<512, 256, 8>`.
    pub placedb_type: String,
    /// Descriptor length.
    pub d_out: usize,
}

impl DemoReport {
    /// True closures / revisiting frames (NaN without revisits).
    pub fn recall(&self) -> f64 {
        self.n_true as f64 / self.n_revisits as f64
    }

    /// True closures / detected closures (NaN without detections).
    pub fn precision(&self) -> f64 {
        self.n_true as f64 / (self.n_true + self.n_false) as f64
    }
}

/// Threshold rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Threshold {
    /// Accept `d1 <= ratio * median(d)`.
    Ratio(f32),
    /// Accept `d1 <= t` (L2).
    Absolute(f32),
}

impl Threshold {
    fn accepts(self, dist: f32, ratio: f32) -> bool {
        match self {
            Threshold::Ratio(r) => ratio <= r,
            Threshold::Absolute(t) => dist <= t,
        }
    }
}

/// Demo settings.
#[derive(Clone, Debug)]
pub struct DemoConfig {
    /// Frames excluded from a query.
    pub exclude: usize,
    /// Acceptance rule.
    pub threshold: Threshold,
    /// Ground-truth radius, metres.
    pub gt_radius: f64,
    /// One view (`Model::describe`, the default) or the mean over yaw
    /// views (`Model::describe_views`).
    pub views: Views,
}

/// Runs loop closure over `seq` (see the module documentation).
pub fn run_loop_closure(model: &Model<'_>, seq: &Sequence, cfg: &DemoConfig) -> Result<DemoReport> {
    let d = model.d_out();
    match d {
        0..=64 => run_db::<64, 2>(model, seq, cfg),
        65..=128 => run_db::<128, 4>(model, seq, cfg),
        129..=256 => run_db::<256, 8>(model, seq, cfg),
        257..=512 => run_db::<512, 16>(model, seq, cfg),
        513..=1024 => run_db::<1024, 32>(model, seq, cfg),
        _ => bail!("descriptor length {d} exceeds the demo's largest PlaceDb (1024)"),
    }
}

fn run_db<const D: usize, const W: usize>(
    model: &Model<'_>,
    seq: &Sequence,
    cfg: &DemoConfig,
) -> Result<DemoReport> {
    // The descriptor is zero-padded to D: padding does not change L2 distances.
    let mut db: Box<PlaceDb<DEMO_CAPACITY, D, W>> = Box::new(PlaceDb::new());
    let mut arena = Vec::new();
    let mut out = vec![0f32; model.d_out()];
    let mut matches = vec![Match::EMPTY; DEMO_CAPACITY];
    let mut frames = Vec::with_capacity(seq.submaps.len());
    let mut closures = Vec::new();
    let (mut t_desc, mut t_db) = (Duration::ZERO, Duration::ZERO);
    let mut max_arena = 0;
    let r2 = cfg.gt_radius * cfg.gt_radius;
    let near = |a: &Pose, b: &Pose| (a.x - b.x).powi(2) + (a.y - b.y).powi(2) <= r2;
    for (i, pts) in seq.submaps.iter().enumerate() {
        let need = cfg.views.arena_bytes(model, pts.len());
        max_arena = max_arena.max(need);
        if arena.len() < need {
            arena.resize(need, 0);
        }
        let t0 = Instant::now();
        cfg.views
            .describe(model, pts, &mut arena, &mut out)
            .map_err(|e| anyhow!("frame {i}: {e}"))?;
        t_desc += t0.elapsed();
        let mut desc = [0f32; D];
        desc[..out.len()].copy_from_slice(&out);
        let t1 = Instant::now();
        let n = db
            .query(&desc, DEMO_CAPACITY, cfg.exclude, &mut matches)
            .map_err(|e| anyhow!("frame {i}: {e}"))?;
        t_db += t1.elapsed();
        // Eligible frames are exactly the ids of the returned matches.
        let pi = &seq.poses[i];
        let revisit = matches[..n]
            .iter()
            .any(|m| near(pi, &seq.poses[m.id as usize]));
        let best = if n > 0 {
            let d1 = matches[0].dist_sq.sqrt();
            let med = matches[n / 2].dist_sq.sqrt();
            let ratio = if med > 0.0 { d1 / med } else { 1.0 };
            Some((matches[0].id as usize, d1, ratio))
        } else {
            None
        };
        let best_correct = best.is_some_and(|(j, _, _)| near(pi, &seq.poses[j]));
        if let Some((j, dist, ratio)) = best {
            if cfg.threshold.accepts(dist, ratio) {
                let pj = &seq.poses[j];
                closures.push(Closure {
                    frame: i,
                    matched: j,
                    distance: dist,
                    ratio,
                    gt_distance_m: (pi.x - pj.x).hypot(pi.y - pj.y),
                    correct: best_correct,
                });
            }
        }
        frames.push(FrameResult {
            frame: i,
            best,
            revisit,
            best_correct,
        });
        let t2 = Instant::now();
        db.add_evicting_oldest(i as u32, &desc)
            .map_err(|e| anyhow!("frame {i}: {e}"))?;
        t_db += t2.elapsed();
    }
    let n_true = closures.iter().filter(|c| c.correct).count();
    Ok(DemoReport {
        n_revisits: frames.iter().filter(|f| f.revisit).count(),
        n_true,
        n_false: closures.len() - n_true,
        frames,
        closures,
        describe_time: t_desc,
        placedb_time: t_db,
        arena_bytes: max_arena,
        placedb_bytes: std::mem::size_of::<PlaceDb<DEMO_CAPACITY, D, W>>(),
        placedb_type: format!("PlaceDb<{DEMO_CAPACITY}, {D}, {W}>"),
        d_out: model.d_out(),
    })
}

/// Precision / recall over every threshold of the kind of `rule` (the
/// nearest match's distance or ratio), as `(threshold, recall, precision)`
/// at each distinct value, ascending.
pub fn sweep(report: &DemoReport, ratio_kind: bool) -> Vec<(f32, f64, f64)> {
    let mut v: Vec<(f32, bool)> = report
        .frames
        .iter()
        .filter_map(|f| {
            f.best
                .map(|(_, d, r)| (if ratio_kind { r } else { d }, f.best_correct))
        })
        .collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out = Vec::new();
    let (mut tp, mut fp) = (0usize, 0usize);
    for (k, &(t, ok)) in v.iter().enumerate() {
        if ok {
            tp += 1;
        } else {
            fp += 1;
        }
        if k + 1 == v.len() || v[k + 1].0 > t {
            out.push((
                t,
                tp as f64 / report.n_revisits.max(1) as f64,
                tp as f64 / (tp + fp) as f64,
            ));
        }
    }
    out
}

/// Draws the trajectory with the detected closures into a PNG.
pub fn plot_demo(path: &Path, seq: &Sequence, report: &DemoReport, title: &str) -> Result<()> {
    use plotters::prelude::*;
    crate::eval::register_font();
    let draw = || -> std::result::Result<(), Box<dyn std::error::Error>> {
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for p in &seq.poses {
            x0 = x0.min(p.x);
            x1 = x1.max(p.x);
            y0 = y0.min(p.y);
            y1 = y1.max(p.y);
        }
        let pad = 0.08 * (x1 - x0).max(y1 - y0).max(1.0);
        // Room above the trajectory for the legend.
        let (x0, x1, y0, y1) = (
            x0 - pad,
            x1 + pad,
            y0 - pad,
            y1 + pad + 0.3 * (y1 - y0).max(0.3 * (x1 - x0)),
        );
        // Equal scale on both axes.
        let plot_w = 1000u32;
        let plot_h = ((plot_w as f64) * (y1 - y0) / (x1 - x0)).clamp(300.0, 1400.0) as u32;
        let root = BitMapBackend::new(path, (plot_w + 90, plot_h + 150)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        chart
            .configure_mesh()
            .x_desc("easting (m)")
            .y_desc("northing (m)")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 15))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()?;
        let traj: Vec<(f64, f64)> = seq.poses.iter().map(|p| (p.x, p.y)).collect();
        let grey = RGBColor(120, 120, 120);
        chart
            .draw_series(LineSeries::new(traj.clone(), grey.stroke_width(2)))?
            .label("trajectory")
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 22, y)], grey.stroke_width(2))
            });
        let orange = RGBColor(255, 150, 0);
        let detected: std::collections::HashSet<usize> = report
            .closures
            .iter()
            .filter(|c| c.correct)
            .map(|c| c.frame)
            .collect();
        chart
            .draw_series(
                report
                    .frames
                    .iter()
                    .filter(|f| f.revisit && !detected.contains(&f.frame))
                    .map(|f| {
                        let p = seq.poses[f.frame];
                        Circle::new((p.x, p.y), 5, orange.filled())
                    }),
            )?
            .label("revisit missed")
            .legend(move |(x, y)| Circle::new((x + 11, y), 5, orange.filled()));
        let green = RGBColor(0, 160, 60);
        let red = RGBColor(220, 20, 30);
        for (ok, color, label) in [
            (true, green, "true loop closure"),
            (false, red, "false loop closure"),
        ] {
            let segs: Vec<_> = report.closures.iter().filter(|c| c.correct == ok).collect();
            let ann = chart.draw_series(segs.iter().map(|c| {
                let (a, b) = (seq.poses[c.frame], seq.poses[c.matched]);
                PathElement::new(vec![(a.x, a.y), (b.x, b.y)], color.stroke_width(3))
            }))?;
            ann.label(label).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(3))
            });
            chart.draw_series(segs.iter().map(|c| {
                let a = seq.poses[c.frame];
                Circle::new((a.x, a.y), 4, color.filled())
            }))?;
        }
        if let (Some(s), Some(e)) = (seq.poses.first(), seq.poses.last()) {
            let blue = RGBColor(30, 90, 200);
            chart
                .draw_series(std::iter::once(TriangleMarker::new(
                    (s.x, s.y),
                    9,
                    blue.filled(),
                )))?
                .label("start")
                .legend(move |(x, y)| TriangleMarker::new((x + 11, y), 7, blue.filled()));
            chart
                .draw_series(std::iter::once(Cross::new(
                    (e.x, e.y),
                    8,
                    blue.stroke_width(3),
                )))?
                .label("end")
                .legend(move |(x, y)| Cross::new((x + 11, y), 6, blue.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow!("drawing {}: {e}", path.display()))
}

/// Runs `bpt-convert demo`.
pub fn run(args: &DemoArgs) -> Result<()> {
    if !args.model.is_file() {
        bail!(
            "model {} not found (run from the repository root, or pass --model FILE.bpt)",
            args.model.display()
        );
    }
    let bytes = crate::blobfile::AlignedBytes::read(&args.model)?;
    let model =
        Model::from_bytes(bytes.bytes()).map_err(|e| anyhow!("{}: {e}", args.model.display()))?;
    let seq = load_sequence(&args.sequence)?;
    if seq.submaps.is_empty() {
        bail!("{}: empty sequence", args.sequence.display());
    }
    let threshold = match args.threshold {
        Some(t) => Threshold::Absolute(t),
        None => Threshold::Ratio(args.ratio),
    };
    let cfg = DemoConfig {
        exclude: args.exclude,
        threshold,
        gt_radius: args.gt_radius,
        views: Views::from_degrees(args.yaw_views.as_deref()),
    };
    let t_all = Instant::now();
    let rep = run_loop_closure(&model, &seq, &cfg)?;
    let wall = t_all.elapsed();
    let n = seq.submaps.len();
    let ms_desc = rep.describe_time.as_secs_f64() * 1e3 / n as f64;
    let us_db = rep.placedb_time.as_secs_f64() * 1e6 / n as f64;
    let rule = match threshold {
        Threshold::Ratio(r) => format!("nearest distance <= {r} x median distance"),
        Threshold::Absolute(t) => format!("nearest L2 distance <= {t}"),
    };
    let sw = sweep(&rep, matches!(threshold, Threshold::Ratio(_)));
    let best_f1 = sw
        .iter()
        .map(|&(t, r, p)| {
            (
                t,
                r,
                p,
                if r + p > 0.0 {
                    2.0 * r * p / (r + p)
                } else {
                    0.0
                },
            )
        })
        .max_by(|a, b| a.3.total_cmp(&b.3));
    let r_at_p100 = sw
        .iter()
        .take_while(|s| s.2 >= 1.0)
        .last()
        .map_or(0.0, |s| s.1);
    let pct = |v: f64| if v.is_finite() { v * 100.0 } else { f64::NAN };
    let show = |v: f64| {
        if v.is_finite() {
            format!("{:.1} %", v * 100.0)
        } else {
            "n/a".to_string()
        }
    };
    let title = format!(
        "{}: {} loop closures ({} true, {} false) - recall {}, precision {}",
        args.sequence
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        rep.closures.len(),
        rep.n_true,
        rep.n_false,
        show(rep.recall()),
        show(rep.precision()),
    );
    plot_demo(&args.png, &seq, &rep, &title)?;
    if args.json {
        outln!(
            "{}",
            json!({
                "model": args.model.to_string_lossy(),
                "sequence": args.sequence.to_string_lossy(),
                "frames": n,
                "points_per_submap": seq.submaps[0].len(),
                "exclude_recent": args.exclude,
                "threshold": rule,
                "gt_radius_m": args.gt_radius,
                "yaw_views_deg": args.yaw_views,
                "revisiting_frames": rep.n_revisits,
                "closures": rep.closures.iter().map(|c| json!({
                    "frame": c.frame, "matched": c.matched, "distance": c.distance,
                    "ratio": c.ratio, "gt_distance_m": c.gt_distance_m, "correct": c.correct
                })).collect::<Vec<_>>(),
                "true_closures": rep.n_true,
                "false_closures": rep.n_false,
                "recall": pct(rep.recall()),
                "precision": pct(rep.precision()),
                "recall_at_100_precision": pct(r_at_p100),
                "best_f1": best_f1.map(|b| json!({"threshold": b.0, "recall": pct(b.1), "precision": pct(b.2), "f1": b.3})),
                "ms_per_descriptor": ms_desc,
                "us_per_placedb_step": us_db,
                "arena_bytes": rep.arena_bytes,
                "placedb_bytes": rep.placedb_bytes,
                "placedb_type": rep.placedb_type,
                "blob_bytes": bytes.bytes().len(),
                "png": args.png.to_string_lossy(),
            })
        );
        return Ok(());
    }
    let c = model.config();
    outln!(
        "model {} ({:?}, d_out {}, {} bytes); sequence {}: {} submaps of {} points",
        args.model.display(),
        c.precision,
        rep.d_out,
        bytes.bytes().len(),
        args.sequence.display(),
        n,
        seq.submaps[0].len()
    );
    outln!(
        "loop closure: query {} with the newest {} frames excluded; accept when {rule}; ground truth: \
         within {} m",
        rep.placedb_type, args.exclude, args.gt_radius
    );
    if let Some(v) = &args.yaw_views {
        outln!(
            "each descriptor is the mean over the yaw views {v:?} degrees (describe_views, \
             outside the model contract; the default --ratio was calibrated for one view, \
             models/calibrate_demo.py --yaw-views calibrates one for views)"
        );
    }
    outln!();
    outln!("  frame  matched   L2 dist  ratio  gt dist   verdict");
    for cl in &rep.closures {
        outln!(
            "  {:5}  {:7}  {:8.4}  {:5.3}  {:6.1} m  {}",
            cl.frame,
            cl.matched,
            cl.distance,
            cl.ratio,
            cl.gt_distance_m,
            if cl.correct { "true" } else { "FALSE" }
        );
    }
    outln!();
    outln!(
        "{} closures detected: {} true, {} false; {} frames revisit a place",
        rep.closures.len(),
        rep.n_true,
        rep.n_false,
        rep.n_revisits
    );
    outln!(
        "recall {}  precision {}   (recall at 100 % precision: {:.1} %{})",
        show(rep.recall()),
        show(rep.precision()),
        pct(r_at_p100),
        best_f1
            .map(|b| format!(
                "; best F1 {:.3} at {} {:.3}: recall {:.1} %, precision {:.1} %",
                b.3,
                if matches!(threshold, Threshold::Ratio(_)) {
                    "ratio"
                } else {
                    "distance"
                },
                b.0,
                pct(b.1),
                pct(b.2)
            ))
            .unwrap_or_default()
    );
    outln!(
        "time: {:.2} ms per descriptor, {:.1} us per PlaceDb query + add ({:.2} s in all)",
        ms_desc,
        us_db,
        wall.as_secs_f64()
    );
    outln!(
        "memory: arena {} bytes, {} {} bytes, model blob {} bytes",
        rep.arena_bytes,
        rep.placedb_type,
        rep.placedb_bytes,
        bytes.bytes().len()
    );
    outln!("wrote {}", args.png.display());
    Ok(())
}
