//! Portable kernels: `count_ones` on `u64` word pairs tiled over 4 outputs,
//! f32 loops the compiler can vectorise across outputs. Every target can run
//! these; the x86 POPCNT path is this code compiled with POPCNT.

use super::{bias_rows, bin_args, GemmShape, Kernels, Path};

/// The portable path.
pub const KERNELS: Kernels = Kernels {
    path: Path::Scalar,
    xor_dots,
    and_dots,
    popcount,
    gemm_f32,
};

/// See [`super::xor_dots`].
pub fn xor_dots(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    xor_dots_impl(x, w, stride, nbits, out)
}

/// See [`super::and_dots`].
pub fn and_dots(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    and_dots_impl(x, w, stride, out)
}

/// See [`super::popcount`].
pub fn popcount(x: &[u32]) -> u32 {
    popcount_impl(x)
}

#[inline(always)]
pub(crate) fn xor_dots_impl(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    let (x, w, out) = bin_args(x, w, stride, out);
    let nb = nbits as i32;
    dots::<true>(x, w, stride, out, |pc| {
        nb.wrapping_sub((pc as i32).wrapping_mul(2))
    });
}

#[inline(always)]
pub(crate) fn and_dots_impl(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    let (x, w, out) = bin_args(x, w, stride, out);
    let px = popcount_impl(x) as i32;
    dots::<false>(x, w, stride, out, |pc| {
        (pc as i32).wrapping_mul(2).wrapping_sub(px)
    });
}

#[inline(always)]
pub(crate) fn popcount_impl(x: &[u32]) -> u32 {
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
fn pair(c: &[u32]) -> u64 {
    u64::from(c[0]) | (u64::from(c[1]) << 32)
}

#[inline(always)]
fn op<const XOR: bool>(a: u64, b: u64) -> u64 {
    if XOR {
        a ^ b
    } else {
        a & b
    }
}

/// popcount(op(x, row)) for one row; `row.len() >= x.len()`.
#[inline(always)]
fn row_count<const XOR: bool>(x: &[u32], row: &[u32]) -> u32 {
    let mut pc = 0u32;
    let mut xp = x.chunks_exact(2);
    let mut rp = row[..x.len()].chunks_exact(2);
    for (a, b) in (&mut xp).zip(&mut rp) {
        pc += op::<XOR>(pair(a), pair(b)).count_ones();
    }
    for (&a, &b) in xp.remainder().iter().zip(rp.remainder()) {
        pc += op::<XOR>(u64::from(a), u64::from(b)).count_ones();
    }
    pc
}

/// `out[o] = finish(popcount(op(x, w_o)))`, rows of `stride` words, 4 rows per
/// tile so each `x` pair is loaded once per 4 outputs. Arguments as returned
/// by [`bin_args`].
#[inline(always)]
fn dots<const XOR: bool>(
    x: &[u32],
    w: &[u32],
    stride: usize,
    out: &mut [i32],
    finish: impl Fn(u32) -> i32,
) {
    let k = x.len();
    if k == 0 {
        out.fill(finish(0));
        return;
    }
    let mut tiles = out.chunks_exact_mut(4);
    let mut rows = w.chunks_exact(4 * stride);
    for (o4, w4) in (&mut tiles).zip(&mut rows) {
        let (r0, rest) = w4.split_at(stride);
        let (r1, rest) = rest.split_at(stride);
        let (r2, r3) = rest.split_at(stride);
        let (r0, r1, r2, r3) = (&r0[..k], &r1[..k], &r2[..k], &r3[..k]);
        let mut c = [0u32; 4];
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
            c[0] += op::<XOR>(a, pair(b0)).count_ones();
            c[1] += op::<XOR>(a, pair(b1)).count_ones();
            c[2] += op::<XOR>(a, pair(b2)).count_ones();
            c[3] += op::<XOR>(a, pair(b3)).count_ones();
        }
        if let [a] = *xp.remainder() {
            let rem = [
                p0.remainder(),
                p1.remainder(),
                p2.remainder(),
                p3.remainder(),
            ];
            for (ci, r) in c.iter_mut().zip(rem) {
                if let [b] = *r {
                    *ci += op::<XOR>(u64::from(a), u64::from(b)).count_ones();
                }
            }
        }
        for (o, &ci) in o4.iter_mut().zip(&c) {
            *o = finish(ci);
        }
    }
    let rest = tiles.into_remainder();
    for (o, row) in rest.iter_mut().zip(rows.remainder().chunks_exact(stride)) {
        *o = finish(row_count::<XOR>(x, row));
    }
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
