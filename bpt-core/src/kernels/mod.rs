//! Compute kernels: the two popcount dot-product forms of the model contract
//! and the f32 GEMM of the real-valued layers.
//!
//! Each public function here is the dispatching entry point; [`naive`] holds
//! the obviously-correct twins the tests compare every path against, and
//! [`scalar`] the portable implementation every target can run.
//!
//! Lengths: kernels never panic; inputs shorter than the sizes given are a
//! caller bug caught by `debug_assert!` and otherwise compute over what is
//! present (iterators zip), so an inconsistency can never read out of bounds.

pub mod naive;
pub mod scalar;

use crate::format::{f16_to_f32, RealWeights};

/// Signed × signed dot products: for each output row `o`,
/// `out[o] = nbits - 2 * popcount(x ^ w[o])` where `w[o]` is
/// `w[o * stride .. o * stride + stride]` and `x` holds `stride` words.
#[inline]
pub fn xor_dots(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    debug_assert!(x.len() >= stride && w.len() >= out.len() * stride);
    scalar::xor_dots(x, w, stride, nbits, out)
}

/// {0,1} × signed dot products: `out[o] = 2 * popcount(x & w[o]) - popcount(x)`.
#[inline]
pub fn and_dots(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    debug_assert!(x.len() >= stride && w.len() >= out.len() * stride);
    scalar::and_dots(x, w, stride, out)
}

/// Number of set bits in a packed row.
#[inline]
pub fn popcount(x: &[u32]) -> u32 {
    x.iter().map(|w| w.count_ones()).sum()
}

/// `out[r][o] = bias[o] + sum_i x[r][i] * w[i][o]` for `rows` rows, summed in
/// ascending `i`, one rounding per multiply and add (see the crate docs on
/// determinism). `x` is `rows x c_in`, `out` is `rows x c_out`, `w` is the
/// layer's `[c_in][c_out]` weights. `wrow` (at least `c_out` floats) is
/// scratch for widening f16/i8 weight rows; f32 weights do not touch it.
#[inline]
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &RealWeights<'_>,
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    wrow: &mut [f32],
) {
    debug_assert!(x.len() >= rows * c_in && out.len() >= rows * c_out);
    match *w {
        RealWeights::F32(w) => scalar::gemm_f32(x, rows, c_in, w, c_out, bias, out),
        RealWeights::F16(h) => {
            scalar::gemm_rows(x, rows, c_in, c_out, bias, out, wrow, |i, dst| {
                for (d, &v) in dst.iter_mut().zip(h.iter().skip(i * c_out)) {
                    *d = f16_to_f32(v);
                }
            })
        }
        RealWeights::I8 { q, scale } => {
            scalar::gemm_rows(x, rows, c_in, c_out, bias, out, wrow, |i, dst| {
                for ((d, &v), &s) in dst.iter_mut().zip(q.iter().skip(i * c_out)).zip(scale) {
                    *d = v as f32 * s;
                }
            })
        }
    }
}

/// Rectified linear unit in place.
#[inline]
pub fn relu(v: &mut [f32]) {
    for x in v {
        if *x < 0.0 {
            *x = 0.0;
        }
    }
}
