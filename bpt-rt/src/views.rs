//! Multi-view descriptors: the mean of the descriptors of a cloud turned by
//! a few yaw angles ([`Model::describe_views`]).
//!
//! This is **outside the model contract** (MODEL.md defines one pass per
//! cloud): an opt-in way to spend more time per submap for a steadier
//! descriptor. A binary model's descriptor moves more with a small change of
//! view than its full-precision counterpart's, and averaging a few views
//! takes part of that out (models/MODEL_CARD.md, "After v8: the descriptor
//! over a few views"). A database and its queries must use the same views.
//!
//! Each view is computed by [`Model::describe`] on a rotated copy of the
//! cloud, `(c x - s y, s x + c y, z)` with `c = cos(yaw)`, `s = sin(yaw)`
//! (`libm`, the same bits on every target), in the caller's arena; the
//! descriptors are summed in view order (starting from the first view's) and
//! the sum divided by the number of views. The view `0.0` rotates nothing,
//! so `describe_views(p, &[0.0])` is `describe(p)` bit for bit.

use crate::arena::{Carver, ALIGN};
use crate::error::Error;
use crate::model::Model;

/// Largest number of views [`Model::describe_views`] takes.
pub const MAX_VIEWS: usize = 64;

/// The rotated copy of the cloud and the sum of the descriptors, carved
/// off the front of the arena (the same code counts and carves).
fn carve_views<'c>(
    c: &mut Carver<'c>,
    n: usize,
    d_out: usize,
) -> Result<(&'c mut [[f32; 3]], &'c mut [f32]), Error> {
    Ok((c.take(n)?, c.take(d_out)?))
}

impl<'a> Model<'a> {
    /// Arena bytes [`Model::describe_views`] needs on top of the
    /// single-view arena for `n` points: the rotated copy of the cloud and
    /// the sum of the descriptors (`usize::MAX` on overflow).
    pub fn views_extra_bytes(&self, n: usize) -> usize {
        let mut c = Carver::counting();
        match carve_views(&mut c, n, self.d_out()) {
            Ok(_) => c.used().saturating_add(ALIGN),
            Err(_) => usize::MAX,
        }
    }

    /// Arena bytes [`Model::describe_views`] needs for `n` points (the
    /// compact plan; with [`Model::arena_bytes_views_fast`] it runs the fast
    /// plan, the same descriptor).
    pub fn arena_bytes_views(&self, n: usize) -> usize {
        self.arena_bytes(n)
            .saturating_add(self.views_extra_bytes(n))
    }

    /// Arena bytes with which [`Model::describe_views`] runs the fast plan.
    pub fn arena_bytes_views_fast(&self, n: usize) -> usize {
        self.arena_bytes_fast(n)
            .saturating_add(self.views_extra_bytes(n))
    }

    /// The mean of the descriptors of `points` turned about z by each angle
    /// of `yaws` (radians), into `out` (`d_out` floats), using only `arena`
    /// (at least [`Model::arena_bytes_views`] of `points.len()`). Outside
    /// the model contract (see the module docs). Never allocates, never
    /// panics: no views, more than [`MAX_VIEWS`] or a non-finite angle is
    /// [`Error::BadViews`]; the cloud's errors are [`Model::describe`]'s, of
    /// the turned copy (a point within [`crate::MAX_COORD`] whose turned x or
    /// y exceeds it, up to `sqrt 2` times larger, is [`Error::BadPoint`]).
    pub fn describe_views(
        &self,
        points: &[[f32; 3]],
        yaws: &[f32],
        arena: &mut [u8],
        out: &mut [f32],
    ) -> Result<(), Error> {
        let d_out = self.d_out();
        if out.len() != d_out {
            return Err(Error::OutputLength {
                expected: d_out,
                got: out.len(),
            });
        }
        if yaws.is_empty() || yaws.len() > MAX_VIEWS {
            return Err(Error::BadViews {
                count: yaws.len(),
                index: None,
            });
        }
        if let Some(index) = yaws.iter().position(|y| !y.is_finite()) {
            return Err(Error::BadViews {
                count: yaws.len(),
                index: Some(index),
            });
        }
        let n = points.len();
        let needed = self.arena_bytes_views(n);
        if arena.len() < needed {
            return Err(Error::ArenaTooSmall {
                needed,
                got: arena.len(),
            });
        }
        let mut carver = Carver::aligned(arena, needed)?;
        let (copy, sum) = carve_views(&mut carver, n, d_out)?;
        let rest = carver.into_rest();
        for (v, &yaw) in yaws.iter().enumerate() {
            let (s, c) = (libm::sinf(yaw), libm::cosf(yaw));
            if s == 0.0 && c == 1.0 {
                // no rotation: the points as given (not `1 x - 0 y`, which
                // would turn a -0.0 coordinate into +0.0)
                copy.copy_from_slice(points);
            } else {
                for (q, p) in copy.iter_mut().zip(points) {
                    *q = [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]];
                }
            }
            self.describe(copy, rest, out)?;
            if v == 0 {
                // the first view as it is (not 0.0 + x, which turns -0.0 into +0.0)
                sum.copy_from_slice(out);
            } else {
                for (a, &x) in sum.iter_mut().zip(out.iter()) {
                    *a += x;
                }
            }
        }
        let k = yaws.len() as f32;
        for (o, &a) in out.iter_mut().zip(sum.iter()) {
            *o = a / k;
        }
        if out.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite);
        }
        Ok(())
    }
}
