//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong reading datasets or generating synthetic scenes.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be read or written.
    #[error("{path}: file access failed")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The pickle stream ended before the value was complete.
    #[error("{path}: pickle truncated at byte {offset} (needed {needed} more bytes)")]
    PickleTruncated {
        /// The file (or a label for in-memory data).
        path: PathBuf,
        /// Byte offset where more data was expected.
        offset: usize,
        /// How many bytes were missing.
        needed: usize,
    },
    /// An opcode outside the small safe subset this reader accepts.
    #[error("{path}: pickle opcode 0x{opcode:02x} at byte {offset} is not supported")]
    PickleOpcode {
        /// The file.
        path: PathBuf,
        /// The opcode byte.
        opcode: u8,
        /// Its offset.
        offset: usize,
    },
    /// A global (`module.name`) outside the allow-list: refused, never imported or called.
    #[error("{path}: pickle global `{module}.{name}` at byte {offset} is not allowed")]
    PickleGlobal {
        /// The file.
        path: PathBuf,
        /// The module the pickle asked for.
        module: String,
        /// The attribute name.
        name: String,
        /// Its offset.
        offset: usize,
    },
    /// The pickle is well formed opcode by opcode but its structure is not what was expected.
    #[error("{path}: malformed pickle at byte {offset}: {reason}")]
    PickleMalformed {
        /// The file.
        path: PathBuf,
        /// Offset of the opcode being executed.
        offset: usize,
        /// What was wrong.
        reason: String,
    },
    /// A limit that bounds memory (stack depth, memo size, array size) was exceeded.
    #[error("{path}: pickle exceeds the limit on {what} ({limit})")]
    PickleLimit {
        /// The file.
        path: PathBuf,
        /// Which limit.
        what: &'static str,
        /// Its value.
        limit: usize,
    },
    /// A torch `.pth` file that is not the legacy (non-zip) format holding one numpy array.
    #[error("{path}: unsupported torch file: {reason}")]
    TorchFormat {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        reason: String,
    },
    /// A decoded value does not have the layout the dataset needs (missing key, wrong type or shape).
    #[error("{path}: record {index}: {reason}")]
    BadRecord {
        /// The file.
        path: PathBuf,
        /// Index of the record in the file's list (0 when the file holds one value).
        index: usize,
        /// What was wrong.
        reason: String,
    },
    /// A text file (split list, pairs CSV) could not be parsed.
    #[error("{path}:{line}: {reason}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        reason: String,
    },
    /// A point cloud could not be read, written or processed.
    #[error(transparent)]
    Cloud(#[from] se3et_cloud::CloudError),
    /// A pose could not be built or used.
    #[error(transparent)]
    Geometry(#[from] se3et_geometry::GeometryError),
    /// A pair list could not be read by the registration crate's readers.
    #[error(transparent)]
    Registration(#[from] se3et_registration::RegistrationError),
    /// A configuration value is out of range.
    #[error("invalid config: {name} = {value}: {reason}")]
    InvalidConfig {
        /// The field.
        name: &'static str,
        /// Its value, formatted.
        value: String,
        /// Why it is invalid.
        reason: &'static str,
    },
    /// A cloud has too few points for the operation.
    #[error("{what}: {actual} points, need at least {required}")]
    TooFewPoints {
        /// Which cloud.
        what: String,
        /// Minimum.
        required: usize,
        /// Found.
        actual: usize,
    },
    /// A synthetic scene produced no pair in the requested overlap range.
    #[error("synthetic scene {scene}: {reason}")]
    Synthesis {
        /// The scene index.
        scene: usize,
        /// What failed.
        reason: String,
    },
}

/// Shorthand for this crate's results.
pub type Result<T, E = DataError> = std::result::Result<T, E>;
