//! x86_64 paths: POPCNT (the scalar kernels compiled with the `popcnt`
//! feature) and AVX2 (nibble-table `vpshufb` popcount, register-blocked f32).
//!
//! Availability: with `std`, `is_x86_feature_detected!` once (cached by
//! [`best`]); without `std`, `cfg(target_feature)` at compile time. The
//! [`Kernels`] sets of this module are only handed out after that check, so
//! their safe entry points may call the `#[target_feature]` code.
//!
//! The loops around the inner kernels (output tiles, GEMM blocks,
//! remainders) are the shared ones of [`tiles`] and [`gemm_tiles`]. Every
//! raw-pointer access is bounded by the clamped lengths of [`BinArgs`] /
//! [`Gemm`]; the `// SAFETY:` comments say which.
#![deny(unsafe_op_in_unsafe_fn)]

use core::arch::x86_64::*;

use super::gemm_tiles::{self, Gemm, GemmRaw, GemmTiles, RealGemm};
use super::scalar::{self, Scalar};
use super::tiles::{self, BinArgs, BinKernels};
use super::{bias_at, Kernels, Path};

#[cfg(feature = "avx512")]
mod avx512;

/// The AVX-512 VPOPCNTDQ set, if built with the `avx512` feature and the
/// CPU has AVX-512F, VPOPCNTDQ and AVX2.
pub(super) fn avx512_kernels() -> Option<Kernels> {
    #[cfg(feature = "avx512")]
    {
        avx512::has_avx512().then_some(avx512::AVX512)
    }
    #[cfg(not(feature = "avx512"))]
    {
        None
    }
}

#[cfg(feature = "std")]
#[cfg_attr(feature = "force-scalar", allow(dead_code))]
fn has_avx512() -> bool {
    #[cfg(feature = "avx512")]
    {
        avx512::has_avx512()
    }
    #[cfg(not(feature = "avx512"))]
    {
        false
    }
}

// ---------------------------------------------------------------------------
// Detection and dispatch

fn has_popcnt() -> bool {
    #[cfg(feature = "std")]
    {
        std::arch::is_x86_feature_detected!("popcnt")
    }
    #[cfg(not(feature = "std"))]
    {
        cfg!(target_feature = "popcnt")
    }
}

fn has_avx2() -> bool {
    #[cfg(feature = "std")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(feature = "std"))]
    {
        cfg!(target_feature = "avx2")
    }
}

const POPCNT: Kernels = tiles::kernels::<Popcnt>(Path::Popcnt, scalar::gemm_f32);

const AVX2: Kernels = Kernels {
    gemm_real: gemm_tiles::gemm_real::<Avx2>,
    ..tiles::kernels::<Avx2>(Path::Avx2, gemm_tiles::gemm_f32::<Avx2>)
};

/// The POPCNT set, if the CPU has POPCNT.
pub(super) fn popcnt_kernels() -> Option<Kernels> {
    has_popcnt().then_some(POPCNT)
}

/// The AVX2 set, if the CPU has AVX2 (and so AVX).
pub(super) fn avx2_kernels() -> Option<Kernels> {
    has_avx2().then_some(AVX2)
}

/// The best set for this CPU. With `std` the detection runs once and the
/// choice is cached.
#[cfg_attr(feature = "force-scalar", allow(dead_code))]
#[inline]
pub(super) fn best() -> Kernels {
    #[cfg(feature = "std")]
    {
        use core::sync::atomic::{AtomicU8, Ordering};
        static CHOICE: AtomicU8 = AtomicU8::new(0);
        let mut c = CHOICE.load(Ordering::Relaxed);
        if c == 0 {
            c = if has_avx512() {
                4
            } else if has_avx2() {
                3
            } else if has_popcnt() {
                2
            } else {
                1
            };
            CHOICE.store(c, Ordering::Relaxed);
        }
        match c {
            #[cfg(feature = "avx512")]
            4 => avx512::AVX512,
            3 => AVX2,
            2 => POPCNT,
            _ => scalar::KERNELS,
        }
    }
    #[cfg(not(feature = "std"))]
    {
        #[cfg(feature = "avx512")]
        if avx512::has_avx512() {
            return avx512::AVX512;
        }
        if cfg!(target_feature = "avx2") {
            AVX2
        } else if cfg!(target_feature = "popcnt") {
            POPCNT
        } else {
            scalar::KERNELS
        }
    }
}

