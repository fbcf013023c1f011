//! The transformer module, conv_fuse, max-pool and head (model contract,
//! steps 5-7), binary (BPT) and full precision (PCT).
//!
//! Binary activations are kept as bits: `F1` and every block's output enter
//! conv_fuse only through `H`, so `Z` is a bit matrix plus one running sum
//! for its `beta`. Each `beta` is a mean over a whole layer input, so a layer
//! is computed in two passes: produce the input row by row (keeping its bits
//! and `sum |x|`), then the layer. The attention map is never stored: its
//! rows are recomputed from the query bits, once for the column sums and once
//! for the bits of `H(A)` (stored transposed, one `n`-bit row per column).

use crate::arena::Carver;
use crate::binary_linear::{self as bl, mean, sum_abs};
use crate::error::Error;
use crate::model::Stage;
use bpt_core::format::{BinaryLayer, RealLayer, TransformerLayers};
use bpt_core::kernels::{and_dots, gemm, relu, xor_dots};
use bpt_core::ModelConfig;
use bpt_core::{attention, bits};

/// What stage 2 hands to the binary transformer: `F1` as bits.
pub(crate) struct BinaryInput<'a> {
    /// `H(F1)` with `pt_last.conv1`'s threshold, `n x words(c2)`.
    pub f1_bits: &'a mut [u32],
    /// `H(Z)` with conv_fuse's threshold, `n x words((n_sa + 1) c2)`; stage 2
    /// fills the `F1` segment (the last), the blocks the others.
    pub z_bits: &'a mut [u32],
    /// `sum F1` (every value is >= 0).
    pub f1_sum: f64,
}

impl<'a> BinaryInput<'a> {
    pub(crate) fn carve(c: &mut Carver<'a>, cfg: &ModelConfig) -> Result<Self, Error> {
        let n = cfg.s2_points as usize;
        Ok(BinaryInput {
            f1_bits: c.take(n * bits::words(cfg.c2 as usize))?,
            z_bits: c.take(n * bits::words(cfg.z_channels()))?,
            f1_sum: 0.0,
        })
    }

    /// Stores token `t` of `F1`.
    pub(crate) fn emit(
        &mut self,
        t: &TransformerLayers<BinaryLayer<'_>>,
        cfg: &ModelConfig,
        token: usize,
        row: &[f32],
    ) {
        let c2 = cfg.c2 as usize;
        let (w2, wz) = (bits::words(c2), bits::words(cfg.z_channels()));
        if let Some(b) = self.f1_bits.get_mut(token * w2..(token + 1) * w2) {
            bl::binarize(&t.pt[0], row, b);
        }
        if let Some(z) = self.z_bits.get_mut(token * wz..(token + 1) * wz) {
            set_segment(z, cfg.n_sa as usize * c2, row, t.fuse.threshold);
        }
        self.f1_sum += sum_abs(row);
    }
}

/// Sets the bits `H(row)` at bit offset `off` of a packed row.
fn set_segment(z: &mut [u32], off: usize, row: &[f32], threshold: f32) {
    for (c, &v) in row.iter().enumerate() {
        if v >= threshold {
            bits::set(z, off + c);
        }
    }
}

/// Scratch of the binary transformer.
pub(crate) struct BinaryScratch<'a> {
    x: &'a mut [f32],
    xb: &'a mut [u32],
    qb: &'a mut [u32],
    vt: &'a mut [u32],
    at: &'a mut [u32],
    db: &'a mut [u32],
    colsum: &'a mut [f32],
    row: &'a mut [f32],
    dots: &'a mut [i32],
    pooled: &'a mut [f32],
    wrow: &'a mut [f32],
    etable: &'a mut [f32],
}

impl<'a> BinaryScratch<'a> {
    pub(crate) fn carve(c: &mut Carver<'a>, cfg: &ModelConfig) -> Result<Self, Error> {
        let n = cfg.s2_points as usize;
        let (c2, qk, cf) = (cfg.c2 as usize, cfg.c_qk as usize, cfg.c_fuse as usize);
        let (w2, wq, wn) = (bits::words(c2), bits::words(qk), bits::words(n));
        let wide = n.max(c2).max(cf).max(cfg.d_out as usize);
        Ok(BinaryScratch {
            x: c.take(n * c2)?,
            xb: c.take(n * w2)?,
            qb: c.take(n * wq)?,
            vt: c.take(c2 * wn)?,
            at: c.take(n * wn)?,
            db: c.take(n * w2)?,
            colsum: c.take(n)?,
            row: c.take(wide)?,
            dots: c.take(wide)?,
            pooled: c.take(cf)?,
            wrow: c.take(cfg.d_out as usize)?,
            etable: c.take(qk + 1)?,
        })
    }
}

