//! The error type of the model crate.

use std::path::PathBuf;

/// Everything that can go wrong building, loading or running the network.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A configuration value is invalid.
    #[error("invalid config: {0}")]
    Config(String),

    /// A configuration file could not be read or parsed.
    #[error("config file {path}: {message}")]
    ConfigFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },

    /// A file could not be read or written.
    #[error("{path}: file access failed")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },

    /// A safetensors file is malformed or holds a tensor of an unsupported dtype.
    #[error("safetensors file {path}: {message}")]
    Safetensors {
        /// The file (or a description of the in-memory source).
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },

    /// The weights lack parameters the model needs.
    #[error("weights {path}: {} missing key(s): {}", keys.len(), keys.join(", "))]
    MissingKeys {
        /// The weights file.
        path: PathBuf,
        /// The missing keys (official names), sorted.
        keys: Vec<String>,
    },

    /// The weights hold keys the model does not know.
    #[error("weights {path}: {} unexpected key(s): {}", keys.len(), keys.join(", "))]
    UnexpectedKeys {
        /// The weights file.
        path: PathBuf,
        /// The unexpected keys (official names), sorted.
        keys: Vec<String>,
    },

    /// Tensors in the weights have the wrong shape or dtype.
    #[error("weights {path}: wrong shape or dtype: {}", mismatches.join("; "))]
    ShapeMismatch {
        /// The weights file.
        path: PathBuf,
        /// One line per offending key: `key: expected [..], found [..]`.
        mismatches: Vec<String>,
    },

    /// A frozen, geometry-derived table in the weights differs from the recomputed one.
    #[error(
        "weights {path}: frozen table {key} does not match the model config ({difference}): weights of another config?"
    )]
    DerivedTableMismatch {
        /// The weights file.
        path: PathBuf,
        /// The official key of the table.
        key: String,
        /// How: its shape, its dtype, or the largest absolute difference of its values.
        difference: String,
    },

    /// An input to the network is unusable (empty, too small, not finite, inconsistent).
    #[error("invalid input: {0}")]
    InvalidInput(String),

    /// A pose could not be estimated.
    #[error("pose estimation failed: {0}")]
    Pose(String),

    /// RANSAC failed.
    #[error("RANSAC: {0}")]
    Registration(#[from] se3et_registration::RegistrationError),

    /// Building the neighbour pyramid failed.
    #[error("pyramid: {0}")]
    Cloud(#[from] se3et_cloud::CloudError),
}
