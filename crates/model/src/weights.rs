//! Weights: safetensors with the official state-dict key names (reference §8).
//!
//! Module parameter paths are the official PyTorch keys (`backbone.encoder1_2.unary1.mlp.weight`,
//! `transformer.transformer.layers.0.attention.attention.proj_q.weight`, ...). The files hold
//! tensors in PyTorch layout: burn's `Linear` weight `[in, out]` is stored transposed as
//! `[out, in]`, and burn's norm `gamma`/`beta` are stored as `weight`/`bias`
//! (burn-store's PyTorch adapters do both directions).
//!
//! The frozen, geometry-derived entries of the official state dict (kernel points, anchors,
//! `kidx_rot`/`ridx_rot`, `div_term`, `anchors_wignerD`, `trace_idx_*`) are not parameters here:
//! the model recomputes them from its config, writes them on save so that the file has every
//! official key, and on load checks the stored values against its own ([`DerivedTable`]).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::burn_pack::Tensor as PackTensor;
use burn::store::{
    ApplyError, BurnToPyTorchAdapter, ModuleAdapter, ModuleContext, ModuleSnapshot,
    PyTorchToBurnAdapter, SafetensorsStore, bridge,
};
use burn::tensor::TensorData;
use safetensors::{Dtype, SafeTensors};

use crate::ModelError;

/// What a load did besides applying every parameter of the module.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct LoadReport {
    /// Number of module parameters that were filled.
    pub num_applied: usize,
    /// Keys (with the load prefix removed) that are in the file under the prefix but that no
    /// module parameter took, sorted. The caller decides whether they are allowed.
    pub unused_keys: Vec<String>,
}

/// A frozen table of the official state dict that the model derives from its config.
#[derive(Debug, Clone, PartialEq)]
pub struct DerivedTable {
    /// Official key, e.g. `backbone.encoder1_1.interso3.conv.kernel_points`.
    pub key: String,
    /// Shape as in the official state dict.
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub values: DerivedValues,
}

/// Values of a [`DerivedTable`], in the official dtype.
#[derive(Debug, Clone, PartialEq)]
pub enum DerivedValues {
    /// `float32` entries.
    F32(Vec<f32>),
    /// `int64` entries.
    I64(Vec<i64>),
}

/// PyTorch layout to burn, plus rank-0 tensors (the official `optimal_transport.alpha` is a
/// scalar parameter of shape `[]`) lifted to shape `[1]`, since burn parameters have rank >= 1.
#[derive(Debug, Clone, Default)]
struct OfficialToBurnAdapter;

impl ModuleAdapter for OfficialToBurnAdapter {
    fn adapt(&self, tensor: PackTensor, ctx: ModuleContext<'_>) -> PackTensor {
        let tensor = PyTorchToBurnAdapter.adapt(tensor, ctx);
        if !tensor.shape.is_empty() {
            return tensor;
        }
        let (name, dtype) = (tensor.name.clone(), tensor.dtype);
        bridge::map_data(tensor, name, dtype, [1].into(), |data: TensorData| {
            let (bytes, _, dtype) = data.into_parts();
            TensorData::from_bytes(bytes, [1], dtype)
        })
    }

    fn get_alternative_param_name(&self, param_name: &str, container_type: &str) -> Option<String> {
        PyTorchToBurnAdapter.get_alternative_param_name(param_name, container_type)
    }

    fn clone_box(&self) -> Box<dyn ModuleAdapter> {
        Box::new(self.clone())
    }
}

/// Official keys whose tensors are scalars (shape `[]`) in the official state dict.
const SCALAR_KEYS: [&str; 1] = ["optimal_transport.alpha"];

fn escape_regex(text: &str) -> String {
    text.chars()
        .flat_map(|c| {
            let special = "\\.+*?()|[]{}^$".contains(c);
            special
                .then_some('\\')
                .into_iter()
                .chain(std::iter::once(c))
        })
        .collect()
}

/// Burn parameter path back to the official name (norm `gamma`/`beta` are `weight`/`bias`).
fn official_name(path: &str, container_stack: &str) -> String {
    let in_norm = container_stack.ends_with("Norm");
    match path.rsplit_once('.') {
        Some((head, "gamma")) if in_norm => format!("{head}.weight"),
        Some((head, "beta")) if in_norm => format!("{head}.bias"),
        _ => path.to_string(),
    }
}

