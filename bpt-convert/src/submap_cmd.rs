//! `bpt-convert submap`: raw scan(s) to one PointNetVLAD submap file.
//!
//! ```text
//! bpt-convert submap SCAN.bin -o OUT.bin                      # one scan
//! bpt-convert submap velodyne/0000{10..30}.bin --poses poses.txt --calib calib.txt -o OUT.bin
//! ```
//!
//! Inputs: KITTI `.bin` (float32 x, y, z, intensity), `.pcd`, `.npy`
//! (`--format` overrides the choice by extension). NaN/inf returns are
//! dropped and counted. Output by extension: `.bin` = PointNetVLAD float64
//! x, y, z; `.npy` = float32 `(N, 3)`. With several scans and `--poses`, the
//! scans are merged in the LiDAR frame of the middle pose
//! ([`crate::accumulate`]).

use crate::accumulate::{
    self, build_accumulated, centre_index, lidar_poses, read_kitti_calib, read_poses, travelled,
    AccumStats, Mat4, PoseTrack, PosedScan, ScanFormat,
};
use crate::blobfile::write_atomic;
use crate::cloud::Point;
use anyhow::{bail, Context, Result};
use bpt_rt::submap::{GroundMode, OutOfBox, Reduce, ScaleMode, SubmapConfig, SubmapStats};
use clap::{Args, ValueEnum};
use std::path::{Path, PathBuf};

/// Ground removal choices on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum GroundArg {
    /// RANSAC plane on the voxel centroids (default).
    Plane,
    /// Height threshold (`--ground-z`).
    Height,
    /// No ground removal.
    None,
}

/// Reduction choices on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ReduceArg {
    /// PointNetVLAD-style grid search (default).
    Grid,
    /// Integer stride over the voxels.
    Stride,
}

/// Scaling choices on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ScaleArg {
    /// Mean distance to the centroid = `--scale-value` (PointNetVLAD: 0.5).
    MeanDistance,
    /// Largest |coordinate| = 1.
    MaxAbs,
    /// Divide by `--scale-value` metres.
    HalfExtent,
}

/// Out-of-box choices on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum OutOfBoxArg {
    /// Drop and refill with in-box voxel centroids (PointNetVLAD).
    Refill,
    /// Clamp to [-1, 1].
    Clamp,
    /// Keep.
    Keep,
}

/// The key [`SubmapConfig`] options (defaults = [`SubmapConfig::DEFAULT`]).
#[derive(Args, Clone, Debug)]
pub struct SubmapOpts {
    /// Points per submap.
    #[arg(long = "n", default_value_t = 4096)]
    pub n_points: usize,
    /// Minimum range from the sensor (m); with poses, applied per scan too.
    #[arg(long, default_value_t = 0.5)]
    pub range_min: f32,
    /// Maximum range from the sensor (m); with poses, applied per scan too.
    #[arg(long, default_value_t = 80.0)]
    pub range_max: f32,
    /// Minimum height (m, sensor frame of the centre scan).
    #[arg(long, default_value_t = -5.0, allow_hyphen_values = true)]
    pub z_min: f32,
    /// Maximum height (m).
    #[arg(long, default_value_t = 10.0, allow_hyphen_values = true)]
    pub z_max: f32,
    /// Ground removal.
    #[arg(long, value_enum, default_value = "plane")]
    pub ground: GroundArg,
    /// Height threshold of `--ground height` (m, points below are ground).
    #[arg(long, default_value_t = -1.5, allow_hyphen_values = true)]
    pub ground_z: f32,
    /// RANSAC iterations of `--ground plane`.
    #[arg(long, default_value_t = 200)]
    pub plane_iterations: u32,
    /// Plane inlier distance (m).
    #[arg(long, default_value_t = 0.5)]
    pub plane_inlier_dist: f32,
    /// Initial voxel edge (m).
    #[arg(long, default_value_t = 0.1)]
    pub voxel_size: f32,
    /// Voxel table capacity (memory: 40 bytes per voxel plus the index).
    #[arg(long, default_value_t = 16384)]
    pub max_voxels: usize,
    /// Reduction to exactly N when there are more voxels.
    #[arg(long, value_enum, default_value = "grid")]
    pub reduce: ReduceArg,
    /// Scaling rule.
    #[arg(long, value_enum, default_value = "mean-distance")]
    pub scale: ScaleArg,
    /// Target mean distance (`mean-distance`) or half extent in m (`half-extent`).
    #[arg(long, default_value_t = 0.5)]
    pub scale_value: f32,
    /// Points outside [-1, 1]^3 after scaling.
    #[arg(long, value_enum, default_value = "refill")]
    pub out_of_box: OutOfBoxArg,
    /// Axes to negate after scaling, e.g. `x` or `xyz` (PointNetVLAD's
    /// benchmark frame from a ROS-convention sensor: `x`).
    #[arg(long, default_value = "")]
    pub flip: String,
}

