//! aarch64 NEON path: `vcntq_u8` popcount with pairwise late reduction, and
//! the register-blocked f32 GEMM (`vmulq_f32` then `vaddq_f32`, never FMA).
//!
//! NEON is part of the aarch64 baseline of every target we build for; the
//! choice is made at compile time from `cfg(target_feature = "neon")`, and
//! the [`Kernels`] set is only handed out when it holds.
//!
//! The loops around the inner kernels (output tiles, GEMM blocks,
//! remainders) are the shared ones of [`tiles`] and [`gemm_tiles`]. Every
//! raw-pointer access is bounded by the clamped lengths of [`BinArgs`] /
//! [`Gemm`]; the `// SAFETY:` comments say which.
#![deny(unsafe_op_in_unsafe_fn)]

use core::arch::aarch64::*;

use super::gemm_tiles::{self, Gemm, GemmRaw, GemmTiles, RealGemm};
use super::tiles::{self, op, BinArgs, BinKernels};
use super::{bias_at, scalar, Kernels, Path};

const NEON: Kernels = Kernels {
    gemm_real: gemm_tiles::gemm_real::<Neon>,
    ..tiles::kernels::<Neon>(Path::Neon, gemm_tiles::gemm_f32::<Neon>)
};

fn has_neon() -> bool {
    cfg!(target_feature = "neon")
}

/// The NEON set, if the target has NEON.
pub(super) fn neon_kernels() -> Option<Kernels> {
    has_neon().then_some(NEON)
}

/// The best set for this target (compile time).
#[cfg_attr(feature = "force-scalar", allow(dead_code))]
#[inline]
pub(super) fn best() -> Kernels {
    if has_neon() {
        NEON
    } else {
        scalar::KERNELS
    }
}

// ---------------------------------------------------------------------------
// Binary kernels

/// The NEON kernels (binary and f32): reachable only through `NEON`, handed
/// out when the target has NEON.
enum Neon {}

impl BinKernels for Neon {
    fn popcount(x: &[u32]) -> u32 {
        // SAFETY: reachable only through `NEON`, handed out when the target has NEON.
        unsafe { popcount_neon(x) }
    }

    fn dots<const XOR: bool>(a: BinArgs<'_, '_>, c: i32) {
        // SAFETY: as in `popcount`.
        unsafe { dots::<XOR>(a, c) }
    }
}

/// Full vectors per byte-counter chunk: 31 * 8 <= 255.
const CHUNK_VECS: usize = 31;

/// Load of 4 words as bytes.
///
/// # Safety
/// NEON is available and `p .. p + 4` is readable.
#[inline]
#[target_feature(enable = "neon")]
unsafe fn ld(p: *const u32) -> uint8x16_t {
    // SAFETY: the caller guarantees 4 readable words.
    unsafe { vld1q_u8(p.cast()) }
}

#[inline]
#[target_feature(enable = "neon")]
fn opv<const XOR: bool>(a: uint8x16_t, b: uint8x16_t) -> uint8x16_t {
    if XOR {
        veorq_u8(a, b)
    } else {
        vandq_u8(a, b)
    }
}

#[inline]
#[target_feature(enable = "neon")]
fn finish4<const XOR: bool>(v: uint32x4_t, c: i32) -> int32x4_t {
    let two = vshlq_n_s32::<1>(vreinterpretq_s32_u32(v));
    if XOR {
        vsubq_s32(vdupq_n_s32(c), two)
    } else {
        vsubq_s32(two, vdupq_n_s32(c))
    }
}

/// Byte counters of four outputs (each <= 248) to their totals `[A, B, C, D]`.
#[inline]
#[target_feature(enable = "neon")]
fn merge4(b: [uint8x16_t; 4]) -> uint32x4_t {
    let ab = vpaddq_u16(vpaddlq_u8(b[0]), vpaddlq_u8(b[1]));
    let cd = vpaddq_u16(vpaddlq_u8(b[2]), vpaddlq_u8(b[3]));
    vpaddlq_u16(vpaddq_u16(ab, cd))
}

