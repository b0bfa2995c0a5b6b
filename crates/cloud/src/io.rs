//! Point cloud file formats: PLY, PCD, NPY, XYZ/TXT and KITTI velodyne `.bin`.
//!
//! ```text
//! bytes --(Format from extension or explicit)--> format parser --> CloudFile { cloud, format, encoding, fields }
//!                                                                  \-> checks: not empty, finite coordinates
//! PointCloud --(Format, Encoding)--> encoder --> bytes
//! ```
//!
//! The parsers are written here rather than taken from `ply-rs-bw` / `pcd-rs` so that every malformed input maps to
//! one structured [`CloudError`] variant naming the file and the problem (declared vs found counts, line numbers,
//! point indices) and so that the code the fuzz targets exercise is the code we ship; the formats are small. PCD
//! `binary_compressed` uses LZF, whose Rust crate (`lzf`) is deprecated, so a bounds-checked LZF codec lives in the
//! private `lzf` module. Every parser works on a byte slice ([`decode`]) so that it can be fuzzed without files
//! (`fuzz/` at the repository root).
//!
//! What each format carries (reading / writing):
//! - PLY: `x y z` (any scalar type), optional `nx ny nz`, `red green blue` (uchar, or float in `[0, 1]`), `intensity`;
//!   other properties and elements (faces...) are parsed to validate the counts, then ignored.
//! - PCD: `x y z`, `normal_x normal_y normal_z`, `rgb`/`rgba` (packed in a float or u32), `intensity`; padding `_`
//!   and other fields ignored. `VIEWPOINT` is parsed but not applied (as PCL's loader).
//! - NPY: `(N, C)` f32/f64, C >= 3: columns 0..3 are xyz; C == 4 gives intensity (KITTI-like); wider columns ignored.
//! - XYZ/TXT/CSV: 3+ columns split by whitespace or commas, `#` comments. A first comment naming the columns
//!   (`# x y z nx ny nz red green blue intensity`, as written here) maps them; without one, 3 columns are xyz,
//!   4 columns xyz + intensity, and columns past the third are otherwise ignored.
//! - KITTI `.bin`: N x 4 little-endian f32 (xyz + intensity).

mod kitti;
mod lzf;
mod npy;
mod pcd;
mod ply;
mod scalar;
mod text;
mod xyz;

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use crate::{CloudError, PointCloud};

/// A point cloud file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// Stanford PLY (`.ply`).
    Ply,
    /// PCL's PCD (`.pcd`).
    Pcd,
    /// NumPy array (`.npy`).
    Npy,
    /// Plain text columns (`.xyz`, `.txt`, `.csv`).
    Xyz,
    /// KITTI velodyne scan (`.bin`).
    KittiBin,
}

impl Format {
    /// All formats, in a fixed order.
    pub const ALL: [Format; 5] = [
        Format::Ply,
        Format::Pcd,
        Format::Npy,
        Format::Xyz,
        Format::KittiBin,
    ];

    /// The format named by `path`'s extension (case-insensitive), if any.
    pub fn from_extension(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "ply" => Some(Format::Ply),
            "pcd" => Some(Format::Pcd),
            "npy" => Some(Format::Npy),
            "xyz" | "txt" | "csv" => Some(Format::Xyz),
            "bin" => Some(Format::KittiBin),
            _ => None,
        }
    }

    /// The format of `path` from its extension.
    ///
    /// # Errors
    /// [`CloudError::UnknownFormat`] when the extension names no format.
    pub fn from_path(path: &Path) -> Result<Format, CloudError> {
        Format::from_extension(path).ok_or_else(|| CloudError::UnknownFormat {
            path: path.to_path_buf(),
        })
    }

    /// The short name used on the command line (`ply`, `pcd`, `npy`, `xyz`, `bin`).
    pub fn name(self) -> &'static str {
        match self {
            Format::Ply => "ply",
            Format::Pcd => "pcd",
            Format::Npy => "npy",
            Format::Xyz => "xyz",
            Format::KittiBin => "bin",
        }
    }

    /// The encoding [`write`] uses for this format.
    pub fn default_encoding(self) -> Encoding {
        match self {
            Format::Xyz => Encoding::Ascii,
            Format::Ply | Format::Pcd | Format::Npy | Format::KittiBin => Encoding::Binary,
        }
    }

    /// The encodings this crate can write for this format.
    pub fn writable_encodings(self) -> &'static [Encoding] {
        match self {
            Format::Ply => &[Encoding::Ascii, Encoding::Binary, Encoding::BinaryBigEndian],
            Format::Pcd => &[
                Encoding::Ascii,
                Encoding::Binary,
                Encoding::BinaryCompressed,
            ],
            Format::Npy => &[Encoding::Binary, Encoding::BinaryBigEndian],
            Format::Xyz => &[Encoding::Ascii],
            Format::KittiBin => &[Encoding::Binary],
        }
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Format::Ply => "PLY",
            Format::Pcd => "PCD",
            Format::Npy => "NPY",
            Format::Xyz => "XYZ",
            Format::KittiBin => "KITTI bin",
        })
    }
}

