//! How the real-valued GEMMs read stored weights as f32: a few at a time in
//! a tile ([`Widen::widen`], the `swar` path's `blocked` GEMM) or a run of
//! one input's weights into scratch ([`Widen::widen_into`], the SIMD paths'
//! widened panels in `gemm_tiles`, the scalar rows). Both give every
//! weight its exact value, `f16_to_f32(h)` and `q as f32 * scale[o]`. The
//! two f16 forms differ on purpose: the tiles' (Cortex-M) call
//! `f16_to_f32`, whose branch is cheap in scalar code and needs no float
//! arithmetic (an M0 has no FPU); the runs are branch-free, for the
//! compiler to vectorise.
#![forbid(unsafe_code)]

use crate::format::f16_to_f32;

/// A form of stored weights.
pub(crate) trait Widen: Copy {
    /// The stored weight.
    type W: Copy;

    /// The weights `w` (outputs `o .. o + CC`) as f32.
    fn widen<const CC: usize>(self, w: &[Self::W; CC], o: usize) -> [f32; CC];

    /// The weights `w` (outputs `o ..`) as f32 into `dst` (as many as both
    /// hold), each as [`Widen::widen`] gives it.
    fn widen_into(self, w: &[Self::W], o: usize, dst: &mut [f32]);
}

/// f32 weights.
#[derive(Clone, Copy)]
pub(crate) struct F32;

impl Widen for F32 {
    type W = f32;

    #[inline(always)]
    fn widen<const CC: usize>(self, w: &[f32; CC], _o: usize) -> [f32; CC] {
        *w
    }

    #[inline(always)]
    fn widen_into(self, w: &[f32], _o: usize, dst: &mut [f32]) {
        for (d, &v) in dst.iter_mut().zip(w) {
            *d = v;
        }
    }
}

/// IEEE binary16 weights.
#[derive(Clone, Copy)]
pub(crate) struct F16;

impl Widen for F16 {
    type W = u16;

    #[inline(always)]
    fn widen<const CC: usize>(self, w: &[u16; CC], _o: usize) -> [f32; CC] {
        w.map(f16_to_f32)
    }

    /// Without a branch per weight (so that the compiler can vectorise
    /// it), each weight computed all three ways and the right one selected:
    /// normal numbers by `f16_to_f32`'s rebias of the exponent; zeros and
    /// subnormals as `m * 2^-24` (`m < 1024` converts exactly and the product
    /// is a normal f32, so no denormal flushing mode can touch it);
    /// infinities and NaNs with their payload, as `f16_to_f32`.
    #[inline(always)]
    fn widen_into(self, w: &[u16], _o: usize, dst: &mut [f32]) {
        for (dv, &hv) in dst.iter_mut().zip(w) {
            let hv = u32::from(hv);
            let em = hv & 0x7FFF;
            let normal = (em << 13) + ((127 - 15) << 23);
            let sub = (em as f32 * SUBNORMAL_UNIT).to_bits();
            let inf_nan = 0x7F80_0000 | ((em & 0x3FF) << 13);
            let bits = if em < 0x0400 {
                sub
            } else if em < 0x7C00 {
                normal
            } else {
                inf_nan
            };
            *dv = f32::from_bits(((hv & 0x8000) << 16) | bits);
        }
    }
}

/// `2^-24`, the binary16 subnormal step.
const SUBNORMAL_UNIT: f32 = 1.0 / 16_777_216.0;

/// i8 weights times the scale of their output (`scale` holds at least one
/// per output; outputs past it read 0, which the GEMMs rule out).
#[derive(Clone, Copy)]
pub(crate) struct I8<'a> {
    pub scale: &'a [f32],
}

impl<'a> I8<'a> {
    /// The stored weights `q` and their form, as every GEMM reads them:
    /// without a scale per output (`scale.len() < c_out`), no weights (the
    /// outputs get their bias only, as `super::gemm` documents).
    #[inline(always)]
    pub(crate) fn form(q: &'a [i8], scale: &'a [f32], c_out: usize) -> (&'a [i8], I8<'a>) {
        let q = if scale.len() >= c_out { q } else { &[] };
        (q, I8 { scale })
    }
}

impl Widen for I8<'_> {
    type W = i8;

    #[inline(always)]
    fn widen<const CC: usize>(self, w: &[i8; CC], o: usize) -> [f32; CC] {
        let mut v = [0f32; CC];
        if let Some(s) = self.scale.get(o..).and_then(|t| t.first_chunk::<CC>()) {
            for ((d, &q), &sc) in v.iter_mut().zip(w).zip(s) {
                *d = q as f32 * sc;
            }
        }
        v
    }

    #[inline(always)]
    fn widen_into(self, w: &[i8], o: usize, dst: &mut [f32]) {
        let s = self.scale.get(o..).unwrap_or(&[]);
        let n = dst.len().min(w.len());
        let (dst, w) = (&mut dst[..n], &w[..n]);
        if s.len() < n {
            dst.fill(0.0);
            return;
        }
        for ((d, &q), &sc) in dst.iter_mut().zip(w).zip(s) {
            *d = q as f32 * sc;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `widen_into` gives every weight the value of `widen` (all 65 536 f16
    /// patterns, in runs of every alignment; i8 with short scales).
    #[test]
    fn widen_into_matches_widen() {
        let all: [u16; 65_536] = core::array::from_fn(|i| i as u16);
        let mut dst = [0f32; 67];
        for start in (0..all.len()).step_by(61) {
            let run = &all[start..(start + 67).min(all.len())];
            dst.fill(f32::NAN);
            F16.widen_into(run, 0, &mut dst);
            for (d, &h) in dst.iter().zip(run) {
                assert_eq!(
                    d.to_bits(),
                    F16.widen(&[h], 0)[0].to_bits(),
                    "{h:#06x} start {start}"
                );
            }
        }
        let q: [i8; 19] = core::array::from_fn(|i| (i as i8).wrapping_mul(37));
        let scale: [f32; 23] = core::array::from_fn(|i| 0.01 * (i as f32 + 0.5));
        for o in 0..6 {
            let mut d = [f32::NAN; 19];
            I8 { scale: &scale }.widen_into(&q, o, &mut d);
            for (c, v) in d.iter().enumerate() {
                let e = if o + 19 <= scale.len() {
                    I8 { scale: &scale }.widen(&[q[c]], o + c)[0]
                } else {
                    0.0
                };
                assert_eq!(v.to_bits(), e.to_bits(), "o {o} c {c}");
            }
        }
    }
}
