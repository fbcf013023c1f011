//! Software popcount for cores without a popcount instruction (Cortex-M0..M7:
//! ARMv6-M / ARMv7-M have none, and `count_ones` there is LLVM's generic
//! 32-bit SWAR plus a multiply per word).
//!
//! Scheme (a tree merge with late reduction): each combined word `x ^ w` or
//! `x & w` goes through only the first two SWAR steps, giving eight 4-bit
//! counts (each <= 4). Two such words are added nibble-wise (<= 8, no
//! carry), split into four byte counts (<= 16) and accumulated; every 15
//! pairs (30 words, bytes <= 240) and at the end of the row the bytes are
//! folded to a scalar with shifts and masks (no multiply: some Cortex-M0
//! parts have a 32-cycle multiplier). Two outputs share each `x` load (more
//! would spill on ARMv7-M). Rows shorter than 4 words use the `scalar`
//! 4-output tiles instead.
//!
//! Chosen by measurement: instructions per 32-bit word of `xor_dots` (64
//! outputs), counted by QEMU (`-icount shift=0`, SysTick) on mps2-an386
//! (Cortex-M4, `thumbv7em-none-eabihf`) and mps2-an385 (`thumbv6m-none-eabi`
//! code), all pure Rust:
//!
//! | words/row | this (M4) | `count_ones` u64 x4 tile (M4) | u32 `count_ones` (M4) | byte table (M4) | this (M0) | u64 x4 (M0) | byte table (M0) |
//! |---|---|---|---|---|---|---|---|
//! | 2  | 18.0 | 20.7 | 28.0 | 29.0 | (= u64 x4) | 32.6 | 39.6 |
//! | 8  | 17.1 | 16.8 | 18.8 | 18.9 | 25.0 | 25.7 | 24.4 |
//! | 40 | 14.1 | 15.8 | 16.2 | 16.8 | 21.1 | 23.8 | 21.5 |
//!
//! (The byte table also costs 2-cycle loads on an M4 and 256 B of flash.)
//! Pure safe Rust: it builds and is tested on every target, and is the
//! dispatch choice on `cfg(all(target_arch = "arm", target_os = "none"))`.

use super::blocked;
use super::scalar::Scalar;
use super::tiles::{self, finish1, op, BinArgs, BinKernels};
use super::{Kernels, Path};

/// The software-popcount path, with the register-blocked GEMMs.
pub const KERNELS: Kernels = Kernels {
    gemm_real: blocked::gemm_real,
    ..tiles::kernels::<Swar>(Path::Swar, blocked::gemm_f32)
};

const M1: u32 = 0x5555_5555;
const M2: u32 = 0x3333_3333;
const M4: u32 = 0x0F0F_0F0F;
const M8: u32 = 0x00FF_00FF;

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

/// Bytes of a word pair's counts: two nibble counts (each <= 4) added
/// (<= 8, no carry), then split into bytes (<= 16).
#[inline(always)]
fn pair_bytes(a: u32, b: u32) -> u32 {
    bytes(nibbles(a) + nibbles(b))
}

/// Rows shorter than this many words go to the `scalar` 4-output tiles
/// (`count_ones` on `u64` pairs), measured faster there (see the module docs).
const SHORT: usize = 4;

/// Word pairs per fold: 15 pairs keep every byte counter <= 240, and a last
/// odd word adds at most 8.
const PAIRS: usize = 15;

/// `popcount(op(x, row))` for one row (`row.len() >= x.len()`).
#[inline(always)]
fn row_count<const XOR: bool>(x: &[u32], row: &[u32]) -> u32 {
    let row = &row[..x.len()];
    let (mut b, mut total, mut pairs) = (0u32, 0u32, 0);
    let mut xp = x.chunks_exact(2);
    let mut rp = row.chunks_exact(2);
    for (a, w) in (&mut xp).zip(&mut rp) {
        b += pair_bytes(op::<XOR, _>(a[0], w[0]), op::<XOR, _>(a[1], w[1]));
        pairs += 1;
        if pairs == PAIRS {
            total += fold(b);
            (b, pairs) = (0, 0);
        }
    }
    if let ([a], [w]) = (xp.remainder(), rp.remainder()) {
        b += bytes(nibbles(op::<XOR, _>(*a, *w)));
    }
    total + fold(b)
}