/// Loads the tensors whose keys start with `prefix` from safetensors `bytes` into `module`,
/// matching each key with `prefix` removed against the module's parameter paths (PyTorch layout,
/// see the module docs). `source` names the file in errors.
///
/// # Errors
/// [`ModelError::Safetensors`] if the bytes are not a safetensors file,
/// [`ModelError::ShapeMismatch`] listing every key whose shape or dtype differs,
/// [`ModelError::MissingKeys`] listing every module parameter the file lacks.
pub fn load_module_from_bytes<M: Module + ModuleSnapshot>(
    module: &mut M,
    bytes: Vec<u8>,
    prefix: &str,
    source: &Path,
) -> Result<LoadReport, ModelError> {
    let keys_under_prefix: BTreeSet<String> = {
        let view = SafeTensors::deserialize(&bytes).map_err(|error| ModelError::Safetensors {
            path: source.to_path_buf(),
            message: error.to_string(),
        })?;
        view.names()
            .into_iter()
            .filter_map(|name| name.strip_prefix(prefix).map(str::to_string))
            .collect()
    };
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
        .with_key_remapping(format!("^{}", escape_regex(prefix)), "")
        .with_from_adapter(OfficialToBurnAdapter)
        .skip_enum_variants(true)
        .allow_partial(true)
        .validate(false);
    let result = module
        .load_from(&mut store)
        .map_err(|error| ModelError::Safetensors {
            path: source.to_path_buf(),
            message: error.to_string(),
        })?;
    let mismatches: Vec<String> = result
        .errors
        .iter()
        .map(|error| match error {
            ApplyError::ShapeMismatch {
                path,
                expected,
                found,
            } => format!(
                "{prefix}{path}: expected {:?}, found {:?}",
                expected.as_slice(),
                found.as_slice()
            ),
            ApplyError::DTypeMismatch {
                path,
                expected,
                found,
            } => format!("{prefix}{path}: expected dtype {expected:?}, found {found:?}"),
            other => other.to_string(),
        })
        .collect();
    if !mismatches.is_empty() {
        return Err(ModelError::ShapeMismatch {
            path: source.to_path_buf(),
            mismatches,
        });
    }
    if !result.missing.is_empty() {
        let mut keys: Vec<String> = result
            .missing
            .iter()
            .map(|(path, stack)| format!("{prefix}{}", official_name(path, stack)))
            .collect();
        keys.sort();
        return Err(ModelError::MissingKeys {
            path: source.to_path_buf(),
            keys,
        });
    }
    let mut unused_keys: Vec<String> = result
        .unused
        .iter()
        .filter(|key| keys_under_prefix.contains(*key))
        .cloned()
        .collect();
    unused_keys.sort();
    Ok(LoadReport {
        num_applied: result.applied.len(),
        unused_keys,
    })
}

/// Reads a weights file and loads it into `module` with [`load_module_from_bytes`] (no prefix).
///
/// # Errors
/// [`ModelError::Io`] if the file cannot be read, otherwise as [`load_module_from_bytes`].
pub fn load_module_from_file<M: Module + ModuleSnapshot>(
    module: &mut M,
    path: &Path,
) -> Result<LoadReport, ModelError> {
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    load_module_from_bytes(module, bytes, "", path)
}

/// The parameters of `module` as safetensors bytes under their official keys (PyTorch layout),
/// plus the given derived tables, with file metadata `metadata`.
///
/// # Errors
/// [`ModelError::Safetensors`] if serialisation fails or a derived key collides with a parameter.
pub fn module_to_bytes<M: Module + ModuleSnapshot>(
    module: &M,
    derived: &[DerivedTable],
    metadata: &[(&str, &str)],
) -> Result<Vec<u8>, ModelError> {
    let in_memory = PathBuf::from("<in-memory weights>");
    let serialise_error = |message: String| ModelError::Safetensors {
        path: in_memory.clone(),
        message,
    };
    let mut store = SafetensorsStore::from_bytes(None)
        .with_to_adapter(BurnToPyTorchAdapter)
        .skip_enum_variants(true);
    module
        .save_into(&mut store)
        .map_err(|error| serialise_error(error.to_string()))?;
    let param_bytes = store
        .get_bytes()
        .map_err(|error| serialise_error(error.to_string()))?;
    let view = SafeTensors::deserialize(&param_bytes)
        .map_err(|error| serialise_error(error.to_string()))?;

    let mut entries: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = view
        .tensors()
        .into_iter()
        .map(|(name, tensor)| {
            let scalar = SCALAR_KEYS.contains(&name.as_str()) && tensor.shape() == [1];
            let shape = if scalar {
                Vec::new()
            } else {
                tensor.shape().to_vec()
            };
            (name, tensor.dtype(), shape, tensor.data().to_vec())
        })
        .collect();
    let param_keys: BTreeSet<String> = entries.iter().map(|entry| entry.0.clone()).collect();
    for table in derived {
        if param_keys.contains(&table.key) {
            return Err(serialise_error(format!(
                "derived table {} collides with a parameter",
                table.key
            )));
        }
        let (dtype, data) = match &table.values {
            DerivedValues::F32(values) => (
                Dtype::F32,
                values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
            DerivedValues::I64(values) => (
                Dtype::I64,
                values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
        };
        entries.push((table.key.clone(), dtype, table.shape.clone(), data));
    }
    entries.sort_by(|a, b| a.0.cmp(&b.0));
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = entries
        .iter()
        .map(|(name, dtype, shape, data)| {
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), data)
                .map(|view| (name.clone(), view))
                .map_err(|error| serialise_error(format!("{name}: {error}")))
        })
        .collect::<Result<_, _>>()?;
    let metadata = metadata
        .iter()
        .map(|(key, value)| (key.to_string(), value.to_string()))
        .collect();
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|error| serialise_error(error.to_string()))?;
    canonical_header(bytes).map_err(serialise_error)
}