impl Default for SubmapOpts {
    fn default() -> Self {
        use clap::Parser;
        #[derive(Parser)]
        struct W {
            #[command(flatten)]
            o: SubmapOpts,
        }
        W::parse_from(["w"]).o
    }
}

impl SubmapOpts {
    /// The validated configuration.
    pub fn config(&self) -> Result<SubmapConfig> {
        let d = SubmapConfig::DEFAULT;
        let ground = match self.ground {
            GroundArg::None => GroundMode::None,
            GroundArg::Height => GroundMode::Height { z: self.ground_z },
            GroundArg::Plane => match d.ground {
                GroundMode::Plane {
                    min_normal_z,
                    max_height,
                    seed,
                    ..
                } => GroundMode::Plane {
                    iterations: self.plane_iterations,
                    inlier_dist: self.plane_inlier_dist,
                    min_normal_z,
                    max_height,
                    seed,
                },
                g => g,
            },
        };
        let mut flip = [false; 3];
        for c in self.flip.chars() {
            match c.to_ascii_lowercase() {
                'x' => flip[0] = true,
                'y' => flip[1] = true,
                'z' => flip[2] = true,
                ',' | ' ' => {}
                _ => bail!("--flip {:?}: use the letters x, y, z", self.flip),
            }
        }
        let cfg = SubmapConfig {
            n_points: self.n_points,
            range_min: self.range_min,
            range_max: self.range_max,
            z_min: self.z_min,
            z_max: self.z_max,
            ground,
            voxel_size: self.voxel_size,
            max_voxels: self.max_voxels,
            reduce: match self.reduce {
                ReduceArg::Grid => Reduce::GridSearch,
                ReduceArg::Stride => Reduce::Stride,
            },
            scale: match self.scale {
                ScaleArg::MeanDistance => ScaleMode::MeanDistance {
                    target: self.scale_value,
                },
                ScaleArg::MaxAbs => ScaleMode::MaxAbs,
                ScaleArg::HalfExtent => ScaleMode::HalfExtent {
                    half_extent: self.scale_value,
                },
            },
            out_of_box: match self.out_of_box {
                OutOfBoxArg::Refill => OutOfBox::Refill,
                OutOfBoxArg::Clamp => OutOfBox::Clamp,
                OutOfBoxArg::Keep => OutOfBox::Keep,
            },
            flip,
        };
        cfg.validate()
            .map_err(|e| anyhow::anyhow!("submap options: {e}"))?;
        Ok(cfg)
    }
}

/// `bpt-convert submap` arguments.
#[derive(Args, Clone, Debug)]
pub struct SubmapArgs {
    /// Raw scans: KITTI .bin (float32 xyzi), .pcd, .npy. Several scans need
    /// --poses (or --same-frame).
    #[arg(required = true)]
    pub scans: Vec<PathBuf>,
    /// Output: .bin (PointNetVLAD float64 x, y, z) or .npy (float32).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Poses of the scans: KITTI poses.txt (3x4 per line), 4x4 matrices, or
    /// CSV timestamp,x,y,z,qx,qy,qz,qw. Scans are matched to poses by their
    /// numeric file name (KITTI 000123.bin = line 123, or a CSV timestamp),
    /// else in order.
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// KITTI calib.txt: its Tr (velodyne to camera-0) turns camera poses into
    /// LiDAR poses. Default: calib.txt next to the poses file if it exists
    /// and the poses are KITTI 3x4; without one, poses are LiDAR poses.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Ignore a calib.txt next to the poses file (poses are LiDAR poses).
    #[arg(long)]
    pub no_calib: bool,
    /// Merge several scans as given, without poses (one scan split in files).
    #[arg(long, conflicts_with = "poses")]
    pub same_frame: bool,
    /// How to read the scans (auto: by extension, .bin = KITTI).
    #[arg(long, value_enum, default_value = "auto")]
    pub format: ScanFormat,
    /// Print the statistics as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub opts: SubmapOpts,
}

