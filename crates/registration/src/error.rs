//! The error type of the registration crate.

/// Everything that can go wrong estimating or evaluating a registration.
#[derive(Debug, thiserror::Error)]
pub enum RegistrationError {
    /// Too few correspondences for the estimator.
    #[error("too few correspondences: got {got}, need at least {need}")]
    TooFewCorrespondences {
        /// How many were given.
        got: usize,
        /// How many the estimator needs.
        need: usize,
    },
}