/// A row-wise view: row `i` of a matrix stored with `stride` elements per row.
fn row_mut<T>(m: &mut [T], i: usize, stride: usize) -> &mut [T] {
    m.get_mut(i * stride..(i + 1) * stride).unwrap_or(&mut [])
}

fn row<T>(m: &[T], i: usize, stride: usize) -> &[T] {
    m.get(i * stride..(i + 1) * stride).unwrap_or(&[])
}

/// Softmax of `e` in place (max subtracted, libm's `expf` on every target).
fn softmax(e: &mut [f32]) {
    let m = e
        .iter()
        .fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a });
    let mut sum = 0.0f32;
    for v in e.iter_mut() {
        *v = libm::expf(*v - m);
        sum += *v;
    }
    for v in e.iter_mut() {
        *v /= sum;
    }
}

/// `table[p] = expf(e_p - e_max)` for the `c_qk + 1` values the binary
/// energy can take: `e_p = beta_Q^2 (c_qk - 2p)`, `p` the popcount of
/// `sign(Q_i) ^ sign(Q_j)`. Every row's maximum is its diagonal,
/// `beta_Q^2 c_qk`, so one table serves all rows: the same floats as calling
/// `expf` per entry, at `c_qk + 1` calls per block instead of `n^2`.
fn exp_table(bq2: f32, qk: usize, table: &mut [f32]) {
    let m = bq2 * qk as f32;
    for (p, t) in table.iter_mut().enumerate().take(qk + 1) {
        let d = qk as i32 - 2 * p as i32;
        *t = libm::expf(bq2 * d as f32 - m);
    }
}

/// Row `i` of `softmax(E)` with the binary energy
/// `E[i][j] = beta_Q^2 * sum_c sign(Q_ic) sign(Q_jc)`, via [`exp_table`].
fn binary_attention_row(
    qb: &[u32],
    wq: usize,
    qk: usize,
    i: usize,
    table: &[f32],
    dots: &mut [i32],
    out: &mut [f32],
) {
    let n = out.len();
    xor_dots(row(qb, i, wq), qb, wq, qk, &mut dots[..n]);
    let mut sum = 0.0f32;
    for (e, &d) in out.iter_mut().zip(dots.iter()) {
        let p = ((qk as i32 - d) / 2) as usize;
        *e = table.get(p).copied().unwrap_or(0.0);
        sum += *e;
    }
    for e in out.iter_mut() {
        *e /= sum;
    }
}

