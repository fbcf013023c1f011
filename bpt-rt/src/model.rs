//! [`Model`]: a validated blob and the pipeline that turns a cloud into its descriptor.

use crate::arena::{Carver, ALIGN};
use crate::error::Error;
use crate::group::{self, GroupScratch};
use crate::transformer::{self, BinaryInput, BinaryScratch, FpInput, FpScratch};
use bpt_core::format::Transformer;
use bpt_core::{Blob, ModelConfig};

/// Largest number of points per cloud (indices are `u32`).
pub const MAX_POINTS: usize = 1 << 24;
/// Largest coordinate magnitude accepted (keeps squared distances finite).
pub const MAX_COORD: f32 = 1.0e15;

/// A model read in place from a blob (flash or RAM); cheap to copy.
#[derive(Clone, Copy, Debug)]
pub struct Model<'a> {
    blob: Blob<'a>,
}

/// A point of the pipeline reached, for timing probes ([`Model::describe_probed`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum Stage {
    /// Input checks done, about to start.
    Start,
    /// Stage 1 (FPS, kNN, embedding of the neighbours, local op) done.
    Stage1,
    /// Stage 2 done (`F1` ready).
    Stage2,
    /// The transformer module done (pt_last and the attention blocks).
    Transformer,
    /// conv_fuse, max-pool and head done.
    Fuse,
}

/// Arena bytes per pipeline phase for one cloud size (all in bytes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ArenaPlan {
    /// Buffers live from stage 2 to the end: the transformer's input (`F1`, `Z`).
    pub transformer_input: usize,
    /// Stage-1 centroids and tokens, live through stage 2.
    pub stage1_tokens: usize,
    /// Stage-1 scratch (FPS distances, one centroid's neighbourhood).
    pub stage1_scratch: usize,
    /// Stage-2 scratch.
    pub stage2_scratch: usize,
    /// Transformer scratch (the real `x`, bit matrices, one attention row).
    pub transformer_scratch: usize,
    /// Total: the size [`Model::describe`] needs, alignment slack included.
    pub total: usize,
}

impl<'a> Model<'a> {
    /// Validates `bytes` (see [`bpt_core::Blob::parse`]) and keeps zero-copy views.
    pub fn from_bytes(bytes: &'a [u8]) -> Result<Self, Error> {
        Ok(Model {
            blob: Blob::parse(bytes)?,
        })
    }

