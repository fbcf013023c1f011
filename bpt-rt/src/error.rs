//! The runtime's errors.

use bpt_core::FormatError;
use core::fmt;

/// Why [`crate::Model::from_bytes`] or [`crate::Model::describe`] failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum Error {
    /// The blob was rejected.
    Blob(FormatError),
    /// The cloud has fewer points than the model's `s1_points`.
    TooFewPoints {
        /// Points given.
        got: usize,
        /// Points needed (`s1_points`).
        need: usize,
    },
    /// The cloud has more points than the runtime indexes (`u32` indices, [`crate::MAX_POINTS`]).
    TooManyPoints {
        /// Points given.
        got: usize,
    },
    /// A coordinate is NaN, infinite or beyond [`crate::MAX_COORD`] in magnitude.
    BadPoint {
        /// Index of the first offending point.
        index: usize,
    },
    /// The arena is smaller than [`crate::Model::arena_bytes`] for this cloud.
    ArenaTooSmall {
        /// Bytes needed.
        needed: usize,
        /// Bytes given.
        got: usize,
    },
    /// The output slice length is not the model's `d_out`.
    OutputLength {
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// The computation overflowed to a non-finite value (weights or input too large).
    NonFinite,
    /// [`crate::Model::describe_views`] was given no views, more than
    /// [`crate::views::MAX_VIEWS`], or a non-finite angle.
    BadViews {
        /// Views given.
        count: usize,
        /// Index of the first non-finite angle (`None`: the count is wrong).
        index: Option<usize>,
    },
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Blob(e) => write!(f, "{e}"),
            Self::TooFewPoints { got, need } => {
                write!(f, "cloud has {got} points, the model needs at least {need}")
            }
            Self::TooManyPoints { got } => {
                write!(f, "cloud has {got} points, more than the runtime supports")
            }
            Self::BadPoint { index } => write!(
                f,
                "point {index} has a NaN, infinite or out-of-range coordinate"
            ),
            Self::ArenaTooSmall { needed, got } => {
                write!(f, "arena too small: {got} bytes given, {needed} needed")
            }
            Self::OutputLength { expected, got } => {
                write!(
                    f,
                    "descriptor buffer has {got} floats, the model gives {expected}"
                )
            }
            Self::NonFinite => write!(f, "computation produced a non-finite value"),
            Self::BadViews { count, index } => match index {
                Some(i) => write!(f, "view angle {i} of {count} is not finite"),
                None => write!(
                    f,
                    "{count} views given, between 1 and {} needed",
                    crate::views::MAX_VIEWS
                ),
            },
        }
    }
}

impl core::error::Error for Error {}

impl From<FormatError> for Error {
    fn from(e: FormatError) -> Self {
        Error::Blob(e)
    }
}
