//! Submap builder: raw LiDAR returns in, the network's input point set out.
//!
//! The network takes a PointNetVLAD-style submap: exactly `n_points` points
//! (4096 by default), ground removed, zero mean, scaled into `[-1, 1]`. The
//! [`SubmapBuilder`] produces it from raw sensor-frame points streamed in
//! chunks of any size, in fixed caller-owned memory (no heap), with a memory
//! need that depends only on the configuration
//! ([`submap_scratch_bytes`]):
//!
//! 1. [`push`](SubmapBuilder::push): non-finite returns are dropped and
//!    counted; the rest is snapped to a 2⁻¹⁶ m integer grid, cropped by 3-D
//!    range and height, optionally height-thresholded as ground, and binned
//!    into a fixed-capacity voxel table holding exact integer sums. When the
//!    table would overflow, the voxel edge doubles and the existing voxels
//!    are merged (exactly).
//! 2. [`finish`](SubmapBuilder::finish): voxels sorted by key, optional
//!    RANSAC ground-plane removal (fixed budget, seeded generator), reduction
//!    to exactly `n_points` (grid search or stride, cyclic duplication when
//!    there are fewer), centring on the mean and scaling (PointNetVLAD's
//!    mean distance 0.5 by default), out-of-box handling.
//!
//! The result is a pure function of the configuration and of the *multiset*
//! of pushed points: neither the chunking nor the order of the points
//! changes a single bit, and only `+ - * /`, `sqrt` and `floor` in a fixed
//! order are used, so every IEEE-754 platform gives the same submap.
//! `docs/SUBMAP.md` has the details; `models/submap_ref.py` is the NumPy
//! reference.
//!
//! ```
//! use bpt_rt::submap::{submap_scratch_bytes, SubmapBuilder, SubmapConfig};
//!
//! const CFG: SubmapConfig = SubmapConfig {
//!     n_points: 64,
//!     max_voxels: 256,
//!     ..SubmapConfig::DEFAULT
//! };
//! let mut scratch = [0u8; submap_scratch_bytes(&CFG)];
//! let mut builder = SubmapBuilder::new(CFG, &mut scratch).unwrap();
//! // Chunks as they arrive from the driver: a 2 m high wall 10 m ahead.
//! for row in 0..20 {
//!     let chunk: Vec<[f32; 3]> = (0..50)
//!         .map(|i| [10.0, i as f32 * 0.2 - 5.0, row as f32 * 0.1 - 1.0])
//!         .collect();
//!     builder.push(&chunk).unwrap();
//! }
//! builder.push(&[[f32::NAN; 3]]).unwrap(); // no-echo beam: dropped
//! let mut out = [[0.0f32; 3]; 64];
//! let stats = builder.finish(&mut out).unwrap();
//! assert_eq!(stats.points_pushed, 1001);
//! assert_eq!(stats.non_finite, 1);
//! assert!(out.iter().flatten().all(|v| (-1.0..=1.0).contains(v)));
//! ```
#![deny(clippy::indexing_slicing, clippy::unwrap_used, clippy::panic)]

mod config;
mod error;
mod ground;
mod reduce;
mod table;

pub use config::{
    GroundMode, OutOfBox, Reduce, ScaleMode, SubmapConfig, MAX_PLANE_ITERATIONS, MAX_POINTS,
    MAX_RANGE_M, MAX_VOXELS, MAX_VOXEL_M, MIN_POINTS, MIN_VOXELS, MIN_VOXEL_M, QUANTUM_M,
};
pub use error::SubmapError;

use table::{coarsen, hash3, index_slots, probe, Probe, Voxel, QUANTA_PER_M};

/// Alignment [`SubmapBuilder::new`] needs internally; a buffer of
/// [`submap_scratch_bytes`] bytes works at any alignment because the formula
/// adds `SCRATCH_ALIGN - 1`.
pub const SCRATCH_ALIGN: usize = table::SCRATCH_ALIGN;

