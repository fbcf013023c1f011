//! Portable kernels: `count_ones` on `u64` word pairs tiled over 4 outputs,
//! f32 loops the compiler can vectorise across outputs. Every target can run
//! these; the x86 POPCNT path is this code compiled with POPCNT.

use super::tiles::{self, op, BinArgs, BinKernels, DotTiles};
use super::widen::{Widen, F16, I8};
use super::{bias_rows, GemmShape, Kernels, Path};
use crate::format::RealWeights;

/// The portable path.
pub const KERNELS: Kernels = tiles::kernels::<Scalar>(Path::Scalar, gemm_f32);

/// See [`super::xor_dots`].
pub fn xor_dots(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    tiles::xor_dots::<Scalar>(x, w, stride, nbits, out)
}

/// See [`super::and_dots`].
pub fn and_dots(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    tiles::and_dots::<Scalar>(x, w, stride, out)
}

/// See [`super::popcount`].
pub fn popcount(x: &[u32]) -> u32 {
    Scalar::popcount(x)
}

/// The portable binary kernels (also those of the x86 POPCNT path, compiled
/// there with POPCNT, and of the `swar` path's short rows).
pub(crate) enum Scalar {}

impl BinKernels for Scalar {
    #[inline(always)]
    fn popcount(x: &[u32]) -> u32 {
        let mut p = x.chunks_exact(2);
        let mut acc = 0u32;
        for c in &mut p {
            acc += pair(c).count_ones();
        }
        for &v in p.remainder() {
            acc += v.count_ones();
        }
        acc
    }

    #[inline(always)]
    fn dots<const XOR: bool>(a: BinArgs<'_, '_>, c: i32) {
        let (x, stride) = (a.x(), a.stride());
        tiles::dots::<XOR, 4>(a, c, 0, Tiles::<XOR> { x, stride, c })
    }
}

/// 4 rows per tile so each `x` pair is loaded once per 4 outputs.
struct Tiles<'a, const XOR: bool> {
    x: &'a [u32],
    stride: usize,
    c: i32,
}

impl<const XOR: bool> DotTiles<4> for Tiles<'_, XOR> {
    #[inline(always)]
    fn tile(&mut self, w4: &[u32], o4: &mut [i32; 4]) {
        let (x, stride) = (self.x, self.stride);
        let k = x.len();
        let (r0, rest) = w4.split_at(stride);
        let (r1, rest) = rest.split_at(stride);
        let (r2, r3) = rest.split_at(stride);
        let (r0, r1, r2, r3) = (&r0[..k], &r1[..k], &r2[..k], &r3[..k]);
        let mut n = [0u32; 4];
        let mut xp = x.chunks_exact(2);
        let mut p0 = r0.chunks_exact(2);
        let mut p1 = r1.chunks_exact(2);
        let mut p2 = r2.chunks_exact(2);
        let mut p3 = r3.chunks_exact(2);
        for ((((a, b0), b1), b2), b3) in (&mut xp)
            .zip(&mut p0)
            .zip(&mut p1)
            .zip(&mut p2)
            .zip(&mut p3)
        {
            let a = pair(a);
            n[0] += op::<XOR, _>(a, pair(b0)).count_ones();
            n[1] += op::<XOR, _>(a, pair(b1)).count_ones();
            n[2] += op::<XOR, _>(a, pair(b2)).count_ones();
            n[3] += op::<XOR, _>(a, pair(b3)).count_ones();
        }
        if let [a] = *xp.remainder() {
            let rem = [
                p0.remainder(),
                p1.remainder(),
                p2.remainder(),
                p3.remainder(),
            ];
            for (ni, r) in n.iter_mut().zip(rem) {
                if let [b] = *r {
                    *ni += op::<XOR, _>(u64::from(a), u64::from(b)).count_ones();
                }
            }
        }
        for (o, &ni) in o4.iter_mut().zip(&n) {
            *o = tiles::finish1::<XOR>(ni, self.c);
        }
    }

    #[inline(always)]
    fn row(&mut self, row: &[u32]) -> u32 {
        row_count::<XOR>(self.x, row)
    }
}

