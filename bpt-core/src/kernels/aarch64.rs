//! aarch64 NEON path: `vcntq_u8` popcount with pairwise late reduction, and
//! the register-blocked f32 GEMM (`vmulq_f32` then `vaddq_f32`, never FMA).
//!
//! NEON is part of the aarch64 baseline of every target we build for; the
//! choice is made at compile time from `cfg(target_feature = "neon")`, and
//! the [`Kernels`] set is only handed out when it holds.
//!
//! Every raw-pointer access is bounded by the normalised lengths of
//! [`bin_args`] / [`GemmShape`]; the `// SAFETY:` comments say which.
#![deny(unsafe_op_in_unsafe_fn)]

use core::arch::aarch64::*;

use super::{bias_at, bias_rows, bin_args, scalar, GemmShape, Kernels, Path};

const NEON: Kernels = Kernels {
    path: Path::Neon,
    xor_dots: neon_xor_dots,
    and_dots: neon_and_dots,
    popcount: neon_popcount,
    gemm_f32: neon_gemm_f32,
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

fn neon_xor_dots(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    let (x, w, out) = bin_args(x, w, stride, out);
    // SAFETY: reachable only through `NEON`, handed out when the target has
    // NEON; the lengths are those of `bin_args`.
    unsafe { dots::<true>(x, w, stride, nbits as i32, out) }
}

fn neon_and_dots(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    let (x, w, out) = bin_args(x, w, stride, out);
    // SAFETY: as in `neon_xor_dots`.
    unsafe {
        let px = popcount_neon(x) as i32;
        dots::<false>(x, w, stride, px, out)
    }
}

fn neon_popcount(x: &[u32]) -> u32 {
    // SAFETY: reachable only through `NEON`, handed out when the target has NEON.
    unsafe { popcount_neon(x) }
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

#[inline(always)]
fn op<const XOR: bool>(a: u32, b: u32) -> u32 {
    if XOR {
        a ^ b
    } else {
        a & b
    }
}

#[inline(always)]
fn finish1<const XOR: bool>(pc: u32, c: i32) -> i32 {
    let two = (pc as i32).wrapping_mul(2);
    if XOR {
        c.wrapping_sub(two)
    } else {
        two.wrapping_sub(c)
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
/// `popcount(x)` (AND).
///
/// # Safety
/// NEON is available; `x.len() <= stride`, `w.len() >= out.len() * stride`
/// (as returned by [`bin_args`]).
#[target_feature(enable = "neon")]
unsafe fn dots<const XOR: bool>(x: &[u32], w: &[u32], stride: usize, c: i32, out: &mut [i32]) {
    let k = x.len();
    let n = out.len();
    if k == 0 {
        out.fill(finish1::<XOR>(0, c));
        return;
    }
    let mut o = 0;
    if k == 2 && stride == 2 {
        // SAFETY: forwarded contract, with k == stride == 2.
        o = unsafe { packed2::<XOR>(x, w, c, out) };
    }
    let full = k / 4 * 4;
    let xp = x.as_ptr();
    let tail = |row: &[u32]| -> u32 {
        x[full..]
            .iter()
            .zip(&row[full..k])
            .map(|(&a, &b)| op::<XOR>(a, b).count_ones())
            .sum()
    };
    while o + 4 <= n {
        // SAFETY: rows o .. o + 4 start inside `w` ((o + 3) * stride <
        // n * stride <= w.len()).
        let r = unsafe {
            let r0 = w.as_ptr().add(o * stride);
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
            let rows = &w[o * stride..(o + 4) * stride];
            let t = [
                tail(rows),
                tail(&rows[stride..]),
                tail(&rows[2 * stride..]),
                tail(&rows[3 * stride..]),
            ];
            // SAFETY: `t` has 4 words.
            tot = vaddq_u32(tot, unsafe { vld1q_u32(t.as_ptr()) });
        }
        // SAFETY: o + 4 <= n = out.len().
        unsafe { vst1q_s32(out.as_mut_ptr().add(o), finish4::<XOR>(tot, c)) };
        o += 4;
    }
    while o < n {
        let row = &w[o * stride..o * stride + k];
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
        out[o] = finish1::<XOR>(tot + tail(row), c);
        o += 1;
    }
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

fn neon_gemm_f32(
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
    bias_rows(out, s.rows_x, s.rows_out, c_out, bias);
    let g = Gemm {
        x: x.as_ptr(),
        xs: c_in,
        rows: s.rows_x,
        k: s.k,
        w: w.as_ptr(),
        n: c_out,
        bias,
        out: out.as_mut_ptr(),
    };
    // SAFETY: reachable only through `NEON`, handed out when the target has
    // NEON. `GemmShape` guarantees x.len() >= rows_x * c_in,
    // w.len() >= k * c_out, out.len() >= rows_x * c_out: the contract of `Gemm`.
    unsafe { gemm_neon(&g) }
}

/// A GEMM with its lengths checked: `x` holds `rows` rows of `xs >= k`
/// floats, `w` holds `k` rows of `n` floats, `out` `rows` rows of `n`.
struct Gemm<'b> {
    x: *const f32,
    xs: usize,
    rows: usize,
    k: usize,
    w: *const f32,
    n: usize,
    bias: Option<&'b [f32]>,
    out: *mut f32,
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

/// The `R x 4V` tile at rows `r0 ..`, columns `o0 ..`.
///
/// # Safety
/// NEON; `g` as documented; `r0 + R <= g.rows`, `o0 + 4 V <= g.n`.
#[inline]
#[target_feature(enable = "neon")]
unsafe fn tile<const R: usize, const V: usize>(g: &Gemm<'_>, r0: usize, o0: usize) {
    let mut acc = [[vdupq_n_f32(0.0); V]; R];
    for v in 0..V {
        let b = bias4(g.bias, o0 + 4 * v);
        for a in acc.iter_mut() {
            a[v] = b;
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
            let orow = g.out.add((r0 + r) * g.n + o0);
            for (v, &av) in a.iter().enumerate() {
                vst1q_f32(orow.add(4 * v), av);
            }
        }
    }
}

/// All row blocks of one column panel of `4V` columns at `o0`.
///
/// # Safety
/// As [`tile`] without the row condition.
#[inline]
#[target_feature(enable = "neon")]
unsafe fn panel<const V: usize>(g: &Gemm<'_>, o0: usize) {
    let mut r = 0;
    // SAFETY: every call has r + R <= g.rows.
    unsafe {
        while r + 4 <= g.rows {
            tile::<4, V>(g, r, o0);
            r += 4;
        }
        match g.rows - r {
            3 => tile::<3, V>(g, r, o0),
            2 => tile::<2, V>(g, r, o0),
            1 => tile::<1, V>(g, r, o0),
            _ => {}
        }
    }
}

/// # Safety
/// NEON; `g` as documented.
#[target_feature(enable = "neon")]
unsafe fn gemm_neon(g: &Gemm<'_>) {
    let n = g.n;
    let mut o = 0;
    // SAFETY: each panel / tile stays within columns 0 .. n and rows 0 .. rows.
    unsafe {
        if g.rows == 1 {
            while o + 32 <= n {
                tile::<1, 8>(g, 0, o);
                o += 32;
            }
        }
        while o + 16 <= n {
            panel::<4>(g, o);
            o += 16;
        }
        while o + 4 <= n {
            panel::<1>(g, o);
            o += 4;
        }
        // Columns o .. n (< 4): the same sums, one lane at a time.
        for r in 0..g.rows {
            for c in o..n {
                let mut acc = bias_at(g.bias, c);
                for i in 0..g.k {
                    acc += *g.x.add(r * g.xs + i) * *g.w.add(i * g.n + c);
                }
                *g.out.add(r * g.n + c) = acc;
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
    let a = vdupq_n_f32(0.999_999_9);
    let b = vdupq_n_f32(1.0e-7);
    let mut acc = [vdupq_n_f32(1.0); CHAINS];
    for (i, v) in acc.iter_mut().enumerate() {
        *v = vdupq_n_f32(1.0 + i as f32);
    }
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = vfmaq_f32(b, *v, a);
        }
    }
    acc.iter().map(|&v| vaddvq_f32(v)).sum()
}

#[target_feature(enable = "neon")]
fn mul_add_loop(iters: usize) -> f32 {
    let a = vdupq_n_f32(0.999_999_9);
    let b = vdupq_n_f32(1.0e-7);
    let mut acc = [vdupq_n_f32(1.0); CHAINS];
    for (i, v) in acc.iter_mut().enumerate() {
        *v = vdupq_n_f32(1.0 + i as f32);
    }
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = vaddq_f32(vmulq_f32(*v, a), b);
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