/// `out[o] = finish(popcount(op(x, w_o)))`; `c` is `nbits` (XOR) or
/// `popcount(x)` (AND). Rows of 2 words go to [`packed2`], the rest (and
/// their last outputs) 4 outputs per tile, each row in full vectors (byte
/// counters reduced every [`CHUNK_VECS`]) and its last `k % 4` words scalar.
#[target_feature(enable = "neon")]
fn dots<const XOR: bool>(mut a: BinArgs<'_, '_>, c: i32) {
    let (x, stride) = (a.x(), a.stride());
    let k = x.len();
    let mut done = 0;
    if k == 2 && stride == 2 {
        // SAFETY: `x` has k == stride == 2 words and `w` `out.len()` rows of
        // them (`BinArgs`).
        done = unsafe { packed2::<XOR>(x, a.w(), c, a.out()) };
    }
    let full = k / 4 * 4;
    let xp = x.as_ptr();
    let tail = |row: &[u32]| -> u32 {
        x[full..]
            .iter()
            .zip(&row[full..k])
            .map(|(&a, &b)| op::<XOR, _>(a, b).count_ones())
            .sum()
    };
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
                let mut tot = vdupq_n_u32(0);
                let mut j = 0;
                while j < full {
                    let end = full.min(j + 4 * CHUNK_VECS);
                    let mut b = [vdupq_n_u8(0); 4];
                    while j < end {
                        // SAFETY: j + 4 <= full <= k <= stride: inside `x` and every row.
                        unsafe {
                            let xv = ld(xp.add(j));
                            for (bi, ri) in b.iter_mut().zip(r) {
                                *bi = vaddq_u8(*bi, vcntq_u8(opv::<XOR>(xv, ld(ri.add(j)))));
                            }
                        }
                        j += 4;
                    }
                    tot = vaddq_u32(tot, merge4(b));
                }
                if full < k {
                    let t = [
                        tail(w4),
                        tail(&w4[stride..]),
                        tail(&w4[2 * stride..]),
                        tail(&w4[3 * stride..]),
                    ];
                    // SAFETY: `t` has 4 words.
                    tot = vaddq_u32(tot, unsafe { vld1q_u32(t.as_ptr()) });
                }
                // SAFETY: `o4` has 4 outputs.
                unsafe { vst1q_s32(o4.as_mut_ptr(), finish4::<XOR>(tot, c)) };
            },
            |row: &[u32]| {
                let row = &row[..k];
                let mut tot = 0u32;
                let mut j = 0;
                while j < full {
                    let end = full.min(j + 4 * CHUNK_VECS);
                    let mut b = vdupq_n_u8(0);
                    while j < end {
                        // SAFETY: j + 4 <= full <= k: inside `x` and `row`.
                        unsafe {
                            b = vaddq_u8(
                                b,
                                vcntq_u8(opv::<XOR>(ld(xp.add(j)), ld(row.as_ptr().add(j)))),
                            );
                        }
                        j += 4;
                    }
                    tot += u32::from(vaddlvq_u8(b));
                }
                tot + tail(row)
            },
        ),
    )
}

/// Stride 2: two outputs per vector, four per step. Returns the outputs done.
///
/// # Safety
/// NEON; `x.len() == 2`, `w.len() >= 2 * out.len()`.
#[target_feature(enable = "neon")]
unsafe fn packed2<const XOR: bool>(x: &[u32], w: &[u32], c: i32, out: &mut [i32]) -> usize {
    let n = out.len();
    let xr = vreinterpretq_u8_u64(vdupq_n_u64(u64::from(x[0]) | (u64::from(x[1]) << 32)));
    let mut o = 0;
    while o + 4 <= n {
        // SAFETY: words 2o .. 2o + 8 <= 2n <= w.len(); outputs o .. o + 4 <= n.
        unsafe {
            let p = w.as_ptr().add(2 * o);
            let c1 = vcntq_u8(opv::<XOR>(xr, ld(p)));
            let c2 = vcntq_u8(opv::<XOR>(xr, ld(p.add(4))));
            let s = vpaddlq_u16(vpaddlq_u8(vpaddq_u8(c1, c2)));
            vst1q_s32(out.as_mut_ptr().add(o), finish4::<XOR>(s, c));
        }
        o += 4;
    }
    o
}

