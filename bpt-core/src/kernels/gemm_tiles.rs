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
//!
//! f16 and i8 weights ([`real`], the paths' `Kernels::gemm_real`) are
//! widened once per call into the caller's `wrow` scratch: for each panel
//! of `PV` vectors of outputs (16 on AVX2 and NEON), the weights of as many
//! inputs as `wrow` holds, then the same blocking runs over that strip of
//! inputs with its sums starting from `out` after the first strip (the
//! tiles' `ACC`). f32 in memory between strips rounds nothing, so every
//! output is still `bias + x[0] w[0] + ...` in ascending order. (Before
//! 2026-12-22 these paths widened one input row at a time and ran the
//! scalar row-by-row loop: v9 with i8 real layers took 1.24 G x86
//! instructions per describe, now 0.51 G; docs/PERFORMANCE.md.)
#![forbid(unsafe_code)]

use super::widen::{Widen, F16, I8};
use super::{bias_rows, GemmShape};
use crate::format::RealWeights;

/// An f32 GEMM clamped to what is present (made only by [`Gemm::new`] and
/// [`Gemm::strip`]): row `r` of `x` is `x[r * xs ..][.. k]` (`xs >= k`), `w`
/// holds `k` rows of `n` floats, row `r` of `out` is `out[r * os ..][.. n]`
/// (`os >= n`), for `r < rows`.
pub(crate) struct Gemm<'a> {
    x: &'a [f32],
    xs: usize,
    rows: usize,
    k: usize,
    w: &'a [f32],
    n: usize,
    bias: Option<&'a [f32]>,
    out: &'a mut [f32],
    os: usize,
}

/// The raw view of a [`Gemm`] the tiles read and write through (the same
/// guarantees while the [`Gemm`] it came from is borrowed).
pub(crate) struct GemmRaw<'b> {
    /// `rows` rows of `k` floats, `xs` apart (`rows` of the [`Gemm`]).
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
    /// `rows` rows of `n` floats, `os` apart.
    pub out: *mut f32,
    /// Floats per row of `out` (`>= n`).
    pub os: usize,
}

impl<'a> Gemm<'a> {
    /// The arguments of [`super::gemm`] with f32 weights, clamped
    /// ([`GemmShape`]); the output rows without an input row get their bias
    /// here. `None` when nothing more is to be written (`c_out == 0`, or no
    /// row with an input).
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
        // GemmShape keeps rows_x * c_in <= x.len(), rows_x * c_out <=
        // out.len() and k * c_out <= w.len(), so this is `None` only
        // without rows, where there is nothing more to do.
        Gemm::strip(x, c_in, s.rows_x, s.k, w, c_out, bias, out, c_out)
    }

    /// The GEMM of `rows` rows `x[r * xs ..][.. k]` by the `k x n` weights
    /// `w` into the rows `out[r * os ..][.. n]`, with `bias` for columns
    /// `0 .. n`. `None` unless all of that is present (`k <= xs`, `n <= os`,
    /// `n >= 1`).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(crate) fn strip(
        x: &'a [f32],
        xs: usize,
        rows: usize,
        k: usize,
        w: &'a [f32],
        n: usize,
        bias: Option<&'a [f32]>,
        out: &'a mut [f32],
        os: usize,
    ) -> Option<Gemm<'a>> {
        let last = rows.checked_sub(1)?;
        let x_need = last.checked_mul(xs)?.checked_add(k)?;
        let o_need = last.checked_mul(os)?.checked_add(n)?;
        let fits = n >= 1
            && k <= xs
            && n <= os
            && x_need <= x.len()
            && o_need <= out.len()
            && k.checked_mul(n)? <= w.len();
        fits.then_some(Gemm {
            x,
            xs,
            rows,
            k,
            w,
            n,
            bias,
            out,
            os,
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
    /// input in ascending order (the tiles' sum, one lane at a time, from the
    /// bias or with `ACC` from `out`); nothing outside the GEMM. (The NEON
    /// tail columns.)
    #[cfg_attr(not(target_arch = "aarch64"), allow(dead_code))]
    #[inline]
    pub(crate) fn one<const ACC: bool>(&mut self, r: usize, o: usize) {
        if !self.holds(r, 1, o, 1) {
            return;
        }
        let xr = self.x.iter().skip(r * self.xs).take(self.k);
        let wc = self.w.iter().skip(o).step_by(self.n);
        let Some(dst) = self.out.get_mut(r * self.os + o) else {
            return;
        };
        let mut acc = if ACC {
            *dst
        } else {
            super::bias_at(self.bias, o)
        };
        for (&xv, &wv) in xr.zip(wc) {
            acc += xv * wv;
        }
        *dst = acc;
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
            os: self.os,
        }
    }
}