// ---------------------------------------------------------------------------
// POPCNT: the portable code, compiled so `count_ones` is one instruction.

/// The POPCNT kernels: reachable only through `POPCNT`, handed out after
/// `has_popcnt()`.
enum Popcnt {}

impl BinKernels for Popcnt {
    fn popcount(x: &[u32]) -> u32 {
        // SAFETY: reachable only through `POPCNT`, handed out after `has_popcnt()`.
        unsafe { popcnt_popcount(x) }
    }

    fn dots<const XOR: bool>(a: BinArgs<'_, '_>, c: i32) {
        // SAFETY: as in `popcount`.
        unsafe { popcnt_dots::<XOR>(a, c) }
    }
}

#[target_feature(enable = "popcnt")]
fn popcnt_popcount(x: &[u32]) -> u32 {
    Scalar::popcount(x)
}

#[target_feature(enable = "popcnt")]
fn popcnt_dots<const XOR: bool>(a: BinArgs<'_, '_>, c: i32) {
    Scalar::dots::<XOR>(a, c)
}

// ---------------------------------------------------------------------------
// AVX2 binary kernels

/// The AVX2 kernels (binary and f32): reachable only through `AVX2` (and the
/// f32 GEMM through `AVX512`), handed out after `has_avx2()`.
enum Avx2 {}

impl BinKernels for Avx2 {
    fn popcount(x: &[u32]) -> u32 {
        // SAFETY: reachable only through `AVX2`, handed out after `has_avx2()`.
        unsafe { popcount_avx2(x) }
    }

    fn dots<const XOR: bool>(a: BinArgs<'_, '_>, c: i32) {
        // SAFETY: as in `popcount`.
        unsafe { dots::<XOR>(a, c) }
    }
}

/// Full vectors per byte-counter chunk: 31 * 8 <= 255.
const CHUNK_VECS: usize = 31;

/// Per-byte popcounts (each <= 8) by two 16-entry nibble lookups.
#[inline]
#[target_feature(enable = "avx2")]
fn pc_bytes(v: __m256i) -> __m256i {
    let lut = _mm256_setr_epi8(
        0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, //
        0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4,
    );
    let m = _mm256_set1_epi8(0x0f);
    let lo = _mm256_and_si256(v, m);
    let hi = _mm256_and_si256(_mm256_srli_epi16::<4>(v), m);
    _mm256_add_epi8(_mm256_shuffle_epi8(lut, lo), _mm256_shuffle_epi8(lut, hi))
}

#[inline]
#[target_feature(enable = "avx2")]
fn opv<const XOR: bool>(a: __m256i, b: __m256i) -> __m256i {
    if XOR {
        _mm256_xor_si256(a, b)
    } else {
        _mm256_and_si256(a, b)
    }
}

/// Unaligned load of 8 words.
///
/// # Safety
/// AVX2 is available and `p .. p + 8` is readable.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn ld(p: *const u32) -> __m256i {
    // SAFETY: the caller guarantees 8 readable words.
    unsafe { _mm256_loadu_si256(p.cast()) }
}

/// Masked load: lanes off in `m` read nothing and are 0.
///
/// # Safety
/// AVX2 is available and every word enabled in `m` is readable.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn ld_mask(p: *const u32, m: __m256i) -> __m256i {
    // SAFETY: `vpmaskmovd` does not touch (or fault on) disabled lanes.
    unsafe { _mm256_maskload_epi32(p.cast(), m) }
}

/// Lanes `0 .. t` on.
#[inline]
#[target_feature(enable = "avx2")]
fn tail_mask(t: usize) -> __m256i {
    _mm256_cmpgt_epi32(
        _mm256_set1_epi32(t as i32),
        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
    )
}