/// Popcount of a whole row (also the peak loop of the benchmarks).
///
/// # Safety
/// NEON is available.
#[target_feature(enable = "neon")]
unsafe fn popcount_neon(x: &[u32]) -> u32 {
    let n = x.len();
    let p = x.as_ptr();
    let mut acc = vdupq_n_u32(0);
    let mut j = 0;
    while j + 8 <= n {
        // 2 x 15 steps of 2 vectors: bytes <= 15 * 16 = 240.
        let end = (n / 8 * 8).min(j + 8 * 15);
        let mut b0 = vdupq_n_u8(0);
        let mut b1 = vdupq_n_u8(0);
        while j < end {
            // SAFETY: j + 8 <= end <= n.
            unsafe {
                b0 = vaddq_u8(b0, vcntq_u8(ld(p.add(j))));
                b1 = vaddq_u8(b1, vcntq_u8(ld(p.add(j + 4))));
            }
            j += 8;
        }
        acc = vpadalq_u16(acc, vaddq_u16(vpaddlq_u8(b0), vpaddlq_u8(b1)));
    }
    let mut total = vaddvq_u32(acc);
    for &v in &x[j..] {
        total += v.count_ones();
    }
    total
}

// ---------------------------------------------------------------------------
// f32 GEMM: lanes across outputs, vmulq then vaddq (no FMA), ascending i.

impl GemmTiles for Neon {
    const LANES: usize = 4;

    #[inline(always)]
    fn tile<const R: usize, const V: usize, const ACC: bool>(
        g: &mut Gemm<'_>,
        r0: usize,
        o0: usize,
    ) {
        if g.holds(r0, R, o0, 4 * V) {
            // SAFETY: reachable only through `NEON`, handed out when the
            // target has NEON; the tile lies inside `g` (just checked).
            unsafe { tile::<R, V, ACC>(&g.raw(), r0, o0) }
        }
    }

    /// Columns `o0 .. n` (< 4): the same sums, one lane at a time.
    #[inline(always)]
    fn tail<const R: usize, const ACC: bool>(g: &mut Gemm<'_>, r0: usize, o0: usize) {
        for r in r0..r0.saturating_add(R) {
            for o in o0..g.n() {
                g.one::<ACC>(r, o);
            }
        }
    }

    fn run(g: &mut Gemm<'_>) {
        // SAFETY: as in `tile`.
        unsafe { gemm_neon(g) }
    }

    fn run_real(a: RealGemm<'_, '_>) {
        // SAFETY: as in `tile`.
        unsafe { gemm_real_neon(a) }
    }
}

/// Register-blocked 4 x 16 (16 q accumulators), 1 x 32 for single rows.
#[target_feature(enable = "neon")]
fn gemm_neon(g: &mut Gemm<'_>) {
    gemm_tiles::gemm::<Neon, 4, false>(g)
}

/// The real GEMM of `NEON`: f16/i8 weights widened in panels of 16
/// outputs ([`gemm_tiles::real`]).
#[target_feature(enable = "neon")]
fn gemm_real_neon(a: RealGemm<'_, '_>) {
    gemm_tiles::real::<Neon, 4>(a)
}

/// Bias lanes `o .. o + 4` (0 where absent).
#[inline]
#[target_feature(enable = "neon")]
fn bias4(bias: Option<&[f32]>, o: usize) -> float32x4_t {
    match bias {
        // SAFETY: o + 4 <= b.len().
        Some(b) if o + 4 <= b.len() => unsafe { vld1q_f32(b.as_ptr().add(o)) },
        _ => {
            let t = [
                bias_at(bias, o),
                bias_at(bias, o + 1),
                bias_at(bias, o + 2),
                bias_at(bias, o + 3),
            ];
            // SAFETY: `t` has 4 floats.
            unsafe { vld1q_f32(t.as_ptr()) }
        }
    }
}

