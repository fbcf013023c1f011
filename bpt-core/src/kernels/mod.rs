//! Compute kernels: the two popcount dot-product forms of the model contract
//! and the f32 GEMM of the real-valued layers.
//!
//! Each public function here is the dispatching entry point; [`naive`] holds
//! the obviously-correct twins the tests compare every path against, and
//! [`scalar`] the portable implementation every target can run.
//!
//! ## Paths
//! A [`Path`] is one complete set of kernels ([`Kernels`]). Which one the
//! entry points use is decided once:
//!
//! | path | target | binary kernels | real GEMM (f32; f16 / i8 weights) | selected |
//! |---|---|---|---|---|
//! | `scalar` | any | `count_ones` on `u64` pairs, 4 outputs per tile | scalar rows (auto-vectorised across outputs); f16 / i8 widened a row at a time | fallback, or `force-scalar` |
//! | `swar` | any (pure Rust) | SWAR tree merge of word pairs, byte counters folded late, 2 outputs per tile | [`blocked`]: 4x4 / 1x8 register-blocked mul+add in scalar registers (pure Rust); f16 / i8 widened in strips of 4 outputs | `arm` + `target_os = "none"` (Cortex-M) |
//! | `popcnt` | x86_64 | `scalar` compiled with POPCNT | scalar | POPCNT but no AVX2 |
//! | `avx2` | x86_64 | nibble-table `vpshufb`, `vpsadbw` late reduction, 4/8 outputs per tile; rows of 1/2/4 words packed several per vector | 4x16 / 1x64 register-blocked mul+add; f16 / i8 widened in panels of 16 outputs, the same tiles | AVX2 |
//! | `avx512` | x86_64, feature `avx512` | `vpopcntq` on zmm, 8 outputs per tile, shuffle-tree reduction; rows of 2/8 words packed | the AVX2 ones | AVX-512F + VPOPCNTDQ |
//! | `neon` | aarch64 | `vcntq_u8`, 4 outputs per tile, pairwise late reduction; rows of 2 words packed | 4x16 / 1x32 register-blocked mul+add; f16 / i8 as AVX2 | NEON (baseline) |
//!
//! On x86_64 with the `std` feature the choice is made at run time
//! (`is_x86_feature_detected!`, cached); without `std` it is made at compile
//! time from `cfg(target_feature)`. The `force-scalar` feature makes every
//! target pick `scalar` (CI uses it to test that path on purpose).
//! [`Path::kernels`] hands out any path the running CPU supports, which is
//! how [`selftest`] checks every available path against [`naive`].
//!
//! Structure: the loops around the inner kernels are written once, in safe
//! code: `tiles` (the binary entry glue and output loop: tiles of outputs,
//! the rows left over, the packed special cases' place) and `gemm_tiles`
//! (the f32 GEMM blocking of the SIMD paths). Each path file holds only its
//! inner kernels, handed to those loops as closures or trait functions and
//! compiled with them in the path's own `#[target_feature]` function.
//!
//! Lengths: kernels never panic; inputs shorter than the sizes given are a
//! caller bug caught by `debug_assert!` and otherwise compute over what is
//! present, so an inconsistency can never read out of bounds. Precisely:
//! - binary: with `stride > 0`, the first `min(out.len(), w.len() / stride)`
//!   outputs are written (the rest are left alone), each over the first
//!   `min(stride, x.len())` words; with `stride == 0` every output is the
//!   empty dot product (`nbits` for [`xor_dots`], 0 for [`and_dots`]).
//! - [`gemm`]: rows `0 .. min(rows, out.len() / c_out)` are written; input
//!   channels beyond `w.len() / c_out` and rows beyond `x.len() / c_in`
//!   contribute nothing; bias entries beyond `bias.len()` count as 0.

pub mod blocked;
pub mod naive;
pub mod scalar;
pub mod selftest;
pub mod swar;

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
mod gemm_tiles;
mod tiles;
mod widen;

#[cfg(target_arch = "aarch64")]
mod aarch64;
#[cfg(target_arch = "x86_64")]
mod x86;

use crate::format::RealWeights;

/// Signature of the [`xor_dots`] kernel of a path.
pub type XorDotsFn = fn(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]);
/// Signature of the [`and_dots`] kernel of a path.
pub type AndDotsFn = fn(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]);
/// Signature of the [`popcount`] kernel of a path.
pub type PopcountFn = fn(x: &[u32]) -> u32;
/// Signature of the f32 GEMM of a path (`gemm` with [`RealWeights::F32`]).
pub type GemmF32Fn = fn(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[f32],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
);

