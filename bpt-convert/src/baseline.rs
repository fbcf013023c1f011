//! Handcrafted place descriptors, evaluated by the same protocol as the
//! network (`bpt-convert eval --baseline ...`).
//!
//! * [`ScanContext`]: Kim & Kim, "Scan Context: Egocentric Spatial Descriptor
//!   for Place Recognition within 3D Point Cloud Map", IROS 2018. A polar
//!   bird's-eye grid of `rings x sectors` cells (20 x 60), each holding the
//!   maximum point height in the cell; compared by the column-shift-invariant
//!   cosine distance of the paper (eq. 5-6), so a rotation about z is a
//!   column shift and costs nothing. The ring key (mean of each ring) is
//!   available for a candidate pre-search.
//! * [`m2dp`]: He, Wang & Zhang, "M2DP: A Novel 3D Point Cloud Descriptor and
//!   Its Application in Loop Closure Detection", IROS 2016. The cloud is
//!   PCA-aligned, projected on 4 x 16 planes, each binned into 8 rings x 16
//!   sectors; the descriptor is the first left and right singular vectors
//!   of that 64 x 128 signature matrix (192 floats, compared by L2).
//!
//! Submaps in the PointNetVLAD layout are centred on their mean and scaled
//! into [-1, 1], and have no ground and no sensor height. Both descriptors
//! therefore use the submap's own frame and extent: the polar grid is
//! centred at the submap origin (its mean, not the sensor), Scan Context's
//! maximum radius is the normalisation bound 1 (points beyond it, in the
//! corners of the [-1, 1] square, fall in the last ring), M2DP's is the
//! farthest point, and heights are measured from the lowest point of the
//! submap (so an occupied cell is `> 0` almost always and an empty cell is
//! `0`, as in the paper where heights are above the ground).

/// A Scan Context descriptor.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanContext {
    /// Number of rings (radial bins).
    pub rings: usize,
    /// Number of sectors (azimuth bins).
    pub sectors: usize,
    /// `rings x sectors`, row-major: `grid[r * sectors + s]` = max height in
    /// ring `r`, sector `s`; `0` for an empty cell.
    pub grid: Vec<f32>,
    /// Mean of each ring (rotation invariant), for candidate pre-search.
    pub ring_key: Vec<f32>,
    /// Mean of each sector (column), for the fast shift estimate.
    pub sector_key: Vec<f32>,
    /// Each column (sector) divided by its L2 norm; zero columns stay zero.
    unit_cols: Vec<f32>,
    /// Which columns are non-empty.
    nonzero_col: Vec<bool>,
}

/// Rings of the paper's configuration.
pub const SC_RINGS: usize = 20;
/// Sectors of the paper's configuration.
pub const SC_SECTORS: usize = 60;
/// Maximum radius of [`ScanContext::new`], in submap units: the bound of
/// the PointNetVLAD normalisation (1 = 25 m on the bpt benchmark; the
/// paper's 80 m sensor range has no meaning after the normalisation).
pub const SC_MAX_RADIUS: f64 = 1.0;

impl ScanContext {
    /// Scan Context of a normalised submap (coordinates in [-1, 1]) with the
    /// paper's 20 rings x 60 sectors out to radius [`SC_MAX_RADIUS`] = 1.
    pub fn new(points: &[[f32; 3]]) -> ScanContext {
        Self::with_params(points, SC_RINGS, SC_SECTORS, Some(SC_MAX_RADIUS))
    }

    /// Scan Context with `rings x sectors` cells, centred at the origin of
    /// the cloud's frame, out to the largest horizontal distance of a point
    /// from the origin (each cloud its own radius).
    pub fn with_size(points: &[[f32; 3]], rings: usize, sectors: usize) -> ScanContext {
        Self::with_params(points, rings, sectors, None)
    }

