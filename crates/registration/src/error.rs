//! The error type of the registration crate.

use std::path::PathBuf;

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
    /// A cloud has fewer points than a stage needs.
    #[error("{what} has {got} points, need at least {need}")]
    TooFewPoints {
        /// Which input.
        what: &'static str,
        /// How many it has.
        got: usize,
        /// How many the stage needs.
        need: usize,
    },
    /// Building a search index failed.
    #[error("could not build a search index: {reason}")]
    Index {
        /// The index library's message.
        reason: String,
    },
    /// A stage of the FPFH pipeline failed.
    #[error("FPFH pipeline, stage `{stage}`: {reason}")]
    Pipeline {
        /// The stage (e.g. "voxel", "ransac").
        stage: &'static str,
        /// What went wrong.
        reason: String,
    },
    /// An input point (or normal) has a NaN or infinite coordinate.
    #[error("{what}: entry {index} is not finite")]
    NonFinite {
        /// Which input ("src_points", "ref_normals", ...).
        what: &'static str,
        /// Index of the first offending entry.
        index: usize,
    },
    /// Two inputs that must have the same length do not.
    #[error("{what}: lengths differ ({left} vs {right})")]
    LengthMismatch {
        /// Which pair of inputs.
        what: &'static str,
        /// Length of the first input.
        left: usize,
        /// Length of the second input.
        right: usize,
    },
    /// A correspondence index points outside its cloud.
    #[error("{what}: index {index} out of range for {len} points")]
    IndexOutOfRange {
        /// Which side ("src" or "ref").
        what: &'static str,
        /// The offending index.
        index: usize,
        /// Number of points of that cloud.
        len: usize,
    },
    /// An input cloud is empty where points are needed.
    #[error("{what} is empty")]
    EmptyInput {
        /// Which input.
        what: &'static str,
    },
    /// A configuration value is out of its valid range.
    #[error("invalid configuration: {field} {reason}")]
    InvalidConfig {
        /// The offending field.
        field: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// Point-to-plane ICP was asked for without reference normals.
    #[error("point-to-plane ICP needs reference normals")]
    MissingNormals,
    /// A file could not be read.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A benchmark file is malformed.
    #[error("{path}:{line}: {reason}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number of the problem.
        line: usize,
        /// What is wrong.
        reason: String,
    },
}