/// Signature of the GEMM of a path for f16 and i8 weights ([`gemm`]'s
/// arguments; f32 weights may come too and are computed exactly alike).
pub type GemmRealFn = fn(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &RealWeights<'_>,
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    wrow: &mut [f32],
);

/// One complete set of kernels. Every function is safe to call with any
/// arguments (see the module docs on lengths); a set for a CPU extension is
/// only handed out by [`Path::kernels`] when the running CPU has it.
#[derive(Clone, Copy)]
pub struct Kernels {
    /// Which path this is.
    pub path: Path,
    /// See [`xor_dots`].
    pub xor_dots: XorDotsFn,
    /// See [`and_dots`].
    pub and_dots: AndDotsFn,
    /// See [`popcount`].
    pub popcount: PopcountFn,
    /// See [`gemm`] (f32 weights).
    pub gemm_f32: GemmF32Fn,
    /// See [`gemm`] (f16 and i8 weights).
    pub gemm_real: GemmRealFn,
}

impl core::fmt::Debug for Kernels {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Kernels").field("path", &self.path).finish()
    }
}

/// The kernel paths this crate has (not all exist on every target).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Path {
    /// Portable: `count_ones`, scalar f32 loops.
    Scalar,
    /// Portable software popcount for cores without a popcount instruction
    /// (Cortex-M); the register-blocked GEMMs of [`blocked`].
    Swar,
    /// x86_64 POPCNT; scalar f32.
    Popcnt,
    /// x86_64 AVX2 (binary and f32).
    Avx2,
    /// x86_64 AVX-512 VPOPCNTDQ binary kernels; the AVX2 f32 GEMM.
    Avx512,
    /// aarch64 NEON (binary and f32).
    Neon,
}

impl Path {
    /// Every path, in order of preference from most portable up.
    pub const ALL: [Path; 6] = [
        Path::Scalar,
        Path::Swar,
        Path::Popcnt,
        Path::Avx2,
        Path::Avx512,
        Path::Neon,
    ];

    /// Short lower-case name.
    pub const fn name(self) -> &'static str {
        match self {
            Path::Scalar => "scalar",
            Path::Swar => "swar",
            Path::Popcnt => "popcnt",
            Path::Avx2 => "avx2",
            Path::Avx512 => "avx512",
            Path::Neon => "neon",
        }
    }

    /// The kernels of this path if the running target and CPU can run them.
    pub fn kernels(self) -> Option<Kernels> {
        match self {
            Path::Scalar => Some(scalar::KERNELS),
            Path::Swar => Some(swar::KERNELS),
            #[cfg(target_arch = "x86_64")]
            Path::Popcnt => x86::popcnt_kernels(),
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 => x86::avx2_kernels(),
            #[cfg(target_arch = "x86_64")]
            Path::Avx512 => x86::avx512_kernels(),
            #[cfg(target_arch = "aarch64")]
            Path::Neon => aarch64::neon_kernels(),
            #[allow(unreachable_patterns)]
            _ => None,
        }
    }
}

/// The kernels the entry points of this module dispatch to.
#[inline]
pub fn active() -> Kernels {
    #[cfg(feature = "force-scalar")]
    {
        scalar::KERNELS
    }
    #[cfg(all(not(feature = "force-scalar"), target_arch = "x86_64"))]
    {
        x86::best()
    }
    #[cfg(all(not(feature = "force-scalar"), target_arch = "aarch64"))]
    {
        aarch64::best()
    }
    #[cfg(all(not(feature = "force-scalar"), target_arch = "arm", target_os = "none"))]
    {
        swar::KERNELS
    }
    #[cfg(all(
        not(feature = "force-scalar"),
        not(any(
            target_arch = "x86_64",
            target_arch = "aarch64",
            all(target_arch = "arm", target_os = "none")
        ))
    ))]
    {
        scalar::KERNELS
    }
}

/// Signed × signed dot products: for each output row `o`,
/// `out[o] = nbits - 2 * popcount(x ^ w[o])` where `w[o]` is
/// `w[o * stride .. o * stride + stride]` and `x` holds `stride` words.
#[inline]
pub fn xor_dots(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    debug_assert!(x.len() >= stride && w.len() >= out.len() * stride);
    (active().xor_dots)(x, w, stride, nbits, out)
}

/// {0,1} × signed dot products: `out[o] = 2 * popcount(x & w[o]) - popcount(x)`.
#[inline]
pub fn and_dots(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    debug_assert!(x.len() >= stride && w.len() >= out.len() * stride);
    (active().and_dots)(x, w, stride, out)
}

