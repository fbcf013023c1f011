//! The loop structure of the binary kernels, written once in safe code.
//!
//! The paths differ in their inner kernels (how one tile of outputs is
//! counted, with which instructions) and nowhere else, so each path supplies
//! only those and the loops and glue around them live here:
//!
//! - [`bin_args`] clamps the arguments to what is present and returns them
//!   as [`BinArgs`], the only way to make one: the SIMD kernels rely on its
//!   guarantees for their raw-pointer loads;
//! - a path implements [`BinKernels`] (its popcount, and its dot products
//!   over [`BinArgs`]); [`kernels`] builds the path's [`Kernels`] set around
//!   the shared entry glue [`xor_dots`] / [`and_dots`];
//! - [`dots`] is the output loop of the paths (all but `swar`, see there):
//!   the empty-row case, the outputs a packed special case of the path
//!   already did, tiles of `T` outputs, then the rows left over one at a
//!   time.
//!
//! [`dots`] is `#[inline(always)]` and takes the inner kernels as a
//! [`DotTiles`] (a pair of closures on the SIMD paths, a small struct with
//! `#[inline(always)]` functions on `scalar`): each path calls it from its
//! own (`#[target_feature]`) function, so the loop and the kernels are
//! compiled there, with the path's instructions, as if the path had written
//! the loop itself. The f32 GEMM of the SIMD paths has its loop in
//! `gemm_tiles`.
#![forbid(unsafe_code)]

use core::ops::{BitAnd, BitXor};

use super::{GemmF32Fn, Kernels, Path};

/// `a ^ b` (signed x signed) or `a & b` ({0,1} x signed).
#[inline(always)]
pub(crate) fn op<const XOR: bool, T: BitXor<Output = T> + BitAnd<Output = T>>(a: T, b: T) -> T {
    if XOR {
        a ^ b
    } else {
        a & b
    }
}

/// One output from its popcount `pc`: `c - 2 pc` (XOR, `c = nbits`) or
/// `2 pc - c` (AND, `c = popcount(x)`), wrapping.
#[inline(always)]
pub(crate) fn finish1<const XOR: bool>(pc: u32, c: i32) -> i32 {
    let two = (pc as i32).wrapping_mul(2);
    if XOR {
        c.wrapping_sub(two)
    } else {
        two.wrapping_sub(c)
    }
}

/// Binary arguments clamped to what is present (made only by [`bin_args`]):
/// `x` has the `k <= stride` words used (`k == 0` whenever `stride == 0`),
/// `w` exactly `out.len()` rows of `stride` words.
pub(crate) struct BinArgs<'a, 'o> {
    x: &'a [u32],
    w: &'a [u32],
    stride: usize,
    out: &'o mut [i32],
}

impl<'a> BinArgs<'a, '_> {
    /// The `k <= stride` words of `x` used.
    #[inline(always)]
    pub(crate) fn x(&self) -> &'a [u32] {
        self.x
    }

    /// `out().len()` weight rows of [`Self::stride`] words.
    #[inline(always)]
    pub(crate) fn w(&self) -> &'a [u32] {
        self.w
    }

    /// Words from one weight row to the next.
    #[inline(always)]
    pub(crate) fn stride(&self) -> usize {
        self.stride
    }

    /// The outputs, one per weight row.
    #[inline(always)]
    pub(crate) fn out(&mut self) -> &mut [i32] {
        self.out
    }
}

/// The binary arguments clamped to what is present (the length rules of the
/// module docs of `kernels`): the outputs with a complete weight row, the
/// words of `x` present.
#[inline]
pub(crate) fn bin_args<'a, 'o>(
    x: &'a [u32],
    w: &'a [u32],
    stride: usize,
    out: &'o mut [i32],
) -> BinArgs<'a, 'o> {
    if stride == 0 {
        return BinArgs {
            x: &[],
            w: &[],
            stride,
            out,
        };
    }
    let n = out.len().min(w.len() / stride);
    let k = stride.min(x.len());
    BinArgs {
        x: &x[..k],
        w: &w[..n * stride],
        stride,
        out: &mut out[..n],
    }
}

/// A path's binary kernels.
pub(crate) trait BinKernels {
    /// Number of set bits in `x` (the path's [`super::popcount`]).
    fn popcount(x: &[u32]) -> u32;