/// The `R x 4V` tile at rows `r0 ..`, columns `o0 ..`, from the bias or
/// (`ACC`) from `out`.
///
/// # Safety
/// NEON; `g` as documented; `r0 + R <= g.rows`, `o0 + 4 V <= g.n`.
#[inline]
#[target_feature(enable = "neon")]
unsafe fn tile<const R: usize, const V: usize, const ACC: bool>(
    g: &GemmRaw<'_>,
    r0: usize,
    o0: usize,
) {
    let mut acc = [[vdupq_n_f32(0.0); V]; R];
    if ACC {
        for (r, a) in acc.iter_mut().enumerate() {
            // SAFETY: output row r0 + r < rows, columns o0 .. o0 + 4V <= n.
            let orow = unsafe { g.out.add((r0 + r) * g.os + o0) };
            for (v, av) in a.iter_mut().enumerate() {
                // SAFETY: as above.
                *av = unsafe { vld1q_f32(orow.add(4 * v)) };
            }
        }
    } else {
        for v in 0..V {
            let b = bias4(g.bias, o0 + 4 * v);
            for a in acc.iter_mut() {
                a[v] = b;
            }
        }
    }
    // SAFETY: row r0 + r < rows of x, column i < k <= xs; weight row i < k,
    // columns o0 .. o0 + 4V <= n; output rows r0 + r < rows.
    unsafe {
        let xp = g.x.add(r0 * g.xs);
        for i in 0..g.k {
            let wr = g.w.add(i * g.n + o0);
            let mut wv = [vdupq_n_f32(0.0); V];
            for (v, wvv) in wv.iter_mut().enumerate() {
                *wvv = vld1q_f32(wr.add(4 * v));
            }
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = vdupq_n_f32(*xp.add(r * g.xs + i));
                for (av, &wvv) in a.iter_mut().zip(&wv) {
                    *av = vaddq_f32(*av, vmulq_f32(xb, wvv));
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let orow = g.out.add((r0 + r) * g.os + o0);
            for (v, &av) in a.iter().enumerate() {
                vst1q_f32(orow.add(4 * v), av);
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Throughput probes for the benchmarks (the "peak" the kernels are rated
// against). Not used by the kernels: the kernels never use FMA.

/// Independent accumulator chains of the probes (covers FMA latency 4..8
/// on two pipes).
const CHAINS: usize = 16;

#[target_feature(enable = "neon")]
fn fma_loop(iters: usize) -> f32 {
    let (a, b) = (vdupq_n_f32(0.999_999_9), vdupq_n_f32(1.0e-7));
    chains(iters, |v| vfmaq_f32(b, v, a))
}

#[target_feature(enable = "neon")]
fn mul_add_loop(iters: usize) -> f32 {
    let (a, b) = (vdupq_n_f32(0.999_999_9), vdupq_n_f32(1.0e-7));
    chains(iters, |v| vaddq_f32(vmulq_f32(v, a), b))
}

/// [`CHAINS`] independent accumulators, `step` applied `iters` times to
/// each; their sum.
#[inline]
#[target_feature(enable = "neon")]
fn chains(iters: usize, step: impl Fn(float32x4_t) -> float32x4_t) -> f32 {
    let mut acc = [vdupq_n_f32(1.0); CHAINS];
    for (i, v) in acc.iter_mut().enumerate() {
        *v = vdupq_n_f32(1.0 + i as f32);
    }
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = step(*v);
        }
    }
    acc.iter().map(|&v| vaddvq_f32(v)).sum()
}

/// `iters` rounds of 16 q-register FMAs: `(flops, checksum)`.
pub(super) fn peak_fma(iters: usize) -> Option<(u64, f32)> {
    if !has_neon() {
        return None;
    }
    // SAFETY: the target has NEON (compile time).
    let s = unsafe { fma_loop(iters) };
    Some((iters as u64 * (CHAINS * 4 * 2) as u64, s))
}

/// `iters` rounds of 16 q-register multiply-then-add pairs.
pub(super) fn peak_mul_add(iters: usize) -> Option<(u64, f32)> {
    if !has_neon() {
        return None;
    }
    // SAFETY: the target has NEON (compile time).
    let s = unsafe { mul_add_loop(iters) };
    Some((iters as u64 * (CHAINS * 4 * 2) as u64, s))
}