/// Runs the binary transformer, conv_fuse, max-pool and head; writes the descriptor.
pub(crate) fn run_binary(
    t: &TransformerLayers<BinaryLayer<'_>>,
    head: Option<&RealLayer<'_>>,
    cfg: &ModelConfig,
    input: &mut BinaryInput<'_>,
    s: &mut BinaryScratch<'_>,
    out: &mut [f32],
    probe: &mut dyn FnMut(Stage),
) {
    let n = cfg.s2_points as usize;
    let (c2, qk, n_sa) = (cfg.c2 as usize, cfg.c_qk as usize, cfg.n_sa as usize);
    let (w2, wq, wn, wz) = (
        bits::words(c2),
        bits::words(qk),
        bits::words(n),
        bits::words(cfg.z_channels()),
    );
    let nc = n * c2;

    // pt_last.conv1 on H(F1): its output only feeds conv2 through H, so keep bits.
    let [pt1, pt2] = &t.pt;
    let beta = mean(input.f1_sum, nc);
    let mut sum = 0.0f64;
    for i in 0..n {
        bl::dots(pt1, row(input.f1_bits, i, w2), s.dots);
        bl::scale(pt1, beta, s.dots, &mut s.row[..c2]);
        relu(&mut s.row[..c2]);
        sum += sum_abs(&s.row[..c2]);
        bl::binarize(pt2, &s.row[..c2], row_mut(s.xb, i, w2));
    }
    // pt_last.conv2: x is real (the blocks add residuals to it).
    let beta = mean(sum, nc);
    for i in 0..n {
        let x = row_mut(s.x, i, c2);
        bl::dots(pt2, row(s.xb, i, w2), s.dots);
        bl::scale(pt2, beta, s.dots, x);
        relu(x);
    }

    let mut z_sum = input.f1_sum;
    for (blk, sa) in t.sa.iter().take(n_sa).enumerate() {
        let beta_x = mean(sum_abs(&s.x[..nc]), nc);
        // Q = q_conv x: keep sign bits and sum |Q|.
        let mut q_sum = 0.0f64;
        for i in 0..n {
            bl::binarize(&sa.q, row(s.x, i, c2), row_mut(s.xb, i, w2));
            bl::dots(&sa.q, row(s.xb, i, w2), s.dots);
            bl::scale(&sa.q, beta_x, s.dots, &mut s.row[..qk]);
            q_sum += sum_abs(&s.row[..qk]);
            bits::pack_sign(&s.row[..qk], row_mut(s.qb, i, wq));
        }
        // V = v_conv x + b_v: sign bits stored transposed (row c holds token bits).
        s.vt.fill(0);
        let mut v_sum = 0.0f64;
        for i in 0..n {
            if sa.v.threshold != sa.q.threshold {
                bl::binarize(&sa.v, row(s.x, i, c2), row_mut(s.xb, i, w2));
            }
            bl::dots(&sa.v, row(s.xb, i, w2), s.dots);
            bl::scale(&sa.v, beta_x, s.dots, &mut s.row[..c2]);
            v_sum += sum_abs(&s.row[..c2]);
            for (c, &v) in s.row[..c2].iter().enumerate() {
                if v >= 0.0 {
                    bits::set(row_mut(s.vt, c, wn), i);
                }
            }
        }
        let beta_q = mean(q_sum, n * qk);
        let bq2 = beta_q * beta_q;
        exp_table(bq2, qk, s.etable);
        // Pass 1: column sums of the softmaxed energy.
        s.colsum.fill(0.0);
        for i in 0..n {
            binary_attention_row(s.qb, wq, qk, i, s.etable, s.dots, &mut s.row[..n]);
            for (c, &v) in s.colsum.iter_mut().zip(s.row[..n].iter()) {
                *c += v;
            }
        }
        // sum_ij A[i][j] = sum_j colsum_j / (1e-9 + colsum_j) (to rounding);
        // then colsum_j becomes column j's threshold of H(A) (`attention`).
        let mut a_sum = 0.0f64;
        for cs in s.colsum.iter_mut() {
            a_sum += (*cs / (1e-9 + *cs)) as f64;
            *cs = attention::column_threshold(cfg.act_threshold, *cs);
        }
        // Pass 2: bits of H(A) transposed: S[i][j] >= threshold_j.
        s.at.fill(0);
        for i in 0..n {
            binary_attention_row(s.qb, wq, qk, i, s.etable, s.dots, &mut s.row[..n]);
            for (j, (&v, &th)) in s.row[..n].iter().zip(s.colsum.iter()).enumerate() {
                if v >= th {
                    bits::set(row_mut(s.at, j, wn), i);
                }
            }
        }
        let bva = mean(v_sum, nc) * mean(a_sum, n * n);
        // R[j][c] = beta_V beta_A sum_i sign(V_ic) H(A_ij); D = x - R as sign bits.
        let mut d_sum = 0.0f64;
        for j in 0..n {
            and_dots(row(s.at, j, wn), s.vt, wn, &mut s.dots[..c2]);
            let x = row(s.x, j, c2);
            for ((d, &r), &xv) in s.row[..c2].iter_mut().zip(s.dots.iter()).zip(x) {
                *d = xv - bva * r as f32;
            }
            d_sum += sum_abs(&s.row[..c2]);
            bits::pack_sign(&s.row[..c2], row_mut(s.db, j, w2));
        }
        // T = relu(after_norm(trans_conv D + b_t)); x = x + T.
        let beta_d = mean(d_sum, nc);
        let mut x_sum = 0.0f64;
        for j in 0..n {
            bl::dots(&sa.t, row(s.db, j, w2), s.dots);
            bl::scale(&sa.t, beta_d, s.dots, &mut s.row[..c2]);
            relu(&mut s.row[..c2]);
            let x = row_mut(s.x, j, c2);
            for (xv, &tv) in x.iter_mut().zip(s.row[..c2].iter()) {
                *xv += tv;
            }
            x_sum += sum_abs(x);
            set_segment(row_mut(input.z_bits, j, wz), blk * c2, x, t.fuse.threshold);
        }
        z_sum += x_sum;
    }

    probe(Stage::Transformer);
    // conv_fuse on H(Z), leaky activation, max over tokens.
    let cf = cfg.c_fuse as usize;
    let beta_z = mean(z_sum, n * cfg.z_channels());
    s.pooled.fill(f32::NEG_INFINITY);
    for i in 0..n {
        bl::dots(&t.fuse, row(input.z_bits, i, wz), s.dots);
        bl::scale(&t.fuse, beta_z, s.dots, &mut s.row[..cf]);
        pool_leaky(&s.row[..cf], cfg.fuse_slope, s.pooled);
    }
    apply_head(head, s.pooled, out, s.wrow);
    probe(Stage::Fuse);
}

