//! A register-blocked GEMM in safe Rust, for cores whose FPU has scalar
//! registers only (Cortex-M4F's FPv4-SP and Cortex-M7's FPv5: 32
//! single-precision registers, no vectors). The `swar` path's `gemm_f32`
//! and `gemm_real`.
//!
//! `scalar::gemm_f32` walks one output row per input channel, so every
//! multiply-add loads and stores its output: on an M4 that is about five
//! instructions per MAC. Here a tile of `R` rows x `C` outputs keeps its
//! `R * C` sums in registers for the whole input: per input channel it
//! loads `R` inputs and `C` weights, then does `R * C` multiplies and adds.
//!
//! - blocks of 4 rows take `4 x 4` tiles (16 sums, 4 weights, 4 inputs: 24
//!   registers), then `4 x 1` tiles for the last outputs;
//! - the 1-3 rows left over, and GEMMs of one row (a centroid's projection,
//!   the head), take `1 x 8` tiles, then `1 x 1`.
//!
//! f16 and i8 weights ([`gemm_real`]) are widened once per call, each weight
//! as `scalar::gemm_rows` widens it (`f16_to_f32(h)`, `q as f32 * scale[o]`):
//! for a strip of 4 outputs, the weights of as many inputs as the caller's
//! `wrow` scratch holds are widened into it, and the same 4 x 4 tiles run
//! over the strip, their sums waiting in `out` between strips of inputs.
//! GEMMs of fewer than 4 rows widen in the 1 x 8 tile instead.
//!
//! Each output is `bias + x[0] w[0] + x[1] w[1] + ...` in ascending input
//! order, one rounding per multiply and per add (Rust never contracts to
//! FMA), exactly as [`super::naive::gemm`]: the blocking decides which
//! instructions compute an output, never its value. Pure safe Rust, so it
//! builds and is tested on every target (`Path::Swar`).
//!
//! Chosen by QEMU's exact instruction counts on the emulated Cortex-M4F
//! (`tests/firmware/run.sh`; docs/FIRMWARE.md), per describe of the shipped
//! v9 on `placedb-m4`: the scalar rows 4 207 M, these 4 x 4 tiles 1 840 M,
//! 4 x 6 tiles 2 362 M (24 sums, 6 weights and an input do not fit the 32
//! registers with the loop's temporaries, so sums spill); `small-m4` 18.5 M,
//! 10.2 M and 11.9 M.
#![forbid(unsafe_code)]

use super::widen::{Widen, F16, F32, I8};
use super::{bias_at, bias_rows, GemmShape};
use crate::format::RealWeights;

/// Rows of a tile in blocks of several rows.
const R: usize = 4;
/// Outputs of a tile in blocks of several rows.
const C: usize = 4;
/// Outputs of a tile of one row.
const C1: usize = 8;

/// f32 GEMM, see [`super::gemm`] (the same clamping of short arguments).
pub fn gemm_f32(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[f32],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    gemm_dec(x, rows, c_in, w, c_out, bias, out, F32)
}

/// [`super::gemm`] for every weight form: f16 and i8 weights are widened
/// into `wrow` a strip at a time (`gemm_strips`), f32 weights read in place.
#[allow(clippy::too_many_arguments)]
pub fn gemm_real(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &RealWeights<'_>,
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    wrow: &mut [f32],
) {
    match *w {
        RealWeights::F32(w) => gemm_dec(x, rows, c_in, w, c_out, bias, out, F32),
        RealWeights::F16(h) => gemm_strips(x, rows, c_in, h, c_out, bias, out, F16, wrow),
        RealWeights::I8 { q, scale } => {
            let (q, d) = I8::form(q, scale, c_out);
            gemm_strips(x, rows, c_in, q, c_out, bias, out, d, wrow)
        }
    }
}