/// Rewrites a safetensors file's JSON header with its keys sorted, metadata included: safetensors
/// writes the metadata from a `HashMap`, so the same weights would otherwise give other bytes
/// from run to run. The data section and its offsets are unchanged.
fn canonical_header(bytes: Vec<u8>) -> Result<Vec<u8>, String> {
    const ALIGN: usize = 8;
    let header_len = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .ok_or("no header length")?;
    let header = bytes.get(8..8 + header_len).ok_or("truncated header")?;
    let entries: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(|e| format!("header: {e}"))?;
    let sorted: BTreeMap<&str, serde_json::Value> = entries
        .iter()
        .map(|(key, value)| {
            let value = match value.as_object() {
                Some(object) if key == "__metadata__" => serde_json::to_value(
                    object
                        .iter()
                        .collect::<BTreeMap<&String, &serde_json::Value>>(),
                )
                .map_err(|e| e.to_string())?,
                _ => value.clone(),
            };
            Ok((key.as_str(), value))
        })
        .collect::<Result<_, String>>()?;
    let mut text = serde_json::to_vec(&sorted).map_err(|e| e.to_string())?;
    text.resize(text.len().div_ceil(ALIGN) * ALIGN, b' ');
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - header_len);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + header_len..]);
    Ok(out)
}

/// Checks the derived tables stored in safetensors `bytes` against the recomputed `tables`
/// (floats to `1e-5 · max(1, |value|)`, ints exactly). A table absent from the file is accepted
/// (files written without them load); present ones must agree.
///
/// # Errors
/// [`ModelError::DerivedTableMismatch`] naming the first table that differs (shape, dtype or
/// values), [`ModelError::Safetensors`] if the bytes are malformed.
pub fn verify_derived_tables(
    bytes: &[u8],
    tables: &[DerivedTable],
    source: &Path,
) -> Result<(), ModelError> {
    let view = SafeTensors::deserialize(bytes).map_err(|error| ModelError::Safetensors {
        path: source.to_path_buf(),
        message: error.to_string(),
    })?;
    for table in tables {
        let Ok(stored) = view.tensor(&table.key) else {
            continue;
        };
        let mismatch = |difference: String| ModelError::DerivedTableMismatch {
            path: source.to_path_buf(),
            key: table.key.clone(),
            difference,
        };
        if stored.shape() != table.shape.as_slice() {
            return Err(mismatch(format!(
                "shape {:?} in the file, {:?} for the config",
                stored.shape(),
                table.shape
            )));
        }
        let max_abs_diff = match (&table.values, stored.dtype()) {
            (DerivedValues::F32(expected), Dtype::F32) => {
                let mut worst = 0.0f64;
                for (chunk, &e) in stored.data().chunks_exact(4).zip(expected) {
                    let v = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
                    let diff = f64::from((v - e).abs());
                    if diff > 1e-5 * f64::from(e.abs()).max(1.0) || !v.is_finite() {
                        worst = worst.max(if diff.is_finite() {
                            diff
                        } else {
                            f64::INFINITY
                        });
                    }
                }
                worst
            }
            (DerivedValues::I64(expected), Dtype::I64) => stored
                .data()
                .chunks_exact(8)
                .zip(expected)
                .map(|(chunk, &e)| {
                    let mut raw = [0u8; 8];
                    raw.copy_from_slice(chunk);
                    (i64::from_le_bytes(raw) - e).unsigned_abs() as f64
                })
                .fold(0.0, f64::max),
            (_, dtype) => return Err(mismatch(format!("dtype {dtype:?} in the file"))),
        };
        if max_abs_diff > 0.0 {
            return Err(mismatch(format!("max |diff| {max_abs_diff}")));
        }
    }
    Ok(())
}
