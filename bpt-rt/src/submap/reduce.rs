//! Getting exactly `n_points` points out of the kept voxels, then centring,
//! scaling and the out-of-box policy.

use super::config::{OutOfBox, Reduce, ScaleMode, SubmapConfig};
use super::table::{hash3, mean_m, merge, probe, Probe, Voxel};

/// Bisection steps of the grid search after the doubling phase.
pub(crate) const SEARCH_ITERS: u32 = 12;
/// Cap on doublings (never reached: past ~2³¹ quanta every cell key is in
/// {-1, 0}³, i.e. at most 8 <= n_points cells).
const MAX_DOUBLINGS: u32 = 64;

/// What [`reduce`] did.
#[derive(Default)]
pub(crate) struct ReduceInfo {
    pub(crate) grid_size: f32,
    pub(crate) cells: usize,
    pub(crate) padded: usize,
    pub(crate) duplicated: usize,
}

/// Grid cell of a centroid: `floor(c / g)` per axis, in `f32`.
fn cell_of(c: [f32; 3], g: f32) -> [i32; 3] {
    c.map(|v| libm::floorf(v / g) as i32)
}

/// `floor(a · b / c)` in `u64` (index strides; `a, b <= 2²⁴` after
/// validation, so the product cannot overflow; saturating anyway).
fn stride(a: usize, b: usize, c: usize) -> usize {
    if c == 0 {
        return 0;
    }
    ((a as u64).saturating_mul(b as u64) / c as u64) as usize
}

/// Number of distinct cells of size `g`, counting stops at `limit + 1`.
fn count_cells(voxels: &[Voxel], index: &mut [u32], g: f32, limit: usize) -> usize {
    index.fill(0);
    let mut k = 0usize;
    for (i, e) in voxels.iter().enumerate() {
        let cell = cell_of(e.centroid(), g);
        match probe(index, voxels, hash3(cell), |r| {
            cell_of(r.centroid(), g) == cell
        }) {
            Some(Probe::Found(_)) => {}
            Some(Probe::Vacant(slot)) => {
                if let Some(s) = index.get_mut(slot) {
                    *s = (i + 1) as u32;
                }
                k += 1;
                if k > limit {
                    return k;
                }
            }
            // Index full: cannot happen (limit + 1 <= max_voxels <= slots / 2).
            None => return usize::MAX,
        }
    }
    k
}

/// Writes exactly `out.len()` points from the `voxels` (non-empty, sorted by
/// key, centroids stored). May reorder `voxels` (grid search); the order it
/// leaves is the one the refill step uses.
pub(crate) fn reduce(
    voxels: &mut [Voxel],
    index: &mut [u32],
    cfg: &SubmapConfig,
    fine_size: f32,
    out: &mut [[f32; 3]],
) -> ReduceInfo {
    let v = voxels.len();
    let n = out.len();
    let mut info = ReduceInfo::default();
    if v == 0 {
        return info;
    }
    if v <= n {
        // All voxels in key order, then repeat them cyclically.
        for (i, o) in out.iter_mut().enumerate() {
            if let Some(e) = voxels.get(i % v) {
                *o = e.centroid();
            }
        }
        info.duplicated = n - v;
        return info;
    }
    match cfg.reduce {
        Reduce::Stride => {
            for (i, o) in out.iter_mut().enumerate() {
                if let Some(e) = voxels.get(stride(i, v, n)) {
                    *o = e.centroid();
                }
            }
        }
        Reduce::GridSearch => {
            let g = search_grid(voxels, index, fine_size, n);
            info.grid_size = g;
            // Cells contiguous, in cell-key order; ties broken by the exact
            // sums and count, which identify a voxel uniquely.
            voxels.sort_unstable_by(|a, b| {
                let ka = (cell_of(a.centroid(), g), a.sum, a.count);
                let kb = (cell_of(b.centroid(), g), b.sum, b.count);
                ka.cmp(&kb)
            });
            let mut k = 0usize;
            let mut run: Option<([i32; 3], Voxel)> = None;
            for e in voxels.iter() {
                let cell = cell_of(e.centroid(), g);
                match &mut run {
                    Some((c, acc)) if *c == cell => merge(acc, e),
                    _ => {
                        if let Some((_, acc)) = run.take() {
                            if let Some(o) = out.get_mut(k) {
                                *o = mean_m(acc.sum, acc.count);
                            }
                            k += 1;
                        }
                        run = Some((cell, *e));
                    }
                }
            }
            if let Some((_, acc)) = run {
                if let Some(o) = out.get_mut(k) {
                    *o = mean_m(acc.sum, acc.count);
                }
                k += 1;
            }
            let k = k.min(n);
            let pad = n - k;
            for t in 0..pad {
                if let (Some(o), Some(e)) = (out.get_mut(k + t), voxels.get(stride(t, v, pad))) {
                    *o = e.centroid();
                }
            }
            info.cells = k;
            info.padded = pad;
        }
    }
    info
}

