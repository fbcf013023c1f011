//! Raw scans on the host: lenient scan reading, pose files, and accumulated
//! submaps (several posed scans merged into one frame, then the same
//! [`bpt_rt::submap`] steps as on the device).
//!
//! * [`read_scan`] reads a raw sensor scan: KITTI `.bin` (float32 x, y, z,
//!   intensity), `.pcd`, `.npy`, or a PointNetVLAD float64 `.bin`. Unlike
//!   [`crate::cloud::read_cloud`] it keeps NaN/inf returns (the builder drops
//!   and counts them) and accepts an empty scan; the file structure is
//!   checked as strictly as by the cloud readers.
//! * [`read_poses`] reads KITTI odometry `poses.txt` (3x4 row-major per
//!   line), 4x4 matrices (16 values per line, or 4 lines of 4), or a CSV /
//!   TUM file `timestamp,x,y,z,qx,qy,qz,qw`. [`read_kitti_calib`] reads the
//!   `Tr` (velodyne to camera-0) line of a KITTI `calib.txt`.
//! * [`Accumulator`] streams posed scans into one [`SubmapBuilder`]: every
//!   scan is cropped by range in its *own* sensor frame (which also drops
//!   no-return zeros and self-hits), transformed into the LiDAR frame of the
//!   centre scan (see [`centre_index`]) and pushed. The builder then does the
//!   crop, ground removal, reduction to exactly `N` and scaling in that frame.
//! * [`raw_to_submap`] is the one-scan conversion `describe --raw` uses.
//!
//! All arithmetic is f64 in a fixed order with no fused multiply-add, so the
//! result is reproducible bit for bit (`models/real_scans.py` reimplements it
//! in NumPy and the tests compare). `docs/SUBMAP.md` ("Host side") documents
//! the choices.

use crate::cloud::{self, CloudError, CloudFormat, Point};
use anyhow::{bail, Context, Result};
use bpt_rt::submap::{submap_scratch_bytes, SubmapBuilder, SubmapConfig, SubmapError, SubmapStats};
use std::path::{Path, PathBuf};

/// A rigid transform as a row-major 4x4 matrix (`p' = M · [p; 1]`).
pub type Mat4 = [[f64; 4]; 4];

/// The identity transform.
pub const IDENTITY: Mat4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

// ---------------------------------------------------------------------------
// Matrix helpers (fixed evaluation order: results are reproducible).

/// `a · b`, each entry `((a_r0·b_0k + a_r1·b_1k) + a_r2·b_2k) + a_r3·b_3k`.
pub fn mat_mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut c = [[0.0; 4]; 4];
    for (r, row) in c.iter_mut().enumerate() {
        for (k, v) in row.iter_mut().enumerate() {
            *v = ((a[r][0] * b[0][k] + a[r][1] * b[1][k]) + a[r][2] * b[2][k]) + a[r][3] * b[3][k];
        }
    }
    c
}

/// Inverse of a rigid transform `[R t; 0 1]`: `[Rᵀ, −Rᵀt; 0 1]`.
pub fn rigid_inverse(m: &Mat4) -> Mat4 {
    let mut o = IDENTITY;
    for r in 0..3 {
        for c in 0..3 {
            o[r][c] = m[c][r];
        }
        o[r][3] = -((m[0][r] * m[0][3] + m[1][r] * m[1][3]) + m[2][r] * m[2][3]);
    }
    o
}

/// Applies `m` to an f32 point in f64 and rounds once to f32:
/// `x' = ((m00·x + m01·y) + m02·z) + m03`, and so on.
pub fn transform_point(m: &Mat4, p: Point) -> Point {
    let [x, y, z] = p.map(f64::from);
    [0, 1, 2].map(|r| (((m[r][0] * x + m[r][1] * y) + m[r][2] * z) + m[r][3]) as f32)
}

/// Translation part of `m`.
pub fn translation(m: &Mat4) -> [f64; 3] {
    [m[0][3], m[1][3], m[2][3]]
}

/// Rotation from a quaternion `(qx, qy, qz, qw)` (normalised first) and a
/// translation.
pub fn from_quaternion(t: [f64; 3], q: [f64; 4]) -> Result<Mat4> {
    let n = ((q[0] * q[0] + q[1] * q[1]) + q[2] * q[2] + q[3] * q[3]).sqrt();
    if !(n.is_finite() && n > 1e-12) {
        bail!("quaternion {q:?} has no direction");
    }
    let [x, y, z, w] = q.map(|v| v / n);
    Ok([
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
            t[0],
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
            t[1],
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
            t[2],
        ],
        [0.0, 0.0, 0.0, 1.0],
    ])
}