/// Bytes per voxel-table entry (`[i32; 3]` key, `u32` count, `[i64; 3]` sums).
pub const VOXEL_ENTRY_BYTES: usize = table::VOXEL_BYTES;

/// Bytes per slot of the table's open-addressing index.
pub const INDEX_SLOT_BYTES: usize = table::SLOT_BYTES;

/// Highest coarsening level (voxel edge `voxel_size · 2^level`).
const MAX_LEVEL: u32 = 31;

/// Scratch bytes `SubmapBuilder::new` needs for `cfg`, for a buffer of any
/// alignment:
///
/// `(SCRATCH_ALIGN - 1) + 40 · max_voxels + 4 · next_pow2(max(2 · max_voxels, 16))`
///
/// (`SCRATCH_ALIGN` = 8). Independent of the number of raw points. The
/// default configuration needs 786 439 bytes. Returns `usize::MAX` on
/// arithmetic overflow. The output slice (`12 · n_points` bytes) is separate.
pub const fn submap_scratch_bytes(cfg: &SubmapConfig) -> usize {
    match scratch_body_bytes(cfg.max_voxels) {
        Some((v, i)) => match v.checked_add(i) {
            Some(b) => match b.checked_add(table::SCRATCH_ALIGN - 1) {
                Some(t) => t,
                None => usize::MAX,
            },
            None => usize::MAX,
        },
        None => usize::MAX,
    }
}

/// (voxel array bytes, index bytes).
const fn scratch_body_bytes(max_voxels: usize) -> Option<(usize, usize)> {
    let v = match max_voxels.checked_mul(table::VOXEL_BYTES) {
        Some(v) => v,
        None => return None,
    };
    let slots = match index_slots(max_voxels) {
        Some(s) => s,
        None => return None,
    };
    match slots.checked_mul(table::SLOT_BYTES) {
        Some(i) => Some((v, i)),
        None => None,
    }
}

/// What the builder did for one submap.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub struct SubmapStats {
    /// Raw points pushed (all of them, including invalid ones).
    pub points_pushed: u64,
    /// Dropped as NaN or infinite (no-echo returns).
    pub non_finite: u64,
    /// Dropped by the range or height crop.
    pub cropped: u64,
    /// Raw points classified as ground (`Height`: while streaming; `Plane`:
    /// the points of the ground voxels).
    pub ground_points: u64,
    /// Raw points binned into voxels (including those later found to be in
    /// ground voxels).
    pub binned_points: u64,
    /// Points dropped because the table could not take them (only past
    /// 2³²−1 binned points per scan; 0 in practice).
    pub dropped_overflow: u64,
    /// How often the voxel edge doubled because the table was full.
    pub coarsenings: u32,
    /// Final fine voxel edge in metres (`voxel_size · 2^coarsenings`, on the
    /// 2⁻¹⁶ m grid).
    pub voxel_size: f32,
    /// Distinct voxels before ground-plane removal.
    pub voxels: usize,
    /// Voxels removed as ground by the plane fit.
    pub ground_voxels: usize,
    /// Voxels left (the `V` of `docs/SUBMAP.md`).
    pub kept_voxels: usize,
    /// Fitted ground plane `[n_x, n_y, n_z, d]` (`n · p + d = 0`, unit `n`,
    /// `n_z > 0`), if the plane mode found one.
    pub plane: Option<[f32; 4]>,
    /// Grid size of the grid search in metres (0 if no search ran).
    pub grid_size: f32,
    /// Grid cells written by the grid search (0 if none ran).
    pub cells: usize,
    /// Fine voxel centroids appended after the grid cells.
    pub padded: usize,
    /// Points that repeat earlier ones because fewer than `n_points` voxels
    /// were left.
    pub duplicated: usize,
    /// Mean of the `n_points` points before scaling (sensor frame, metres).
    pub centroid: [f64; 3],
    /// Divisor applied after centring (metres per output unit).
    pub scale_divisor: f64,
    /// Points outside `[-1, 1]³` after scaling.
    pub out_of_box: usize,
    /// Of those, replaced by in-box voxel centroids (`OutOfBox::Refill`).
    pub refilled: usize,
    /// Points clamped to the box (`OutOfBox::Clamp`, or the refill fallback
    /// when no voxel lands in the box).
    pub clamped: usize,
}

