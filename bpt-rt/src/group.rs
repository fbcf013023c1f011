//! The embedding and the two grouping stages (model contract, steps 1-4):
//! FPS, kNN, the local op on `[f_j - f_c ; f_c]`, max over neighbours.
//!
//! Streaming: a stage never holds its `k x C` grouped tensor for more than
//! one centroid. The first conv of a local op uses the exact split
//! `W [f_j - f_c ; f_c] = U f_j + (V - U) f_c`: `(V - U) f_c + b` is computed
//! once per centroid (as `(V f_c + b) - U f_c`) and added to the
//! per-neighbour product `U f_j`, halving that product's work.
//!
//! Two plans, bit-identical in their results: *compact* computes `U f_j`
//! (and, in stage 1, the embedding `f_j`) for every neighbour as it is
//! gathered; *fast* computes `U f_j` once per input point into a table
//! (`n x c_out` floats) and gathers rows of it. Both evaluate each row with
//! the same kernel calls in the same order, so they give the same bits.

use crate::arena::Carver;
use crate::error::Error;
use crate::fps::fps;
use crate::knn::knn;
use bpt_core::format::RealLayer;
use bpt_core::kernels::{gemm, relu};
use bpt_core::Blob;

/// Per-centroid scratch of one grouping stage.
pub(crate) struct GroupScratch<'a> {
    mindist: &'a mut [f32],
    kd: &'a mut [f32],
    ki: &'a mut [u32],
    /// Gathered neighbour inputs: `k x c_src`.
    gathered: &'a mut [f32],
    /// Stage 1 only: embedding hidden and output, `k x c_emb` each.
    e1: &'a mut [f32],
    f: &'a mut [f32],
    h1: &'a mut [f32],
    h2: &'a mut [f32],
    /// Centroid feature and its embedding hidden layer.
    cfeat: &'a mut [f32],
    chid: &'a mut [f32],
    cu: &'a mut [f32],
    cproj: &'a mut [f32],
    wrow: &'a mut [f32],
    /// Fast plan: `U f_j` of every input point, `n_in x c_out` (empty when compact).
    table: &'a mut [f32],
}

impl<'a> GroupScratch<'a> {
    /// Carves the scratch of stage `stage` (0 or 1) for `n_in` input points.
    pub(crate) fn carve(
        c: &mut Carver<'a>,
        blob: &Blob<'_>,
        stage: usize,
        n_in: usize,
        fast: bool,
    ) -> Result<Self, Error> {
        let cfg = &blob.config;
        let (k, c_src, c_half, c_out) = if stage == 0 {
            (cfg.s1_k, 3, cfg.c_emb, cfg.c1)
        } else {
            (cfg.s2_k, cfg.c1, cfg.c1, cfg.c2)
        };
        let (k, c_src, c_half, c_out) =
            (k as usize, c_src as usize, c_half as usize, c_out as usize);
        let emb = if stage == 0 { k * c_half } else { 0 };
        let table = if fast {
            n_in.checked_mul(c_out)
                .ok_or(Error::TooManyPoints { got: n_in })?
        } else {
            0
        };
        Ok(GroupScratch {
            mindist: c.take(n_in)?,
            kd: c.take(k)?,
            ki: c.take(k)?,
            gathered: c.take(k * c_src)?,
            e1: c.take(emb)?,
            f: c.take(emb)?,
            h1: c.take(k * c_out)?,
            h2: c.take(k * c_out)?,
            cfeat: c.take(c_half)?,
            chid: c.take(if stage == 0 { c_half } else { 0 })?,
            cu: c.take(c_out)?,
            cproj: c.take(c_out)?,
            wrow: c.take(c_out.max(c_half))?,
            table: c.take(table)?,
        })
    }
}

/// The embedding `f = relu(bn2(conv2 relu(bn1(conv1 p))))` of `rows` points
/// (`xyz` is `rows x 3`), into `f` via the hidden buffer `e1`.
pub(crate) fn embed(
    blob: &Blob<'_>,
    xyz: &[f32],
    rows: usize,
    e1: &mut [f32],
    f: &mut [f32],
    wrow: &mut [f32],
) {
    let [l1, l2] = &blob.embed;
    gemm(xyz, rows, 3, &l1.w, l1.c_out, Some(l1.bias), e1, wrow);
    relu(&mut e1[..rows * l1.c_out]);
    gemm(e1, rows, l1.c_out, &l2.w, l2.c_out, Some(l2.bias), f, wrow);
    relu(&mut f[..rows * l2.c_out]);
}

/// `cproj = (V f_c + b) - U f_c` of the first conv `a` of a local op.
fn centroid_proj(
    a: &RealLayer<'_>,
    cfeat: &[f32],
    cu: &mut [f32],
    cproj: &mut [f32],
    wrow: &mut [f32],
) {
    let half = a.c_in / 2;
    let u = a.w.input_rows(0, half, a.c_out);
    let v = a.w.input_rows(half, half, a.c_out);
    gemm(cfeat, 1, half, &u, a.c_out, None, cu, wrow);
    gemm(cfeat, 1, half, &v, a.c_out, Some(a.bias), cproj, wrow);
    for (p, &q) in cproj.iter_mut().zip(cu.iter()) {
        *p -= q;
    }
}

/// `U f` for `rows` feature rows (`x` is `rows x c_in/2`).
fn u_proj(a: &RealLayer<'_>, x: &[f32], rows: usize, out: &mut [f32], wrow: &mut [f32]) {
    let half = a.c_in / 2;
    gemm(
        x,
        rows,
        half,
        &a.w.input_rows(0, half, a.c_out),
        a.c_out,
        None,
        out,
        wrow,
    );
}

