//! AVX-512 VPOPCNTDQ binary kernels (the real GEMMs stay the AVX2 ones):
//! `vpopcntq` on zmm, 8 outputs per tile, a shuffle-tree late reduction;
//! rows of 2 and 8 words stored back to back are packed 8 / 2 per zmm.
//!
//! Built only with the `avx512` cargo feature: the AVX-512 intrinsics are
//! stable since Rust 1.89, above the workspace's declared `rust-version`
//! (hence the `incompatible_msrv` allowance below). Selected at run time
//! (`std`) or compile time like the other x86 paths.
#![deny(unsafe_op_in_unsafe_fn)]
// The `avx512` feature documents that it needs rustc >= 1.89.
#![allow(clippy::incompatible_msrv)]

use core::arch::x86_64::*;

use super::super::tiles::{self, BinArgs, BinKernels};
use super::{finish8, Kernels, Path, AVX2};

/// AVX-512F, VPOPCNTDQ and AVX2 (run time with `std`, else compile time).
pub(super) fn has_avx512() -> bool {
    #[cfg(feature = "std")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vpopcntdq")
            && std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(feature = "std"))]
    {
        cfg!(all(
            target_feature = "avx512f",
            target_feature = "avx512vpopcntdq",
            target_feature = "avx2"
        ))
    }
}

/// The set; handed out by the parent only after [`has_avx512`].
pub(super) const AVX512: Kernels = Kernels {
    gemm_real: AVX2.gemm_real,
    ..tiles::kernels::<Avx512>(Path::Avx512, AVX2.gemm_f32)
};

/// The AVX-512 binary kernels: reachable only through `AVX512`, handed out
/// after `has_avx512()`.
enum Avx512 {}

impl BinKernels for Avx512 {
    fn popcount(x: &[u32]) -> u32 {
        // SAFETY: reachable only through `AVX512`, handed out after `has_avx512()`.
        unsafe { popcount512(x) }
    }

    fn dots<const XOR: bool>(a: BinArgs<'_, '_>, c: i32) {
        // SAFETY: as in `popcount`.
        unsafe { dots512::<XOR>(a, c) }
    }
}

#[inline]
#[target_feature(enable = "avx512f")]
fn opz<const XOR: bool>(a: __m512i, b: __m512i) -> __m512i {
    if XOR {
        _mm512_xor_si512(a, b)
    } else {
        _mm512_and_si512(a, b)
    }
}

/// Unaligned load of 16 words.
///
/// # Safety
/// AVX-512F is available and `p .. p + 16` is readable.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn ldz(p: *const u32) -> __m512i {
    // SAFETY: the caller guarantees 16 readable words.
    unsafe { _mm512_loadu_si512(p.cast()) }
}

/// Masked load: words off in `m` read nothing and are 0.
///
/// # Safety
/// AVX-512F is available and every word enabled in `m` is readable.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn ldz_mask(p: *const u32, m: __mmask16) -> __m512i {
    // SAFETY: masked-off lanes of `vmovdqu32` are not accessed (no fault).
    unsafe { _mm512_maskz_loadu_epi32(m, p.cast()) }
}

/// Pairs the qwords of `a` and `b` within 128-bit lanes:
/// lane j = `[a.q(2j) + a.q(2j+1), b.q(2j) + b.q(2j+1)]`.
#[inline]
#[target_feature(enable = "avx512f")]
fn hadd_pairs(a: __m512i, b: __m512i) -> __m512i {
    _mm512_add_epi64(_mm512_unpacklo_epi64(a, b), _mm512_unpackhi_epi64(a, b))
}

/// Lane sums of 128-bit lanes (0, 2) + (1, 3) of `a` then of `b`:
/// `[a.L0 + a.L1, a.L2 + a.L3, b.L0 + b.L1, b.L2 + b.L3]`.
#[inline]
#[target_feature(enable = "avx512f")]
fn hadd_lanes(a: __m512i, b: __m512i) -> __m512i {
    _mm512_add_epi64(
        _mm512_shuffle_i64x2::<0b10_00_10_00>(a, b),
        _mm512_shuffle_i64x2::<0b11_01_11_01>(a, b),
    )
}

