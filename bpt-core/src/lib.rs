//! # bpt-core: the BPT model blob, bit packing and the compute kernels
//!
//! This crate is the bottom layer of the BPT runtime. It has no `std`, no
//! `alloc`, and no knowledge of the pipeline order; `bpt-rt` builds the
//! network from it.
//!
//! - [`config`]: the model configuration carried by every blob (the sizes of
//!   `docs/MODEL-READING.md` / the model contract).
//! - [`format`]: the blob layout (`docs/FORMAT.md`): a fixed header, the
//!   postcard-encoded configuration, a table of [`format::LayerRecord`]s and
//!   16-byte aligned little-endian sections, closed by a CRC-32. Validation
//!   happens once in [`format::Blob::parse`]; the views it returns are
//!   zero-copy borrows of the blob (usable straight from flash).
//! - [`bits`]: how binary values are packed into `u32` words.
//! - [`kernels`]: popcount dot products (the two forms of the contract) and
//!   the f32 GEMM used by the real-valued layers. Every kernel has a naive
//!   twin in [`kernels::naive`] that the tests compare against.
//! - [`attention`]: the rule that binarizes the attention map without the
//!   tie an f32 quotient leaves at `A = 1/2`.
//! - [`crc32`]: the checksum (IEEE 802.3 polynomial, table-driven, `const`).
//!
//! ## Determinism
//! Binary results are integers and identical everywhere. The f32 kernels
//! compute every output as `bias + x[0]*w[0] + x[1]*w[1] + ...` in ascending
//! input order with one rounding per multiply and per add (no FMA); SIMD
//! lanes run across outputs, never across the summation. So every path gives
//! bit-identical floats, and the bits binarized from them are identical too.
#![no_std]
#![deny(missing_docs)]
#![cfg_attr(
    not(any(target_arch = "x86_64", target_arch = "aarch64")),
    forbid(unsafe_code)
)]

#[cfg(feature = "std")]
extern crate std;

pub mod attention;
pub mod bits;
pub mod config;
pub mod crc32;
pub mod error;
pub mod format;
pub mod kernels;

pub use config::{ModelConfig, Precision, RealDtype};
pub use error::FormatError;
pub use format::Blob;
