//! `RUN_DIR/log.jsonl`: one JSON object per line, `"kind": "step"` for every optimiser step and
//! `"kind": "validation"` for every validation of a set.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError, io_error};
use crate::validate::ValidationMetrics;

/// The log file of a run directory.
pub const LOG_FILE: &str = "log.jsonl";

/// Milliseconds of one optimiser step by phase (summed over accumulated pairs).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StepTimings {
    /// Drawing the pair (generation or reading, subset, augmentation).
    pub data_ms: f64,
    /// The neighbour pyramid and its tensors.
    pub pyramid_ms: f64,
    /// The training forward with the losses.
    pub forward_ms: f64,
    /// Backward and gradient collection.
    pub backward_ms: f64,
    /// Gradient norm, clipping and the Adam update.
    pub optimizer_ms: f64,
    /// The whole step.
    pub total_ms: f64,
}

/// One optimiser step (`"kind": "step"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Steps done after this one (1-based).
    pub step: usize,
    /// Total loss (mean over accumulated pairs).
    pub loss: f64,
    /// Coarse (circle) loss.
    pub coarse_loss: f64,
    /// Fine (point matching) loss.
    pub fine_loss: f64,
    /// Learning rate of this update.
    pub lr: f64,
    /// Global L2 norm of the gradient before clipping.
    pub grad_norm: f64,
    /// Whether the gradient was clipped.
    pub clipped: bool,
    /// Points per cloud of the (last) pair, `[ref, src]`, at stage 0.
    pub num_points: [usize; 2],
    /// Where the time went.
    pub timings: StepTimings,
    /// Training metrics of the step's pairs (mean): `pir`, `ir`, `num_gt_node_pairs`, ...
    pub metrics: BTreeMap<String, f64>,
}

/// One validation of one set (`"kind": "validation"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationRecord {
    /// Steps done when it ran.
    pub step: usize,
    /// `synthetic` (the held-out set) or `real`.
    pub set: String,
    /// The metrics.
    #[serde(flatten)]
    pub metrics: ValidationMetrics,
}

/// A line of the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LogRecord {
    /// A step.
    Step(StepRecord),
    /// A validation.
    Validation(ValidationRecord),
}

impl LogRecord {
    /// The step the record belongs to.
    pub fn step(&self) -> usize {
        match self {
            Self::Step(r) => r.step,
            Self::Validation(r) => r.step,
        }
    }
}

/// Appends records to `log.jsonl` and keeps them for the plot.
#[derive(Debug)]
pub struct RunLog {
    path: PathBuf,
    /// Every record of the run so far, in order.
    pub records: Vec<LogRecord>,
}

impl RunLog {
    /// Opens the log of `run_dir`, keeping only records up to `step` (a resumed run repeats the
    /// steps after its checkpoint, so their lines from the interrupted run are dropped). The kept
    /// lines are written back as they were, byte for byte: parsing and printing a float again
    /// need not give the same digits.
    ///
    /// # Errors
    /// [`TrainError::Io`]; [`TrainError::CorruptCheckpoint`] naming the log for a line that is
    /// not a record (a half-written last line is dropped).
    pub fn open(run_dir: &Path, step: usize) -> Result<Self> {
        let path = run_dir.join(LOG_FILE);
        let mut records = Vec::new();
        let mut kept = String::new();
        if path.is_file() {
            let text = std::fs::read_to_string(&path).map_err(io_error(&path))?;
            let lines: Vec<&str> = text.lines().collect();
            for (k, line) in lines.iter().enumerate() {
                match serde_json::from_str::<LogRecord>(line) {
                    Ok(r) if r.step() <= step => {
                        records.push(r);
                        kept.push_str(line);
                        kept.push('\n');
                    }
                    Ok(_) => {}
                    // An interrupted write leaves at most a partial last line.
                    Err(_) if k + 1 == lines.len() && !text.ends_with('\n') => {}
                    Err(e) => {
                        return Err(TrainError::CorruptCheckpoint {
                            path,
                            reason: format!("line {}: {e}", k + 1),
                        });
                    }
                }
            }
        }
        crate::checkpoint::write_atomic(&path, kept.as_bytes())?;
        Ok(Self { path, records })
    }

    /// Appends `record`.
    ///
    /// # Errors
    /// [`TrainError::Io`].
    pub fn append(&mut self, record: LogRecord) -> Result<()> {
        let text = line(&record)?;
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&self.path)
            .map_err(io_error(&self.path))?;
        file.write_all(text.as_bytes())
            .map_err(io_error(&self.path))?;
        self.records.push(record);
        Ok(())
    }
}

fn line(record: &LogRecord) -> Result<String> {
    let mut text = serde_json::to_string(record).map_err(|e| TrainError::Config(e.to_string()))?;
    text.push('\n');
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reopening_keeps_the_lines_up_to_the_step_byte_for_byte_and_drops_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        // A line of a real run whose float prints with other digits after a parse.
        let step = |k: usize| {
            format!(
                r#"{{"kind":"step","step":{k},"loss":2.725311517715454,"coarse_loss":0.936301589012146,"fine_loss":1.789009928703308,"lr":0.0000984193226658097,"grad_norm":3.1,"clipped":false,"num_points":[27537,26096],"timings":{{"data_ms":3.285764,"pyramid_ms":180.51020200000002,"forward_ms":1.0,"backward_ms":2.0,"optimizer_ms":0.5,"total_ms":4.0}},"metrics":{{"ir":0.5}}}}"#
            )
        };
        let kept = format!("{}\n{}\n", step(1), step(2));
        let text = format!("{kept}{}\n{}", step(3), &step(4)[..40]);
        std::fs::write(dir.path().join(LOG_FILE), &text).unwrap();
        let log = RunLog::open(dir.path(), 2).unwrap();
        assert_eq!(log.records.len(), 2);
        assert_eq!(log.records[1].step(), 2);
        assert_eq!(
            std::fs::read_to_string(dir.path().join(LOG_FILE)).unwrap(),
            kept
        );
        std::fs::write(
            dir.path().join(LOG_FILE),
            format!("{kept}not json\n{}", step(3)),
        )
        .unwrap();
        let error = RunLog::open(dir.path(), 3).unwrap_err().to_string();
        assert!(error.contains("line 3"), "{error}");
    }
}
