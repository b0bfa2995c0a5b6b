//! Checkpoints of a run directory, written atomically (temporary file + rename) and checked
//! byte for byte on resume.
//!
//! ```text
//! RUN_DIR/train.toml               the resolved training config (absolute paths, model inline)
//! RUN_DIR/model.toml               the model config with the calibrated neighbour limits
//! RUN_DIR/model.safetensors        the weights under the official keys (`se3et register --weights`)
//! RUN_DIR/checkpoint/model.bpk     the same weights as a burn record, which keeps the ParamIds
//!                                  that key the optimiser state
//! RUN_DIR/checkpoint/optimizer.bpk Adam's moments and step counts
//! RUN_DIR/checkpoint/state.json    step, seed, neighbour limits, config hash, and the length
//!                                  and FNV-1a hash of every file above (written last)
//! ```
//!
//! All randomness of a step is addressed by (seed, step), so the RNG state and the schedule
//! state are the step count.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use se3et_model::se3et::Se3et;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError, io_error};

/// The `format` tag of `state.json`.
pub const FORMAT: &str = "se3et-train-checkpoint";
/// The layout version of `state.json`.
pub const VERSION: u32 = 1;

/// The resolved training config of a run.
pub const TRAIN_CONFIG_FILE: &str = "train.toml";
/// The model config with calibrated limits.
pub const MODEL_CONFIG_FILE: &str = "model.toml";
/// The official-key weights.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// The burn record of the weights.
pub const MODEL_RECORD_FILE: &str = "checkpoint/model.bpk";
/// The optimiser record.
pub const OPTIMIZER_RECORD_FILE: &str = "checkpoint/optimizer.bpk";
/// The checkpoint state.
pub const STATE_FILE: &str = "checkpoint/state.json";

/// Length and hash of one checkpoint file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileDigest {
    /// Length in bytes.
    pub bytes: u64,
    /// FNV-1a (64 bit) of the content, hex.
    pub fnv1a64: String,
}

impl FileDigest {
    /// The digest of `data`.
    pub fn of(data: &[u8]) -> Self {
        Self {
            bytes: data.len() as u64,
            fnv1a64: format!("{:016x}", fnv1a64(data)),
        }
    }
}

/// FNV-1a, 64 bit.
pub fn fnv1a64(data: &[u8]) -> u64 {
    data.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// What `state.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// Optimiser steps done.
    pub step: usize,
    /// The run's budget.
    pub total_steps: usize,
    /// The run's seed (with `step`, the whole RNG state).
    pub seed: u64,
    /// Learning rate of the last step taken (the schedule is a function of the step).
    pub lr: f64,
    /// The calibrated neighbour limits the model trains with.
    pub neighbor_limits: Vec<usize>,
    /// FNV-1a of `train.toml`.
    pub config_hash: String,
    /// Digest of every other checkpoint file, by path relative to the run directory.
    pub files: BTreeMap<String, FileDigest>,
}