/// The GEMM of stored (f16 / i8) weights, each widened once per call: for
/// each strip of `C` outputs, the weights of `kb = wrow.len() / C` inputs at
/// a time are widened into `wrow`, and every block of 4 rows (then every row
/// left) adds those inputs' products to its sums, which wait in `out`
/// between the blocks of inputs (f32 in memory, so nothing is rounded
/// twice: the same bits as one pass). Columns past the last strip, GEMMs
/// of fewer than 4 rows and a `wrow` shorter than `C` widen in the tile
/// ([`gemm_dec`]'s tiles).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gemm_strips<D: Widen>(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[D::W],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    d: D,
    wrow: &mut [f32],
) {
    let kb = wrow.len() / C;
    let Some(s) = GemmShape::new(x.len(), rows, c_in, w.len(), c_out, out.len()) else {
        return;
    };
    // Fewer than 4 rows use each widened weight once anyway: widen in the
    // tile (1 x 8), without the strip's store and load.
    if kb == 0 || s.k == 0 || s.rows_x < R {
        return gemm_dec(x, rows, c_in, w, c_out, bias, out, d);
    }
    let (n, k, rx) = (c_out, s.k, s.rows_x);
    bias_rows(out, 0, s.rows_out, n, bias);
    // GemmShape keeps rx * c_in <= x.len(), rx * n <= out.len(), k * n <= w.len().
    let (Some(x), Some(out), Some(w)) = (x.get(..rx * c_in), out.get_mut(..rx * n), w.get(..k * n))
    else {
        return;
    };
    let mut o = 0;
    while o + C <= n {
        let mut i0 = 0;
        while i0 < k {
            let kk = kb.min(k - i0);
            let strip = &mut wrow[..kk * C];
            for (dst, wr) in strip.chunks_exact_mut(C).zip(w[i0 * n..].chunks_exact(n)) {
                if let Some(wc) = wr.get(o..).and_then(|t| t.first_chunk::<C>()) {
                    dst.copy_from_slice(&d.widen(wc, o));
                }
            }
            let strip = &wrow[..kk * C];
            let mut xb = x.chunks_exact(R * c_in);
            let mut ob = out.chunks_exact_mut(R * n);
            for (xr, or) in (&mut xb).zip(&mut ob) {
                let mut acc = [[0f32; C]; R];
                for (a, r) in acc.iter_mut().zip(or.chunks_exact(n)) {
                    if let Some(src) = r.get(o..).and_then(|t| t.first_chunk::<C>()) {
                        *a = *src;
                    }
                }
                let mut xi = xr.chunks_exact(c_in);
                let xa: [&[f32]; R] =
                    core::array::from_fn(|_| xi.next().map_or(&[][..], |r| part(r, i0, kk)));
                strip4(&xa, strip, &mut acc);
                for (a, r) in acc.iter().zip(or.chunks_exact_mut(n)) {
                    if let Some(dst) = r.get_mut(o..).and_then(|t| t.first_chunk_mut::<C>()) {
                        *dst = *a;
                    }
                }
            }
            let rest = xb.remainder().chunks_exact(c_in);
            for (xr, or) in rest.zip(ob.into_remainder().chunks_exact_mut(n)) {
                if let Some(dst) = or.get_mut(o..).and_then(|t| t.first_chunk_mut::<C>()) {
                    let mut a = *dst;
                    for (wc, &v) in strip.chunks_exact(C).zip(part(xr, i0, kk)) {
                        if let Some(wc) = wc.first_chunk::<C>() {
                            mul_add(&mut a, v, wc);
                        }
                    }
                    *dst = a;
                }
            }
            i0 += kk;
        }
        o += C;
    }
    // The last `n % C` columns: whole sums from the bias, widened in the tile.
    if o < n {
        let x_rows = x.chunks_exact(c_in).map(|r| r.get(..k).unwrap_or(&[]));
        for (xr, or) in x_rows.zip(out.chunks_exact_mut(n)) {
            for oc in o..n {
                let [a] = tile1::<D, 1>(xr, w, n, oc, bias, d);
                if let Some(dst) = or.get_mut(oc) {
                    *dst = a;
                }
            }
        }
    }
}

/// Inputs `i0 .. i0 + kk` of a row (empty if it is shorter).
#[inline(always)]
fn part(r: &[f32], i0: usize, kk: usize) -> &[f32] {
    r.get(i0..i0 + kk).unwrap_or(&[])
}

/// `acc[r] += x[r][i] * strip[i]` for the inputs `i` of a strip (`strip`
/// holds rows of `C` widened weights; each `x[r]` as many inputs).
#[inline(always)]
fn strip4(x: &[&[f32]; R], strip: &[f32], acc: &mut [[f32; C]; R]) {
    let [x0, x1, x2, x3] = *x;
    let [a0, a1, a2, a3] = acc;
    for ((((wc, &v0), &v1), &v2), &v3) in strip.chunks_exact(C).zip(x0).zip(x1).zip(x2).zip(x3) {
        let Some(wc) = wc.first_chunk::<C>() else {
            break;
        };
        mul_add(a0, v0, wc);
        mul_add(a1, v1, wc);
        mul_add(a2, v2, wc);
        mul_add(a3, v3, wc);
    }
}

/// The GEMM with weights read through `d`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gemm_dec<D: Widen>(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[D::W],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    d: D,
) {
    let Some(s) = GemmShape::new(x.len(), rows, c_in, w.len(), c_out, out.len()) else {
        return;
    };
    let n = c_out;
    if s.k == 0 {
        bias_rows(out, 0, s.rows_out, n, bias);
        return;
    }
    bias_rows(out, s.rows_x, s.rows_out, n, bias);
    // k >= 1, so c_in >= 1; n >= 1 (GemmShape); and GemmShape keeps
    // rows_x * c_in <= x.len(), rows_x * n <= out.len(), k * n <= w.len().
    let w = w.get(..s.k * n).unwrap_or(&[]);
    let x_rows = x.chunks_exact(c_in).take(s.rows_x);
    let mut o_rows = out.chunks_exact_mut(n).take(s.rows_x);
    let mut x_rows = x_rows.map(|r| r.get(..s.k).unwrap_or(&[]));
    loop {
        let (Some(x0), Some(o0)) = (x_rows.next(), o_rows.next()) else {
            return;
        };
        // Four rows if there are; otherwise this one alone.
        let more = (x_rows.len() >= R - 1) && (o_rows.len() >= R - 1);
        if more {
            if let (Some(x1), Some(x2), Some(x3), Some(o1), Some(o2), Some(o3)) = (
                x_rows.next(),
                x_rows.next(),
                x_rows.next(),
                o_rows.next(),
                o_rows.next(),
                o_rows.next(),
            ) {
                block4([x0, x1, x2, x3], w, n, bias, [o0, o1, o2, o3], d);
                continue;
            }
            return;
        }
        row1(x0, w, n, bias, o0, d);
    }
}