    /// Scan Context with `rings x sectors` cells out to `max_radius` (in the
    /// cloud's units; points beyond fall in the last ring), or out to the
    /// largest horizontal distance of a point when `None`.
    pub fn with_params(
        points: &[[f32; 3]],
        rings: usize,
        sectors: usize,
        max_radius: Option<f64>,
    ) -> ScanContext {
        assert!(
            rings > 0 && sectors > 0,
            "Scan Context needs rings, sectors > 0"
        );
        let mut grid = vec![0f32; rings * sectors];
        let finite = points.iter().filter(|p| p.iter().all(|v| v.is_finite()));
        let mut r_max = 0f64;
        let mut z_min = f64::INFINITY;
        for p in finite.clone() {
            r_max = r_max.max((p[0] as f64).hypot(p[1] as f64));
            z_min = z_min.min(p[2] as f64);
        }
        if let Some(r) = max_radius {
            r_max = r;
        }
        if r_max > 0.0 {
            for p in finite {
                let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
                let r = x.hypot(y);
                // Ring index: r in [0, r_max] -> 0 .. rings-1 (r_max in the last ring).
                let ri = ((r / r_max * rings as f64) as usize).min(rings - 1);
                // Azimuth in [0, 2pi) -> sector.
                let mut a = y.atan2(x);
                if a < 0.0 {
                    a += std::f64::consts::TAU;
                }
                let si = ((a / std::f64::consts::TAU * sectors as f64) as usize).min(sectors - 1);
                let h = (z - z_min) as f32;
                let c = &mut grid[ri * sectors + si];
                if h > *c {
                    *c = h;
                }
            }
        }
        let sector_key = (0..sectors)
            .map(|c| (0..rings).map(|r| grid[r * sectors + c]).sum::<f32>() / rings as f32)
            .collect();
        let ring_key = (0..rings)
            .map(|r| grid[r * sectors..(r + 1) * sectors].iter().sum::<f32>() / sectors as f32)
            .collect();
        // Column-major unit columns: unit_cols[s * rings + r].
        let mut unit_cols = vec![0f32; rings * sectors];
        let mut nonzero_col = vec![false; sectors];
        for s in 0..sectors {
            let norm = (0..rings)
                .map(|r| (grid[r * sectors + s] as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            if norm > 0.0 {
                nonzero_col[s] = true;
                for r in 0..rings {
                    unit_cols[s * rings + r] = (grid[r * sectors + s] as f64 / norm) as f32;
                }
            }
        }
        ScanContext {
            rings,
            sectors,
            grid,
            ring_key,
            sector_key,
            unit_cols,
            nonzero_col,
        }
    }

    /// The paper's distance (eq. 5-6): the minimum over column shifts `n` of
    /// `1 - mean_j cos(c_j(self), c_{j+n}(other))`, the mean taken over the
    /// columns that are non-empty in both. Returns `(distance, shift)`, the
    /// distance in `[0, 2]` (`1` when no column pair is non-empty in both).
    /// `other` shifted by `shift` sectors is aligned with `self`.
    pub fn distance(&self, other: &ScanContext) -> (f32, usize) {
        self.check_size(other);
        self.best_of_shifts(other, 0..self.sectors)
    }

    /// The distance of the authors' reference implementation: the column
    /// shift is first estimated by aligning the sector keys (the mean of
    /// each column), then [`distance`](Self::distance)'s expression is
    /// minimised over that shift +- `round(0.05 * sectors)` (3 of 60,
    /// `SEARCH_RATIO = 0.1`) only. About 8 times cheaper; at least
    /// [`distance`](Self::distance).
    pub fn distance_fast(&self, other: &ScanContext) -> (f32, usize) {
        self.check_size(other);
        let ns = self.sectors;
        let mut best = (f32::INFINITY, 0usize);
        for shift in 0..ns {
            let d: f32 = (0..ns)
                .map(|j| {
                    let e = self.sector_key[j] - other.sector_key[(j + shift) % ns];
                    e * e
                })
                .sum();
            if d < best.0 {
                best = (d, shift);
            }
        }
        let w = ((0.05 * ns as f64).round() as usize).min(ns / 2);
        let shifts = (0..=2 * w).map(|k| (best.1 + ns + k - w) % ns);
        self.best_of_shifts(other, shifts)
    }

    fn check_size(&self, other: &ScanContext) {
        assert!(
            self.rings == other.rings && self.sectors == other.sectors,
            "Scan Contexts of different sizes"
        );
    }

    fn best_of_shifts(
        &self,
        other: &ScanContext,
        shifts: impl Iterator<Item = usize>,
    ) -> (f32, usize) {
        let (nr, ns) = (self.rings, self.sectors);
        let mut best = (f32::INFINITY, 0usize);
        for shift in shifts {
            let mut sum = 0f32;
            let mut n = 0usize;
            for j in 0..ns {
                let k = (j + shift) % ns;
                if !(self.nonzero_col[j] && other.nonzero_col[k]) {
                    continue;
                }
                let a = &self.unit_cols[j * nr..(j + 1) * nr];
                let b = &other.unit_cols[k * nr..(k + 1) * nr];
                sum += a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
                n += 1;
            }
            let d = if n == 0 { 1.0 } else { 1.0 - sum / n as f32 };
            if d < best.0 {
                best = (d, shift);
            }
        }
        best
    }

    /// Squared L2 distance of the ring keys (rotation invariant; the
    /// paper's candidate pre-search).
    pub fn ring_key_distance(&self, other: &ScanContext) -> f32 {
        self.ring_key
            .iter()
            .zip(&other.ring_key)
            .map(|(a, b)| (a - b) * (a - b))
            .sum()
    }
}

/// M2DP parameters of the paper: azimuths, elevations, rings, sectors.
const M2DP_P: usize = 4;
const M2DP_Q: usize = 16;
const M2DP_L: usize = 8;
const M2DP_T: usize = 16;
/// Length of an [`m2dp`] descriptor (`p * q + l * t` = 64 + 128).
pub const M2DP_LEN: usize = M2DP_P * M2DP_Q + M2DP_L * M2DP_T;

/// The M2DP descriptor of `points` (192 floats, compared by L2).
///
/// Steps (paper section III): centre on the centroid; rotate into the
/// principal axes (PCA; each of the first two axes oriented so the third
/// moment of the coordinates along it is positive, the third axis their
/// cross product); for each of `p = 4` azimuths `theta in [0, pi)` and
/// `q = 16` elevations `phi in [0, pi/2)`, project the points on the plane
/// with normal `(cos theta cos phi, sin theta cos phi, sin phi)` and count
/// them in a polar grid of `l = 8` rings (radii `r_max * i^2 / l^2`,
/// `r_max` the largest distance of a point from the centroid) x `t = 16`
/// sectors; stack the 64 count vectors into `A` (64 x 128) and return the
/// first left singular vector (64) followed by the first right singular
/// vector (128). `A >= 0`, so both vectors are taken non-negative
/// (Perron-Frobenius), which removes the sign ambiguity of the SVD.
pub fn m2dp(points: &[[f32; 3]]) -> Vec<f32> {
    let pts: Vec<[f64; 3]> = points
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
        .collect();
    let mut out = vec![0f32; M2DP_LEN];
    if pts.len() < 3 {
        return out;
    }
    let n = pts.len() as f64;
    let mut mean = [0f64; 3];
    for p in &pts {
        for a in 0..3 {
            mean[a] += p[a] / n;
        }
    }
    let centred: Vec<[f64; 3]> = pts
        .iter()
        .map(|p| [p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]])
        .collect();
    let mut cov = [[0f64; 3]; 3];
    for p in &centred {
        for a in 0..3 {
            for b in 0..3 {
                cov[a][b] += p[a] * p[b] / n;
            }
        }
    }
    let axes = principal_axes(cov);
    // Orient the first two axes by the sign of the third moment.
    let mut e = axes;
    for e_k in e.iter_mut().take(2) {
        let m3: f64 = centred.iter().map(|p| dot3(p, e_k).powi(3)).sum();
        if m3 < 0.0 {
            for v in e_k.iter_mut() {
                *v = -*v;
            }
        }
    }
    e[2] = cross3(&e[0], &e[1]);
    let local: Vec<[f64; 3]> = centred
        .iter()
        .map(|p| [dot3(p, &e[0]), dot3(p, &e[1]), dot3(p, &e[2])])
        .collect();
    let r_max = local.iter().map(|p| dot3(p, p).sqrt()).fold(0f64, f64::max);
    if r_max <= 0.0 {
        return out;
    }
    let (rows, cols) = (M2DP_P * M2DP_Q, M2DP_L * M2DP_T);
    let mut a = vec![0f64; rows * cols];
    for ip in 0..M2DP_P {
        let theta = std::f64::consts::PI * ip as f64 / M2DP_P as f64;
        for iq in 0..M2DP_Q {
            let phi = std::f64::consts::FRAC_PI_2 * iq as f64 / M2DP_Q as f64;
            let m = [theta.cos() * phi.cos(), theta.sin() * phi.cos(), phi.sin()];
            // In-plane basis: u = normalize(z x m) = (-sin theta, cos theta, 0), v = m x u.
            let u = [-theta.sin(), theta.cos(), 0.0];
            let v = cross3(&m, &u);
            let row = &mut a[(ip * M2DP_Q + iq) * cols..(ip * M2DP_Q + iq + 1) * cols];
            for p in &local {
                let (x, y) = (dot3(p, &u), dot3(p, &v));
                let rho = x.hypot(y);
                // Ring i (0-based) holds rho in (r_max i^2 / l^2, r_max (i+1)^2 / l^2].
                let ri =
                    (((rho / r_max) * (M2DP_L * M2DP_L) as f64).sqrt() as usize).min(M2DP_L - 1);
                let mut ang = y.atan2(x);
                if ang < 0.0 {
                    ang += std::f64::consts::TAU;
                }
                let si = ((ang / std::f64::consts::TAU * M2DP_T as f64) as usize).min(M2DP_T - 1);
                row[ri * M2DP_T + si] += 1.0;
            }
        }
    }
    let (u1, v1) = top_singular_vectors(&a, rows, cols);
    for (o, x) in out.iter_mut().zip(u1.iter().chain(v1.iter())) {
        *o = *x as f32;
    }
    out
}

fn dot3(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross3(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Eigenvectors of a symmetric 3 x 3 matrix (cyclic Jacobi), sorted by
/// eigenvalue, largest first.
fn principal_axes(mut m: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]; // columns = eigenvectors
    for _ in 0..50 {
        let off = m[0][1].powi(2) + m[0][2].powi(2) + m[1][2].powi(2);
        if off < 1e-30 {
            break;
        }
        for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
            if m[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = (m[q][q] - m[p][p]) / (2.0 * m[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            // m <- J^T m J with the rotation J in the (p, q) plane.
            for row in m.iter_mut() {
                let (mkp, mkq) = (row[p], row[q]);
                row[p] = c * mkp - s * mkq;
                row[q] = s * mkp + c * mkq;
            }
            let (rp, rq) = (m[p], m[q]);
            for k in 0..3 {
                m[p][k] = c * rp[k] - s * rq[k];
                m[q][k] = s * rp[k] + c * rq[k];
            }
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| m[b][b].total_cmp(&m[a][a]));
    let mut out = [[0f64; 3]; 3];
    for (k, &i) in order.iter().enumerate() {
        out[k] = [v[0][i], v[1][i], v[2][i]];
    }
    out
}

/// First left and right singular vectors of the non-negative `rows x cols`
/// matrix `a` (row-major), by power iteration on `A A^T` from the all-ones
/// vector; both returned with unit norm and a non-negative sum.
fn top_singular_vectors(a: &[f64], rows: usize, cols: usize) -> (Vec<f64>, Vec<f64>) {
    let mut u = vec![1.0 / (rows as f64).sqrt(); rows];
    let mut v = vec![0f64; cols];
    for _ in 0..200 {
        // v = A^T u
        v.iter_mut().for_each(|x| *x = 0.0);
        for (r, ur) in u.iter().enumerate() {
            for (c, vc) in v.iter_mut().enumerate() {
                *vc += a[r * cols + c] * ur;
            }
        }
        // u' = A v
        let mut nu = vec![0f64; rows];
        for (r, nur) in nu.iter_mut().enumerate() {
            *nur = a[r * cols..(r + 1) * cols]
                .iter()
                .zip(&v)
                .map(|(x, y)| x * y)
                .sum();
        }
        let norm = nu.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm == 0.0 {
            return (vec![0.0; rows], vec![0.0; cols]);
        }
        nu.iter_mut().for_each(|x| *x /= norm);
        let delta: f64 = nu.iter().zip(&u).map(|(a, b)| (a - b).abs()).sum();
        u = nu;
        if delta < 1e-12 {
            break;
        }
    }
    v.iter_mut().for_each(|x| *x = 0.0);
    for (r, ur) in u.iter().enumerate() {
        for (c, vc) in v.iter_mut().enumerate() {
            *vc += a[r * cols + c] * ur;
        }
    }
    let nv = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    if nv > 0.0 {
        v.iter_mut().for_each(|x| *x /= nv);
    }
    (u, v)
}
