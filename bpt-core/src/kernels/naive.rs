//! Naive twins of the kernels: one bit or one product at a time, written for
//! obviousness. Tests compare every optimised path against these.

use crate::bits;

/// `sum_i s(x_i) * s(w_i)` with `s(bit) = +1 / -1`, over the first `nbits` bits.
pub fn xor_dot(x: &[u32], w: &[u32], nbits: usize) -> i32 {
    (0..nbits)
        .map(|i| {
            let a = if bits::get(x, i) { 1 } else { -1 };
            let b = if bits::get(w, i) { 1 } else { -1 };
            a * b
        })
        .sum()
}

/// `sum_i x_i * s(w_i)` with `x_i` in {0,1}, over the first `nbits` bits.
pub fn and_dot(x: &[u32], w: &[u32], nbits: usize) -> i32 {
    (0..nbits)
        .map(|i| {
            let a = i32::from(bits::get(x, i));
            let b = if bits::get(w, i) { 1 } else { -1 };
            a * b
        })
        .sum()
}

/// `out[r][o] = bias[o] + sum_i x[r][i] * w[i][o]`, ascending `i`.
pub fn gemm(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[f32],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    for r in 0..rows {
        for o in 0..c_out {
            let mut acc = bias.map_or(0.0, |b| b[o]);
            for i in 0..c_in {
                acc += x[r * c_in + i] * w[i * c_out + o];
            }
            out[r * c_out + o] = acc;
        }
    }
}

/// Number of set bits among the first `nbits` bits.
pub fn popcount(x: &[u32], nbits: usize) -> u32 {
    (0..nbits).filter(|&i| bits::get(x, i)).count() as u32
}
