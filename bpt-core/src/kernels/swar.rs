//! Software popcount for cores without a popcount instruction (Cortex-M0..M7:
//! ARMv6-M / ARMv7-M have none, and `count_ones` there is LLVM's generic
//! 32-bit SWAR plus a multiply per word).
//!
//! Scheme (a tree merge with late reduction): each combined word `x ^ w` or
//! `x & w` goes through only the first two SWAR steps, giving eight 4-bit
//! counts (each <= 4). Three such words are added nibble-wise (<= 12, no
//! carry), the sum is split into four byte counts (<= 24) and accumulated;
//! after at most 10 triples (30 words, bytes <= 240) the bytes are folded to
//! a scalar. Per word that is about 7 ALU operations instead of ~12, and one
//! fold per row instead of a multiply per word. Pure safe Rust: it builds and
//! is tested on every target, and is the dispatch choice on
//! `cfg(all(target_arch = "arm", target_os = "none"))`.

use super::{bin_args, scalar, Kernels, Path};

/// The software-popcount path (f32 kernels are the scalar ones).
pub const KERNELS: Kernels = Kernels {
    path: Path::Swar,
    xor_dots,
    and_dots,
    popcount,
    gemm_f32: scalar::gemm_f32,
};

const M1: u32 = 0x5555_5555;
const M2: u32 = 0x3333_3333;
const M4: u32 = 0x0F0F_0F0F;
const M8: u32 = 0x00FF_00FF;
/// Words per chunk: 10 triples keep every byte counter <= 240.
const CHUNK: usize = 30;

/// Eight 4-bit popcounts of `v` (each <= 4).
#[inline(always)]
fn nibbles(v: u32) -> u32 {
    let v = v - ((v >> 1) & M1);
    (v & M2) + ((v >> 2) & M2)
}

/// Nibble counts summed pairwise into four byte counts.
#[inline(always)]
fn bytes(n: u32) -> u32 {
    (n & M4) + ((n >> 4) & M4)
}

/// Sum of the four byte counters (each <= 255).
#[inline(always)]
fn fold(b: u32) -> u32 {
    let h = (b & M8) + ((b >> 8) & M8);
    (h & 0xFFFF) + (h >> 16)
}

#[inline(always)]
fn op<const XOR: bool>(a: u32, b: u32) -> u32 {
    if XOR {
        a ^ b
    } else {
        a & b
    }
}

/// `popcount(op(x, row))` over `x.len()` words (`row.len() >= x.len()`).
#[inline(always)]
fn row_count<const XOR: bool>(x: &[u32], row: &[u32]) -> u32 {
    let mut total = 0;
    let row = &row[..x.len()];
    for (xc, rc) in x.chunks(CHUNK).zip(row.chunks(CHUNK)) {
        let mut b = 0u32;
        let mut xt = xc.chunks_exact(3);
        let mut rt = rc.chunks_exact(3);
        for (a, w) in (&mut xt).zip(&mut rt) {
            let n = nibbles(op::<XOR>(a[0], w[0]))
                + nibbles(op::<XOR>(a[1], w[1]))
                + nibbles(op::<XOR>(a[2], w[2]));
            b += bytes(n);
        }
        let mut n = 0;
        for (&a, &w) in xt.remainder().iter().zip(rt.remainder()) {
            n += nibbles(op::<XOR>(a, w));
        }
        // A short tail only occurs in a chunk of < 30 words: bytes stay <= 240.
        b += bytes(n);
        total += fold(b);
    }
    total
}

/// See [`super::xor_dots`].
pub fn xor_dots(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    let (x, w, out) = bin_args(x, w, stride, out);
    let nb = nbits as i32;
    if x.is_empty() {
        out.fill(nb);
        return;
    }
    for (o, row) in out.iter_mut().zip(w.chunks_exact(stride)) {
        *o = nb.wrapping_sub((row_count::<true>(x, row) as i32).wrapping_mul(2));
    }
}

/// See [`super::and_dots`].
pub fn and_dots(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    let (x, w, out) = bin_args(x, w, stride, out);
    if x.is_empty() {
        out.fill(0);
        return;
    }
    let px = popcount(x) as i32;
    for (o, row) in out.iter_mut().zip(w.chunks_exact(stride)) {
        *o = (row_count::<false>(x, row) as i32)
            .wrapping_mul(2)
            .wrapping_sub(px);
    }
}

/// See [`super::popcount`].
pub fn popcount(x: &[u32]) -> u32 {
    // `x & x` is `x`: the same tree with the AND form.
    row_count::<false>(x, x)
}