/// Four qword-lane count vectors to the four totals `[A, B, C, D]`.
#[inline]
#[target_feature(enable = "avx2")]
fn merge4(q: [__m256i; 4]) -> __m128i {
    let ab = _mm256_or_si256(q[0], _mm256_slli_epi64::<32>(q[1]));
    let cd = _mm256_or_si256(q[2], _mm256_slli_epi64::<32>(q[3]));
    let s = _mm256_add_epi32(_mm256_unpacklo_epi64(ab, cd), _mm256_unpackhi_epi64(ab, cd));
    _mm_add_epi32(_mm256_castsi256_si128(s), _mm256_extracti128_si256::<1>(s))
}

#[inline]
#[target_feature(enable = "avx2")]
fn hsum64(q: __m256i) -> u32 {
    let s = _mm_add_epi64(_mm256_castsi256_si128(q), _mm256_extracti128_si256::<1>(q));
    (_mm_cvtsi128_si64(s) as u64).wrapping_add(_mm_extract_epi64::<1>(s) as u64) as u32
}

#[inline]
#[target_feature(enable = "avx2")]
fn finish4<const XOR: bool>(v: __m128i, c: i32) -> __m128i {
    let two = _mm_slli_epi32::<1>(v);
    if XOR {
        _mm_sub_epi32(_mm_set1_epi32(c), two)
    } else {
        _mm_sub_epi32(two, _mm_set1_epi32(c))
    }
}

#[inline]
#[target_feature(enable = "avx2")]
fn finish8<const XOR: bool>(v: __m256i, c: i32) -> __m256i {
    let two = _mm256_slli_epi32::<1>(v);
    if XOR {
        _mm256_sub_epi32(_mm256_set1_epi32(c), two)
    } else {
        _mm256_sub_epi32(two, _mm256_set1_epi32(c))
    }
}

/// `out[o] = finish(popcount(op(x, w_o)))`; `c` is `nbits` (XOR) or
/// `popcount(x)` (AND). Rows of 1, 2, 4 and 8 words go to the packed
/// kernels, the rest (and their last outputs) 4 outputs per tile, each row
/// in full vectors (byte counters, `vpsadbw` every [`CHUNK_VECS`]) and a
/// masked tail vector.
#[target_feature(enable = "avx2")]
fn dots<const XOR: bool>(mut a: BinArgs<'_, '_>, c: i32) {
    let (x, stride) = (a.x(), a.stride());
    let k = x.len();
    let mut done = 0;
    if k == stride {
        // SAFETY: `x` has k == stride words and `w` `out.len()` rows of them
        // (`BinArgs`).
        done = unsafe {
            match k {
                1 => packed1::<XOR>(x, a.w(), c, a.out()),
                2 => packed2::<XOR>(x, a.w(), c, a.out()),
                4 => packed4::<XOR>(x, a.w(), c, a.out()),
                _ => 0,
            }
        };
    }
    if k == 8 {
        // SAFETY: `x` has k == 8 <= stride words, `w` `out.len()` rows of
        // `stride` (`BinArgs`).
        done = unsafe { one_vector::<XOR>(x, a.w(), stride, c, a.out()) };
    }
    let full = k / 8 * 8;
    let mask = tail_mask(k - full);
    let zero = _mm256_setzero_si256();
    let xp = x.as_ptr();
    tiles::dots::<XOR, 4>(
        a,
        c,
        done,
        (
            |w4: &[u32], o4: &mut [i32; 4]| {
                // SAFETY: `w4` holds 4 rows of `stride` words (`tiles::dots`).
                let r = unsafe {
                    let r0 = w4.as_ptr();
                    [r0, r0.add(stride), r0.add(2 * stride), r0.add(3 * stride)]
                };
                let mut q = [zero; 4];
                let mut j = 0;
                while j < full {
                    let end = full.min(j + 8 * CHUNK_VECS);
                    let mut b = [zero; 4];
                    while j < end {
                        // SAFETY: j + 8 <= full <= k <= stride: inside `x` and every row.
                        unsafe {
                            let xv = ld(xp.add(j));
                            for (bi, ri) in b.iter_mut().zip(r) {
                                *bi = _mm256_add_epi8(*bi, pc_bytes(opv::<XOR>(xv, ld(ri.add(j)))));
                            }
                        }
                        j += 8;
                    }
                    for (qi, bi) in q.iter_mut().zip(b) {
                        *qi = _mm256_add_epi64(*qi, _mm256_sad_epu8(bi, zero));
                    }
                }
                if j < k {
                    // SAFETY: the mask enables words j .. k only, inside `x` and the rows.
                    unsafe {
                        let xv = ld_mask(xp.add(j), mask);
                        for (qi, ri) in q.iter_mut().zip(r) {
                            let v = opv::<XOR>(xv, ld_mask(ri.add(j), mask));
                            *qi = _mm256_add_epi64(*qi, pc_qwords(v));
                        }
                    }
                }
                let v = finish4::<XOR>(merge4(q), c);
                // SAFETY: `o4` has 4 outputs.
                unsafe { _mm_storeu_si128(o4.as_mut_ptr().cast(), v) };
            },
            |row: &[u32]| {
                let ri = row.as_ptr();
                let mut q = zero;
                let mut j = 0;
                while j < full {
                    let end = full.min(j + 8 * CHUNK_VECS);
                    let mut b = zero;
                    while j < end {
                        // SAFETY: j + 8 <= full <= k <= stride = row.len().
                        unsafe {
                            let v = opv::<XOR>(ld(xp.add(j)), ld(ri.add(j)));
                            b = _mm256_add_epi8(b, pc_bytes(v));
                        }
                        j += 8;
                    }
                    q = _mm256_add_epi64(q, _mm256_sad_epu8(b, zero));
                }
                if j < k {
                    // SAFETY: the mask enables words j .. k only.
                    unsafe {
                        let v = opv::<XOR>(ld_mask(xp.add(j), mask), ld_mask(ri.add(j), mask));
                        q = _mm256_add_epi64(q, pc_qwords(v));
                    }
                }
                hsum64(q)
            },
        ),
    )
}

