//! The crate's error type.

use thiserror::Error;

/// Everything that can go wrong in se3et-geometry: malformed or degenerate input, never an internal failure.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GeometryError {
    /// Two inputs that must pair up element for element have different lengths.
    #[error("length mismatch for {what}: expected {expected}, got {actual}")]
    LengthMismatch {
        /// Which input disagrees (e.g. "ref_ points", "weights").
        what: &'static str,
        /// The length it must have.
        expected: usize,
        /// The length it has.
        actual: usize,
    },
    /// Fewer (positively weighted) points than the problem needs.
    #[error("too few points: need at least {required} with positive weight, got {actual}")]
    TooFewPoints {
        /// The minimum count.
        required: usize,
        /// The count given.
        actual: usize,
    },
    /// A NaN or infinite value.
    #[error("non-finite value in {what} at index {index}")]
    NonFinite {
        /// Which input holds it (e.g. "src points", "weights", "matrix").
        what: &'static str,
        /// Index of the offending element (for matrices: column-major entry index).
        index: usize,
    },
    /// A weight below zero.
    #[error("negative weight {value} at index {index}")]
    NegativeWeight {
        /// Index of the weight.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// The weights sum to zero (or to a subnormal number), so no weighted mean exists.
    #[error("total weight is numerically zero ({total})")]
    ZeroTotalWeight {
        /// The sum of the weights.
        total: f64,
    },
    /// The input does not determine the answer (coincident or collinear points, rank-deficient covariance).
    #[error("degenerate input: {reason}")]
    DegenerateInput {
        /// What is degenerate, with the measured quantity.
        reason: String,
    },
    /// A matrix that should be a rigid transform or rotation is not one.
    #[error("invalid matrix: {reason}")]
    InvalidMatrix {
        /// What is wrong, with the measured quantity.
        reason: String,
    },
    /// An Euler axis sequence that scipy's `Rotation.from_euler` would reject.
    #[error(
        "invalid Euler sequence {seq:?}: need 3 axes from xyz (extrinsic) or XYZ (intrinsic), no two adjacent equal"
    )]
    InvalidEulerSequence {
        /// The sequence given.
        seq: String,
    },
    /// A set of rotations and anchors given to `RotationGroup::new` is not a finite rotation group acting on them.
    #[error("not a rotation group: {reason}")]
    NotAGroup {
        /// Which property fails, and for which elements.
        reason: String,
    },
}
