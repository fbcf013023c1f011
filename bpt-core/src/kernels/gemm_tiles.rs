//! The f32 GEMM loop of the SIMD paths (x86_64 AVX2, aarch64 NEON), written
//! once in safe code. A path supplies its register-blocked tiles
//! ([`GemmTiles`]: lanes across outputs, mul then add, never FMA) and gets
//! its `Kernels::gemm_f32` as [`gemm_f32`]; [`gemm`] is the blocking:
//!
//! - single rows (`rows == 1`) first take `1 x 8`-vector tiles (8
//!   accumulators, 64 columns on AVX2, 32 on NEON);
//! - then panels of `PV` vectors (the path's choice: 2 on AVX2, 4 on NEON),
//!   each over row blocks of 4, then one block of the 3, 2 or 1 rows left;
//! - then panels of one vector the same way;
//! - then the last columns (fewer than a vector) by the path's tail tiles,
//!   4 rows at a time, then 1.
//!
//! Each output is computed by exactly one tile, as `bias + x[0] w[0] + ...`
//! in ascending input order (the tiles' contract), so the blocking decides
//! which instructions compute an output, never its value.
//!
//! [`gemm`] is `#[inline(always)]` and the tiles are trait functions: a path
//! calls [`gemm`] from its own `#[target_feature]` function
//! ([`GemmTiles::run`]), where the loops and its tiles are compiled together.
#![forbid(unsafe_code)]

use super::{bias_rows, GemmShape};

/// An f32 GEMM clamped to what is present (made only by [`Gemm::new`]): `x`
/// holds `rows` rows of `xs >= k` floats, `w` holds `k` rows of `n` floats,
/// `out` `rows` rows of `n`.
pub(crate) struct Gemm<'a> {
    x: &'a [f32],
    xs: usize,
    rows: usize,
    k: usize,
    w: &'a [f32],
    n: usize,
    bias: Option<&'a [f32]>,
    out: &'a mut [f32],
}

/// The raw view of a [`Gemm`] the tiles read and write through (the same
/// guarantees while the [`Gemm`] it came from is borrowed).
pub(crate) struct GemmRaw<'b> {
    /// `rows` rows of `xs` floats (`rows` of the [`Gemm`]).
    pub x: *const f32,
    /// Floats per row of `x` (`>= k`).
    pub xs: usize,
    /// Input channels summed (rows of `w`).
    pub k: usize,
    /// `k` rows of `n` floats.
    pub w: *const f32,
    /// Outputs per row.
    pub n: usize,
    /// Bias (entries beyond its length count as 0).
    pub bias: Option<&'b [f32]>,
    /// `rows` rows of `n` floats.
    pub out: *mut f32,
}

impl<'a> Gemm<'a> {
    /// The arguments of [`super::gemm`] with f32 weights, clamped
    /// ([`GemmShape`]); the output rows without an input row get their bias
    /// here. `None` when nothing is written (`c_out == 0`).
    #[inline]
    pub(crate) fn new(
        x: &'a [f32],
        rows: usize,
        c_in: usize,
        w: &'a [f32],
        c_out: usize,
        bias: Option<&'a [f32]>,
        out: &'a mut [f32],
    ) -> Option<Gemm<'a>> {
        let s = GemmShape::new(x.len(), rows, c_in, w.len(), c_out, out.len())?;
        bias_rows(out, s.rows_x, s.rows_out, c_out, bias);
        Some(Gemm {
            x,
            xs: c_in,
            rows: s.rows_x,
            k: s.k,
            w,
            n: c_out,
            bias,
            out,
        })
    }

    /// Rows with products.
    #[inline(always)]
    pub(crate) fn rows(&self) -> usize {
        self.rows
    }

    /// Outputs per row.
    #[inline(always)]
    pub(crate) fn n(&self) -> usize {
        self.n
    }

    /// Whether rows `r0 .. r0 + rows` and columns `o0 .. o0 + cols` lie
    /// inside the GEMM.
    #[inline(always)]
    pub(crate) fn holds(&self, r0: usize, rows: usize, o0: usize, cols: usize) -> bool {
        r0 <= self.rows && rows <= self.rows - r0 && o0 <= self.n && cols <= self.n - o0
    }

    /// Output `(r, o)` computed in safe code, one multiply and one add per
    /// input in ascending order (the tiles' sum, one lane at a time); nothing
    /// outside the GEMM. (The NEON tail columns.)
    #[cfg_attr(not(target_arch = "aarch64"), allow(dead_code))]
    #[inline]
    pub(crate) fn one(&mut self, r: usize, o: usize) {
        if !self.holds(r, 1, o, 1) {
            return;
        }
        let xr = self.x.iter().skip(r * self.xs).take(self.k);
        let wc = self.w.iter().skip(o).step_by(self.n);
        let mut acc = super::bias_at(self.bias, o);
        for (&xv, &wv) in xr.zip(wc) {
            acc += xv * wv;
        }
        self.out[r * self.n + o] = acc;
    }

    /// The raw view for the tiles.
    #[inline(always)]
    pub(crate) fn raw(&mut self) -> GemmRaw<'_> {
        GemmRaw {
            x: self.x.as_ptr(),
            xs: self.xs,
            k: self.k,
            w: self.w.as_ptr(),
            n: self.n,
            bias: self.bias,
            out: self.out.as_mut_ptr(),
        }
    }
}