    /// The model configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.blob.config
    }

    /// The validated blob view (layer weights, for tools and tests).
    pub fn blob(&self) -> &Blob<'a> {
        &self.blob
    }

    /// Descriptor length.
    pub fn d_out(&self) -> usize {
        self.blob.config.d_out as usize
    }

    /// Arena bytes [`Model::describe`] needs for a cloud of `n` points (the
    /// compact plan: the least memory).
    pub fn arena_bytes(&self, n: usize) -> usize {
        self.arena_plan(n, false).total
    }

    /// Arena bytes with which [`Model::describe`] runs the *fast* plan: the
    /// grouping convs' `U f_j` computed once per point into a table instead of
    /// once per neighbour. Same descriptor, bit for bit; more memory.
    pub fn arena_bytes_fast(&self, n: usize) -> usize {
        self.arena_plan(n, true).total
    }

    /// The arena split by phase for `n` points (see [`ArenaPlan`]), for the
    /// compact or the fast plan.
    pub fn arena_plan(&self, n: usize, fast: bool) -> ArenaPlan {
        let mut plan = ArenaPlan::default();
        let mut c = Carver::counting();
        // Counting never fails except on arithmetic overflow; report that as usize::MAX.
        match self.pipeline(&mut c, &[], n, &mut [], fast, Some(&mut plan), &mut |_| {}) {
            Ok(()) => plan,
            Err(_) => ArenaPlan {
                total: usize::MAX,
                ..plan
            },
        }
    }

    /// Computes the descriptor of `points` into `out` (`d_out` floats), using
    /// only `arena` (at least [`Model::arena_bytes`] of `points.len()`) for
    /// working memory. Never allocates, never panics. With an arena of at
    /// least [`Model::arena_bytes_fast`] it runs the fast plan (same result).
    pub fn describe(
        &self,
        points: &[[f32; 3]],
        arena: &mut [u8],
        out: &mut [f32],
    ) -> Result<(), Error> {
        self.describe_probed(points, arena, out, &mut |_| {})
    }

    /// [`Model::describe`], calling `probe` as each [`Stage`] is reached (for
    /// per-stage timing; the probe must not assume anything about the data).
    pub fn describe_probed(
        &self,
        points: &[[f32; 3]],
        arena: &mut [u8],
        out: &mut [f32],
        probe: &mut dyn FnMut(Stage),
    ) -> Result<(), Error> {
        let cfg = &self.blob.config;
        if out.len() != cfg.d_out as usize {
            return Err(Error::OutputLength {
                expected: cfg.d_out as usize,
                got: out.len(),
            });
        }
        let n = points.len();
        if n < cfg.s1_points as usize {
            return Err(Error::TooFewPoints {
                got: n,
                need: cfg.s1_points as usize,
            });
        }
        if n > MAX_POINTS {
            return Err(Error::TooManyPoints { got: n });
        }
        if let Some(index) = points
            .iter()
            .position(|p| !p.iter().all(|v| v.is_finite() && v.abs() <= MAX_COORD))
        {
            return Err(Error::BadPoint { index });
        }
        let needed = self.arena_bytes(n);
        if arena.len() < needed {
            return Err(Error::ArenaTooSmall {
                needed,
                got: arena.len(),
            });
        }
        let fast = arena.len() >= self.arena_bytes_fast(n);
        let mut c = Carver::aligned(arena, needed)?;
        probe(Stage::Start);
        self.pipeline(&mut c, points, n, out, fast, None, probe)?;
        if out.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite);
        }
        Ok(())
    }

    /// The pipeline, once for counting (`c` counting, no computation) and once
    /// for real: the same carving sequence both times.
    #[allow(clippy::too_many_arguments)]
    fn pipeline(
        &self,
        c: &mut Carver<'_>,
        points: &[[f32; 3]],
        n: usize,
        out: &mut [f32],
        fast: bool,
        mut plan: Option<&mut ArenaPlan>,
        probe: &mut dyn FnMut(Stage),
    ) -> Result<(), Error> {
        let blob = &self.blob;
        let cfg = &blob.config;
        let real = c.is_real();
        let (s1, c1, c2) = (cfg.s1_points as usize, cfg.c1 as usize, cfg.c2 as usize);
        let mut record = |f: &mut dyn FnMut(&mut ArenaPlan)| {
            if let Some(p) = plan.as_deref_mut() {
                f(p);
            }
        };

        let start = c.used();
        let (mut bin_in, mut fp_in) = match blob.transformer {
            Transformer::Binary(_) => (Some(BinaryInput::carve(c, cfg)?), None),
            Transformer::Fp(_) => (None, Some(FpInput::carve(c, cfg)?)),
        };
        let after_input = c.used();
        record(&mut |p| p.transformer_input = after_input - start);

        {
            let mut c12 = c.sub();
            let idx1: &mut [u32] = c12.take(s1)?;
            let xyz1: &mut [[f32; 3]] = c12.take(s1)?;
            let tokens1: &mut [f32] = c12.take(s1 * c1)?;
            let after_tokens = c12.used();
            record(&mut |p| p.stage1_tokens = after_tokens - after_input);
            {
                let mut s = c12.sub();
                let mut scratch = GroupScratch::carve(&mut s, blob, 0, n, fast)?;
                let used = s.used();
                record(&mut |p| p.stage1_scratch = used - after_tokens);
                if real {
                    group::stage1(blob, points, idx1, xyz1, tokens1, &mut scratch);
                    probe(Stage::Stage1);
                }
                let peak = s.peak();
                c12.join(peak);
            }
            {
                let mut s = c12.sub();
                let idx2: &mut [u32] = s.take(cfg.s2_points as usize)?;
                let row: &mut [f32] = s.take(c2)?;
                let mut scratch = GroupScratch::carve(&mut s, blob, 1, s1, fast)?;
                let used = s.used();
                record(&mut |p| p.stage2_scratch = used - after_tokens);
                if real {
                    match (&blob.transformer, bin_in.as_mut(), fp_in.as_mut()) {
                        (Transformer::Binary(t), Some(bi), _) => {
                            group::stage2(blob, xyz1, tokens1, idx2, &mut scratch, row, |tok, r| {
                                bi.emit(t, cfg, tok, r)
                            })
                        }
                        (_, _, Some(fi)) => {
                            group::stage2(blob, xyz1, tokens1, idx2, &mut scratch, row, |tok, r| {
                                fi.emit(cfg, tok, r)
                            })
                        }
                        _ => {}
                    }
                    probe(Stage::Stage2);
                }
                let peak = s.peak();
                c12.join(peak);
            }
            let peak = c12.peak();
            c.join(peak);
        }
        {
            let mut s = c.sub();
            match (&blob.transformer, bin_in.as_mut(), fp_in.as_mut()) {
                (Transformer::Binary(t), Some(bi), _) => {
                    let mut scratch = BinaryScratch::carve(&mut s, cfg)?;
                    if real {
                        transformer::run_binary(
                            t,
                            blob.head.as_ref(),
                            cfg,
                            bi,
                            &mut scratch,
                            out,
                            probe,
                        );
                    }
                }
                (Transformer::Fp(t), _, Some(fi)) => {
                    let mut scratch = FpScratch::carve(&mut s, cfg)?;
                    if real {
                        transformer::run_fp(
                            t,
                            blob.head.as_ref(),
                            cfg,
                            fi,
                            &mut scratch,
                            out,
                            probe,
                        );
                    }
                }
                _ => {}
            }
            let used = s.used();
            record(&mut |p| p.transformer_scratch = used - after_input);
            let peak = s.peak();
            c.join(peak);
        }
        let total = c.peak() + ALIGN;
        record(&mut |p| p.total = total);
        Ok(())
    }
}