    /// `out[o] = finish1::<XOR>(popcount(op::<XOR>(x, w_o)), c)` for every
    /// output of `a`: `c` is `nbits` (XOR) or `popcount(x)` (AND).
    fn dots<const XOR: bool>(a: BinArgs<'_, '_>, c: i32);
}

/// [`super::xor_dots`] on path `K`.
pub(crate) fn xor_dots<K: BinKernels>(
    x: &[u32],
    w: &[u32],
    stride: usize,
    nbits: usize,
    out: &mut [i32],
) {
    K::dots::<true>(bin_args(x, w, stride, out), nbits as i32)
}

/// [`super::and_dots`] on path `K`.
pub(crate) fn and_dots<K: BinKernels>(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    let a = bin_args(x, w, stride, out);
    let px = K::popcount(a.x()) as i32;
    K::dots::<false>(a, px)
}

/// The [`Kernels`] set of path `K`, with the f32 GEMM `gemm_f32`.
pub(crate) const fn kernels<K: BinKernels>(path: Path, gemm_f32: GemmF32Fn) -> Kernels {
    Kernels {
        path,
        xor_dots: xor_dots::<K>,
        and_dots: and_dots::<K>,
        popcount: K::popcount,
        gemm_f32,
        gemm_real: super::scalar::gemm_real,
    }
}

/// A path's inner kernels for [`dots`]. Each path's [`BinKernels::dots`]
/// makes one per call (a pair of closures, or a type whose functions are
/// `#[inline(always)]`), holding `x` and whatever it precomputed.
pub(crate) trait DotTiles<const T: usize> {
    /// The `T` finished outputs of `T` consecutive weight rows (`rows` is
    /// exactly `T * stride` words, row `i` at `i * stride`).
    fn tile(&mut self, rows: &[u32], out: &mut [i32; T]);

    /// `popcount(op(x, row))` of one weight row (exactly `stride` words).
    fn row(&mut self, row: &[u32]) -> u32;
}

/// A pair of closures `(tile, row)` as [`DotTiles`]: how the SIMD paths
/// write their inner kernels (a closure is compiled with the target
/// features of the function it is written in).
impl<const T: usize, F, G> DotTiles<T> for (F, G)
where
    F: FnMut(&[u32], &mut [i32; T]),
    G: FnMut(&[u32]) -> u32,
{
    #[inline(always)]
    fn tile(&mut self, rows: &[u32], out: &mut [i32; T]) {
        (self.0)(rows, out)
    }

    #[inline(always)]
    fn row(&mut self, row: &[u32]) -> u32 {
        (self.1)(row)
    }
}

/// The output loop of every binary path: `out[o] = finish1::<XOR>(pc_o, c)`
/// with `pc_o = popcount(op::<XOR>(x, w_o))`.
///
/// Outputs `0 .. done` were written by a packed special case of the path and
/// are left alone. The rest go `T` at a time to `kern.tile`, then the rows
/// left over one at a time to `kern.row` (see [`DotTiles`]); both use the
/// first `k = x.len() <= stride` words of a row. Without words (`k == 0`)
/// every output is the empty dot product.
#[inline(always)]
pub(crate) fn dots<const XOR: bool, const T: usize>(
    a: BinArgs<'_, '_>,
    c: i32,
    done: usize,
    mut kern: impl DotTiles<T>,
) {
    let BinArgs { x, w, stride, out } = a;
    if x.is_empty() {
        out.fill(finish1::<XOR>(0, c));
        return;
    }
    if done >= out.len() {
        return;
    }
    let (Some(mut w), Some(out)) = (w.get(done * stride..), out.get_mut(done..)) else {
        return;
    };
    // From the front of `w`, `T` rows at a time (no division by the stride;
    // `T * stride` overflows only when there are no rows).
    let Some(t_words) = T.checked_mul(stride) else {
        return;
    };
    let (tiles, rest) = out.as_chunks_mut::<T>();
    for o in tiles {
        let Some((rows, more)) = w.split_at_checked(t_words) else {
            return;
        };
        kern.tile(rows, o);
        w = more;
    }
    for o in rest {
        let Some((row, more)) = w.split_at_checked(stride) else {
            return;
        };
        *o = finish1::<XOR>(kern.row(row), c);
        w = more;
    }
}