/// The rest of the local op of one centroid, from `h1 = U f_j` (`k x c_out`):
/// `h1 += cproj`, relu, conv_b, relu, max over the `k` rows into `out`.
fn local_tail(
    b: &RealLayer<'_>,
    h1: &mut [f32],
    k: usize,
    cproj: &[f32],
    h2: &mut [f32],
    wrow: &mut [f32],
    out: &mut [f32],
) {
    let c_mid = cproj.len();
    for row in h1.chunks_exact_mut(c_mid.max(1)).take(k) {
        for (h, &p) in row.iter_mut().zip(cproj) {
            let v = *h + p;
            *h = if v < 0.0 { 0.0 } else { v };
        }
    }
    gemm(h1, k, c_mid, &b.w, b.c_out, Some(b.bias), h2, wrow);
    out.fill(f32::NEG_INFINITY);
    for row in h2.chunks_exact(b.c_out.max(1)).take(k) {
        for (o, &v) in out.iter_mut().zip(row) {
            // relu then max: max(0, v) folded into the running max.
            let v = if v < 0.0 { 0.0 } else { v };
            if v > *o {
                *o = v;
            }
        }
    }
}

/// Copies rows `idx` of a `stride`-wide table into `dst` (`idx.len() x stride`).
fn gather(table: &[f32], stride: usize, idx: &[u32], dst: &mut [f32]) {
    for (d, &j) in dst.chunks_exact_mut(stride.max(1)).zip(idx) {
        let j = j as usize;
        if let Some(src) = table.get(j * stride..(j + 1) * stride) {
            d.copy_from_slice(src);
        }
    }
}

/// Stage 1: FPS of `s1_points` centroids among `points` (indices into
/// `idx`, coordinates into `xyz`), the local op on embedded neighbours, one
/// `c1` token per centroid into `tokens`.
pub(crate) fn stage1(
    blob: &Blob<'_>,
    points: &[[f32; 3]],
    idx: &mut [u32],
    xyz: &mut [[f32; 3]],
    tokens: &mut [f32],
    s: &mut GroupScratch<'_>,
) {
    let cfg = &blob.config;
    let (k, c_emb, c1) = (cfg.s1_k as usize, cfg.c_emb as usize, cfg.c1 as usize);
    let a = &blob.local[0][0];
    let fast = !s.table.is_empty();
    if fast {
        // U f_j of every point, k points at a time through the same buffers.
        for (chunk, out) in points.chunks(k).zip(s.table.chunks_mut(k * c1)) {
            let rows = chunk.len();
            for (g, p) in s.gathered.chunks_exact_mut(3).zip(chunk) {
                g.copy_from_slice(p);
            }
            embed(blob, s.gathered, rows, s.e1, s.f, s.wrow);
            u_proj(a, s.f, rows, out, s.wrow);
        }
    }
    fps(points, s.mindist, idx);
    for ((ci, x), tok) in idx
        .iter()
        .zip(xyz.iter_mut())
        .zip(tokens.chunks_exact_mut(c1))
    {
        let Some(c) = points.get(*ci as usize) else {
            return;
        };
        *x = *c;
        embed(blob, c, 1, s.chid, s.cfeat, s.wrow);
        centroid_proj(a, &s.cfeat[..c_emb], s.cu, s.cproj, s.wrow);
        knn(points, c, s.kd, s.ki);
        if fast {
            gather(s.table, c1, s.ki, s.h1);
        } else {
            for (g, &j) in s.gathered.chunks_exact_mut(3).zip(s.ki.iter()) {
                if let Some(p) = points.get(j as usize) {
                    g.copy_from_slice(p);
                }
            }
            embed(blob, s.gathered, k, s.e1, s.f, s.wrow);
            u_proj(a, s.f, k, s.h1, s.wrow);
        }
        local_tail(&blob.local[0][1], s.h1, k, s.cproj, s.h2, s.wrow, tok);
    }
}

/// Stage 2: FPS of `s2_points` among the stage-1 centroids, kNN among them,
/// the local op on their tokens; calls `emit(t, row)` with each `c2` output
/// token (`F1`) so the caller stores it in the form the transformer reads.
pub(crate) fn stage2(
    blob: &Blob<'_>,
    xyz1: &[[f32; 3]],
    tokens1: &[f32],
    idx: &mut [u32],
    s: &mut GroupScratch<'_>,
    row: &mut [f32],
    mut emit: impl FnMut(usize, &[f32]),
) {
    let cfg = &blob.config;
    let (k, c1, c2) = (cfg.s2_k as usize, cfg.c1 as usize, cfg.c2 as usize);
    let a = &blob.local[1][0];
    let fast = !s.table.is_empty();
    if fast {
        for (chunk, out) in tokens1.chunks(k * c1).zip(s.table.chunks_mut(k * c2)) {
            u_proj(a, chunk, chunk.len() / c1.max(1), out, s.wrow);
        }
    }
    fps(xyz1, s.mindist, idx);
    for (t, ci) in idx.iter().enumerate() {
        let ci = *ci as usize;
        let (Some(c), Some(cf)) = (xyz1.get(ci), tokens1.get(ci * c1..(ci + 1) * c1)) else {
            return;
        };
        s.cfeat.copy_from_slice(cf);
        centroid_proj(a, s.cfeat, s.cu, s.cproj, s.wrow);
        knn(xyz1, c, s.kd, s.ki);
        if fast {
            gather(s.table, c2, s.ki, s.h1);
        } else {
            gather(tokens1, c1, s.ki, s.gathered);
            u_proj(a, s.gathered, k, s.h1, s.wrow);
        }
        local_tail(&blob.local[1][1], s.h1, k, s.cproj, s.h2, s.wrow, row);
        emit(t, row);
    }
}