/// Checks that `m` is a rigid transform (finite, last row `0 0 0 1`,
/// orthonormal rotation within 1e-3, determinant > 0).
fn check_rigid(m: &Mat4) -> Result<(), String> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err("non-finite entry".into());
    }
    let last = m[3];
    if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-9 {
        return Err(format!("last row is {last:?}, expected [0, 0, 0, 1]"));
    }
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > 1e-3 {
                return Err("rotation part is not orthonormal (is the file column-major, or not a pose file?)".into());
            }
        }
    }
    let r = |i: usize, j: usize| m[i][j];
    let det = r(0, 0) * (r(1, 1) * r(2, 2) - r(1, 2) * r(2, 1))
        - r(0, 1) * (r(1, 0) * r(2, 2) - r(1, 2) * r(2, 0))
        + r(0, 2) * (r(1, 0) * r(2, 1) - r(1, 1) * r(2, 0));
    if det <= 0.0 {
        return Err("rotation part is a reflection (determinant <= 0)".into());
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Pose files.

/// Layout a pose file was read as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseFormat {
    /// KITTI odometry: 12 values per line, a 3x4 row-major `[R | t]`.
    Kitti,
    /// 16 values per line, or blocks of 4 lines of 4 values: 4x4 row-major.
    Matrix4,
    /// `timestamp,x,y,z,qx,qy,qz,qw` (comma- or whitespace-separated, so TUM
    /// files too); an optional header line.
    Quaternion,
}

/// Poses read from a file, one per scan of the trajectory.
#[derive(Clone, Debug)]
pub struct PoseTrack {
    /// `T_world_frame` per line/record.
    pub poses: Vec<Mat4>,
    /// Timestamps (only for [`PoseFormat::Quaternion`]), as written.
    pub timestamps: Option<Vec<f64>>,
    /// The layout detected.
    pub format: PoseFormat,
}

fn parse_numbers(line: &str) -> Option<Vec<f64>> {
    line.split(|c: char| c == ',' || c.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
        .map(|t| t.parse::<f64>().ok())
        .collect()
}

/// Parses a pose file (see [`PoseFormat`]; the layout is detected from the
/// number of values per line). Every pose must be a rigid transform.
pub fn parse_poses(text: &str) -> Result<PoseTrack> {
    let mut rows: Vec<(usize, Vec<f64>)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') || t.starts_with("//") {
            continue;
        }
        match parse_numbers(t) {
            Some(v) => rows.push((i + 1, v)),
            None if rows.is_empty() => continue, // a header line
            None => bail!("line {}: not a list of numbers: {t:?}", i + 1),
        }
    }
    let Some((_, first)) = rows.first() else {
        bail!("no poses in the file");
    };
    let width = first.len();
    if let Some((line, v)) = rows.iter().find(|(_, v)| v.len() != width) {
        bail!(
            "line {line}: {} values, but the first pose line has {width}",
            v.len()
        );
    }
    let (format, poses, timestamps) = match width {
        12 => {
            let poses = rows
                .iter()
                .map(|(_, v)| {
                    let mut m = IDENTITY;
                    for r in 0..3 {
                        m[r].copy_from_slice(&v[4 * r..4 * r + 4]);
                    }
                    m
                })
                .collect();
            (PoseFormat::Kitti, poses, None)
        }
        16 => {
            let poses = rows
                .iter()
                .map(|(_, v)| {
                    let mut m = IDENTITY;
                    for r in 0..4 {
                        m[r].copy_from_slice(&v[4 * r..4 * r + 4]);
                    }
                    m
                })
                .collect();
            (PoseFormat::Matrix4, poses, None)
        }
        4 => {
            if !rows.len().is_multiple_of(4) {
                bail!(
                    "{} rows of 4 values: not a whole number of 4x4 matrices",
                    rows.len()
                );
            }
            let poses = rows
                .chunks_exact(4)
                .map(|c| {
                    let mut m = IDENTITY;
                    for (r, (_, v)) in c.iter().enumerate() {
                        m[r].copy_from_slice(v);
                    }
                    m
                })
                .collect();
            (PoseFormat::Matrix4, poses, None)
        }
        8 => {
            let mut poses = Vec::with_capacity(rows.len());
            let mut ts = Vec::with_capacity(rows.len());
            for (line, v) in &rows {
                ts.push(v[0]);
                poses.push(
                    from_quaternion([v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]])
                        .with_context(|| format!("line {line}"))?,
                );
            }
            (PoseFormat::Quaternion, poses, Some(ts))
        }
        w => bail!(
            "{w} values per line: expected 12 (KITTI 3x4), 16 or 4 (4x4 matrices) or 8 \
             (timestamp,x,y,z,qx,qy,qz,qw)"
        ),
    };
    for (i, m) in poses.iter().enumerate() {
        check_rigid(m).map_err(|e| anyhow::anyhow!("pose {i}: {e}"))?;
    }
    if let Some(ts) = &timestamps {
        if ts.iter().any(|t| !t.is_finite()) {
            bail!("non-finite timestamp");
        }
    }
    Ok(PoseTrack {
        poses,
        timestamps,
        format,
    })
}

