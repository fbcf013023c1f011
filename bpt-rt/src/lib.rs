//! # bpt-rt: the BPT inference runtime
//!
//! A LiDAR submap goes in, a place descriptor comes out, computed with 1-bit
//! weights and activations in the transformer, in a caller-owned arena whose
//! size is known before the run. `no_std`, no `alloc`, no `unsafe`.
//!
//! The modules follow the model contract (`docs/MODEL-READING.md`):
//!
//! | step | module |
//! |---|---|
//! | raw scan to submap | [`submap`] |
//! | blob, validation, views | [`Model`] (over `bpt_core::format`) |
//! | 1. embedding, 2-4. FPS + kNN grouping, local ops | [`fps`], [`knn`], `group` |
//! | 5. binary transformer, offset attention | `transformer`, [`binary_linear`] |
//! | 6-7. conv_fuse, max-pool, head | `transformer` |
//! | the mean over a few yaw views (outside the contract, opt-in) | [`views`] |
//! | loop closure | [`placedb`] |
//!
//! ```no_run
//! # fn f(blob: &[u8], points: &[[f32; 3]]) -> Result<(), bpt_rt::Error> {
//! let model = bpt_rt::Model::from_bytes(blob)?;          // validated once, zero-copy
//! let mut arena = vec![0u8; model.arena_bytes(points.len())]; // or a static buffer
//! let mut descriptor = [0.0f32; 256];
//! model.describe(points, &mut arena, &mut descriptor)?;
//! # Ok(()) }
//! ```
#![no_std]
#![forbid(unsafe_code)]
#![deny(missing_docs)]

#[cfg(test)]
extern crate std;

pub mod arena;
pub mod binary_linear;
pub mod budget;
pub mod error;
pub mod fps;
mod group;
pub mod knn;
mod model;
pub mod placedb;
pub mod submap;
mod transformer;
pub mod views;

pub use bpt_core::{ModelConfig, Precision};
pub use error::Error;
pub use model::{ArenaPlan, Model, Stage, MAX_COORD, MAX_POINTS};