/// Writes `data` to `path` through a temporary file in the same directory and a rename, so a
/// reader sees the old or the new file, never half of one.
///
/// # Errors
/// [`TrainError::Io`].
pub fn write_atomic(path: &Path, data: &[u8]) -> Result<()> {
    let tmp = temporary(path);
    std::fs::write(&tmp, data).map_err(io_error(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_error(path))
}

fn temporary(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

fn record_error(path: &Path) -> impl FnOnce(burn::store::RecordError) -> TrainError {
    let path = path.to_path_buf();
    move |error| TrainError::Record {
        path,
        message: error.to_string(),
    }
}

/// Saves the model and optimiser of a run at `step` (model.safetensors, the two records, then
/// state.json). `meta` carries everything of [`CheckpointState`] but `step`, `lr` and `files`.
///
/// # Errors
/// [`TrainError::Io`], [`TrainError::Record`], [`TrainError::Model`].
pub fn save(
    run_dir: &Path,
    model: &Se3et,
    optimizer: &ModuleOptimizer,
    step: usize,
    lr: f64,
    meta: &CheckpointState,
) -> Result<()> {
    std::fs::create_dir_all(run_dir.join("checkpoint")).map_err(io_error(run_dir))?;
    let mut files = BTreeMap::new();

    let weights = run_dir.join(WEIGHTS_FILE);
    let tmp = temporary(&weights);
    model.save(&tmp)?;
    let bytes = std::fs::read(&tmp).map_err(io_error(&tmp))?;
    std::fs::rename(&tmp, &weights).map_err(io_error(&weights))?;
    files.insert(WEIGHTS_FILE.to_string(), FileDigest::of(&bytes));

    let path = run_dir.join(MODEL_RECORD_FILE);
    let record = model
        .clone()
        .into_record()
        .into_bytes()
        .map_err(record_error(&path))?;
    write_atomic(&path, &record)?;
    files.insert(MODEL_RECORD_FILE.to_string(), FileDigest::of(&record));

    let path = run_dir.join(OPTIMIZER_RECORD_FILE);
    let record = optimizer.into_bytes().map_err(record_error(&path))?;
    write_atomic(&path, &record)?;
    files.insert(OPTIMIZER_RECORD_FILE.to_string(), FileDigest::of(&record));

    let path = run_dir.join(MODEL_CONFIG_FILE);
    let bytes = std::fs::read(&path).map_err(io_error(&path))?;
    files.insert(MODEL_CONFIG_FILE.to_string(), FileDigest::of(&bytes));

    let state = CheckpointState {
        step,
        lr,
        files,
        ..meta.clone()
    };
    let json = serde_json::to_vec_pretty(&state).map_err(|error| TrainError::Record {
        path: run_dir.join(STATE_FILE),
        message: error.to_string(),
    })?;
    write_atomic(&run_dir.join(STATE_FILE), &json)
}

/// Reads and checks `state.json` of `run_dir`.
///
/// # Errors
/// [`TrainError::NoCheckpoint`] when it is missing, [`TrainError::ForeignCheckpoint`] when it is
/// not this trainer's (unparsable, other format tag or version).
pub fn read_state(run_dir: &Path) -> Result<CheckpointState> {
    let path = run_dir.join(STATE_FILE);
    if !path.is_file() {
        return Err(TrainError::NoCheckpoint { path });
    }
    let bytes = std::fs::read(&path).map_err(io_error(&path))?;
    let foreign = |reason: String| TrainError::ForeignCheckpoint {
        path: path.clone(),
        reason,
    };
    let value: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| foreign(format!("not JSON ({e})")))?;
    match value.get("format").and_then(serde_json::Value::as_str) {
        Some(FORMAT) => {}
        other => {
            return Err(foreign(format!(
                "format tag {other:?}, expected {FORMAT:?}"
            )));
        }
    }
    let state: CheckpointState =
        serde_json::from_value(value).map_err(|e| foreign(format!("malformed state ({e})")))?;
    if state.version != VERSION {
        return Err(foreign(format!(
            "version {}, this build reads {VERSION}",
            state.version
        )));
    }
    Ok(state)
}

/// Reads checkpoint file `name` of `run_dir` and checks it against its recorded digest.
///
/// # Errors
/// [`TrainError::CorruptCheckpoint`] naming the file when the state lists no digest for it or
/// its length or hash differ; [`TrainError::Io`].
pub fn read_checked(run_dir: &Path, state: &CheckpointState, name: &str) -> Result<Vec<u8>> {
    let path = run_dir.join(name);
    let corrupt = |reason: String| TrainError::CorruptCheckpoint {
        path: path.clone(),
        reason,
    };
    let expected = state
        .files
        .get(name)
        .ok_or_else(|| corrupt(format!("{STATE_FILE} lists no digest for it")))?;
    let bytes = std::fs::read(&path).map_err(io_error(&path))?;
    let actual = FileDigest::of(&bytes);
    if actual.bytes != expected.bytes {
        return Err(corrupt(format!(
            "{} bytes, the checkpoint wrote {} (truncated or replaced)",
            actual.bytes, expected.bytes
        )));
    }
    if actual.fnv1a64 != expected.fnv1a64 {
        return Err(corrupt(format!(
            "content hash {} differs from the checkpoint's {}",
            actual.fnv1a64, expected.fnv1a64
        )));
    }
    Ok(bytes)
}

/// Loads the model record (with its ParamIds) into `model` and the optimiser record into
/// `optimizer`, both checked against `state`.
///
/// # Errors
/// [`TrainError::CorruptCheckpoint`], [`TrainError::Record`] (a record that does not fit the
/// model), [`TrainError::Io`].
pub fn load_records(
    run_dir: &Path,
    state: &CheckpointState,
    model: Se3et,
    optimizer: ModuleOptimizer,
) -> Result<(Se3et, ModuleOptimizer)> {
    let path = run_dir.join(MODEL_RECORD_FILE);
    let bytes = read_checked(run_dir, state, MODEL_RECORD_FILE)?;
    let record =
        ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes)).map_err(record_error(&path))?;
    let model = model.try_load_record(record).map_err(record_error(&path))?;

    let path = run_dir.join(OPTIMIZER_RECORD_FILE);
    let bytes = read_checked(run_dir, state, OPTIMIZER_RECORD_FILE)?;
    let record = burn::optim::OptimizerRecord::from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(record_error(&path))?;
    let expected = record.len();
    let optimizer = optimizer.load_record(record);
    // burn skips state it cannot rebuild instead of failing; an exact resume needs all of it.
    let loaded = optimizer.to_record().len();
    if loaded != expected {
        return Err(TrainError::Record {
            path,
            message: format!("only {loaded} of {expected} optimiser state tensors fit the model"),
        });
    }
    Ok((model, optimizer))
}
