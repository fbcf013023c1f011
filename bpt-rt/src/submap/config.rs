//! [`SubmapConfig`] and its parameter enums.

use super::error::SubmapError;

/// Size of the integer coordinate grid every accepted point is snapped to,
/// in metres: 2⁻¹⁶ m ≈ 15.3 µm.
///
/// A point coordinate `x` becomes the integer `floor(x · 65536)`; cropping,
/// voxel keys and voxel sums are all computed on these integers, which is
/// what makes the voxel stage exact and independent of the point order.
pub const QUANTUM_M: f32 = 1.0 / 65536.0;

/// Largest accepted `range_max`, `|z_min|`, `|z_max|` and `|Height::z|`
/// (metres). Keeps every quantised coordinate below 2³⁰ in magnitude.
pub const MAX_RANGE_M: f32 = 16_000.0;

/// Smallest accepted initial voxel edge (metres).
pub const MIN_VOXEL_M: f32 = 0.001;

/// Largest accepted initial voxel edge (metres).
pub const MAX_VOXEL_M: f32 = 100.0;

/// Smallest accepted `n_points` (a grid search always terminates with at most
/// 8 cells, see `docs/SUBMAP.md`).
pub const MIN_POINTS: usize = 8;

/// Largest accepted `n_points`.
pub const MAX_POINTS: usize = 1 << 24;

/// Smallest accepted `max_voxels` (at level 30 every key is in {-1, 0}³,
/// so 8 voxels always suffice and coarsening terminates).
pub const MIN_VOXELS: usize = 8;

/// Largest accepted `max_voxels`.
pub const MAX_VOXELS: usize = 1 << 24;

/// Largest accepted RANSAC iteration budget.
pub const MAX_PLANE_ITERATIONS: u32 = 1_000_000;

/// Ground removal mode.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum GroundMode {
    /// Keep everything that survives the range and height crop.
    None,
    /// Height threshold on raw points in the sensor frame: a point with
    /// `z < z` is ground and is dropped while streaming (before voxelisation).
    Height {
        /// Threshold height in metres (sensor frame, `z` up).
        z: f32,
    },
    /// RANSAC plane fit on the voxel centroids with a fixed iteration budget
    /// and a seeded SplitMix64 generator; voxels within `inlier_dist` of the
    /// best plane are ground.
    Plane {
        /// Number of sampled planes (each iteration draws three voxels,
        /// including iterations whose plane is rejected).
        iterations: u32,
        /// Inlier (and removal) distance to the plane in metres.
        inlier_dist: f32,
        /// Minimum `|n_z|` of the unit plane normal (cosine of the maximum
        /// tilt from horizontal), in `(0, 1]`.
        min_normal_z: f32,
        /// Maximum height of the plane at the sensor origin, `z` at
        /// `x = y = 0`, in metres. `0.0` means "the ground is below the
        /// sensor" and rejects ceilings and roofs.
        max_height: f32,
        /// Generator seed.
        seed: u64,
    },
}

/// How the voxel set is brought down to exactly `n_points` when there are
/// more non-ground voxels than that.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum Reduce {
    /// PointNetVLAD's rule: search the grid size `g` (doubling, then 12
    /// bisection steps) for the finest grid whose cells hold at most
    /// `n_points` voxel centroids, average each cell exactly, and pad with
    /// fine voxel centroids picked by an integer stride.
    GridSearch,
    /// Pick `n_points` voxels by the integer stride `i · V / n_points`
    /// (cheap; no search).
    Stride,
}

/// Scale applied after centring on the mean of the `n_points` output points.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum ScaleMode {
    /// PointNetVLAD: scale so that the mean distance of the points from the
    /// centroid is `target` (the benchmark uses 0.5).
    MeanDistance {
        /// Target mean distance.
        target: f32,
    },
    /// Divide by the largest `|coordinate|` after centring: every output lies
    /// in `[-1, 1]`.
    MaxAbs,
    /// Divide by a fixed half extent in metres (e.g. 25 for a 50 m box).
    HalfExtent {
        /// Half extent in metres.
        half_extent: f32,
    },
}

/// What happens to points that end up outside `[-1, 1]³` after scaling.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum OutOfBox {
    /// PointNetVLAD: drop them and append fine voxel centroids that land
    /// inside the box, visited in a fixed golden-ratio stride order. The
    /// centroid and scale are not recomputed (as in the benchmark).
    Refill,
    /// Clamp each coordinate to `[-1, 1]`.
    Clamp,
    /// Leave them as they are.
    Keep,
}

