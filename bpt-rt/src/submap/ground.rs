//! RANSAC ground-plane fit on voxel centroids (fixed budget, SplitMix64).
//!
//! All plane arithmetic is `f32` with the operation order written out below
//! (mirrored by `models/submap_ref.py`); `sqrt` is `libm::sqrtf` (correctly
//! rounded).

use super::table::Voxel;

/// SplitMix64 (Steele, Lea, Flood 2014).
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform-ish integer in `0..n` (`n < 2³²`): `((r >> 32) · n) >> 32`.
    pub(crate) fn below(&mut self, n: usize) -> usize {
        let r = self.next_u64() >> 32;
        ((r * (n as u64 & 0xFFFF_FFFF)) >> 32) as usize
    }
}

/// Unit normal `n` (with `n_z >= 0`) and offset `d`: `n · p + d = 0`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Plane {
    pub(crate) n: [f32; 3],
    pub(crate) d: f32,
}

impl Plane {
    /// `|((n_x·x + n_y·y) + n_z·z) + d|`.
    pub(crate) fn dist(&self, p: [f32; 3]) -> f32 {
        let [nx, ny, nz] = self.n;
        let [x, y, z] = p;
        libm::fabsf(((nx * x + ny * y) + nz * z) + self.d)
    }

    /// Plane through three points, or `None` if degenerate.
    fn through(p0: [f32; 3], p1: [f32; 3], p2: [f32; 3]) -> Option<Plane> {
        let u = [p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]];
        let w = [p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]];
        let nx = u[1] * w[2] - u[2] * w[1];
        let ny = u[2] * w[0] - u[0] * w[2];
        let nz = u[0] * w[1] - u[1] * w[0];
        let len = libm::sqrtf((nx * nx + ny * ny) + nz * nz);
        if !(len > 0.0 && len.is_finite()) {
            return None;
        }
        let (mut nx, mut ny, mut nz) = (nx / len, ny / len, nz / len);
        if nz < 0.0 {
            nx = -nx;
            ny = -ny;
            nz = -nz;
        }
        let d = -((nx * p0[0] + ny * p0[1]) + nz * p0[2]);
        Some(Plane { n: [nx, ny, nz], d })
    }
}

/// Parameters of the fit.
pub(crate) struct FitParams {
    pub(crate) iterations: u32,
    pub(crate) inlier_dist: f32,
    pub(crate) min_normal_z: f32,
    pub(crate) max_height: f32,
    pub(crate) seed: u64,
}

/// Best plane (most inlier voxels, earliest on ties) and its inlier count.
/// `None` with fewer than 3 voxels or if every sample was rejected.
pub(crate) fn fit(voxels: &[Voxel], p: &FitParams) -> Option<(Plane, usize)> {
    let v = voxels.len();
    if v < 3 {
        return None;
    }
    let mut rng = SplitMix64::new(p.seed);
    let mut best: Option<(Plane, usize)> = None;
    for _ in 0..p.iterations {
        // Three distinct indices, always three draws per iteration.
        let i0 = rng.below(v);
        let mut i1 = rng.below(v - 1);
        let mut i2 = rng.below(v - 2);
        if i1 >= i0 {
            i1 += 1;
        }
        let (lo, hi) = if i0 < i1 { (i0, i1) } else { (i1, i0) };
        if i2 >= lo {
            i2 += 1;
        }
        if i2 >= hi {
            i2 += 1;
        }
        let (Some(a), Some(b), Some(c)) = (voxels.get(i0), voxels.get(i1), voxels.get(i2)) else {
            continue;
        };
        let Some(plane) = Plane::through(a.centroid(), b.centroid(), c.centroid()) else {
            continue;
        };
        if plane.n[2] < p.min_normal_z {
            continue;
        }
        // Height of the plane at x = y = 0 (n_z > 0 here).
        let z0 = -plane.d / plane.n[2];
        // NaN z0 (never with n_z > 0 and finite inputs) is rejected too.
        if z0.is_nan() || z0 > p.max_height {
            continue;
        }
        let need = best.map_or(0, |(_, c)| c);
        let mut count = 0usize;
        for (k, e) in voxels.iter().enumerate() {
            if plane.dist(e.centroid()) <= p.inlier_dist {
                count += 1;
            }
            // Cannot beat the best any more: stop scoring (same outcome).
            if count + (v - 1 - k) <= need {
                break;
            }
        }
        if count > need {
            best = Some((plane, count));
        }
    }
    best
}