/// A SIMD path's f32 tiles. Each output of a tile is `bias + x[0] w[0] +
/// x[1] w[1] + ...` in ascending input order, one rounding per multiply and
/// per add (no FMA), in vector lanes across outputs.
pub(crate) trait GemmTiles {
    /// f32 lanes per vector.
    const LANES: usize;

    /// The `R x LANES V` block at rows `r0 ..`, columns `o0 ..`, its sums
    /// starting from the bias or, with `ACC`, from `out`; nothing unless it
    /// lies inside `g`.
    fn tile<const R: usize, const V: usize, const ACC: bool>(
        g: &mut Gemm<'_>,
        r0: usize,
        o0: usize,
    );

    /// The `R x (n - o0)` block at rows `r0 ..` where `n - o0 < LANES`, as
    /// [`GemmTiles::tile`]; nothing unless it lies inside `g`.
    fn tail<const R: usize, const ACC: bool>(g: &mut Gemm<'_>, r0: usize, o0: usize);

    /// The whole GEMM: [`gemm`] with the path's panel width, called in its
    /// `#[target_feature]` function.
    fn run(g: &mut Gemm<'_>);

    /// The whole real GEMM of any weight form: [`real`] with the path's
    /// panel width, called in its `#[target_feature]` function.
    fn run_real(a: RealGemm<'_, '_>);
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

/// The blocking of the module docs, panels of `PV` vectors, the sums
/// starting from the bias or, with `ACC`, from `out` (a compile-time choice:
/// a run-time flag in the tiles made the f32 path about 4 % slower on x86
/// in two alternating `bpt-convert bench` runs). (The
/// loop conditions are the tiles' own [`Gemm::holds`] checks, so those fold
/// away.)
#[inline(always)]
pub(crate) fn gemm<K: GemmTiles, const PV: usize, const ACC: bool>(g: &mut Gemm<'_>) {
    let l = K::LANES;
    let mut o = 0;
    if g.rows() == 1 {
        while g.holds(0, 1, o, 8 * l) {
            K::tile::<1, 8, ACC>(g, 0, o);
            o += 8 * l;
        }
    }
    while g.holds(0, 0, o, PV * l) {
        panel::<K, PV, ACC>(g, o, PV * l);
        o += PV * l;
    }
    while g.holds(0, 0, o, l) {
        panel::<K, 1, ACC>(g, o, l);
        o += l;
    }
    if o < g.n() {
        let mut r = 0;
        while g.holds(r, 4, o, 0) {
            K::tail::<4, ACC>(g, r, o);
            r += 4;
        }
        while g.holds(r, 1, o, 0) {
            K::tail::<1, ACC>(g, r, o);
            r += 1;
        }
    }
}

/// All row blocks of the `cols = LANES V` columns at `o0`.
#[inline(always)]
fn panel<K: GemmTiles, const V: usize, const ACC: bool>(g: &mut Gemm<'_>, o0: usize, cols: usize) {
    let mut r = 0;
    while g.holds(r, 4, o0, cols) {
        K::tile::<4, V, ACC>(g, r, o0);
        r += 4;
    }
    match g.rows().saturating_sub(r) {
        3 => K::tile::<3, V, ACC>(g, r, o0),
        2 => K::tile::<2, V, ACC>(g, r, o0),
        1 => K::tile::<1, V, ACC>(g, r, o0),
        _ => {}
    }
}

/// The arguments of a `Kernels::gemm_real` call (see [`super::gemm`]).
pub(crate) struct RealGemm<'a, 'w> {
    x: &'a [f32],
    rows: usize,
    c_in: usize,
    w: &'a RealWeights<'w>,
    c_out: usize,
    bias: Option<&'a [f32]>,
    out: &'a mut [f32],
    wrow: &'a mut [f32],
}

/// `Kernels::gemm_real` of path `K` (see [`super::gemm`]).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_real<K: GemmTiles>(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &RealWeights<'_>,
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    wrow: &mut [f32],
) {
    K::run_real(RealGemm {
        x,
        rows,
        c_in,
        w,
        c_out,
        bias,
        out,
        wrow,
    })
}

/// The real GEMM with panels of `PV` vectors, called in the path's
/// `#[target_feature]` function (so that the widening is compiled, and
/// vectorised, with the tiles): f32 weights as [`gemm_f32`]; f16 and i8
/// weights widened into `wrow` ([`gemm_widened`]). A `wrow` shorter than
/// `c_out` (against [`super::gemm`]'s contract) is handled as
/// `scalar::gemm_real` handles it.
#[inline(always)]
pub(crate) fn real<K: GemmTiles, const PV: usize>(a: RealGemm<'_, '_>) {
    let RealGemm {
        x,
        rows,
        c_in,
        w,
        c_out,
        bias,
        out,
        wrow,
    } = a;
    if wrow.len() < c_out {
        return super::scalar::gemm_real(x, rows, c_in, w, c_out, bias, out, wrow);
    }
    match *w {
        RealWeights::F32(w) => {
            if let Some(mut g) = Gemm::new(x, rows, c_in, w, c_out, bias, out) {
                gemm::<K, PV, false>(&mut g)
            }
        }
        RealWeights::F16(h) => {
            gemm_widened::<K, PV, _>(x, rows, c_in, h, c_out, bias, out, wrow, F16)
        }
        RealWeights::I8 { q, scale } => {
            let (q, d) = I8::form(q, scale, c_out);
            gemm_widened::<K, PV, _>(x, rows, c_in, q, c_out, bias, out, wrow, d)
        }
    }
}

/// The GEMM of stored weights, each widened once per call: for each panel
/// of `PV` vectors of outputs (the last one narrower), the weights of as
/// many inputs as `wrow` holds for that panel are widened into it (`d`),
/// and [`gemm`]'s blocking runs over that strip of inputs, the sums
/// waiting in `out` between strips (f32 in memory, so nothing is rounded
/// twice: the same bits as one pass, `bias + x[0] w[0] + ...` in ascending
/// order). `wrow` holds at least `c_out` floats ([`real`]).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gemm_widened<K: GemmTiles, const PV: usize, D: Widen>(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[D::W],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    wrow: &mut [f32],
    d: D,
) {
    let Some(s) = GemmShape::new(x.len(), rows, c_in, w.len(), c_out, out.len()) else {
        return;
    };
    let (n, k, rx) = (c_out, s.k, s.rows_x);
    if k == 0 {
        bias_rows(out, 0, s.rows_out, n, bias);
        return;
    }
    bias_rows(out, rx, s.rows_out, n, bias);
    if rx == 0 {
        return;
    }
    let pw = PV * K::LANES;
    let mut o0 = 0;
    while o0 < n {
        let p = pw.min(n - o0);
        // p <= n <= wrow.len(), so at least one input per strip.
        let kb = (wrow.len() / p).max(1);
        let mut i0 = 0;
        while i0 < k {
            let kk = kb.min(k - i0);
            let Some(strip) = wrow.get_mut(..kk * p) else {
                return;
            };
            // GemmShape keeps k * n <= w.len(), so every weight row is whole.
            let w_rows = w.chunks_exact(n).skip(i0);
            for (dst, wr) in strip.chunks_exact_mut(p).zip(w_rows) {
                d.widen_into(wr.get(o0..).unwrap_or(&[]), o0, dst);
            }
            let panel_bias = bias.map(|b| b.get(o0..).unwrap_or(&[]));
            let g = Gemm::strip(
                x.get(i0..).unwrap_or(&[]),
                c_in,
                rx,
                kk,
                strip,
                p,
                panel_bias,
                out.get_mut(o0..).unwrap_or(&mut []),
                n,
            );
            match g {
                Some(mut g) if i0 > 0 => gemm::<K, PV, true>(&mut g),
                Some(mut g) => gemm::<K, PV, false>(&mut g),
                None => return,
            }
            i0 += kk;
        }
        o0 += p;
    }
}