/// Reads a pose file (see [`parse_poses`]).
pub fn read_poses(path: &Path) -> Result<PoseTrack> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read poses {}", path.display()))?;
    parse_poses(&text).with_context(|| format!("poses {}", path.display()))
}

/// Parses the velodyne→camera-0 transform of a KITTI `calib.txt`: the line
/// `Tr: 12 values` (or `Tr_velo_to_cam:` as in the raw recordings).
pub fn parse_kitti_calib(text: &str) -> Result<Mat4> {
    for line in text.lines() {
        let Some((key, vals)) = line.split_once(':') else {
            continue;
        };
        if matches!(key.trim(), "Tr" | "Tr_velo_to_cam" | "Tr_velo_cam") {
            let v = parse_numbers(vals).context("Tr: not a list of numbers")?;
            if v.len() != 12 {
                bail!("Tr has {} values, expected 12", v.len());
            }
            let mut m = IDENTITY;
            for r in 0..3 {
                m[r].copy_from_slice(&v[4 * r..4 * r + 4]);
            }
            check_rigid(&m).map_err(|e| anyhow::anyhow!("Tr: {e}"))?;
            return Ok(m);
        }
    }
    bail!("no Tr line (velodyne to camera transform)")
}

/// Reads a KITTI `calib.txt` (see [`parse_kitti_calib`]).
pub fn read_kitti_calib(path: &Path) -> Result<Mat4> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read calibration {}", path.display()))?;
    parse_kitti_calib(&text).with_context(|| format!("calibration {}", path.display()))
}

/// Reads a KITTI `times.txt`: one time in seconds per line.
pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        let v: f64 = t
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
            .with_context(|| format!("{}: line {}: not a time: {t:?}", path.display(), i + 1))?;
        out.push(v);
    }
    Ok(out)
}

/// LiDAR poses `L_i = T_world_lidar_i`: the file's poses times `calib`
/// (KITTI: `P_i · Tr`, the camera-0 poses of `poses.txt` turned into
/// velodyne poses). Without a calibration the poses are taken as LiDAR poses.
pub fn lidar_poses(track: &PoseTrack, calib: Option<&Mat4>) -> Vec<Mat4> {
    match calib {
        Some(tr) => track.poses.iter().map(|p| mat_mul(p, tr)).collect(),
        None => track.poses.clone(),
    }
}

/// Cumulative travelled distance along `poses` (f64, `d_0 = 0`,
/// `d_i = d_(i-1) + |t_i − t_(i-1)|`).
pub fn travelled(poses: &[Mat4]) -> Vec<f64> {
    let mut out = Vec::with_capacity(poses.len());
    let mut d = 0.0f64;
    for (i, p) in poses.iter().enumerate() {
        if i > 0 {
            let a = translation(&poses[i - 1]);
            let b = translation(p);
            let (dx, dy, dz) = (b[0] - a[0], b[1] - a[1], b[2] - a[2]);
            d += ((dx * dx + dy * dy) + dz * dz).sqrt();
        }
        out.push(d);
    }
    out
}

/// The middle pose of a window: the first index whose travelled distance
/// `dist[i]` is closest to the half of the window's distance (the index
/// midpoint when the sensor did not move).
pub fn centre_index(dist: &[f64]) -> usize {
    let (Some(&a), Some(&b)) = (dist.first(), dist.last()) else {
        return 0;
    };
    if b - a <= 0.0 {
        return (dist.len() - 1) / 2;
    }
    let half = a + (b - a) * 0.5;
    let mut best = 0;
    for (i, &d) in dist.iter().enumerate() {
        if (d - half).abs() < (dist[best] - half).abs() {
            best = i;
        }
    }
    best
}

// ---------------------------------------------------------------------------
// Raw scans.

/// How to read a raw scan.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum ScanFormat {
    /// By extension: `.bin` = KITTI (float32 x, y, z, intensity), `.pcd`, `.npy`.
    #[default]
    Auto,
    /// KITTI velodyne `.bin`: little-endian float32 x, y, z, intensity.
    Kitti,
    /// PointNetVLAD `.bin`: little-endian float64 x, y, z.
    Pnv,
    /// NumPy `.npy` (N, M >= 3) float16/32/64.
    Npy,
    /// PCL `.pcd` (ascii, binary, binary_compressed).
    Pcd,
}

impl ScanFormat {
    fn resolve(self, path: &Path) -> Result<CloudFormat> {
        Ok(match self {
            ScanFormat::Kitti => CloudFormat::KittiBin,
            ScanFormat::Pnv => CloudFormat::PnvBin,
            ScanFormat::Npy => CloudFormat::Npy,
            ScanFormat::Pcd => CloudFormat::Pcd,
            ScanFormat::Auto => match CloudFormat::from_path(path)? {
                CloudFormat::PnvBin => CloudFormat::KittiBin,
                f => f,
            },
        })
    }
}