/// The software-popcount binary kernels.
enum Swar {}

impl BinKernels for Swar {
    #[inline(always)]
    fn popcount(x: &[u32]) -> u32 {
        // `x & x` is `x`: the same tree with the AND form.
        row_count::<false>(x, x)
    }

    #[inline(always)]
    fn dots<const XOR: bool>(a: BinArgs<'_, '_>, c: i32) {
        if a.x().len() < SHORT {
            return Scalar::dots::<XOR>(a, c);
        }
        dots::<XOR>(a, c)
    }
}

/// `out[o] = finish1(popcount(op(x, w_o)), c)` for rows of at least
/// [`SHORT`] words, two outputs per tile so each `x` word is loaded once per
/// two rows (more would spill on ARMv7-M's 13 registers).
///
/// This path keeps its own output loop rather than `tiles::dots`: inside the
/// shared loop the same tile costs up to 5 % more instructions per word on
/// ARMv6-M / ARMv7-M (register allocation; measured with
/// `bpt-core/benches/cortex-m`, see docs/KERNELS.md).
#[inline(always)]
fn dots<const XOR: bool>(mut a: BinArgs<'_, '_>, c: i32) {
    let (x, w, stride) = (a.x(), a.w(), a.stride());
    let k = x.len();
    // `stride >= k >= SHORT`; `2 * stride` overflows only without rows.
    let Some(pair_words) = stride.checked_mul(2).filter(|&n| n > 0) else {
        return;
    };
    let mut tiles = a.out().chunks_exact_mut(2);
    let mut rows = w.chunks_exact(pair_words);
    for (o2, w2) in (&mut tiles).zip(&mut rows) {
        let (r0, r1) = w2.split_at(stride);
        let (r0, r1) = (&r0[..k], &r1[..k]);
        let (mut b0, mut b1, mut t0, mut t1, mut pairs) = (0u32, 0u32, 0u32, 0u32, 0);
        let mut xp = x.chunks_exact(2);
        let mut p0 = r0.chunks_exact(2);
        let mut p1 = r1.chunks_exact(2);
        for ((a, w0), w1) in (&mut xp).zip(&mut p0).zip(&mut p1) {
            b0 += pair_bytes(op::<XOR, _>(a[0], w0[0]), op::<XOR, _>(a[1], w0[1]));
            b1 += pair_bytes(op::<XOR, _>(a[0], w1[0]), op::<XOR, _>(a[1], w1[1]));
            pairs += 1;
            if pairs == PAIRS {
                t0 += fold(b0);
                t1 += fold(b1);
                (b0, b1, pairs) = (0, 0, 0);
            }
        }
        if let ([a], [w0], [w1]) = (xp.remainder(), p0.remainder(), p1.remainder()) {
            b0 += bytes(nibbles(op::<XOR, _>(*a, *w0)));
            b1 += bytes(nibbles(op::<XOR, _>(*a, *w1)));
        }
        o2[0] = finish1::<XOR>(t0 + fold(b0), c);
        o2[1] = finish1::<XOR>(t1 + fold(b1), c);
    }
    for (o, row) in tiles
        .into_remainder()
        .iter_mut()
        .zip(rows.remainder().chunks_exact(stride))
    {
        *o = finish1::<XOR>(row_count::<XOR>(x, row), c);
    }
}

/// See [`super::xor_dots`].
pub fn xor_dots(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    tiles::xor_dots::<Swar>(x, w, stride, nbits, out)
}

/// See [`super::and_dots`].
pub fn and_dots(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    tiles::and_dots::<Swar>(x, w, stride, out)
}

/// See [`super::popcount`].
pub fn popcount(x: &[u32]) -> u32 {
    Swar::popcount(x)
}