/// Output kind by extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutKind {
    /// PointNetVLAD float64 `.bin`.
    PnvBin,
    /// float32 `.npy`.
    Npy,
}

/// The output kind of `path` (`.bin` or `.npy`).
pub fn out_kind(path: &Path) -> Result<OutKind> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("bin") => Ok(OutKind::PnvBin),
        Some("npy") => Ok(OutKind::Npy),
        _ => bail!(
            "{}: output must end in .bin (PointNetVLAD float64) or .npy",
            path.display()
        ),
    }
}

/// PointNetVLAD `.bin` bytes: little-endian float64 x, y, z.
pub fn pnv_bin_bytes(points: &[Point]) -> Vec<u8> {
    let mut b = Vec::with_capacity(points.len() * 24);
    for p in points {
        for &v in p {
            b.extend_from_slice(&f64::from(v).to_le_bytes());
        }
    }
    b
}

/// Writes a submap by extension, atomically (no partial file on failure).
pub fn write_submap(path: &Path, points: &[Point]) -> Result<()> {
    match out_kind(path)? {
        OutKind::PnvBin => write_atomic(path, &pnv_bin_bytes(points)),
        OutKind::Npy => {
            let dir = path
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
            let res =
                crate::cloud::write_npy(&tmp, points).and_then(|_| std::fs::rename(&tmp, path));
            if res.is_err() {
                let _ = std::fs::remove_file(&tmp);
            }
            res.with_context(|| format!("cannot write {}", path.display()))
        }
    }
}

/// Index of each scan into `track`: by numeric file stem (a KITTI frame
/// number, or a CSV timestamp), else in order when the counts agree.
pub fn match_poses(scans: &[PathBuf], track: &PoseTrack) -> Result<Vec<usize>> {
    let stems: Option<Vec<&str>> = scans
        .iter()
        .map(|p| p.file_stem().and_then(|s| s.to_str()))
        .collect();
    if let (Some(stems), Some(ts)) = (&stems, &track.timestamps) {
        let by_ts: Option<Vec<usize>> = stems
            .iter()
            .map(|s| {
                let v: f64 = s.parse().ok()?;
                ts.iter().position(|&t| t == v)
            })
            .collect();
        if let Some(v) = by_ts {
            return Ok(v);
        }
    }
    if let Some(stems) = &stems {
        let by_index: Option<Vec<usize>> = stems
            .iter()
            .map(|s| s.parse::<usize>().ok().filter(|&i| i < track.poses.len()))
            .collect();
        if let Some(v) = by_index {
            return Ok(v);
        }
    }
    if scans.len() == track.poses.len() {
        return Ok((0..scans.len()).collect());
    }
    bail!(
        "cannot match {} scan(s) to {} pose(s): name the scans by frame number (KITTI 000123.bin \
         = pose line 123) or by CSV timestamp, or give exactly one pose per scan in order",
        scans.len(),
        track.poses.len()
    )
}

/// Resolves the calibration for a poses file (explicit, or `calib.txt` next
/// to a KITTI `poses.txt`/`NN.txt`).
pub fn resolve_calib(
    poses: &Path,
    track: &PoseTrack,
    calib: Option<&Path>,
    no_calib: bool,
) -> Result<Option<Mat4>> {
    if no_calib {
        return Ok(None);
    }
    if let Some(c) = calib {
        return read_kitti_calib(c).map(Some);
    }
    if track.format == accumulate::PoseFormat::Kitti {
        let next = poses.with_file_name("calib.txt");
        if next.is_file() {
            return read_kitti_calib(&next).map(Some);
        }
    }
    Ok(None)
}