/// Quantised crop thresholds derived from the configuration.
#[derive(Clone, Copy, Debug)]
struct Limits {
    range_max: f32,
    rmin2: i64,
    rmax2: i64,
    zmin: i64,
    zmax: i64,
    ground_z: Option<i64>,
    /// Initial voxel edge in quanta, `floor(voxel_size · 2¹⁶ + 0.5)` (>= 66).
    voxel_q: i64,
}

/// `floor(x · 2¹⁶)` (exact product; callers keep `|x| <= 16000`).
fn quantise(x: f32) -> i64 {
    libm::floorf(x * QUANTA_PER_M) as i64
}

impl Limits {
    fn new(cfg: &SubmapConfig) -> Self {
        let rmin = quantise(cfg.range_min);
        let rmax = quantise(cfg.range_max);
        Limits {
            range_max: cfg.range_max,
            rmin2: rmin * rmin,
            rmax2: rmax * rmax,
            zmin: quantise(cfg.z_min),
            zmax: quantise(cfg.z_max),
            ground_z: match cfg.ground {
                GroundMode::Height { z } => Some(quantise(z)),
                _ => None,
            },
            voxel_q: libm::floorf(cfg.voxel_size * QUANTA_PER_M + 0.5) as i64,
        }
    }
}

/// Streaming submap builder over caller-owned scratch memory.
///
/// Create with [`new`](Self::new), [`push`](Self::push) chunks as they
/// arrive, then [`finish`](Self::finish); `finish` (also on
/// [`SubmapError::NoPoints`]) leaves the builder reset for the next scan.
pub struct SubmapBuilder<'a> {
    cfg: SubmapConfig,
    lim: Limits,
    voxels: &'a mut [Voxel],
    index: &'a mut [u32],
    len: usize,
    level: u32,
    pushed: u64,
    non_finite: u64,
    cropped: u64,
    ground: u64,
    binned: u64,
    dropped: u64,
}

impl core::fmt::Debug for SubmapBuilder<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SubmapBuilder")
            .field("cfg", &self.cfg)
            .field("voxels", &self.len)
            .field("level", &self.level)
            .field("pushed", &self.pushed)
            .finish_non_exhaustive()
    }
}