/// `vpsadbw(lut_pos[lo], lut_neg[hi])` = per-qword `popcount(v)`: the
/// lookups give `4 + pc(lo)` and `4 - pc(hi)`, so `|a - b| = pc(lo) + pc(hi)`
/// and the byte add before the `vpsadbw` is saved.
#[inline]
#[target_feature(enable = "avx2")]
fn pc_qwords(v: __m256i) -> __m256i {
    let pos = _mm256_setr_epi8(
        4, 5, 5, 6, 5, 6, 6, 7, 5, 6, 6, 7, 6, 7, 7, 8, //
        4, 5, 5, 6, 5, 6, 6, 7, 5, 6, 6, 7, 6, 7, 7, 8,
    );
    let neg = _mm256_setr_epi8(
        4, 3, 3, 2, 3, 2, 2, 1, 3, 2, 2, 1, 2, 1, 1, 0, //
        4, 3, 3, 2, 3, 2, 2, 1, 3, 2, 2, 1, 2, 1, 1, 0,
    );
    let m = _mm256_set1_epi8(0x0f);
    let lo = _mm256_and_si256(v, m);
    let hi = _mm256_and_si256(_mm256_srli_epi16::<4>(v), m);
    _mm256_sad_epu8(_mm256_shuffle_epi8(pos, lo), _mm256_shuffle_epi8(neg, hi))
}

/// Eight qword-lane count vectors to the eight totals.
#[inline]
#[target_feature(enable = "avx2")]
fn merge8(q: [__m256i; 8]) -> __m256i {
    let pair = |a: __m256i, b: __m256i| _mm256_or_si256(a, _mm256_slli_epi64::<32>(b));
    let (ab, cd) = (pair(q[0], q[1]), pair(q[2], q[3]));
    let s1 = _mm256_add_epi32(_mm256_unpacklo_epi64(ab, cd), _mm256_unpackhi_epi64(ab, cd));
    let (ef, gh) = (pair(q[4], q[5]), pair(q[6], q[7]));
    let s2 = _mm256_add_epi32(_mm256_unpacklo_epi64(ef, gh), _mm256_unpackhi_epi64(ef, gh));
    _mm256_add_epi32(
        _mm256_permute2x128_si256::<0x20>(s1, s2),
        _mm256_permute2x128_si256::<0x31>(s1, s2),
    )
}