/// Reads a raw scan. NaN and infinite coordinates are kept (the submap
/// builder drops and counts them); an empty scan gives an empty vector.
/// Everything else is as strict as [`cloud::read_cloud`].
pub fn read_scan(path: &Path, format: ScanFormat) -> Result<Vec<Point>> {
    let f = format.resolve(path)?;
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read scan {}", path.display()))?;
    parse_scan(&bytes, f).with_context(|| format!("reading scan {}", path.display()))
}

/// [`read_scan`] on bytes in memory (`format` must not be `Auto`).
pub fn parse_scan(bytes: &[u8], format: CloudFormat) -> Result<Vec<Point>, CloudError> {
    match cloud::parse_cloud(bytes, format) {
        Ok(v) => Ok(v),
        Err(CloudError::Empty { .. }) => Ok(Vec::new()),
        // The strict reader has checked the structure up to the first
        // non-finite value; decode everything, keeping non-finite values.
        Err(CloudError::NonFinite { .. }) => lenient::decode(bytes, format),
        Err(e) => Err(e),
    }
}

mod lenient {
    //! Decoding that keeps non-finite coordinates. Only reached after the
    //! strict reader accepted the header and sizes and stopped at a
    //! non-finite value; still checks every access (never panics).
    use super::*;

    fn bad(format: CloudFormat, reason: impl Into<String>) -> CloudError {
        CloudError::BadData {
            format,
            reason: reason.into(),
        }
    }

    #[derive(Clone, Copy)]
    enum Sc {
        F16(bool),
        F32(bool),
        F64(bool),
    }

