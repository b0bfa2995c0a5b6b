//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong setting up, running, checkpointing or resuming a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A file could not be read or written.
    #[error("{path}: file access failed")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A training config file could not be parsed.
    #[error("training config {path}: {message}")]
    ConfigFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// A training config value is invalid.
    #[error("invalid training config: {0}")]
    Config(String),
    /// A fresh run was asked for in a directory that already holds files.
    #[error("run directory {dir} is not empty: resume it with --resume, or pick a new --out")]
    RunDirNotEmpty {
        /// The run directory.
        dir: PathBuf,
    },
    /// `--resume` on a directory without a checkpoint.
    #[error("{path}: no checkpoint to resume (missing file)")]
    NoCheckpoint {
        /// The checkpoint state file that is missing.
        path: PathBuf,
    },
    /// A file that is not a checkpoint of this trainer.
    #[error("{path}: not a se3et-train checkpoint: {reason}")]
    ForeignCheckpoint {
        /// The file.
        path: PathBuf,
        /// What gave it away.
        reason: String,
    },
    /// A checkpoint file whose bytes differ from what the checkpoint recorded (truncated,
    /// overwritten, or from another checkpoint).
    #[error("{path}: corrupt checkpoint file: {reason}")]
    CorruptCheckpoint {
        /// The file.
        path: PathBuf,
        /// What differs.
        reason: String,
    },
    /// A checkpoint written under another configuration than the one beside it.
    #[error("{path}: checkpoint does not match the run's configuration: {reason}")]
    ConfigMismatch {
        /// The file that disagrees.
        path: PathBuf,
        /// What differs.
        reason: String,
    },
    /// A burn record (module or optimiser) could not be encoded or decoded.
    #[error("{path}: {message}")]
    Record {
        /// The record file.
        path: PathBuf,
        /// burn's message.
        message: String,
    },
    /// The registration method labelling pairs could not be set up.
    #[error("teacher: {0}")]
    Teacher(String),
    /// The network failed (config, weights, forward, loss).
    #[error(transparent)]
    Model(#[from] se3et_model::ModelError),
    /// The data stream failed.
    #[error(transparent)]
    Data(#[from] se3et_data::DataError),
    /// Pyramid construction or calibration failed.
    #[error(transparent)]
    Cloud(#[from] se3et_cloud::CloudError),
    /// A validation pair list could not be read.
    #[error(transparent)]
    Registration(#[from] se3et_registration::RegistrationError),
    /// The loss or a gradient became NaN or infinite.
    #[error("step {step}: {what} is not finite ({value})")]
    NonFinite {
        /// The step (1-based) at which it happened.
        step: usize,
        /// `loss` or `gradient norm`.
        what: &'static str,
        /// The value.
        value: f64,
    },
    /// The PNG plot could not be drawn.
    #[error("{path}: plot failed: {message}")]
    Plot {
        /// The PNG file.
        path: PathBuf,
        /// The drawing backend's message.
        message: String,
    },
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, TrainError>;

/// A closure mapping an I/O error on `path` to [`TrainError::Io`].
pub(crate) fn io_error(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> TrainError {
    let path = path.to_path_buf();
    move |source| TrainError::Io { path, source }
}