/// Rows of exactly one vector (k == 8, BPT's 256-bit rows): eight outputs
/// per tile, each `popcount` one [`pc_qwords`]. Returns the outputs done.
///
/// # Safety
/// AVX2; `x.len() == 8 <= stride`, `w.len() >= out.len() * stride`.
#[target_feature(enable = "avx2")]
unsafe fn one_vector<const XOR: bool>(
    x: &[u32],
    w: &[u32],
    stride: usize,
    c: i32,
    out: &mut [i32],
) -> usize {
    let n = out.len();
    // SAFETY: x has 8 words.
    let xv = unsafe { ld(x.as_ptr()) };
    let mut o = 0;
    while o + 8 <= n {
        // SAFETY: rows o .. o + 8 lie inside `w` ((o + 7) * stride + 8 <=
        // n * stride <= w.len()), 8 words read from each; outputs o .. o + 8 <= n.
        unsafe {
            let r0 = w.as_ptr().add(o * stride);
            let mut q = [_mm256_setzero_si256(); 8];
            for (i, qi) in q.iter_mut().enumerate() {
                *qi = pc_qwords(opv::<XOR>(xv, ld(r0.add(i * stride))));
            }
            let v = finish8::<XOR>(merge8(q), c);
            _mm256_storeu_si256(out.as_mut_ptr().add(o).cast(), v);
        }
        o += 8;
    }
    o
}

/// Stride 1: eight outputs per vector. Returns the outputs done (a multiple
/// of 8); the caller finishes the rest.
///
/// # Safety
/// AVX2; `x.len() == 1`, `w.len() >= out.len()`.
#[target_feature(enable = "avx2")]
unsafe fn packed1<const XOR: bool>(x: &[u32], w: &[u32], c: i32, out: &mut [i32]) -> usize {
    let n = out.len();
    let xr = _mm256_set1_epi32(x[0] as i32);
    let ones8 = _mm256_set1_epi8(1);
    let ones16 = _mm256_set1_epi16(1);
    let mut o = 0;
    while o + 8 <= n {
        // SAFETY: words o .. o + 8 <= n <= w.len(); outputs o .. o + 8 <= n.
        unsafe {
            let b = pc_bytes(opv::<XOR>(xr, ld(w.as_ptr().add(o))));
            let d = _mm256_madd_epi16(_mm256_maddubs_epi16(b, ones8), ones16);
            _mm256_storeu_si256(out.as_mut_ptr().add(o).cast(), finish8::<XOR>(d, c));
        }
        o += 8;
    }
    o
}

/// Stride 2: four outputs per vector, `vpsadbw` gives each one's count.
///
/// # Safety
/// AVX2; `x.len() == 2`, `w.len() >= 2 * out.len()`.
#[target_feature(enable = "avx2")]
unsafe fn packed2<const XOR: bool>(x: &[u32], w: &[u32], c: i32, out: &mut [i32]) -> usize {
    let n = out.len();
    let xr = _mm256_set1_epi64x((u64::from(x[0]) | (u64::from(x[1]) << 32)) as i64);
    let idx = _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7);
    let mut o = 0;
    while o + 8 <= n {
        // SAFETY: words 2o .. 2o + 16 <= 2n <= w.len(); outputs o .. o + 8 <= n.
        unsafe {
            let p = w.as_ptr().add(2 * o);
            let a = pc_qwords(opv::<XOR>(xr, ld(p)));
            let b = pc_qwords(opv::<XOR>(xr, ld(p.add(8))));
            let t = _mm256_or_si256(a, _mm256_slli_epi64::<32>(b));
            let v = _mm256_permutevar8x32_epi32(t, idx);
            _mm256_storeu_si256(out.as_mut_ptr().add(o).cast(), finish8::<XOR>(v, c));
        }
        o += 8;
    }
    o
}