impl<'a> SubmapBuilder<'a> {
    /// Validates `cfg` and carves the voxel table out of `scratch` (aligned
    /// internally; [`submap_scratch_bytes`] bytes always suffice).
    pub fn new(cfg: SubmapConfig, scratch: &'a mut [u8]) -> Result<Self, SubmapError> {
        cfg.validate()?;
        let needed = submap_scratch_bytes(&cfg);
        let got = scratch.len();
        let too_small = SubmapError::ScratchTooSmall { needed, got };
        let (vox_bytes, idx_bytes) = scratch_body_bytes(cfg.max_voxels).ok_or(too_small)?;
        let pad = (scratch.as_ptr() as usize).wrapping_neg() & (table::SCRATCH_ALIGN - 1);
        let (_, rest) = scratch.split_at_mut_checked(pad).ok_or(too_small)?;
        let (vb, rest) = rest.split_at_mut_checked(vox_bytes).ok_or(too_small)?;
        let (ib, _) = rest.split_at_mut_checked(idx_bytes).ok_or(too_small)?;
        let voxels: &mut [Voxel] = bytemuck::try_cast_slice_mut(vb).map_err(|_| too_small)?;
        let index: &mut [u32] = bytemuck::try_cast_slice_mut(ib).map_err(|_| too_small)?;
        index.fill(0);
        Ok(SubmapBuilder {
            lim: Limits::new(&cfg),
            cfg,
            voxels,
            index,
            len: 0,
            level: 0,
            pushed: 0,
            non_finite: 0,
            cropped: 0,
            ground: 0,
            binned: 0,
            dropped: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SubmapConfig {
        &self.cfg
    }

    /// Raw points pushed since the last reset.
    pub fn points_pushed(&self) -> u64 {
        self.pushed
    }

    /// Distinct voxels currently held (at most `max_voxels`).
    pub fn voxels_held(&self) -> usize {
        self.len
    }

    /// Discards the current scan.
    pub fn reset(&mut self) {
        self.index.fill(0);
        self.len = 0;
        self.level = 0;
        self.pushed = 0;
        self.non_finite = 0;
        self.cropped = 0;
        self.ground = 0;
        self.binned = 0;
        self.dropped = 0;
    }

    /// Adds a chunk of raw sensor-frame points (metres). Call as often as
    /// chunks arrive; chunk boundaries do not affect the result. NaN and
    /// infinite returns are dropped and counted. Never fails at present (the
    /// `Result` is reserved).
    pub fn push(&mut self, points: &[[f32; 3]]) -> Result<(), SubmapError> {
        for &p in points {
            self.push_point(p);
        }
        Ok(())
    }

    /// Adds one raw point (same as a one-point [`push`](Self::push)).
    pub fn push_point(&mut self, p: [f32; 3]) {
        self.pushed = self.pushed.saturating_add(1);
        if !p.iter().all(|v| v.is_finite()) {
            self.non_finite += 1;
            return;
        }
        let lim = self.lim;
        if p.iter().any(|&v| libm::fabsf(v) > lim.range_max) {
            self.cropped += 1;
            return;
        }
        let q = p.map(quantise);
        let [qx, qy, qz] = q;
        let r2 = qx * qx + qy * qy + qz * qz;
        if r2 < lim.rmin2 || r2 > lim.rmax2 || qz < lim.zmin || qz > lim.zmax {
            self.cropped += 1;
            return;
        }
        if lim.ground_z.is_some_and(|g| qz < g) {
            self.ground += 1;
            return;
        }
        if self.binned >= u64::from(u32::MAX) {
            self.dropped += 1;
            return;
        }
        let base = q.map(|v| v.div_euclid(lim.voxel_q) as i32);
        if self.insert(base, q) {
            self.binned += 1;
        } else {
            self.dropped += 1;
        }
    }

    /// Bins a point with level-0 key `base` and quantised coordinates `q`.
    fn insert(&mut self, base: [i32; 3], q: [i64; 3]) -> bool {
        let cap = self.voxels.len();
        loop {
            let key = base.map(|k| k >> self.level);
            let held = self.voxels.get(..self.len).unwrap_or(&[]);
            match probe(self.index, held, hash3(key), |v| v.tag == key) {
                Some(Probe::Found(i)) => {
                    if let Some(e) = self.voxels.get_mut(i) {
                        e.count += 1;
                        for (s, v) in e.sum.iter_mut().zip(q) {
                            *s = s.wrapping_add(v);
                        }
                        return true;
                    }
                    return false;
                }
                Some(Probe::Vacant(slot)) if self.len < cap => {
                    let (Some(e), Some(s)) =
                        (self.voxels.get_mut(self.len), self.index.get_mut(slot))
                    else {
                        return false;
                    };
                    *e = Voxel {
                        tag: key,
                        count: 1,
                        sum: q,
                    };
                    self.len += 1;
                    *s = self.len as u32;
                    return true;
                }
                _ => {
                    // Table full: double the voxel edge and merge.
                    if self.level >= MAX_LEVEL {
                        return false;
                    }
                    self.level += 1;
                    self.len = coarsen(self.voxels, self.index, self.len);
                }
            }
        }
    }

    /// Builds the submap into `out` (exactly `n_points` points) and resets
    /// the builder. [`SubmapError::OutputLength`] leaves the scan untouched;
    /// [`SubmapError::NoPoints`] (nothing left after filtering) resets it.
    pub fn finish(&mut self, out: &mut [[f32; 3]]) -> Result<SubmapStats, SubmapError> {
        if out.len() != self.cfg.n_points {
            return Err(SubmapError::OutputLength {
                expected: self.cfg.n_points,
                got: out.len(),
            });
        }
        let r = self.build(out);
        self.reset();
        r
    }

    fn build(&mut self, out: &mut [[f32; 3]]) -> Result<SubmapStats, SubmapError> {
        let cfg = self.cfg;
        let mut st = SubmapStats {
            points_pushed: self.pushed,
            non_finite: self.non_finite,
            cropped: self.cropped,
            ground_points: self.ground,
            binned_points: self.binned,
            dropped_overflow: self.dropped,
            coarsenings: self.level,
            voxels: self.len,
            ..SubmapStats::default()
        };
        let fine_q = self.lim.voxel_q.checked_shl(self.level).unwrap_or(i64::MAX);
        st.voxel_size = fine_q as f32 * QUANTUM_M;
        let Some(vox) = self.voxels.get_mut(..self.len) else {
            return Err(SubmapError::NoPoints);
        };
        if vox.is_empty() {
            return Err(SubmapError::NoPoints);
        }
        // Canonical order: keys are unique, so the order is total.
        vox.sort_unstable_by_key(|v| v.tag);
        for v in vox.iter_mut() {
            v.store_centroid();
        }
        // Ground plane.
        let mut kept = vox.len();
        if let GroundMode::Plane {
            iterations,
            inlier_dist,
            min_normal_z,
            max_height,
            seed,
        } = cfg.ground
        {
            let params = ground::FitParams {
                iterations,
                inlier_dist,
                min_normal_z,
                max_height,
                seed,
            };
            if let Some((plane, _)) = ground::fit(vox, &params) {
                st.plane = Some([plane.n[0], plane.n[1], plane.n[2], plane.d]);
                let mut w = 0usize;
                for i in 0..vox.len() {
                    let Some(&e) = vox.get(i) else { break };
                    if plane.dist(e.centroid()) <= inlier_dist {
                        st.ground_voxels += 1;
                        st.ground_points += u64::from(e.count);
                    } else {
                        if let Some(d) = vox.get_mut(w) {
                            *d = e;
                        }
                        w += 1;
                    }
                }
                kept = w;
            }
        }
        st.kept_voxels = kept;
        let Some(vox) = vox.get_mut(..kept) else {
            return Err(SubmapError::NoPoints);
        };
        if vox.is_empty() {
            return Err(SubmapError::NoPoints);
        }
        let r = reduce::reduce(vox, self.index, &cfg, st.voxel_size, out);
        st.grid_size = r.grid_size;
        st.cells = r.cells;
        st.padded = r.padded;
        st.duplicated = r.duplicated;
        let nrm = reduce::normalise(out, vox, &cfg);
        st.centroid = nrm.centroid;
        st.scale_divisor = nrm.divisor;
        st.out_of_box = nrm.out_of_box;
        st.refilled = nrm.refilled;
        st.clamped = nrm.clamped;
        Ok(st)
    }
}

/// One-shot convenience: builds the submap of `points` into `out` using
/// `scratch` (see [`SubmapBuilder`]).
pub fn submap_from_points(
    cfg: &SubmapConfig,
    scratch: &mut [u8],
    points: &[[f32; 3]],
    out: &mut [[f32; 3]],
) -> Result<SubmapStats, SubmapError> {
    let mut b = SubmapBuilder::new(*cfg, scratch)?;
    b.push(points)?;
    b.finish(out)
}
