//! Legacy (non-zip) `torch.save` files holding one numpy array, as 3DMatch fragments ship.
//!
//! Layout: five consecutive pickles: torch's magic number, the protocol version (1001), a sys-info
//! dict, the saved object, and the list of tensor storage keys (empty for a numpy payload).

use std::path::Path;

use crate::error::{DataError, Result};
use crate::pickle::{self, NdArray, PickleLimits, Value};

/// torch's `MAGIC_NUMBER` for the legacy format.
pub const TORCH_MAGIC: i64 = 0x1950a86a20f9469cfc6c_i128 as i64;
/// torch's legacy `PROTOCOL_VERSION`.
pub const TORCH_PROTOCOL_VERSION: i64 = 1001;

/// Decodes a legacy `.pth` holding one numpy array.
///
/// # Errors
/// [`DataError::TorchFormat`] for a zip-format file, a wrong magic or version, or a tensor payload
/// (non-empty storage keys); the pickle errors of [`pickle::decode`] for a corrupt stream.
pub fn decode_numpy_pth(bytes: &[u8], name: &Path) -> Result<NdArray> {
    let bad = |reason: String| DataError::TorchFormat {
        path: name.to_path_buf(),
        reason,
    };
    if bytes.starts_with(b"PK\x03\x04") {
        return Err(bad(
            "zip-format torch file (torch >= 1.6 default); re-save with _use_new_zipfile_serialization=False or convert to .npy".into(),
        ));
    }
    let limits = PickleLimits::default();
    let mut offset = 0;
    let mut next = |what: &str| -> Result<Value> {
        let (value, used) = pickle::decode(&bytes[offset..], name, &limits).map_err(|e| {
            if let DataError::PickleTruncated { .. } = e {
                DataError::TorchFormat {
                    path: name.to_path_buf(),
                    reason: format!("truncated in the {what}"),
                }
            } else {
                e
            }
        })?;
        offset += used;
        Ok(value)
    };
    match next("magic number")? {
        Value::Int(TORCH_MAGIC) => {}
        other => return Err(bad(format!("magic number is {other:?}, not torch's"))),
    }
    match next("protocol version")? {
        Value::Int(TORCH_PROTOCOL_VERSION) => {}
        other => return Err(bad(format!("protocol version {other:?}, expected 1001"))),
    }
    if !matches!(next("sys info")?, Value::Dict(_)) {
        return Err(bad("sys info is not a dict".into()));
    }
    let object = next("saved object")?;
    match next("storage keys")? {
        Value::List(keys) if keys.is_empty() => {}
        Value::List(keys) => {
            return Err(bad(format!(
                "holds {} torch tensor storages; only numpy arrays are supported",
                keys.len()
            )));
        }
        other => return Err(bad(format!("storage keys are a {}", other.type_name()))),
    }
    if offset != bytes.len() {
        return Err(bad(format!("{} trailing bytes", bytes.len() - offset)));
    }
    match object {
        Value::Array(a) => Ok(a),
        other => Err(bad(format!(
            "saved object is a {}, not a numpy array",
            other.type_name()
        ))),
    }
}

/// Reads a legacy `.pth` fragment as `(N, 3)` points (extra columns ignored).
///
/// # Errors
/// [`DataError::Io`], the errors of [`decode_numpy_pth`], [`DataError::BadRecord`] when the array
/// is not `(N, >=3)` or holds NaN/inf.
pub fn read_pth_points(path: &Path) -> Result<Vec<[f32; 3]>> {
    let bytes = std::fs::read(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let array = decode_numpy_pth(&bytes, path)?;
    array_to_points(&array, path)
}

/// Converts an `(N, >=3)` array to points.
///
/// # Errors
/// [`DataError::BadRecord`] for another shape or non-finite values.
pub fn array_to_points(array: &NdArray, path: &Path) -> Result<Vec<[f32; 3]>> {
    let bad = |reason: String| DataError::BadRecord {
        path: path.to_path_buf(),
        index: 0,
        reason,
    };
    let [n, cols] = array.shape[..] else {
        return Err(bad(format!("array shape {:?} is not (N, 3)", array.shape)));
    };
    if cols < 3 {
        return Err(bad(format!(
            "array shape {:?} has fewer than 3 columns",
            array.shape
        )));
    }
    let mut points = Vec::with_capacity(n);
    for (i, row) in array.data.chunks_exact(cols).enumerate() {
        if !row[..3].iter().all(|v| v.is_finite()) {
            return Err(bad(format!("point {i} is not finite")));
        }
        points.push([row[0] as f32, row[1] as f32, row[2] as f32]);
    }
    Ok(points)
}