/// `pooled = max(pooled, leaky(y))`.
fn pool_leaky(y: &[f32], slope: f32, pooled: &mut [f32]) {
    for (p, &v) in pooled.iter_mut().zip(y) {
        let v = if v >= 0.0 { v } else { slope * v };
        if v > *p {
            *p = v;
        }
    }
}

fn apply_head(head: Option<&RealLayer<'_>>, pooled: &[f32], out: &mut [f32], wrow: &mut [f32]) {
    match head {
        Some(h) => gemm(pooled, 1, h.c_in, &h.w, h.c_out, Some(h.bias), out, wrow),
        None => {
            for (o, &p) in out.iter_mut().zip(pooled) {
                *o = p;
            }
        }
    }
}

/// What stage 2 hands to the fp transformer: `F1` and the block outputs, real.
pub(crate) struct FpInput<'a> {
    /// `n x c2` for `F1`, then `n_sa` blocks of `n x c2` for `x_1 .. x_n_sa`.
    pub z: &'a mut [f32],
}

impl<'a> FpInput<'a> {
    pub(crate) fn carve(c: &mut Carver<'a>, cfg: &ModelConfig) -> Result<Self, Error> {
        Ok(FpInput {
            z: c.take(cfg.s2_points as usize * cfg.z_channels())?,
        })
    }

    pub(crate) fn emit(&mut self, cfg: &ModelConfig, token: usize, row: &[f32]) {
        let c2 = cfg.c2 as usize;
        if let Some(d) = self.z.get_mut(token * c2..(token + 1) * c2) {
            d.copy_from_slice(row);
        }
    }
}

/// Scratch of the fp transformer.
pub(crate) struct FpScratch<'a> {
    x: &'a mut [f32],
    h: &'a mut [f32],
    q: &'a mut [f32],
    v: &'a mut [f32],
    r: &'a mut [f32],
    colsum: &'a mut [f32],
    row: &'a mut [f32],
    zrow: &'a mut [f32],
    pooled: &'a mut [f32],
    wrow: &'a mut [f32],
}

impl<'a> FpScratch<'a> {
    pub(crate) fn carve(c: &mut Carver<'a>, cfg: &ModelConfig) -> Result<Self, Error> {
        let n = cfg.s2_points as usize;
        let (c2, qk, cf) = (cfg.c2 as usize, cfg.c_qk as usize, cfg.c_fuse as usize);
        Ok(FpScratch {
            x: c.take(n * c2)?,
            h: c.take(n * c2)?,
            q: c.take(n * qk)?,
            v: c.take(n * c2)?,
            r: c.take(n * c2)?,
            colsum: c.take(n)?,
            row: c.take(n.max(cf))?,
            zrow: c.take(cfg.z_channels())?,
            pooled: c.take(cf)?,
            wrow: c.take(cf.max(cfg.d_out as usize))?,
        })
    }
}