/// A SIMD path's f32 tiles. Each output of a tile is `bias + x[0] w[0] +
/// x[1] w[1] + ...` in ascending input order, one rounding per multiply and
/// per add (no FMA), in vector lanes across outputs.
pub(crate) trait GemmTiles {
    /// f32 lanes per vector.
    const LANES: usize;

    /// The `R x LANES V` block at rows `r0 ..`, columns `o0 ..`; nothing
    /// unless it lies inside `g`.
    fn tile<const R: usize, const V: usize>(g: &mut Gemm<'_>, r0: usize, o0: usize);

    /// The `R x (n - o0)` block at rows `r0 ..` where `n - o0 < LANES`;
    /// nothing unless it lies inside `g`.
    fn tail<const R: usize>(g: &mut Gemm<'_>, r0: usize, o0: usize);

    /// The whole GEMM: [`gemm`] with the path's panel width, called in its
    /// `#[target_feature]` function.
    fn run(g: &mut Gemm<'_>);
}

/// `Kernels::gemm_f32` of path `K` (see [`super::gemm`]).
pub(crate) fn gemm_f32<K: GemmTiles>(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[f32],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    if let Some(mut g) = Gemm::new(x, rows, c_in, w, c_out, bias, out) {
        K::run(&mut g)
    }
}

/// The blocking of the module docs, panels of `PV` vectors. (The loop
/// conditions are the tiles' own [`Gemm::holds`] checks, so those fold away.)
#[inline(always)]
pub(crate) fn gemm<K: GemmTiles, const PV: usize>(g: &mut Gemm<'_>) {
    let l = K::LANES;
    let mut o = 0;
    if g.rows() == 1 {
        while g.holds(0, 1, o, 8 * l) {
            K::tile::<1, 8>(g, 0, o);
            o += 8 * l;
        }
    }
    while g.holds(0, 0, o, PV * l) {
        panel::<K, PV>(g, o, PV * l);
        o += PV * l;
    }
    while g.holds(0, 0, o, l) {
        panel::<K, 1>(g, o, l);
        o += l;
    }
    if o < g.n() {
        let mut r = 0;
        while g.holds(r, 4, o, 0) {
            K::tail::<4>(g, r, o);
            r += 4;
        }
        while g.holds(r, 1, o, 0) {
            K::tail::<1>(g, r, o);
            r += 1;
        }
    }
}

/// All row blocks of the `cols = LANES V` columns at `o0`.
#[inline(always)]
fn panel<K: GemmTiles, const V: usize>(g: &mut Gemm<'_>, o0: usize, cols: usize) {
    let mut r = 0;
    while g.holds(r, 4, o0, cols) {
        K::tile::<4, V>(g, r, o0);
        r += 4;
    }
    match g.rows().saturating_sub(r) {
        3 => K::tile::<3, V>(g, r, o0),
        2 => K::tile::<2, V>(g, r, o0),
        1 => K::tile::<1, V>(g, r, o0),
        _ => {}
    }
}
