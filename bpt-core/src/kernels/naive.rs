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

/// IEEE binary16 to f32, field by field (the twin of
/// [`crate::format::f16_to_f32`]).
pub fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h as u32) & 0x8000) << 16;
    let exp = ((h >> 10) & 0x1F) as u32;
    let man = (h & 0x3FF) as u32;
    let bits = if exp == 0 {
        if man == 0 {
            sign
        } else {
            // Subnormal: normalise one bit at a time.
            let mut e = 127 - 15 + 1;
            let mut m = man;
            while m & 0x400 == 0 {
                m <<= 1;
                e -= 1;
            }
            sign | ((e as u32) << 23) | ((m & 0x3FF) << 13)
        }
    } else if exp == 0x1F {
        sign | 0x7F80_0000 | (man << 13)
    } else {
        sign | ((exp + 127 - 15) << 23) | (man << 13)
    };
    f32::from_bits(bits)
}