/// Row `i` of the fp energy `E = Q Q^T`, softmaxed.
fn fp_attention_row(q: &[f32], qk: usize, i: usize, out: &mut [f32]) {
    let qi = row(q, i, qk);
    for (e, qj) in out.iter_mut().zip(q.chunks_exact(qk)) {
        let mut acc = 0.0f32;
        for (&a, &b) in qi.iter().zip(qj) {
            acc += a * b;
        }
        *e = acc;
    }
    softmax(out);
}

/// Runs the fp transformer, conv_fuse, max-pool and head.
pub(crate) fn run_fp(
    t: &TransformerLayers<RealLayer<'_>>,
    head: Option<&RealLayer<'_>>,
    cfg: &ModelConfig,
    input: &mut FpInput<'_>,
    s: &mut FpScratch<'_>,
    out: &mut [f32],
    probe: &mut dyn FnMut(Stage),
) {
    let n = cfg.s2_points as usize;
    let (c2, qk, n_sa) = (cfg.c2 as usize, cfg.c_qk as usize, cfg.n_sa as usize);
    let nc = n * c2;
    let [pt1, pt2] = &t.pt;
    gemm(
        &input.z[..nc],
        n,
        c2,
        &pt1.w,
        c2,
        Some(pt1.bias),
        s.h,
        s.wrow,
    );
    relu(&mut s.h[..nc]);
    gemm(s.h, n, c2, &pt2.w, c2, Some(pt2.bias), s.x, s.wrow);
    relu(&mut s.x[..nc]);
    for (blk, sa) in t.sa.iter().take(n_sa).enumerate() {
        gemm(s.x, n, c2, &sa.q.w, qk, Some(sa.q.bias), s.q, s.wrow);
        gemm(s.x, n, c2, &sa.v.w, c2, Some(sa.v.bias), s.v, s.wrow);
        s.colsum.fill(0.0);
        for i in 0..n {
            fp_attention_row(s.q, qk, i, &mut s.row[..n]);
            for (c, &v) in s.colsum.iter_mut().zip(s.row[..n].iter()) {
                *c += v;
            }
        }
        // R[j] = sum_i A[i][j] V[i], accumulated row by row of A.
        s.r.fill(0.0);
        for i in 0..n {
            fp_attention_row(s.q, qk, i, &mut s.row[..n]);
            let vi = row(s.v, i, c2);
            for (j, (&sv, &cs)) in s.row[..n].iter().zip(s.colsum.iter()).enumerate() {
                let a = sv / (1e-9 + cs);
                for (r, &v) in row_mut(s.r, j, c2).iter_mut().zip(vi) {
                    *r += a * v;
                }
            }
        }
        for (r, &x) in s.r[..nc].iter_mut().zip(s.x.iter()) {
            *r = x - *r;
        }
        gemm(s.r, n, c2, &sa.t.w, c2, Some(sa.t.bias), s.h, s.wrow);
        relu(&mut s.h[..nc]);
        for (x, &h) in s.x[..nc].iter_mut().zip(s.h.iter()) {
            *x += h;
        }
        if let Some(dst) = input.z.get_mut((blk + 1) * nc..(blk + 2) * nc) {
            dst.copy_from_slice(&s.x[..nc]);
        }
    }
    probe(Stage::Transformer);
    // Z = concat(x_1, .., x_n_sa, F1) per token, conv_fuse, leaky, max.
    let cf = cfg.c_fuse as usize;
    s.pooled.fill(f32::NEG_INFINITY);
    for i in 0..n {
        for seg in 0..=n_sa {
            let src = if seg < n_sa { seg + 1 } else { 0 };
            if let (Some(d), Some(z)) = (
                s.zrow.get_mut(seg * c2..(seg + 1) * c2),
                input.z.get(src * nc + i * c2..src * nc + (i + 1) * c2),
            ) {
                d.copy_from_slice(z);
            }
        }
        gemm(
            s.zrow,
            1,
            cfg.z_channels(),
            &t.fuse.w,
            cf,
            Some(t.fuse.bias),
            s.row,
            s.wrow,
        );
        pool_leaky(&s.row[..cf], cfg.fuse_slope, s.pooled);
    }
    apply_head(head, s.pooled, out, s.wrow);
    probe(Stage::Fuse);
}