    impl Sc {
        fn size(self) -> usize {
            match self {
                Sc::F16(_) => 2,
                Sc::F32(_) => 4,
                Sc::F64(_) => 8,
            }
        }
        fn get(self, b: &[u8], at: usize) -> f32 {
            let Some(s) = at.checked_add(self.size()).and_then(|end| b.get(at..end)) else {
                return f32::NAN;
            };
            match self {
                Sc::F16(big) => {
                    let a = [s[0], s[1]];
                    let v = if big {
                        u16::from_be_bytes(a)
                    } else {
                        u16::from_le_bytes(a)
                    };
                    half::f16::from_bits(v).to_f32()
                }
                Sc::F32(big) => {
                    let a = [s[0], s[1], s[2], s[3]];
                    if big {
                        f32::from_be_bytes(a)
                    } else {
                        f32::from_le_bytes(a)
                    }
                }
                Sc::F64(big) => {
                    let a = [s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]];
                    (if big {
                        f64::from_be_bytes(a)
                    } else {
                        f64::from_le_bytes(a)
                    }) as f32
                }
            }
        }
    }

    pub(super) fn decode(bytes: &[u8], format: CloudFormat) -> Result<Vec<Point>, CloudError> {
        match format {
            CloudFormat::KittiBin => Ok(raw(bytes, 16, Sc::F32(false))),
            CloudFormat::PnvBin => Ok(raw(bytes, 24, Sc::F64(false))),
            CloudFormat::Npy => npy(bytes),
            CloudFormat::Pcd => pcd(bytes),
            CloudFormat::Auto => Err(CloudError::UndetectedFormat),
        }
    }

    fn raw(bytes: &[u8], record: usize, sc: Sc) -> Vec<Point> {
        let s = sc.size();
        bytes
            .chunks_exact(record)
            .map(|r| [sc.get(r, 0), sc.get(r, s), sc.get(r, 2 * s)])
            .collect()
    }

    /// The value after `'key':` in a NumPy header dict.
    fn npy_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
        let at = header.find(&format!("'{key}'"))? + key.len() + 2;
        let rest = header.get(at..)?.trim_start().strip_prefix(':')?;
        Some(rest.trim_start())
    }

    fn npy(bytes: &[u8]) -> Result<Vec<Point>, CloudError> {
        const F: CloudFormat = CloudFormat::Npy;
        let major = *bytes.get(6).ok_or_else(|| bad(F, "short header"))?;
        let (hl, start) = if major == 1 {
            let b = bytes.get(8..10).ok_or_else(|| bad(F, "short header"))?;
            (usize::from(u16::from_le_bytes([b[0], b[1]])), 10)
        } else {
            let b = bytes.get(8..12).ok_or_else(|| bad(F, "short header"))?;
            (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize, 12)
        };
        let header = bytes
            .get(start..start + hl)
            .and_then(|h| std::str::from_utf8(h).ok())
            .ok_or_else(|| bad(F, "bad header"))?;
        let data = bytes.get(start + hl..).unwrap_or(&[]);
        let descr = npy_value(header, "descr")
            .and_then(|v| v.get(1..4))
            .ok_or_else(|| bad(F, "no descr"))?;
        let big = descr.starts_with('>') || (descr.starts_with('=') && cfg!(target_endian = "big"));
        let sc = match descr.get(1..) {
            Some("f2") => Sc::F16(big),
            Some("f4") => Sc::F32(big),
            Some("f8") => Sc::F64(big),
            _ => return Err(bad(F, format!("dtype {descr}"))),
        };
        let fortran = npy_value(header, "fortran_order").is_some_and(|v| v.starts_with("True"));
        let shape = npy_value(header, "shape")
            .and_then(|v| v.strip_prefix('('))
            .and_then(|v| v.split(')').next())
            .ok_or_else(|| bad(F, "no shape"))?;
        let dims: Vec<usize> = shape
            .split(',')
            .map(|t| t.trim().trim_end_matches('L'))
            .filter(|t| !t.is_empty())
            .map(|t| t.parse::<usize>().map_err(|_| bad(F, "bad shape")))
            .collect::<Result<_, _>>()?;
        let [n, m] = dims[..] else {
            return Err(bad(F, "shape is not (N, M)"));
        };
        let isz = sc.size();
        if n.checked_mul(m).and_then(|e| e.checked_mul(isz)) != Some(data.len()) || m < 3 {
            return Err(bad(F, "data size does not match the shape"));
        }
        Ok((0..n)
            .map(|i| {
                let at = |c: usize| {
                    let e = if fortran { c * n + i } else { i * m + c };
                    sc.get(data, e * isz)
                };
                [at(0), at(1), at(2)]
            })
            .collect())
    }

    fn pcd(bytes: &[u8]) -> Result<Vec<Point>, CloudError> {
        const F: CloudFormat = CloudFormat::Pcd;
        let mut rest = bytes;
        let (mut names, mut sizes, mut types, mut counts) = (vec![], vec![], vec![], vec![]);
        let (mut width, mut height, mut points) = (0usize, 1usize, None);
        let kind;
        loop {
            let nl = rest
                .iter()
                .position(|&b| b == b'\n')
                .ok_or_else(|| bad(F, "no DATA line"))?;
            let line = String::from_utf8_lossy(&rest[..nl]).trim().to_string();
            rest = &rest[nl + 1..];
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let mut toks = line.split_ascii_whitespace();
            let kw = toks.next().unwrap_or("").to_ascii_uppercase();
            let vals: Vec<&str> = toks.collect();
            let nums = || -> Vec<usize> { vals.iter().filter_map(|v| v.parse().ok()).collect() };
            match kw.as_str() {
                "FIELDS" => names = vals.iter().map(|s| s.to_string()).collect(),
                "SIZE" => sizes = nums(),
                "TYPE" => types = vals.iter().map(|s| s.to_ascii_uppercase()).collect(),
                "COUNT" => counts = nums(),
                "WIDTH" => width = nums().first().copied().unwrap_or(0),
                "HEIGHT" => height = nums().first().copied().unwrap_or(1),
                "POINTS" => points = nums().first().copied(),
                "DATA" => {
                    kind = vals
                        .first()
                        .map(|s| s.to_ascii_lowercase())
                        .unwrap_or_default();
                    break;
                }
                _ => {}
            }
        }
        if counts.is_empty() {
            counts = vec![1; names.len()];
        }
        if sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
            return Err(bad(F, "inconsistent FIELDS/SIZE/TYPE/COUNT"));
        }
        let n = points.unwrap_or(width.saturating_mul(height));
        // Offsets (AoS bytes, ascii tokens) of every field.
        let mut off = Vec::with_capacity(names.len());
        let mut tok = Vec::with_capacity(names.len());
        let (mut o, mut t) = (0usize, 0usize);
        for (s, c) in sizes.iter().zip(&counts) {
            off.push(o);
            tok.push(t);
            o = o.saturating_add(s.saturating_mul(*c));
            t = t.saturating_add(*c);
        }
        let (point_size, ntok) = (o, t);
        let mut xyz = [0usize; 3];
        for (a, want) in ["x", "y", "z"].iter().enumerate() {
            xyz[a] = names
                .iter()
                .position(|f| f == want)
                .ok_or_else(|| bad(F, format!("no {want} field")))?;
        }
        let sc = xyz.map(|i| {
            if sizes[i] == 8 {
                Sc::F64(false)
            } else {
                Sc::F32(false)
            }
        });
        match kind.as_str() {
            "ascii" => {
                let mut out = Vec::with_capacity(n.min(rest.len() / 2 + 1));
                for (li, raw) in rest.split(|&b| b == b'\n').enumerate() {
                    let text = std::str::from_utf8(raw)
                        .map_err(|_| bad(F, format!("data line {}: not text", li + 1)))?
                        .trim();
                    if text.is_empty() {
                        continue;
                    }
                    let toks: Vec<&str> = text.split_ascii_whitespace().collect();
                    if toks.len() != ntok {
                        return Err(bad(
                            F,
                            format!("data line {}: expected {ntok} values", li + 1),
                        ));
                    }
                    for tk in &toks {
                        tk.parse::<f64>().map_err(|_| {
                            bad(F, format!("data line {}: {tk:?} is not a number", li + 1))
                        })?;
                    }
                    let p = [0, 1, 2].map(|a| toks[tok[xyz[a]]].parse::<f32>().unwrap_or(f32::NAN));
                    out.push(p);
                }
                if out.len() != n {
                    return Err(CloudError::PointCount {
                        format: F,
                        expected: n,
                        got: out.len(),
                    });
                }
                Ok(out)
            }
            "binary" => {
                if n.checked_mul(point_size) != Some(rest.len()) {
                    return Err(bad(F, "data size does not match the header"));
                }
                Ok(rest
                    .chunks_exact(point_size.max(1))
                    .map(|r| [0, 1, 2].map(|a| sc[a].get(r, off[xyz[a]])))
                    .collect())
            }
            "binary_compressed" => {
                let hdr = rest.get(..8).ok_or_else(|| bad(F, "no compressed sizes"))?;
                let csize = u32::from_le_bytes([hdr[0], hdr[1], hdr[2], hdr[3]]) as usize;
                let usz = u32::from_le_bytes([hdr[4], hdr[5], hdr[6], hdr[7]]) as usize;
                let payload = rest
                    .get(8..8usize.saturating_add(csize))
                    .ok_or_else(|| bad(F, "truncated"))?;
                if n.checked_mul(point_size) != Some(usz) {
                    return Err(bad(F, "uncompressed size does not match the header"));
                }
                let raw = lzf(payload, usz).map_err(|e| bad(F, format!("LZF: {e}")))?;
                // Structure of arrays: field f at [n · off_f, n · (off_f + size_f)).
                Ok((0..n)
                    .map(|i| {
                        [0, 1, 2].map(|a| {
                            let f = xyz[a];
                            sc[a].get(&raw, n * off[f] + i * sizes[f])
                        })
                    })
                    .collect())
            }
            k => Err(bad(F, format!("DATA {k}"))),
        }
    }

    /// liblzf decompression into exactly `out_len` bytes.
    fn lzf(input: &[u8], out_len: usize) -> Result<Vec<u8>, String> {
        let mut out: Vec<u8> = Vec::with_capacity(out_len.min(input.len().saturating_mul(88)));
        let mut ip = 0usize;
        while let Some(&c) = input.get(ip) {
            let ctrl = usize::from(c);
            ip += 1;
            if ctrl < 32 {
                let lit = input.get(ip..ip + ctrl + 1).ok_or("literal past the end")?;
                if out.len() + lit.len() > out_len {
                    return Err("output too long".into());
                }
                out.extend_from_slice(lit);
                ip += ctrl + 1;
            } else {
                let mut len = ctrl >> 5;
                if len == 7 {
                    len += usize::from(*input.get(ip).ok_or("length past the end")?);
                    ip += 1;
                }
                let lo = usize::from(*input.get(ip).ok_or("offset past the end")?);
                ip += 1;
                len += 2;
                let dist = ((ctrl & 0x1f) << 8) + lo + 1;
                if dist > out.len() || out.len() + len > out_len {
                    return Err("bad back-reference".into());
                }
                let start = out.len() - dist;
                for k in 0..len {
                    let b = out[start + k];
                    out.push(b);
                }
            }
        }
        if out.len() != out_len {
            return Err("stream shorter than declared".into());
        }
        Ok(out)
    }
}