/// An unrecognised format name given to [`Format::from_str`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown format `{0}` (expected ply, pcd, npy, xyz, txt, csv or bin)")]
pub struct ParseFormatError(pub String);

impl FromStr for Format {
    type Err = ParseFormatError;

    /// Parses `ply`, `pcd`, `npy`, `xyz`/`txt`/`csv`, `bin`/`kitti` (case-insensitive, leading dot allowed).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let name = s.trim_start_matches('.').to_ascii_lowercase();
        match name.as_str() {
            "ply" => Ok(Format::Ply),
            "pcd" => Ok(Format::Pcd),
            "npy" => Ok(Format::Npy),
            "xyz" | "txt" | "csv" => Ok(Format::Xyz),
            "bin" | "kitti" | "kitti_bin" => Ok(Format::KittiBin),
            _ => Err(ParseFormatError(s.to_string())),
        }
    }
}

/// How the data section of a file is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Encoding {
    /// Text.
    Ascii,
    /// Little-endian binary (PLY `binary_little_endian`, PCD `binary`, npy `<`).
    Binary,
    /// Big-endian binary (PLY `binary_big_endian`, npy `>`).
    BinaryBigEndian,
    /// PCD `binary_compressed` (LZF, one column per field).
    BinaryCompressed,
}

impl fmt::Display for Encoding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Encoding::Ascii => "ascii",
            Encoding::Binary => "binary (little endian)",
            Encoding::BinaryBigEndian => "binary (big endian)",
            Encoding::BinaryCompressed => "binary_compressed",
        })
    }
}

/// A decoded file: the cloud plus what the file said about itself.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudFile {
    /// The points and the attributes this crate understands.
    pub cloud: PointCloud,
    /// The file's format.
    pub format: Format,
    /// How its data was stored.
    pub encoding: Encoding,
    /// Every per-point field the file declares, in file order (including ignored ones).
    pub fields: Vec<String>,
}

/// What a format parser hands back before the common checks.
struct Decoded {
    cloud: PointCloud,
    encoding: Encoding,
    fields: Vec<String>,
}

/// Reads a point cloud, choosing the format from the extension.
///
/// # Errors
/// [`CloudError::Io`] if the file cannot be read, [`CloudError::UnknownFormat`] for an unknown extension, and every
/// parse error of [`decode`].
pub fn read(path: impl AsRef<Path>) -> Result<PointCloud, CloudError> {
    read_file(path.as_ref(), None).map(|file| file.cloud)
}

/// Reads a point cloud in the given format, whatever the extension.
///
/// # Errors
/// As [`read`], without `UnknownFormat`.
pub fn read_as(path: impl AsRef<Path>, format: Format) -> Result<PointCloud, CloudError> {
    read_file(path.as_ref(), Some(format)).map(|file| file.cloud)
}