/// Submap builder configuration (plain data, `Copy`).
///
/// [`SubmapConfig::DEFAULT`] (also [`Default`]) follows the PointNetVLAD
/// benchmark where it has a value (4096 points, 0.5 m ground-plane distance,
/// mean distance 0.5, drop-and-refill to `[-1, 1]`) and uses values suited to
/// a single spinning-LiDAR revolution elsewhere. See `docs/SUBMAP.md`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SubmapConfig {
    /// Number of output points (exactly this many are written).
    pub n_points: usize,
    /// Minimum 3-D range from the sensor origin in metres (inclusive).
    pub range_min: f32,
    /// Maximum 3-D range from the sensor origin in metres (inclusive).
    pub range_max: f32,
    /// Minimum height (sensor-frame `z`) in metres (inclusive).
    pub z_min: f32,
    /// Maximum height (sensor-frame `z`) in metres (inclusive).
    pub z_max: f32,
    /// Ground removal.
    pub ground: GroundMode,
    /// Initial voxel edge in metres; it is doubled (exactly) each time the
    /// voxel table overflows.
    pub voxel_size: f32,
    /// Capacity of the voxel table (distinct voxels held while streaming).
    /// Determines the scratch size; see [`submap_scratch_bytes`](super::submap_scratch_bytes).
    pub max_voxels: usize,
    /// Rule used when more than `n_points` voxels remain.
    pub reduce: Reduce,
    /// Scaling rule.
    pub scale: ScaleMode,
    /// Handling of points outside `[-1, 1]³` after scaling.
    pub out_of_box: OutOfBox,
    /// Negate output axis `x`, `y`, `z` after scaling (the PointNetVLAD
    /// benchmark negates all three axes of its INS frame).
    pub flip: [bool; 3],
}

impl SubmapConfig {
    /// The default configuration.
    pub const DEFAULT: SubmapConfig = SubmapConfig {
        n_points: 4096,
        range_min: 0.5,
        range_max: 80.0,
        z_min: -5.0,
        z_max: 10.0,
        ground: GroundMode::Plane {
            iterations: 200,
            inlier_dist: 0.5,
            min_normal_z: 0.9,
            max_height: 0.0,
            seed: 0x0B97_5EED,
        },
        voxel_size: 0.1,
        max_voxels: 16384,
        reduce: Reduce::GridSearch,
        scale: ScaleMode::MeanDistance { target: 0.5 },
        out_of_box: OutOfBox::Refill,
        flip: [false; 3],
    };

    /// Scratch bytes a [`SubmapBuilder`](super::SubmapBuilder) with this
    /// configuration needs (same as [`submap_scratch_bytes`](super::submap_scratch_bytes)).
    pub const fn scratch_bytes(&self) -> usize {
        super::submap_scratch_bytes(self)
    }

    /// Checks every field; [`SubmapBuilder::new`](super::SubmapBuilder::new)
    /// calls this.
    pub fn validate(&self) -> Result<(), SubmapError> {
        let bad = |reason| Err(SubmapError::InvalidConfig { reason });
        if self.n_points < MIN_POINTS || self.n_points > MAX_POINTS {
            return bad("n_points must be in 8..=2^24");
        }
        if !(self.range_min.is_finite() && self.range_min >= 0.0) {
            return bad("range_min must be finite and >= 0");
        }
        if !(self.range_max.is_finite() && self.range_max > self.range_min) {
            return bad("range_max must be finite and > range_min");
        }
        if self.range_max > MAX_RANGE_M {
            return bad("range_max must be <= 16000 m");
        }
        if !(in_range(self.z_min) && in_range(self.z_max) && self.z_max > self.z_min) {
            return bad("z_min < z_max, both finite with |z| <= 16000 m");
        }
        if !(self.voxel_size.is_finite()
            && self.voxel_size >= MIN_VOXEL_M
            && self.voxel_size <= MAX_VOXEL_M)
        {
            return bad("voxel_size must be in 0.001..=100 m");
        }
        if self.max_voxels < MIN_VOXELS || self.max_voxels > MAX_VOXELS {
            return bad("max_voxels must be in 8..=2^24");
        }
        match self.ground {
            GroundMode::None => {}
            GroundMode::Height { z } => {
                if !in_range(z) {
                    return bad("Height::z must be finite with |z| <= 16000 m");
                }
            }
            GroundMode::Plane {
                iterations,
                inlier_dist,
                min_normal_z,
                max_height,
                seed: _,
            } => {
                if iterations > MAX_PLANE_ITERATIONS {
                    return bad("Plane::iterations must be <= 1000000");
                }
                if !(inlier_dist.is_finite() && inlier_dist > 0.0) {
                    return bad("Plane::inlier_dist must be finite and > 0");
                }
                if !(min_normal_z > 0.0 && min_normal_z <= 1.0) {
                    return bad("Plane::min_normal_z must be in (0, 1]");
                }
                if !in_range(max_height) {
                    return bad("Plane::max_height must be finite with |z| <= 16000 m");
                }
            }
        }
        match self.scale {
            ScaleMode::MeanDistance { target } => {
                if !(target.is_finite() && target > 0.0) {
                    return bad("MeanDistance::target must be finite and > 0");
                }
            }
            ScaleMode::MaxAbs => {}
            ScaleMode::HalfExtent { half_extent } => {
                if !(half_extent.is_finite() && half_extent > 0.0) {
                    return bad("HalfExtent::half_extent must be finite and > 0");
                }
            }
        }
        Ok(())
    }
}

impl Default for SubmapConfig {
    fn default() -> Self {
        Self::DEFAULT
    }
}

fn in_range(z: f32) -> bool {
    z.is_finite() && (-MAX_RANGE_M..=MAX_RANGE_M).contains(&z)
}