// ---------------------------------------------------------------------------
// Accumulation.

/// What the accumulation did (before the builder's own statistics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AccumStats {
    /// Scans pushed.
    pub scans: usize,
    /// Raw points read.
    pub points: u64,
    /// Non-finite returns (passed on to the builder, which drops and counts
    /// them as `non_finite`).
    pub non_finite: u64,
    /// Dropped by the per-scan range crop in the scan's own frame.
    pub scan_cropped: u64,
}

/// Streams posed scans into a [`SubmapBuilder`] in the frame of a centre
/// pose.
///
/// Per scan `i` with LiDAR pose `L_i` and centre pose `L_c`, the transform is
/// `M_i = rigid_inverse(L_c) · L_i` (exactly the identity for the centre scan
/// itself). Each finite point `p` is kept if
/// `range_min² ≤ (x² + y²) + z² ≤ range_max²` in f64 in its own frame (the
/// configuration's range, so no-return zeros, self-hits and far returns of
/// every scan go), then `transform_point(M_i, p)` is pushed. Non-finite
/// points are pushed unchanged (the builder counts them).
pub struct Accumulator<'a> {
    builder: SubmapBuilder<'a>,
    centre_inv: Mat4,
    rmin2: f64,
    rmax2: f64,
    stats: AccumStats,
}

