//! [`SubmapError`].

use core::fmt;

/// Errors of the submap builder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum SubmapError {
    /// The scratch buffer is too small for the configuration.
    ScratchTooSmall {
        /// Bytes needed for a buffer of any alignment
        /// ([`submap_scratch_bytes`](super::submap_scratch_bytes)).
        needed: usize,
        /// Bytes given.
        got: usize,
    },
    /// The output slice does not hold exactly `n_points` points.
    OutputLength {
        /// `n_points` of the configuration.
        expected: usize,
        /// Length of the given slice.
        got: usize,
    },
    /// No point survived the non-finite filter, range/height crop and
    /// ground removal (empty scan, all returns invalid, everything on the
    /// ground): no submap can be formed. Returned by `finish`, which has
    /// then reset the builder.
    NoPoints,
    /// A configuration field is out of its valid range.
    InvalidConfig {
        /// Which field and what it must satisfy.
        reason: &'static str,
    },
}

impl fmt::Display for SubmapError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SubmapError::ScratchTooSmall { needed, got } => {
                write!(
                    f,
                    "submap scratch too small: {got} bytes given, {needed} needed"
                )
            }
            SubmapError::OutputLength { expected, got } => {
                write!(f, "submap output holds {got} points, expected {expected}")
            }
            SubmapError::NoPoints => f.write_str("no points left after filtering"),
            SubmapError::InvalidConfig { reason } => {
                write!(f, "invalid submap config: {reason}")
            }
        }
    }
}

impl core::error::Error for SubmapError {}
