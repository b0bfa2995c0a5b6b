//! The error type of the cloud crate.

use std::path::PathBuf;

/// Everything that can go wrong reading, writing or processing a point cloud.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    /// An I/O error on a file.
    #[error("{path}: file access failed")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file extension names no supported format (and none was given explicitly).
    #[error(
        "{}: cannot tell the point cloud format from the extension (expected .ply, .pcd, .npy, .xyz, .txt, .csv or .bin)",
        path.display()
    )]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
    /// A missing, malformed or self-contradictory header.
    #[error("{}: bad header: {reason}", path.display())]
    BadHeader {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A field or property type that the format reader does not know.
    #[error("{}: unsupported type `{type_name}` for field `{field}`", path.display())]
    UnsupportedType {
        /// The file.
        path: PathBuf,
        /// The field (property) name.
        field: String,
        /// The type as written in the file.
        type_name: String,
    },
    /// A required field (x, y or z) is absent.
    #[error("{}: missing field `{field}`", path.display())]
    MissingField {
        /// The file.
        path: PathBuf,
        /// The absent field.
        field: String,
    },
    /// The data ends before the number of items its header declares.
    #[error("{}: truncated {what}: expected {expected} {unit}, found {found}", path.display())]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Which data ("binary data", "ascii data", ...).
        what: &'static str,
        /// Items the header declares.
        expected: usize,
        /// Complete items present.
        found: usize,
        /// What an item is ("vertices", "points", "rows").
        unit: String,
    },
    /// More data follows than the header declares.
    #[error(
        "{}: more data than declared: header declares {declared} {unit}, followed by {extra}",
        path.display()
    )]
    TooMuchData {
        /// The file.
        path: PathBuf,
        /// Items the header declares.
        declared: usize,
        /// What an item is.
        unit: String,
        /// What follows ("16 bytes", "3 lines").
        extra: String,
    },
    /// An ascii data line that is not valid UTF-8.
    #[error("{}: line {line} is not valid UTF-8", path.display())]
    InvalidUtf8 {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
    },
    /// A token that is not a number of the expected kind.
    #[error("{}: line {line}: `{token}` is not a valid number", path.display())]
    InvalidNumber {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The offending token (shortened to 40 characters).
        token: String,
    },
    /// An ascii data line with the wrong number of columns.
    #[error("{}: line {line}: expected {expected} columns, found {found}", path.display())]
    ColumnCount {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// Columns required.
        expected: usize,
        /// Columns present.
        found: usize,
    },
    /// A value in binary data that cannot be valid (e.g. a negative list length).
    #[error("{}: bad data: {reason}", path.display())]
    BadData {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A `.npy` element type other than little/big-endian f32 or f64.
    #[error("{}: unsupported npy dtype `{descr}` (expected <f4, >f4, <f8 or >f8)", path.display())]
    NpyDtype {
        /// The file.
        path: PathBuf,
        /// The dtype descriptor as written.
        descr: String,
    },
    /// A `.npy` array that is not two-dimensional with at least 3 columns.
    #[error("{}: unsupported npy shape {shape:?} (expected (N, 3) or wider)", path.display())]
    NpyShape {
        /// The file.
        path: PathBuf,
        /// The shape as written.
        shape: Vec<usize>,
    },
    /// A KITTI velodyne `.bin` whose length is not a whole number of 16-byte points.
    #[error(
        "{}: KITTI .bin length {len} bytes is not a multiple of 16 (4 f32 per point)",
        path.display()
    )]
    BinLength {
        /// The file.
        path: PathBuf,
        /// File length in bytes.
        len: usize,
    },
    /// Corrupt LZF stream in a PCD `binary_compressed` file.
    #[error("{}: corrupt binary_compressed data: {reason}", path.display())]
    Decompress {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A cloud attribute whose length differs from the number of points (when writing).
    #[error("{}: {attribute} has {found} entries but the cloud has {expected} points", path.display())]
    AttributeLength {
        /// The file being written.
        path: PathBuf,
        /// Which attribute ("normals", "colors", "intensity").
        attribute: &'static str,
        /// Number of points.
        expected: usize,
        /// Number of attribute entries.
        found: usize,
    },
    /// A format/encoding pair that cannot be written (e.g. XYZ in binary).
    #[error("{}: cannot write {format} with encoding {encoding}", path.display())]
    UnsupportedEncoding {
        /// The file being written.
        path: PathBuf,
        /// The format.
        format: crate::io::Format,
        /// The encoding asked for.
        encoding: crate::io::Encoding,
    },
    /// A voxel size that is NaN, infinite, zero or negative.
    #[error("invalid voxel size {voxel_size_m} m: must be finite and positive")]
    InvalidVoxelSize {
        /// The rejected voxel size (metres).
        voxel_size_m: f32,
    },
    /// A point with a NaN or infinite coordinate.
    #[error("{what}: point {index} has a non-finite coordinate {point:?}")]
    NonFinitePoint {
        /// Which cloud (e.g. "ref points").
        what: String,
        /// The offending point's index.
        index: usize,
        /// Its coordinates.
        point: [f32; 3],
    },
    /// A cloud with no points where at least one is needed.
    #[error("{what}: the cloud is empty")]
    EmptyCloud {
        /// Which cloud.
        what: String,
    },
    /// A configuration value that cannot be used.
    #[error("invalid configuration: {reason}")]
    InvalidConfig {
        /// What is wrong.
        reason: String,
    },
    /// Neighbour-limit calibration was given no cloud pairs.
    #[error("neighbour-limit calibration needs at least one cloud pair, got none")]
    NoCalibrationData,
}