/// Stride 4: two outputs per vector.
///
/// # Safety
/// AVX2; `x.len() == 4`, `w.len() >= 4 * out.len()`.
#[target_feature(enable = "avx2")]
unsafe fn packed4<const XOR: bool>(x: &[u32], w: &[u32], c: i32, out: &mut [i32]) -> usize {
    let n = out.len();
    // SAFETY: x has 4 words.
    let xr = _mm256_broadcastsi128_si256(unsafe { _mm_loadu_si128(x.as_ptr().cast()) });
    let idx = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    let mut o = 0;
    while o + 8 <= n {
        // SAFETY: words 4o .. 4o + 32 <= 4n <= w.len(); outputs o .. o + 8 <= n.
        unsafe {
            let p = w.as_ptr().add(4 * o);
            let s0 = pc_qwords(opv::<XOR>(xr, ld(p)));
            let s1 = pc_qwords(opv::<XOR>(xr, ld(p.add(8))));
            let s2 = pc_qwords(opv::<XOR>(xr, ld(p.add(16))));
            let s3 = pc_qwords(opv::<XOR>(xr, ld(p.add(24))));
            let t01 = _mm256_or_si256(s0, _mm256_slli_epi64::<32>(s1));
            let t23 = _mm256_or_si256(s2, _mm256_slli_epi64::<32>(s3));
            let s = _mm256_add_epi32(
                _mm256_unpacklo_epi64(t01, t23),
                _mm256_unpackhi_epi64(t01, t23),
            );
            let v = _mm256_permutevar8x32_epi32(s, idx);
            _mm256_storeu_si256(out.as_mut_ptr().add(o).cast(), finish8::<XOR>(v, c));
        }
        o += 8;
    }
    o
}

/// Popcount of a whole row, 4 vectors per step (also the peak loop of the
/// benchmarks).
///
/// # Safety
/// AVX2 is available.
#[target_feature(enable = "avx2")]
unsafe fn popcount_avx2(x: &[u32]) -> u32 {
    let n = x.len();
    let p = x.as_ptr();
    let zero = _mm256_setzero_si256();
    let mut acc = zero;
    let mut j = 0;
    while j + 32 <= n {
        // 7 steps of 4 vectors: bytes <= 7 * 32 = 224.
        let end = (n / 32 * 32).min(j + 7 * 32);
        let mut b = zero;
        while j < end {
            // SAFETY: j + 32 <= end <= n.
            unsafe {
                let a = _mm256_add_epi8(pc_bytes(ld(p.add(j))), pc_bytes(ld(p.add(j + 8))));
                let c = _mm256_add_epi8(pc_bytes(ld(p.add(j + 16))), pc_bytes(ld(p.add(j + 24))));
                b = _mm256_add_epi8(b, _mm256_add_epi8(a, c));
            }
            j += 32;
        }
        acc = _mm256_add_epi64(acc, _mm256_sad_epu8(b, zero));
    }
    while j + 8 <= n {
        // SAFETY: j + 8 <= n.
        let v = unsafe { ld(p.add(j)) };
        acc = _mm256_add_epi64(acc, pc_qwords(v));
        j += 8;
    }
    let mut total = hsum64(acc);
    for &v in &x[j..] {
        total += v.count_ones();
    }
    total
}

// ---------------------------------------------------------------------------
// AVX2 f32 GEMM: lanes across outputs, mul then add (no FMA), ascending i.

impl GemmTiles for Avx2 {
    const LANES: usize = 8;

    #[inline(always)]
    fn tile<const R: usize, const V: usize, const ACC: bool>(
        g: &mut Gemm<'_>,
        r0: usize,
        o0: usize,
    ) {
        if g.holds(r0, R, o0, 8 * V) {
            // SAFETY: reachable only through `AVX2` / `AVX512`, handed out
            // after `has_avx2()`; the tile lies inside `g` (just checked).
            unsafe { tile::<R, V, ACC>(&g.raw(), r0, o0) }
        }
    }

    #[inline(always)]
    fn tail<const R: usize, const ACC: bool>(g: &mut Gemm<'_>, r0: usize, o0: usize) {
        let t = g.n().wrapping_sub(o0);
        if t < 8 && g.holds(r0, R, o0, t) {
            // SAFETY: as in `tile`, with t < 8 columns.
            unsafe { tile_tail::<R, ACC>(&g.raw(), r0, o0, t) }
        }
    }

    fn run(g: &mut Gemm<'_>) {
        // SAFETY: as in `tile`.
        unsafe { gemm_avx2(g) }
    }

