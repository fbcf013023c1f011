//! Which descriptor a command computes: the model contract's (one view,
//! `Model::describe`) or the mean over yaw views (`Model::describe_views`,
//! outside the contract; the `--yaw-views` option of `describe`, `eval` and
//! `demo`). One place picks the arena size and the call for both.

use bpt_rt::{Error, Model};

/// The views a descriptor is computed over; the default is one view.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Views(Option<Vec<f32>>);

impl Views {
    /// The mean over these yaw angles, in radians.
    pub fn radians(yaws: &[f32]) -> Self {
        Views(Some(yaws.to_vec()))
    }

    /// From a `--yaw-views` option (degrees; `None`: one view), converted
    /// with `f32::to_radians`.
    pub fn from_degrees(deg: Option<&[f32]>) -> Self {
        Views(deg.map(|v| v.iter().map(|d| d.to_radians()).collect()))
    }

    /// The yaw angles in radians (`None`: one view).
    pub fn yaws(&self) -> Option<&[f32]> {
        self.0.as_deref()
    }

    /// Arena bytes for `n` points (the compact plan).
    pub fn arena_bytes(&self, model: &Model<'_>, n: usize) -> usize {
        match self.0 {
            Some(_) => model.arena_bytes_views(n),
            None => model.arena_bytes(n),
        }
    }

    /// Arena bytes with which the fast plan runs (the same descriptor).
    pub fn arena_bytes_fast(&self, model: &Model<'_>, n: usize) -> usize {
        match self.0 {
            Some(_) => model.arena_bytes_views_fast(n),
            None => model.arena_bytes_fast(n),
        }
    }

    /// The descriptor of `points` into `out`.
    pub fn describe(
        &self,
        model: &Model<'_>,
        points: &[[f32; 3]],
        arena: &mut [u8],
        out: &mut [f32],
    ) -> Result<(), Error> {
        match &self.0 {
            Some(y) => model.describe_views(points, y, arena, out),
            None => model.describe(points, arena, out),
        }
    }
}