/// [`xor_dots`] for `rows` packed input rows at once: `x` is `rows` rows of
/// `stride` words, `out` is `rows` rows of `c_out` outputs
/// (`out[r * c_out + o]`). One dispatch for the whole block.
#[inline]
pub fn xor_gemm(
    x: &[u32],
    rows: usize,
    w: &[u32],
    stride: usize,
    nbits: usize,
    c_out: usize,
    out: &mut [i32],
) {
    debug_assert!(x.len() >= rows * stride && out.len() >= rows * c_out);
    let f = active().xor_dots;
    if c_out == 0 {
        return;
    }
    for (r, o) in out.chunks_exact_mut(c_out).take(rows).enumerate() {
        f(x.get(r * stride..).unwrap_or(&[]), w, stride, nbits, o);
    }
}

/// [`and_dots`] for `rows` packed input rows at once (layout as [`xor_gemm`]).
#[inline]
pub fn and_gemm(x: &[u32], rows: usize, w: &[u32], stride: usize, c_out: usize, out: &mut [i32]) {
    debug_assert!(x.len() >= rows * stride && out.len() >= rows * c_out);
    let f = active().and_dots;
    if c_out == 0 {
        return;
    }
    for (r, o) in out.chunks_exact_mut(c_out).take(rows).enumerate() {
        f(x.get(r * stride..).unwrap_or(&[]), w, stride, o);
    }
}

/// Number of set bits in a packed row.
#[inline]
pub fn popcount(x: &[u32]) -> u32 {
    (active().popcount)(x)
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
        RealWeights::F32(w) => (active().gemm_f32)(x, rows, c_in, w, c_out, bias, out),
        _ => (active().gemm_real)(x, rows, c_in, w, c_out, bias, out, wrow),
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

// ---------------------------------------------------------------------------
// Argument normalisation shared by every path (the length rules above; the
// binary one is `tiles::bin_args`). The SIMD paths rely on these guarantees
// for their raw-pointer loads.

/// A GEMM shape clamped to what is present.
#[derive(Clone, Copy, Debug)]
pub(crate) struct GemmShape {
    /// Rows written (initialised from the bias at least).
    pub rows_out: usize,
    /// Rows that also get the products (`<= rows_out`).
    pub rows_x: usize,
    /// Input channels used (`<= c_in`).
    pub k: usize,
}

impl GemmShape {
    /// `None` when nothing is written (`c_out == 0`).
    #[inline]
    pub(crate) fn new(
        x_len: usize,
        rows: usize,
        c_in: usize,
        w_len: usize,
        c_out: usize,
        out_len: usize,
    ) -> Option<GemmShape> {
        if c_out == 0 {
            return None;
        }
        let rows_out = rows.min(out_len / c_out);
        let k = c_in.min(w_len / c_out);
        let rows_x = x_len
            .checked_div(c_in)
            .map_or(rows_out, |r| rows_out.min(r));
        Some(GemmShape {
            rows_out,
            rows_x,
            k,
        })
    }
}

/// Bias entry `o`, 0 where absent.
#[inline(always)]
pub(crate) fn bias_at(bias: Option<&[f32]>, o: usize) -> f32 {
    match bias {
        Some(b) => b.get(o).copied().unwrap_or(0.0),
        None => 0.0,
    }
}

/// Fill rows `from .. to` of `out` (`c_out` wide) with the bias.
#[inline]
pub(crate) fn bias_rows(
    out: &mut [f32],
    from: usize,
    to: usize,
    c_out: usize,
    bias: Option<&[f32]>,
) {
    for r in out.chunks_exact_mut(c_out).take(to).skip(from) {
        for (o, d) in r.iter_mut().enumerate() {
            *d = bias_at(bias, o);
        }
    }
}

/// Throughput probe for benchmarks: `iters` rounds of independent vector FMA
/// chains (AVX2+FMA ymm on x86_64, NEON q registers on aarch64). Returns the
/// flops executed (2 per lane per FMA) and a checksum, or `None` where there
/// is no vector FMA. This is the f32 "peak" the GEMM is rated against; the
/// kernels themselves never use FMA (see the crate docs on determinism).
pub fn peak_fma(iters: usize) -> Option<(u64, f32)> {
    #[cfg(target_arch = "x86_64")]
    {
        x86::peak_fma(iters)
    }
    #[cfg(target_arch = "aarch64")]
    {
        aarch64::peak_fma(iters)
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        let _ = iters;
        None
    }
}

/// [`peak_fma`] with a separate multiply and add per step (the instruction
/// mix of the deterministic GEMM).
pub fn peak_mul_add(iters: usize) -> Option<(u64, f32)> {
    #[cfg(target_arch = "x86_64")]
    {
        x86::peak_mul_add(iters)
    }
    #[cfg(target_arch = "aarch64")]
    {
        aarch64::peak_mul_add(iters)
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        let _ = iters;
        None
    }
}