    fn run_real(a: RealGemm<'_, '_>) {
        // SAFETY: as in `tile`.
        unsafe { gemm_real_avx2(a) }
    }
}

/// Register-blocked 4 x 16 (8 ymm accumulators), 1 x 64 for single rows,
/// masked tail columns.
#[target_feature(enable = "avx2")]
fn gemm_avx2(g: &mut Gemm<'_>) {
    gemm_tiles::gemm::<Avx2, 2, false>(g)
}

/// The real GEMM of `AVX2` (and `AVX512`): f16/i8 weights widened in panels of 16
/// outputs ([`gemm_tiles::real`]).
#[target_feature(enable = "avx2")]
fn gemm_real_avx2(a: RealGemm<'_, '_>) {
    gemm_tiles::real::<Avx2, 2>(a)
}

/// Bias lanes `o .. o + 8` (0 where absent).
#[inline]
#[target_feature(enable = "avx2")]
fn bias8(bias: Option<&[f32]>, o: usize) -> __m256 {
    match bias {
        // SAFETY: o + 8 <= b.len().
        Some(b) if o + 8 <= b.len() => unsafe { _mm256_loadu_ps(b.as_ptr().add(o)) },
        _ => {
            let mut t = [0f32; 8];
            for (l, v) in t.iter_mut().enumerate() {
                *v = bias_at(bias, o + l);
            }
            // SAFETY: `t` has 8 floats.
            unsafe { _mm256_loadu_ps(t.as_ptr()) }
        }
    }
}

/// The `R x 8V` tile at rows `r0 ..`, columns `o0 ..`, from the bias or
/// (`ACC`) from `out`.
///
/// # Safety
/// AVX2; `g` as documented; `r0 + R <= g.rows`, `o0 + 8 V <= g.n`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn tile<const R: usize, const V: usize, const ACC: bool>(
    g: &GemmRaw<'_>,
    r0: usize,
    o0: usize,
) {
    let mut acc = [[_mm256_setzero_ps(); V]; R];
    if ACC {
        for (r, a) in acc.iter_mut().enumerate() {
            // SAFETY: output row r0 + r < rows, columns o0 .. o0 + 8V <= n.
            let orow = unsafe { g.out.add((r0 + r) * g.os + o0) };
            for (v, av) in a.iter_mut().enumerate() {
                // SAFETY: as above.
                *av = unsafe { _mm256_loadu_ps(orow.add(8 * v)) };
            }
        }
    } else {
        for v in 0..V {
            let b = bias8(g.bias, o0 + 8 * v);
            for a in acc.iter_mut() {
                a[v] = b;
            }
        }
    }
    // SAFETY: row r0 + r < rows of x, column i < k <= xs; weight row i < k,
    // columns o0 .. o0 + 8V <= n; output rows r0 + r < rows.
    unsafe {
        let xp = g.x.add(r0 * g.xs);
        for i in 0..g.k {
            let wr = g.w.add(i * g.n + o0);
            let mut wv = [_mm256_setzero_ps(); V];
            for (v, wvv) in wv.iter_mut().enumerate() {
                *wvv = _mm256_loadu_ps(wr.add(8 * v));
            }
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = _mm256_set1_ps(*xp.add(r * g.xs + i));
                for (av, &wvv) in a.iter_mut().zip(&wv) {
                    *av = _mm256_add_ps(*av, _mm256_mul_ps(xb, wvv));
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let orow = g.out.add((r0 + r) * g.os + o0);
            for (v, &av) in a.iter().enumerate() {
                _mm256_storeu_ps(orow.add(8 * v), av);
            }
        }
    }
}

/// The `R x t` tile (t < 8 columns) at rows `r0 ..`, columns `o0 .. o0 + t`,
/// from the bias or (`ACC`) from `out`.
///
/// # Safety
/// AVX2; `g` as documented; `r0 + R <= g.rows`, `o0 + t == g.n`, `t < 8`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn tile_tail<const R: usize, const ACC: bool>(
    g: &GemmRaw<'_>,
    r0: usize,
    o0: usize,
    t: usize,
) {
    let m = tail_mask(t);
    let mut acc = [_mm256_setzero_ps(); R];
    if ACC {
        for (r, a) in acc.iter_mut().enumerate() {
            // SAFETY: output row r0 + r < rows, columns o0 .. o0 + t (the
            // mask disables the rest: masked lanes are not accessed).
            *a = unsafe { _mm256_maskload_ps(g.out.add((r0 + r) * g.os + o0), m) };
        }
    } else {
        acc = [bias8(g.bias, o0); R];
    }
    // SAFETY: as in `tile`, with the weight and output columns o0 .. o0 + t
    // (the mask disables the rest: masked lanes are not accessed).
    unsafe {
        let xp = g.x.add(r0 * g.xs);
        for i in 0..g.k {
            let wv = _mm256_maskload_ps(g.w.add(i * g.n + o0), m);
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = _mm256_set1_ps(*xp.add(r * g.xs + i));
                *a = _mm256_add_ps(*a, _mm256_mul_ps(xb, wv));
            }
        }
        for (r, &a) in acc.iter().enumerate() {
            _mm256_maskstore_ps(g.out.add((r0 + r) * g.os + o0), m, a);
        }
    }
}

