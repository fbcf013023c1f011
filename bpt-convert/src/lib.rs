//! # bpt-convert: the host side of bpt
//!
//! Converts trained PCT/BPT checkpoints (safetensors) into model blobs and
//! runs them: `convert`, `describe`, and the float references the tests
//! compare the runtime against.
pub mod accumulate;
pub mod baseline;
pub mod bench;
pub mod blobfile;
pub mod checkpoint;
pub mod cloud;
pub mod convert;
pub mod csv;
pub mod dataset;
pub mod demo;
pub mod eval;
pub mod reference;
pub mod report;
pub mod submap_cmd;