/// Eight vectors of eight qword counts to the eight totals (as dwords).
#[inline]
#[target_feature(enable = "avx512f")]
fn merge8z(q: [__m512i; 8]) -> __m256i {
    let ab = hadd_pairs(q[0], q[1]);
    let cd = hadd_pairs(q[2], q[3]);
    let ef = hadd_pairs(q[4], q[5]);
    let gh = hadd_pairs(q[6], q[7]);
    // [a01 b01 | a45 b45 | c01 d01 | c45 d45] + [.. 23 .. 67 ..]
    let abcd = hadd_lanes(ab, cd);
    let efgh = hadd_lanes(ef, gh);
    // [a b | c d | e f | g h]
    _mm512_cvtepi64_epi32(hadd_lanes(abcd, efgh))
}

/// `out[o] = finish(popcount(op(x, w_o)))`: rows of 2 and 8 words go to
/// [`packed512`], the rest (and their last outputs) 8 outputs per tile, in
/// full zmm and a masked tail.
#[target_feature(enable = "avx512f,avx512vpopcntdq,avx2")]
fn dots512<const XOR: bool>(mut a: BinArgs<'_, '_>, c: i32) {
    let (x, stride) = (a.x(), a.stride());
    let k = x.len();
    let mut done = 0;
    if k == stride && (k == 2 || k == 8) {
        // SAFETY: `x` has k == stride words and `w` `out.len()` rows of them
        // (`BinArgs`).
        done = unsafe { packed512::<XOR>(x, a.w(), k, c, a.out()) };
    }
    let full = k / 16 * 16;
    let mask: __mmask16 = ((1u32 << (k - full)) - 1) as u16;
    let xp = x.as_ptr();
    let zero = _mm512_setzero_si512();
    tiles::dots::<XOR, 8>(
        a,
        c,
        done,
        (
            |w8: &[u32], o8: &mut [i32; 8]| {
                // SAFETY: `w8` holds 8 rows of `stride` words (`tiles::dots`);
                // words j .. j + 16 <= full <= k <= stride of each are read, and
                // the masked tail enables words full .. k only; `o8` has 8
                // outputs.
                unsafe {
                    let r0 = w8.as_ptr();
                    let mut q = [zero; 8];
                    let mut j = 0;
                    while j < full {
                        let xv = ldz(xp.add(j));
                        for (i, qi) in q.iter_mut().enumerate() {
                            let v = opz::<XOR>(xv, ldz(r0.add(i * stride + j)));
                            *qi = _mm512_add_epi64(*qi, _mm512_popcnt_epi64(v));
                        }
                        j += 16;
                    }
                    if j < k {
                        let xv = ldz_mask(xp.add(j), mask);
                        for (i, qi) in q.iter_mut().enumerate() {
                            let v = opz::<XOR>(xv, ldz_mask(r0.add(i * stride + j), mask));
                            *qi = _mm512_add_epi64(*qi, _mm512_popcnt_epi64(v));
                        }
                    }
                    let v = finish8::<XOR>(merge8z(q), c);
                    _mm256_storeu_si256(o8.as_mut_ptr().cast(), v);
                }
            },
            |row: &[u32]| {
                // SAFETY: as above for the single row (`stride` words).
                unsafe {
                    let r = row.as_ptr();
                    let mut q = zero;
                    let mut j = 0;
                    while j < full {
                        let v = opz::<XOR>(ldz(xp.add(j)), ldz(r.add(j)));
                        q = _mm512_add_epi64(q, _mm512_popcnt_epi64(v));
                        j += 16;
                    }
                    if j < k {
                        let v = opz::<XOR>(ldz_mask(xp.add(j), mask), ldz_mask(r.add(j), mask));
                        q = _mm512_add_epi64(q, _mm512_popcnt_epi64(v));
                    }
                    _mm512_reduce_add_epi64(q) as u32
                }
            },
        ),
    )
}

