//! The error type of the cloud crate.

use std::path::PathBuf;

/// Everything that can go wrong reading, writing or processing a point cloud.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    /// An I/O error on a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}