/// Human-readable summary of a build (stderr).
pub fn summary(st: &SubmapStats, a: &AccumStats) -> String {
    format!(
        "{} scan(s), {} raw points: {} non-finite, {} cropped per scan, {} cropped, {} ground \
         points; {} voxels ({} ground) at {:.3} m, {} kept; {} grid cells + {} padded, {} \
         duplicated, {} out of box (refilled {}, clamped {}); scale divisor {:.4} m",
        a.scans,
        a.points,
        st.non_finite,
        a.scan_cropped,
        st.cropped,
        st.ground_points,
        st.voxels,
        st.ground_voxels,
        st.voxel_size,
        st.kept_voxels,
        st.cells,
        st.padded,
        st.duplicated,
        st.out_of_box,
        st.refilled,
        st.clamped,
        st.scale_divisor
    )
}

/// The statistics as JSON.
pub fn stats_json(st: &SubmapStats, a: &AccumStats) -> serde_json::Value {
    serde_json::json!({
        "scans": a.scans, "points": a.points, "scan_cropped": a.scan_cropped,
        "points_pushed": st.points_pushed, "non_finite": st.non_finite, "cropped": st.cropped,
        "ground_points": st.ground_points, "binned_points": st.binned_points,
        "coarsenings": st.coarsenings, "voxel_size": st.voxel_size, "voxels": st.voxels,
        "ground_voxels": st.ground_voxels, "kept_voxels": st.kept_voxels,
        "plane": st.plane, "grid_size": st.grid_size, "cells": st.cells, "padded": st.padded,
        "duplicated": st.duplicated, "centroid": st.centroid, "scale_divisor": st.scale_divisor,
        "out_of_box": st.out_of_box, "refilled": st.refilled, "clamped": st.clamped,
    })
}

/// The submap of `args` (no file written).
pub fn build(args: &SubmapArgs) -> Result<(Vec<Point>, SubmapStats, AccumStats)> {
    let cfg = args.opts.config()?;
    if args.scans.len() > 1 && args.poses.is_none() && !args.same_frame {
        bail!(
            "{} scans given: pass --poses FILE to accumulate them, or --same-frame if they are \
             parts of one scan in the same sensor frame",
            args.scans.len()
        );
    }
    let Some(poses_path) = &args.poses else {
        // One scan (or parts of one): the builder alone.
        let mut pts = Vec::new();
        for s in &args.scans {
            pts.extend(accumulate::read_scan(s, args.format)?);
        }
        let (out, st) = accumulate::raw_to_submap_with(&cfg, &pts)?;
        let a = AccumStats {
            scans: args.scans.len(),
            points: pts.len() as u64,
            non_finite: st.non_finite,
            scan_cropped: 0,
        };
        return Ok((out, st, a));
    };
    let track = read_poses(poses_path)?;
    let calib = resolve_calib(poses_path, &track, args.calib.as_deref(), args.no_calib)?;
    let lidar = lidar_poses(&track, calib.as_ref());
    let idx = match_poses(&args.scans, &track)?;
    // Trajectory order: by pose index.
    let mut order: Vec<usize> = (0..args.scans.len()).collect();
    order.sort_by_key(|&i| (idx[i], i));
    let scans: Vec<PosedScan> = order
        .iter()
        .map(|&i| PosedScan {
            path: args.scans[i].clone(),
            pose: lidar[idx[i]],
        })
        .collect();
    let poses: Vec<Mat4> = scans.iter().map(|s| s.pose).collect();
    let centre = centre_index(&travelled(&poses));
    let bar = crate::dataset::progress(scans.len() as u64, "scans", scans.len() > 1);
    let r = build_accumulated(&cfg, &scans, centre, args.format, || bar.inc(1));
    bar.finish_and_clear();
    if scans.len() > 1 {
        eprintln!(
            "accumulated {} scans over {:.2} m in the frame of {}",
            scans.len(),
            travelled(&poses).last().copied().unwrap_or(0.0),
            scans[centre].path.display()
        );
    }
    r
}

/// Runs `bpt-convert submap`.
pub fn run(args: &SubmapArgs) -> Result<()> {
    out_kind(&args.output)?;
    let (out, st, a) = build(args)?;
    write_submap(&args.output, &out)?;
    if args.json {
        outln!("{}", stats_json(&st, &a));
    }
    eprintln!(
        "wrote {} ({} points): {}",
        args.output.display(),
        out.len(),
        summary(&st, &a)
    );
    Ok(())
}