/// Rows of exactly `k` = 2 or 8 words stored back to back: 8 or 2 outputs
/// per zmm. Returns the outputs done (a multiple of 8).
///
/// # Safety
/// AVX-512F + VPOPCNTDQ + AVX2; `x.len() == k`, `k` is 2 or 8,
/// `w.len() >= out.len() * k`.
#[target_feature(enable = "avx512f,avx512vpopcntdq,avx2")]
unsafe fn packed512<const XOR: bool>(
    x: &[u32],
    w: &[u32],
    k: usize,
    c: i32,
    out: &mut [i32],
) -> usize {
    let n = out.len();
    let wp = w.as_ptr();
    let mut o = 0;
    if k == 2 {
        let xr = _mm512_set1_epi64((u64::from(x[0]) | (u64::from(x[1]) << 32)) as i64);
        while o + 8 <= n {
            // SAFETY: words 2o .. 2o + 16 <= 2n <= w.len(); outputs o .. o + 8 <= n.
            unsafe {
                let q = _mm512_popcnt_epi64(opz::<XOR>(xr, ldz(wp.add(2 * o))));
                let v = finish8::<XOR>(_mm512_cvtepi64_epi32(q), c);
                _mm256_storeu_si256(out.as_mut_ptr().add(o).cast(), v);
            }
            o += 8;
        }
    } else {
        // SAFETY: x has 8 words.
        let xr = _mm512_broadcast_i64x4(unsafe { _mm256_loadu_si256(x.as_ptr().cast()) });
        // Qword order after the reduction: [o0 o2 | o1 o3 | o4 o6 | o5 o7].
        let idx = _mm256_setr_epi32(0, 2, 1, 3, 4, 6, 5, 7);
        while o + 8 <= n {
            // SAFETY: words 8o .. 8o + 64 <= 8n <= w.len(); outputs o .. o + 8 <= n.
            unsafe {
                let p = wp.add(8 * o);
                let z = |i: usize| _mm512_popcnt_epi64(opz::<XOR>(xr, ldz(p.add(16 * i))));
                let t01 = hadd_pairs(z(0), z(1));
                let t23 = hadd_pairs(z(2), z(3));
                let s = _mm512_cvtepi64_epi32(_mm512_add_epi64(
                    _mm512_shuffle_i64x2::<0b10_00_10_00>(t01, t23),
                    _mm512_shuffle_i64x2::<0b11_01_11_01>(t01, t23),
                ));
                let v = finish8::<XOR>(_mm256_permutevar8x32_epi32(s, idx), c);
                _mm256_storeu_si256(out.as_mut_ptr().add(o).cast(), v);
            }
            o += 8;
        }
    }
    o
}

/// Popcount of a whole row with VPOPCNTQ, 4 zmm per step (also the AVX-512
/// peak loop of the benchmarks).
///
/// # Safety
/// AVX-512F + VPOPCNTDQ are available.
#[target_feature(enable = "avx512f,avx512vpopcntdq")]
unsafe fn popcount512(x: &[u32]) -> u32 {
    let n = x.len();
    let p = x.as_ptr();
    let mut acc = [_mm512_setzero_si512(); 4];
    let mut j = 0;
    while j + 64 <= n {
        for (i, a) in acc.iter_mut().enumerate() {
            // SAFETY: j + 16 i + 16 <= j + 64 <= n.
            let v = unsafe { ldz(p.add(j + 16 * i)) };
            *a = _mm512_add_epi64(*a, _mm512_popcnt_epi64(v));
        }
        j += 64;
    }
    while j + 16 <= n {
        // SAFETY: j + 16 <= n.
        let v = unsafe { ldz(p.add(j)) };
        acc[0] = _mm512_add_epi64(acc[0], _mm512_popcnt_epi64(v));
        j += 16;
    }
    if j < n {
        let m = ((1u32 << (n - j)) - 1) as u16;
        // SAFETY: the mask enables words j .. n only.
        let v = unsafe { ldz_mask(p.add(j), m) };
        acc[1] = _mm512_add_epi64(acc[1], _mm512_popcnt_epi64(v));
    }
    let s = _mm512_add_epi64(
        _mm512_add_epi64(acc[0], acc[1]),
        _mm512_add_epi64(acc[2], acc[3]),
    );
    _mm512_reduce_add_epi64(s) as u32
}