/// Four rows: `4 x C` tiles, then `4 x 1` for the last outputs. Every `x`
/// row has the same length `k` and `w` holds `k` rows of `n`.
#[inline(always)]
fn block4<D: Widen>(
    x: [&[f32]; R],
    w: &[D::W],
    n: usize,
    bias: Option<&[f32]>,
    out: [&mut [f32]; R],
    d: D,
) {
    let [o0, o1, o2, o3] = out;
    let mut o = 0;
    while o + C <= n {
        let acc = tile4::<D, C>(&x, w, n, o, bias, d);
        for (dst, a) in [&mut *o0, &mut *o1, &mut *o2, &mut *o3]
            .into_iter()
            .zip(acc)
        {
            if let Some(d) = dst.get_mut(o..o + C) {
                d.copy_from_slice(&a);
            }
        }
        o += C;
    }
    while o < n {
        let acc = tile4::<D, 1>(&x, w, n, o, bias, d);
        for (dst, a) in [&mut *o0, &mut *o1, &mut *o2, &mut *o3]
            .into_iter()
            .zip(acc)
        {
            if let Some(d) = dst.get_mut(o) {
                *d = a[0];
            }
        }
        o += 1;
    }
}

/// One row: `1 x C1` tiles, then `1 x 1`.
#[inline(always)]
fn row1<D: Widen>(x: &[f32], w: &[D::W], n: usize, bias: Option<&[f32]>, out: &mut [f32], d: D) {
    let mut o = 0;
    while o + C1 <= n {
        let acc = tile1::<D, C1>(x, w, n, o, bias, d);
        if let Some(d) = out.get_mut(o..o + C1) {
            d.copy_from_slice(&acc);
        }
        o += C1;
    }
    while o < n {
        let acc = tile1::<D, 1>(x, w, n, o, bias, d);
        if let Some(d) = out.get_mut(o) {
            *d = acc[0];
        }
        o += 1;
    }
}

/// The bias of outputs `o .. o + CC` (0 where absent).
#[inline(always)]
fn bias_tile<const CC: usize>(bias: Option<&[f32]>, o: usize) -> [f32; CC] {
    let mut b = [0f32; CC];
    for (c, v) in b.iter_mut().enumerate() {
        *v = bias_at(bias, o + c);
    }
    b
}

/// `s += xv * w` for each of the tile's outputs: one multiply and one add.
#[inline(always)]
fn mul_add<const CC: usize>(acc: &mut [f32; CC], xv: f32, w: &[f32; CC]) {
    for (s, &wv) in acc.iter_mut().zip(w) {
        *s += xv * wv;
    }
}

/// The `4 x CC` sums at outputs `o .. o + CC` (`o + CC <= n`) of four rows
/// `x`, with `w` holding rows of `n` weights (read through `d`), one per
/// input: the bias, then one multiply and one add per input in ascending
/// input order. The input count is the shortest of the rows and `w`'s (all
/// equal when called).
#[inline(always)]
fn tile4<D: Widen, const CC: usize>(
    x: &[&[f32]; R],
    w: &[D::W],
    n: usize,
    o: usize,
    bias: Option<&[f32]>,
    d: D,
) -> [[f32; CC]; R] {
    let mut acc = [bias_tile::<CC>(bias, o); R];
    let [x0, x1, x2, x3] = *x;
    let [a0, a1, a2, a3] = &mut acc;
    for ((((wr, &v0), &v1), &v2), &v3) in w.chunks_exact(n).zip(x0).zip(x1).zip(x2).zip(x3) {
        let Some(wc) = wr.get(o..).and_then(|t| t.first_chunk::<CC>()) else {
            break;
        };
        let wc = d.widen(wc, o);
        mul_add(a0, v0, &wc);
        mul_add(a1, v1, &wc);
        mul_add(a2, v2, &wc);
        mul_add(a3, v3, &wc);
    }
    acc
}

/// [`tile4`] for one row.
#[inline(always)]
fn tile1<D: Widen, const CC: usize>(
    x: &[f32],
    w: &[D::W],
    n: usize,
    o: usize,
    bias: Option<&[f32]>,
    d: D,
) -> [f32; CC] {
    let mut acc = bias_tile::<CC>(bias, o);
    for (wr, &v) in w.chunks_exact(n).zip(x) {
        let Some(wc) = wr.get(o..).and_then(|t| t.first_chunk::<CC>()) else {
            break;
        };
        mul_add(&mut acc, v, &d.widen(wc, o));
    }
    acc
}