#[inline(always)]
fn pair(c: &[u32]) -> u64 {
    u64::from(c[0]) | (u64::from(c[1]) << 32)
}

/// popcount(op(x, row)) for one row; `row.len() >= x.len()`.
#[inline(always)]
fn row_count<const XOR: bool>(x: &[u32], row: &[u32]) -> u32 {
    let mut pc = 0u32;
    let mut xp = x.chunks_exact(2);
    let mut rp = row[..x.len()].chunks_exact(2);
    for (a, b) in (&mut xp).zip(&mut rp) {
        pc += op::<XOR, _>(pair(a), pair(b)).count_ones();
    }
    for (&a, &b) in xp.remainder().iter().zip(rp.remainder()) {
        pc += op::<XOR, _>(u64::from(a), u64::from(b)).count_ones();
    }
    pc
}

/// f32 GEMM, see [`super::gemm`].
pub fn gemm_f32(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[f32],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let Some(s) = GemmShape::new(x.len(), rows, c_in, w.len(), c_out, out.len()) else {
        return;
    };
    bias_rows(out, 0, s.rows_out, c_out, bias);
    if s.k == 0 {
        return;
    }
    for (xr, orow) in x
        .chunks_exact(c_in)
        .zip(out.chunks_exact_mut(c_out))
        .take(s.rows_x)
    {
        for (&xv, wr) in xr[..s.k].iter().zip(w.chunks_exact(c_out)) {
            for (d, &wv) in orow.iter_mut().zip(wr) {
                *d += xv * wv;
            }
        }
    }
}

/// [`super::gemm`] for every weight form: f16 and i8 weights widened a row
/// (one input channel) at a time into `wrow` by [`gemm_rows`].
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
        RealWeights::F32(w) => gemm_f32(x, rows, c_in, w, c_out, bias, out),
        RealWeights::F16(h) => gemm_widened(x, rows, c_in, h, c_out, bias, out, wrow, F16),
        RealWeights::I8 { q, scale } => {
            let (q, d) = I8::form(q, scale, c_out);
            gemm_widened(x, rows, c_in, q, c_out, bias, out, wrow, d)
        }
    }
}

/// [`gemm_rows`] over stored weights `w`, each row widened by `d`.
#[allow(clippy::too_many_arguments)]
#[inline]
fn gemm_widened<D: Widen>(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[D::W],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    wrow: &mut [f32],
    d: D,
) {
    gemm_rows(x, rows, c_in, w.len(), c_out, bias, out, wrow, |i, dst| {
        d.widen_into(w.get(i * c_out..).unwrap_or(&[]), 0, dst)
    })
}

/// GEMM over weight rows produced by `row(i, dst)` (for widened f16/i8 weights).
/// `row` writes the `c_out` weights of input channel `i` into `dst`; `w_len`
/// is the number of weights present (`c_in * c_out` for a whole layer).
#[allow(clippy::too_many_arguments)]
pub fn gemm_rows(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w_len: usize,
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    wrow: &mut [f32],
    mut row: impl FnMut(usize, &mut [f32]),
) {
    let Some(s) = GemmShape::new(x.len(), rows, c_in, w_len, c_out, out.len()) else {
        return;
    };
    bias_rows(out, 0, s.rows_out, c_out, bias);
    let Some(wrow) = wrow.get_mut(..c_out) else {
        return;
    };
    for i in 0..s.k {
        row(i, wrow);
        for (xr, orow) in x
            .chunks_exact(c_in)
            .zip(out.chunks_exact_mut(c_out))
            .take(s.rows_x)
        {
            let xv = xr[i];
            for (d, &wv) in orow.iter_mut().zip(wrow.iter()) {
                *d += xv * wv;
            }
        }
    }
}