/// Reads a file with its format, encoding and declared fields; `format: None` takes it from the extension.
///
/// # Errors
/// As [`read`].
pub fn read_file(path: &Path, format: Option<Format>) -> Result<CloudFile, CloudError> {
    let format = match format {
        Some(format) => format,
        None => Format::from_path(path)?,
    };
    let bytes = std::fs::read(path).map_err(|source| CloudError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode(&bytes, format, path)
}

/// Parses the bytes of a file in `format`; `path` only names the source in errors.
///
/// # Errors
/// A [`CloudError`] naming `path` and the problem: `BadHeader`, `UnsupportedType`, `MissingField`, `Truncated`,
/// `TooMuchData`, `InvalidUtf8`, `InvalidNumber`, `ColumnCount`, `BadData`, `NpyDtype`, `NpyShape`, `BinLength`,
/// `Decompress`; `EmptyCloud` for a file with no points and `NonFinitePoint` (with the first offending index) for a
/// NaN or infinite coordinate.
pub fn decode(bytes: &[u8], format: Format, path: &Path) -> Result<CloudFile, CloudError> {
    let decoded = match format {
        Format::Ply => ply::decode(bytes, path)?,
        Format::Pcd => pcd::decode(bytes, path)?,
        Format::Npy => npy::decode(bytes, path)?,
        Format::Xyz => xyz::decode(bytes, path)?,
        Format::KittiBin => kitti::decode(bytes, path)?,
    };
    check_cloud(&decoded.cloud, path)?;
    Ok(CloudFile {
        cloud: decoded.cloud,
        format,
        encoding: decoded.encoding,
        fields: decoded.fields,
    })
}

/// Parses bytes in `format` into a cloud; `path` only names the source in errors.
///
/// # Errors
/// As [`decode`].
pub fn read_bytes(bytes: &[u8], format: Format, path: &Path) -> Result<PointCloud, CloudError> {
    decode(bytes, format, path).map(|file| file.cloud)
}

/// Writes a point cloud, choosing the format from the extension and its [`Format::default_encoding`].
///
/// # Errors
/// `UnknownFormat`, the checks of [`encode`], and [`CloudError::Io`] if the file cannot be written.
pub fn write(path: impl AsRef<Path>, cloud: &PointCloud) -> Result<(), CloudError> {
    let path = path.as_ref();
    let format = Format::from_path(path)?;
    write_as(path, cloud, format, format.default_encoding())
}

/// Writes a point cloud in the given format and encoding, whatever the extension.
///
/// # Errors
/// As [`write`], without `UnknownFormat`.
pub fn write_as(
    path: impl AsRef<Path>,
    cloud: &PointCloud,
    format: Format,
    encoding: Encoding,
) -> Result<(), CloudError> {
    let path = path.as_ref();
    let bytes = encode(cloud, format, encoding, path)?;
    std::fs::write(path, bytes).map_err(|source| CloudError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Serialises a cloud; `path` only names the destination in errors.
///
/// Attributes the format cannot hold are dropped: NPY keeps xyz (+ intensity as a 4th column), KITTI keeps xyz +
/// intensity (0 when absent); PLY, PCD and XYZ keep everything.
///
/// # Errors
/// `UnsupportedEncoding` for a pair outside [`Format::writable_encodings`]; `EmptyCloud`, `NonFinitePoint` and
/// `AttributeLength` for a cloud that could not be read back.
pub fn encode(
    cloud: &PointCloud,
    format: Format,
    encoding: Encoding,
    path: &Path,
) -> Result<Vec<u8>, CloudError> {
    if !format.writable_encodings().contains(&encoding) {
        return Err(CloudError::UnsupportedEncoding {
            path: path.to_path_buf(),
            format,
            encoding,
        });
    }
    check_cloud(cloud, path)?;
    check_attribute_lengths(cloud, path)?;
    Ok(match format {
        Format::Ply => ply::encode(cloud, encoding),
        Format::Pcd => pcd::encode(cloud, encoding),
        Format::Npy => npy::encode(cloud, encoding),
        Format::Xyz => xyz::encode(cloud),
        Format::KittiBin => kitti::encode(cloud),
    })
}

/// Rejects empty clouds and NaN/inf coordinates.
fn check_cloud(cloud: &PointCloud, path: &Path) -> Result<(), CloudError> {
    if cloud.is_empty() {
        return Err(CloudError::EmptyCloud {
            what: path.display().to_string(),
        });
    }
    if let Some(index) = cloud.first_non_finite() {
        return Err(CloudError::NonFinitePoint {
            what: path.display().to_string(),
            index,
            point: cloud.points[index],
        });
    }
    Ok(())
}

fn check_attribute_lengths(cloud: &PointCloud, path: &Path) -> Result<(), CloudError> {
    let expected = cloud.len();
    let lengths = [
        ("normals", cloud.normals.as_ref().map(Vec::len)),
        ("colors", cloud.colors.as_ref().map(Vec::len)),
        ("intensity", cloud.intensity.as_ref().map(Vec::len)),
    ];
    for (attribute, found) in lengths {
        if let Some(found) = found.filter(|&found| found != expected) {
            return Err(CloudError::AttributeLength {
                path: path.to_path_buf(),
                attribute,
                expected,
                found,
            });
        }
    }
    Ok(())
}

/// Builds a `PathBuf` for errors.
fn owned(path: &Path) -> PathBuf {
    path.to_path_buf()
}

/// Converts a float colour channel in `[0, 1]` or an integer one in `[0, 255]` to a byte (rounded, clamped).
fn color_byte(value: f64, is_float: bool) -> u8 {
    let scaled = if is_float { value * 255.0 } else { value };
    // `as` saturates and maps NaN to 0, which is the clamping wanted here.
    scaled.round() as u8
}
