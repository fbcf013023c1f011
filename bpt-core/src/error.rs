//! Errors of blob validation.

use core::fmt;

/// Why a blob was rejected by [`crate::Blob::parse`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum FormatError {
    /// Fewer bytes than the fixed header and checksum need.
    TooShort {
        /// Bytes present.
        len: usize,
    },
    /// The first four bytes are not `BPTM`.
    BadMagic,
    /// A format version this build does not read.
    UnsupportedVersion {
        /// Version found in the header.
        found: u16,
    },
    /// The header's total length differs from the slice length.
    LengthMismatch {
        /// Length the header declares.
        declared: usize,
        /// Length of the bytes given.
        actual: usize,
    },
    /// The CRC-32 over the blob does not match the stored one.
    Checksum {
        /// Checksum stored in the blob.
        stored: u32,
        /// Checksum computed over the bytes.
        computed: u32,
    },
    /// The blob does not start on a 4-byte boundary, so it cannot be read in place.
    Misaligned,
    /// A header field that must be zero is not, or the header is malformed.
    BadHeader {
        /// Which field.
        what: &'static str,
    },
    /// The postcard-encoded configuration cannot be decoded.
    BadConfig,
    /// The configuration's sizes are out of range or disagree.
    InconsistentConfig {
        /// What disagrees.
        what: &'static str,
    },
    /// The layer table does not list the layers the configuration implies.
    BadLayerTable {
        /// Index of the offending record.
        index: u8,
        /// What is wrong with it.
        what: &'static str,
    },
    /// A section lies outside the data area or is not 16-byte aligned.
    SectionOutOfRange {
        /// Index of the layer record that names the section.
        index: u8,
    },
    /// A stored weight, scale, alpha or threshold is NaN or infinite.
    NonFinite {
        /// Index of the layer record.
        index: u8,
    },
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::TooShort { len } => write!(f, "blob too short ({len} bytes)"),
            Self::BadMagic => write!(f, "not a BPT model blob (bad magic)"),
            Self::UnsupportedVersion { found } => write!(f, "unsupported blob version {found}"),
            Self::LengthMismatch { declared, actual } => {
                write!(f, "blob length {actual} differs from the declared {declared} (truncated?)")
            }
            Self::Checksum { stored, computed } => write!(
                f,
                "checksum mismatch (stored {stored:#010x}, computed {computed:#010x}): corrupted blob"
            ),
            Self::Misaligned => write!(f, "blob not 4-byte aligned in memory"),
            Self::BadHeader { what } => write!(f, "bad blob header: {what}"),
            Self::BadConfig => write!(f, "bad model configuration in blob header"),
            Self::InconsistentConfig { what } => write!(f, "inconsistent model configuration: {what}"),
            Self::BadLayerTable { index, what } => write!(f, "bad layer table entry {index}: {what}"),
            Self::SectionOutOfRange { index } => {
                write!(f, "section of layer {index} out of range or misaligned")
            }
            Self::NonFinite { index } => write!(f, "layer {index} holds a non-finite value"),
        }
    }
}

impl core::error::Error for FormatError {}