impl<'a> Accumulator<'a> {
    /// A builder over `scratch` ([`submap_scratch_bytes`] bytes) whose output
    /// frame is the LiDAR frame of `centre` (a LiDAR pose).
    pub fn new(cfg: SubmapConfig, scratch: &'a mut [u8], centre: &Mat4) -> Result<Self> {
        let builder = SubmapBuilder::new(cfg, scratch).map_err(|e| anyhow::anyhow!("{e}"))?;
        let (rmin, rmax) = (f64::from(cfg.range_min), f64::from(cfg.range_max));
        Ok(Accumulator {
            builder,
            centre_inv: rigid_inverse(centre),
            rmin2: rmin * rmin,
            rmax2: rmax * rmax,
            stats: AccumStats::default(),
        })
    }

    /// Transform from a scan with LiDAR pose `pose` to the centre frame
    /// (`None` = the centre scan itself: identity).
    pub fn transform_for(&self, pose: Option<&Mat4>) -> Mat4 {
        match pose {
            Some(p) => mat_mul(&self.centre_inv, p),
            None => IDENTITY,
        }
    }

    /// Pushes one scan with its LiDAR pose (`None` for the centre scan).
    pub fn push_scan(&mut self, points: &[Point], pose: Option<&Mat4>) {
        let m = self.transform_for(pose);
        let ident = pose.is_none();
        self.stats.scans += 1;
        self.stats.points += points.len() as u64;
        for &p in points {
            if !p.iter().all(|v| v.is_finite()) {
                self.stats.non_finite += 1;
                self.builder.push_point(p);
                continue;
            }
            let [x, y, z] = p.map(f64::from);
            let r2 = (x * x + y * y) + z * z;
            if r2 < self.rmin2 || r2 > self.rmax2 {
                self.stats.scan_cropped += 1;
                continue;
            }
            self.builder
                .push_point(if ident { p } else { transform_point(&m, p) });
        }
    }

    /// Accumulation statistics so far.
    pub fn stats(&self) -> AccumStats {
        self.stats
    }

    /// Builds the submap (see [`SubmapBuilder::finish`]).
    pub fn finish(&mut self, out: &mut [Point]) -> Result<SubmapStats, SubmapError> {
        self.stats = AccumStats::default();
        self.builder.finish(out)
    }
}

/// The merged cloud an [`Accumulator`] would push, for inspection and tests:
/// every scan cropped in its own frame and transformed into the frame of
/// `poses[centre]`; non-finite points dropped.
pub fn merged_cloud(
    scans: &[Vec<Point>],
    poses: &[Mat4],
    centre: usize,
    range: (f32, f32),
) -> Vec<Point> {
    let inv = rigid_inverse(&poses[centre]);
    let (rmin, rmax) = (f64::from(range.0), f64::from(range.1));
    let mut out = Vec::new();
    for (i, (scan, pose)) in scans.iter().zip(poses).enumerate() {
        let m = if i == centre {
            IDENTITY
        } else {
            mat_mul(&inv, pose)
        };
        for &p in scan {
            if !p.iter().all(|v| v.is_finite()) {
                continue;
            }
            let [x, y, z] = p.map(f64::from);
            let r2 = (x * x + y * y) + z * z;
            if r2 < rmin * rmin || r2 > rmax * rmax {
                continue;
            }
            out.push(if i == centre {
                p
            } else {
                transform_point(&m, p)
            });
        }
    }
    out
}

/// A loaded, posed scan for [`build_accumulated`].
pub struct PosedScan {
    /// The scan file.
    pub path: PathBuf,
    /// Its LiDAR pose `T_world_lidar`.
    pub pose: Mat4,
}

/// Builds one accumulated submap: scans are read one at a time (only one is
/// held in memory), pushed in the frame of `scans[centre]`, and reduced.
/// `on_scan` is called after each scan (progress).
pub fn build_accumulated(
    cfg: &SubmapConfig,
    scans: &[PosedScan],
    centre: usize,
    format: ScanFormat,
    mut on_scan: impl FnMut(),
) -> Result<(Vec<Point>, SubmapStats, AccumStats)> {
    let c = scans.get(centre).context("centre scan out of range")?;
    let mut scratch = vec![0u8; submap_scratch_bytes(cfg)];
    let mut acc = Accumulator::new(*cfg, &mut scratch, &c.pose)?;
    for (i, s) in scans.iter().enumerate() {
        let pts = read_scan(&s.path, format)?;
        acc.push_scan(&pts, (i != centre).then_some(&s.pose));
        on_scan();
    }
    let astats = acc.stats();
    let mut out = vec![[0f32; 3]; cfg.n_points];
    let st = acc.finish(&mut out).map_err(|e| submap_error(e, &astats))?;
    Ok((out, st, astats))
}

