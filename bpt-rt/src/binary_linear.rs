//! The binary linear of the model contract:
//! `Y = alpha * beta * (X_b . W_b^T) + b`, then the layer's BatchNorm, here
//! folded into a per-channel `scale` and `shift`.

use bpt_core::bits;
use bpt_core::format::{Binarizer, BinaryLayer};
use bpt_core::kernels::{and_dots, xor_dots};

/// The integer dot products of one packed input row `x` with every weight row.
#[inline]
pub fn dots(layer: &BinaryLayer<'_>, x: &[u32], out: &mut [i32]) {
    let m = layer.c_out.min(out.len());
    let out = &mut out[..m];
    match layer.binarizer {
        Binarizer::Sign => xor_dots(x, layer.bits, layer.stride, layer.c_in, out),
        _ => and_dots(x, layer.bits, layer.stride, out),
    }
}

/// `y[o] = scale[o] * (alpha * beta * dot[o]) + shift[o]`.
#[inline]
pub fn scale(layer: &BinaryLayer<'_>, beta: f32, dots: &[i32], y: &mut [f32]) {
    let ab = layer.alpha * beta;
    for (((y, &d), &s), &t) in y.iter_mut().zip(dots).zip(layer.scale).zip(layer.shift) {
        *y = s * (ab * d as f32) + t;
    }
}

/// Binarizes a real row the way `layer` binarizes its input.
#[inline]
pub fn binarize(layer: &BinaryLayer<'_>, x: &[f32], row: &mut [u32]) {
    match layer.binarizer {
        Binarizer::Sign => bits::pack_sign(x, row),
        _ => bits::pack_step(x, layer.threshold, row),
    }
}

/// `beta = mean |x|` from a sum of absolute values over `count` values.
#[inline]
pub fn mean(sum_abs: f64, count: usize) -> f32 {
    if count == 0 {
        0.0
    } else {
        (sum_abs / count as f64) as f32
    }
}

/// Sum of `|x|` in f64, ascending order.
#[inline]
pub fn sum_abs(x: &[f32]) -> f64 {
    x.iter().map(|v| libm::fabs(*v as f64)).sum()
}