/// Smallest grid size found (doubling from the fine voxel size, then
/// [`SEARCH_ITERS`] bisection steps) whose cells number at most `n`.
fn search_grid(voxels: &[Voxel], index: &mut [u32], fine_size: f32, n: usize) -> f32 {
    let mut lo = fine_size;
    if count_cells(voxels, index, lo, n) <= n {
        return lo;
    }
    let mut hi = lo * 2.0;
    let mut doublings = 0;
    while count_cells(voxels, index, hi, n) > n && doublings < MAX_DOUBLINGS {
        lo = hi;
        hi *= 2.0;
        doublings += 1;
    }
    for _ in 0..SEARCH_ITERS {
        let mid = (lo + hi) * 0.5;
        if !(mid > lo && mid < hi) {
            break;
        }
        if count_cells(voxels, index, mid, n) <= n {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// What [`normalise`] did.
#[derive(Default)]
pub(crate) struct NormInfo {
    pub(crate) centroid: [f64; 3],
    pub(crate) divisor: f64,
    pub(crate) out_of_box: usize,
    pub(crate) refilled: usize,
    pub(crate) clamped: usize,
}

/// The centring and scaling map (sensor frame metres → normalised).
struct Transform {
    c: [f64; 3],
    div: f64,
    flip: [bool; 3],
}

impl Transform {
    fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let mut r = [0.0f32; 3];
        for (((r, &p), &c), &f) in r.iter_mut().zip(&p).zip(&self.c).zip(&self.flip) {
            let v = ((p as f64 - c) / self.div) as f32;
            *r = if f { -v } else { v };
        }
        r
    }
}

fn inside(p: [f32; 3]) -> bool {
    p.iter().all(|&v| (-1.0..=1.0).contains(&v))
}

fn clamp(p: [f32; 3]) -> [f32; 3] {
    p.map(|v| v.clamp(-1.0, 1.0))
}

/// Visiting order of the refill: `j ← (j + step) mod V` from 0, with `step`
/// the golden-ratio fraction of `V` bumped to the next value coprime to `V`
/// (a full cycle visits every voxel once).
fn golden_step(v: usize) -> usize {
    if v <= 1 {
        return 1;
    }
    let mut s = (((v as u64) * 0x9E37_79B9) >> 32) as usize;
    if s == 0 {
        s = 1;
    }
    while gcd(s, v) != 1 && s < v {
        s += 1;
    }
    s
}

fn gcd(mut a: usize, mut b: usize) -> usize {
    while b != 0 {
        let t = a % b;
        a = b;
        b = t;
    }
    a
}

/// Centres `out` on its mean, scales it, flips axes and applies the
/// out-of-box policy (refill candidates: `voxels` in the order `reduce`
/// left them).
pub(crate) fn normalise(out: &mut [[f32; 3]], voxels: &[Voxel], cfg: &SubmapConfig) -> NormInfo {
    let n = out.len();
    let mut info = NormInfo::default();
    if n == 0 {
        return info;
    }
    let nf = n as f64;
    // Mean: sequential f64 sums in output order.
    let mut s = [0.0f64; 3];
    for p in out.iter() {
        for (s, &v) in s.iter_mut().zip(p) {
            *s += v as f64;
        }
    }
    let c = s.map(|v| v / nf);
    let div = match cfg.scale {
        ScaleMode::MeanDistance { target } => {
            let mut sum = 0.0f64;
            for p in out.iter() {
                let dx = p[0] as f64 - c[0];
                let dy = p[1] as f64 - c[1];
                let dz = p[2] as f64 - c[2];
                sum += libm::sqrt((dx * dx + dy * dy) + dz * dz);
            }
            (sum / nf) / target as f64
        }
        ScaleMode::MaxAbs => {
            let mut m = 0.0f64;
            for p in out.iter() {
                for (&v, &c) in p.iter().zip(&c) {
                    let a = libm::fabs(v as f64 - c);
                    if a > m {
                        m = a;
                    }
                }
            }
            m
        }
        ScaleMode::HalfExtent { half_extent } => half_extent as f64,
    };
    let div = if div > 0.0 && div.is_finite() {
        div
    } else {
        1.0
    };
    info.centroid = c;
    info.divisor = div;
    let t = Transform {
        c,
        div,
        flip: cfg.flip,
    };
    for p in out.iter_mut() {
        *p = t.apply(*p);
    }
    match cfg.out_of_box {
        OutOfBox::Keep => {
            info.out_of_box = out.iter().filter(|p| !inside(**p)).count();
        }
        OutOfBox::Clamp => {
            for p in out.iter_mut() {
                if !inside(*p) {
                    *p = clamp(*p);
                    info.clamped += 1;
                }
            }
            info.out_of_box = info.clamped;
        }
        OutOfBox::Refill => refill(out, voxels, &t, &mut info),
    }
    info
}

fn refill(out: &mut [[f32; 3]], voxels: &[Voxel], t: &Transform, info: &mut NormInfo) {
    let n = out.len();
    // Keep the in-box points, compacted in order.
    let mut kept = 0usize;
    for i in 0..n {
        let Some(&p) = out.get(i) else { break };
        if inside(p) {
            if let Some(o) = out.get_mut(kept) {
                *o = p;
            }
            kept += 1;
        }
    }
    info.out_of_box = n - kept;
    if kept == n {
        return;
    }
    let v = voxels.len();
    if v == 0 {
        // Unreachable (finish rejects an empty voxel set); keep n points.
        for o in out.iter_mut().skip(kept) {
            *o = [0.0; 3];
        }
        return;
    }
    let step = golden_step(v);
    let mut w = kept;
    let mut j = 0usize;
    for _ in 0..v {
        if w == n {
            break;
        }
        if let Some(e) = voxels.get(j) {
            let q = t.apply(e.centroid());
            if inside(q) {
                if let Some(o) = out.get_mut(w) {
                    *o = q;
                }
                w += 1;
            }
        }
        j = (j + step) % v;
    }
    let got = w - kept;
    if w < n {
        if got > 0 {
            // Cycling again would accept the same candidates in the same
            // order: copy them.
            for i in w..n {
                let src = kept + (i - kept) % got;
                if let Some(&p) = out.get(src) {
                    if let Some(o) = out.get_mut(i) {
                        *o = p;
                    }
                }
            }
        } else {
            // No voxel lands inside: clamp candidates in the same order.
            j = 0;
            for i in w..n {
                if let (Some(e), Some(o)) = (voxels.get(j), out.get_mut(i)) {
                    *o = clamp(t.apply(e.centroid()));
                }
                j = (j + step) % v;
                info.clamped += 1;
            }
        }
    }
    info.refilled = n - kept - info.clamped;
}