/// A readable error for a failed submap build.
pub fn submap_error(e: SubmapError, a: &AccumStats) -> anyhow::Error {
    match e {
        SubmapError::NoPoints => anyhow::anyhow!(
            "no usable points: {} raw points in {} scan(s), {} non-finite, {} outside the range \
             crop; nothing left after the crop and ground removal (empty scan, only no-echo \
             returns, or everything on the ground)",
            a.points,
            a.scans,
            a.non_finite,
            a.scan_cropped
        ),
        e => anyhow::anyhow!("submap: {e}"),
    }
}

/// Builds the submap of one raw scan with `cfg` (no accumulation, no
/// transform): exactly `cfg.n_points` points.
pub fn raw_to_submap_with(
    cfg: &SubmapConfig,
    points: &[Point],
) -> Result<(Vec<Point>, SubmapStats)> {
    let mut scratch = vec![0u8; submap_scratch_bytes(cfg)];
    let mut b = SubmapBuilder::new(*cfg, &mut scratch).map_err(|e| anyhow::anyhow!("{e}"))?;
    b.push(points).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut out = vec![[0f32; 3]; cfg.n_points];
    let a = AccumStats {
        scans: 1,
        points: points.len() as u64,
        non_finite: points
            .iter()
            .filter(|p| !p.iter().all(|v| v.is_finite()))
            .count() as u64,
        scan_cropped: 0,
    };
    let st = b.finish(&mut out).map_err(|e| submap_error(e, &a))?;
    Ok((out, st))
}

/// The network input of one raw scan: [`SubmapConfig::DEFAULT`] with
/// `n_points` points (`describe --raw` passes 4096, or the model's
/// `s1_points` if larger).
pub fn raw_to_submap_n(points: &[Point], n_points: usize) -> Result<Vec<Point>> {
    let cfg = SubmapConfig {
        n_points,
        ..SubmapConfig::DEFAULT
    };
    Ok(raw_to_submap_with(&cfg, points)?.0)
}

/// The network input of one raw scan with the default configuration
/// ([`SubmapConfig::DEFAULT`]: 4096 points).
pub fn raw_to_submap(points: &[Point]) -> Result<Vec<Point>> {
    raw_to_submap_n(points, SubmapConfig::DEFAULT.n_points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_inverse_round_trip() {
        let m = from_quaternion([1.0, -2.0, 0.5], [0.1, 0.2, -0.3, 0.9]).unwrap();
        let i = mat_mul(&rigid_inverse(&m), &m);
        for (r, row) in i.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                let want = if r == c { 1.0 } else { 0.0 };
                assert!((v - want).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn pose_formats() {
        let k = "1 0 0 1 0 1 0 2 0 0 1 3\n1 0 0 4 0 1 0 5 0 0 1 6\n";
        let t = parse_poses(k).unwrap();
        assert_eq!(t.format, PoseFormat::Kitti);
        assert_eq!(translation(&t.poses[1]), [4.0, 5.0, 6.0]);
        let q = "timestamp,x,y,z,qx,qy,qz,qw\n10,1,2,3,0,0,0,1\n11.5,1,2,3,0,0,0.7071067811865476,0.7071067811865476\n";
        let t = parse_poses(q).unwrap();
        assert_eq!(t.format, PoseFormat::Quaternion);
        assert_eq!(t.timestamps.as_deref(), Some(&[10.0, 11.5][..]));
        assert!((t.poses[1][0][1] + 1.0).abs() < 1e-12);
        let m = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\n1 0 0 1\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";
        assert_eq!(parse_poses(m).unwrap().poses.len(), 2);
        assert!(parse_poses("1 2 3 4 5 6 7 8 9 10 11 12\n").is_err()); // not rigid
        assert!(parse_poses("1 2 3\n").is_err());
        assert!(parse_poses("").is_err());
    }

    #[test]
    fn centre_of_a_window() {
        assert_eq!(centre_index(&[0.0, 1.0, 2.0, 3.0, 4.0]), 2);
        assert_eq!(centre_index(&[0.0, 0.0, 0.0, 0.0]), 1);
        assert_eq!(centre_index(&[0.0, 1.0, 2.0, 3.0]), 1);
        assert_eq!(centre_index(&[5.0]), 0);
    }

    #[test]
    fn lenient_keeps_nan() {
        let mut b = Vec::new();
        for p in [[1.0f32, 2.0, 3.0, 0.0], [f32::NAN, 0.0, 0.0, 0.0]] {
            for v in p {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        let v = parse_scan(&b, CloudFormat::KittiBin).unwrap();
        assert_eq!(v.len(), 2);
        assert!(v[1][0].is_nan());
        assert!(parse_scan(&[], CloudFormat::KittiBin).unwrap().is_empty());
        let pcd = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n1 2 3\nnan nan nan\n4 5 6\n";
        let v = parse_scan(pcd, CloudFormat::Pcd).unwrap();
        assert_eq!(v.len(), 3);
        assert_eq!(v[2], [4.0, 5.0, 6.0]);
    }
}