// ---------------------------------------------------------------------------
// Throughput probes for the benchmarks (the "peak" the kernels are rated
// against). Not used by the kernels: the kernels never use FMA.

fn has_fma() -> bool {
    #[cfg(feature = "std")]
    {
        std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(feature = "std"))]
    {
        cfg!(target_feature = "fma")
    }
}

/// Independent accumulator chains of the probes (FMA latency 4 x 2 ports
/// needs 8; 12 leave margin and fit the 16 ymm registers).
const CHAINS: usize = 12;

#[target_feature(enable = "avx2,fma")]
fn fma_loop(iters: usize) -> f32 {
    let (a, b) = (_mm256_set1_ps(0.999_999_9), _mm256_set1_ps(1.0e-7));
    chains(iters, |v| _mm256_fmadd_ps(v, a, b))
}

#[target_feature(enable = "avx2")]
fn mul_add_loop(iters: usize) -> f32 {
    let (a, b) = (_mm256_set1_ps(0.999_999_9), _mm256_set1_ps(1.0e-7));
    chains(iters, |v| _mm256_add_ps(_mm256_mul_ps(v, a), b))
}

/// [`CHAINS`] independent accumulators, `step` applied `iters` times to
/// each; their sum.
#[inline]
#[target_feature(enable = "avx2")]
fn chains(iters: usize, step: impl Fn(__m256) -> __m256) -> f32 {
    let mut acc = [_mm256_set1_ps(1.0); CHAINS];
    for (i, v) in acc.iter_mut().enumerate() {
        *v = _mm256_set1_ps(1.0 + i as f32);
    }
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = step(*v);
        }
    }
    hsum_ps(acc)
}

#[inline]
#[target_feature(enable = "avx2")]
fn hsum_ps(acc: [__m256; CHAINS]) -> f32 {
    let mut s = _mm256_setzero_ps();
    for v in acc {
        s = _mm256_add_ps(s, v);
    }
    let h = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps::<1>(s));
    let h = _mm_add_ps(h, _mm_movehl_ps(h, h));
    _mm_cvtss_f32(_mm_add_ss(h, _mm_shuffle_ps::<1>(h, h)))
}

/// `iters` rounds of 12 ymm FMAs: `(flops, checksum)`, `None` without FMA.
pub(super) fn peak_fma(iters: usize) -> Option<(u64, f32)> {
    if !(has_avx2() && has_fma()) {
        return None;
    }
    // SAFETY: AVX2 and FMA were detected just above.
    let s = unsafe { fma_loop(iters) };
    Some((iters as u64 * (CHAINS * 8 * 2) as u64, s))
}

/// `iters` rounds of 12 ymm multiply-then-add pairs: `(flops, checksum)`.
pub(super) fn peak_mul_add(iters: usize) -> Option<(u64, f32)> {
    if !has_avx2() {
        return None;
    }
    // SAFETY: AVX2 was detected just above.
    let s = unsafe { mul_add_loop(iters) };
    Some((iters as u64 * (CHAINS * 8 * 2) as u64, s))
}
