//! Self-training on unlabeled scans (`se3et adapt`): rounds of pseudo-labelling and fine-tuning,
//! in the manner of self-supervised geometric perception (Yang et al., CVPR 2021), with the
//! caller's registration method as the teacher.
//!
//! ```text
//! RUN_DIR/adapt.toml               the run: settings, scan folder, starting model
//! RUN_DIR/init/                    the starting model, when the caller copies it in first
//! RUN_DIR/candidates.json          the candidate pairs (fixed at creation)
//! RUN_DIR/round_K/labels.jsonl     the teacher's answer per candidate (a journal: resumable)
//! RUN_DIR/round_K/pseudo_pairs.csv the kept pseudo-labels (data::pair_list)
//! RUN_DIR/round_K/summary.json     counts and costs of the round's labelling
//! RUN_DIR/round_K/gt_report.json   precision and recall against --gt (measurement only)
//! RUN_DIR/round_K/train/           a se3et-train run from the previous round's weights
//! ```
//!
//! Each round:
//! 1. The teacher (round 0: the starting model; then the previous round's) registers every
//!    candidate pair.
//! 2. Its answers flagged reliable are kept unless the scene's loops outvote them
//!    ([`se3et_registration::cycles`]).
//! 3. The model is fine-tuned on the kept pairs as `se3et train` does (random rotations, point
//!    limit, checkpoints, exact resume, validation); the next round relabels with it.

pub mod gt;
pub mod scans;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use nalgebra::{Isometry3, Matrix4};
use se3et_cloud::pyramid::CalibrationConfig;
use se3et_data::pair_list::{ListedPair, write_pair_list};
use se3et_data::stream::{Augmentation, PairSource};
use se3et_data::threedmatch::ThreeDMatchAugmentation;
use se3et_geometry::se3;
use se3et_model::config::Se3etConfig;
use se3et_registration::cycles::{CycleConfig, PoseEdge, cycle_votes};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, MODEL_CONFIG_FILE, WEIGHTS_FILE};
use crate::config::{
    CheckpointConfig, DataConfig, InitConfig, ModelSource, OptimizerConfig, ScheduleConfig,
    TrainConfig, ValidationConfig,
};
use crate::error::{Result, TrainError};
use crate::trainer::{RunOutcome, TrainObserver, Trainer};
use scans::Candidate;

/// The settings of a run (`configs/adapt/*.toml`); the fine-tuning keys mean what they mean in
/// a training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdaptConfig {
    /// Rounds of labelling and fine-tuning (2).
    pub rounds: usize,
    /// Optimiser steps per round (300).
    pub steps_per_round: usize,
    /// Pair scans `i < j` of a scene only when `j - i <= max_gap` in name order (`None`: every
    /// pair; scans taken in sequence overlap mostly with their neighbours).
    pub max_gap: Option<usize>,
    /// When a loop of three pseudo-poses closes.
    pub cycles: CycleConfig,
    /// Seeds every round's fine-tuning (round `K` uses `seed + K`).
    pub seed: u64,
    /// Points per scan in fine-tuning, as `data.point_limit` (`[30000, 30000]`).
    pub point_limit: Option<[usize; 2]>,
    /// Augmentation of the fine-tuning pairs (a random rotation of one scan, 5 mm noise).
    pub augmentation: Augmentation,
    /// Adam (peak lr 5e-5, as the fine-tuning recipe).
    pub optimizer: OptimizerConfig,
    /// Warm-up and cosine per round (lr_min 5e-6, 30 warm-up steps).
    pub schedule: ScheduleConfig,
    /// Validation of each round (held-out synthetic rooms at the end of the round).
    pub validation: ValidationConfig,
    /// Checkpoints within a round (every 100 steps).
    pub checkpoint: CheckpointConfig,
    /// Neighbour-limit calibration of each round on its pairs.
    pub calibration: CalibrationConfig,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        Self {
            rounds: 2,
            steps_per_round: 300,
            max_gap: None,
            cycles: CycleConfig::default(),
            seed: 1,
            point_limit: Some([30_000, 30_000]),
            augmentation: Augmentation::ThreeDMatch(ThreeDMatchAugmentation::default()),
            optimizer: OptimizerConfig {
                lr: 5e-5,
                ..OptimizerConfig::default()
            },
            schedule: ScheduleConfig {
                lr_min: 5e-6,
                warmup_steps: 30,
            },
            validation: ValidationConfig {
                every: 0,
                num_pairs: 8,
                point_limit: Some(30_000),
                ..ValidationConfig::default()
            },
            checkpoint: CheckpointConfig { every: 100 },
            calibration: CalibrationConfig::default(),
        }
    }
}

impl AdaptConfig {
    /// Reads a TOML adapt config.
    ///
    /// # Errors
    /// [`TrainError::Io`], [`TrainError::ConfigFile`] naming the file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| TrainError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        toml::from_str(&text).map_err(|error| TrainError::ConfigFile {
            path: path.to_path_buf(),
            message: error.to_string(),
        })
    }

    fn validate(&self) -> Result<()> {
        if self.rounds == 0 || self.steps_per_round == 0 {
            return Err(TrainError::Config(
                "rounds and steps_per_round must be positive".into(),
            ));
        }
        if self.max_gap == Some(0) {
            return Err(TrainError::Config(
                "max_gap must be at least 1 (or absent: every pair)".into(),
            ));
        }
        Ok(())
    }
}

/// A run as `RUN_DIR/adapt.toml` keeps it: what a resume needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptRun {
    /// The scan folder, or the CSV of candidate pairs (absolute).
    pub scans: PathBuf,
    /// The starting model's config (`model.toml`, absolute).
    pub init_model: PathBuf,
    /// The starting weights (official-key safetensors, absolute).
    pub init_weights: PathBuf,
    /// Settings.
    pub config: AdaptConfig,
}

/// The teacher's answer on one pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PseudoLabel {
    /// `ref_from_src`, row by row.
    pub ref_from_src: [[f64; 4]; 4],
    /// The teacher's own reliability flag.
    pub reliable: bool,
    /// Its verification score, when it has one.
    pub score: Option<f64>,
    /// Its estimated overlap, when it has one.
    pub overlap: Option<f64>,
    /// Which hypothesis or method gave the pose.
    pub source: String,
}

impl PseudoLabel {
    /// Builds a label from a pose.
    pub fn new(
        ref_from_src: &Isometry3<f64>,
        reliable: bool,
        score: Option<f64>,
        overlap: Option<f64>,
        source: String,
    ) -> Self {
        Self {
            ref_from_src: se3et_registration::pose_rows::matrix_rows(ref_from_src),
            reliable,
            score,
            overlap,
            source,
        }
    }

    /// The pose.
    ///
    /// # Errors
    /// [`TrainError::Config`] when the stored matrix is not rigid (an edited journal).
    pub fn pose(&self) -> Result<Isometry3<f64>> {
        let m = Matrix4::from_fn(|r, c| self.ref_from_src[r][c]);
        se3::isometry_from_matrix(&m)
            .map_err(|e| TrainError::Config(format!("pseudo-label pose: {e}")))
    }
}

/// A teacher: registers one pair of scan files.
pub trait Teacher {
    /// The answer on `ref_path`/`src_path`, or why there is none (recorded, not fatal).
    fn label(
        &mut self,
        ref_path: &Path,
        src_path: &Path,
    ) -> std::result::Result<PseudoLabel, String>;
}

/// Builds the teacher of a round from a model config and its weights.
pub type TeacherFactory<'a> = dyn FnMut(&Path, &Path) -> Result<Box<dyn Teacher>> + 'a;

/// One line of `labels.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelRecord {
    /// Index into the candidates.
    pub index: usize,
    /// The answer.
    pub label: Option<PseudoLabel>,
    /// Why there is none.
    pub error: Option<String>,
    /// Wall time of the answer, ms.
    pub time_ms: f64,
}

/// The labelling of a round (`summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundSummary {
    /// The round.
    pub round: usize,
    /// Candidate pairs.
    pub candidates: usize,
    /// Pairs the teacher answered.
    pub answered: usize,
    /// ... and flagged reliable.
    pub reliable: usize,
    /// ... of those, dropped by their loops.
    pub dropped_by_cycles: usize,
    /// Pseudo-labels kept.
    pub kept: usize,
    /// Median teacher time per pair, ms.
    pub median_label_ms: f64,
    /// Teacher time of the round, s.
    pub label_seconds: f64,
}

/// What the caller sees of a run.
pub trait AdaptObserver {
    /// Before labelling a round: pairs already done and all of them.
    fn on_labelling(&mut self, _round: usize, _done: usize, _total: usize) {}
    /// After each pair labelled.
    fn on_label(&mut self, _round: usize, _record: &LabelRecord) {}
    /// After a round's labels are filtered.
    fn on_summary(&mut self, _summary: &RoundSummary, _gt: Option<&gt::LabelReport>) {}
    /// The observer of the round's fine-tuning.
    fn trainer(&mut self, round: usize) -> &mut dyn TrainObserver;
}

/// How [`Adapter::run`] ended.
#[derive(Debug, Clone, PartialEq)]
pub enum AdaptOutcome {
    /// Every round is done; the adapted model is in `dir` (`model.toml`, `model.safetensors`).
    Finished {
        /// The last round's training run.
        dir: PathBuf,
    },
    /// Stopped (`stop_at` or the flag) with everything saved; a resume continues.
    Stopped {
        /// The round it stopped in.
        round: usize,
        /// Optimiser steps done over all rounds.
        step: usize,
    },
}

/// The file names of a run.
pub const RUN_FILE: &str = "adapt.toml";
/// See [`RUN_FILE`].
pub const CANDIDATES_FILE: &str = "candidates.json";
/// See [`RUN_FILE`].
pub const LABELS_FILE: &str = "labels.jsonl";
/// See [`RUN_FILE`].
pub const PSEUDO_PAIRS_FILE: &str = "pseudo_pairs.csv";
/// See [`RUN_FILE`].
pub const SUMMARY_FILE: &str = "summary.json";
/// See [`RUN_FILE`].
pub const GT_REPORT_FILE: &str = "gt_report.json";
/// See [`RUN_FILE`].
pub const TRAIN_DIR: &str = "train";
/// See [`RUN_FILE`].
pub const INIT_DIR: &str = "init";

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
    checkpoint::write_atomic(path, text.as_bytes())
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(io_error(path))?;
    serde_json::from_str(&text).map_err(|e| TrainError::Record {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// An adaptation run in its run directory.
pub struct Adapter {
    run_dir: PathBuf,
    run: AdaptRun,
    candidates: Vec<Candidate>,
}

impl Adapter {
    /// Starts a run: finds the scenes and candidate pairs of `run.scans` and writes `adapt.toml`
    /// and `candidates.json`. `run_dir` may hold [`INIT_DIR`] and nothing else.
    ///
    /// # Errors
    /// [`TrainError::RunDirNotEmpty`], bad settings, an unreadable scan folder.
    pub fn create(run: AdaptRun, run_dir: &Path) -> Result<Self> {
        run.config.validate()?;
        if std::fs::read_dir(run_dir).is_ok_and(|d| d.flatten().any(|e| e.file_name() != INIT_DIR))
        {
            return Err(TrainError::RunDirNotEmpty {
                dir: run_dir.to_path_buf(),
            });
        }
        let candidates = scans::candidates(&run.scans, run.config.max_gap)?;
        std::fs::create_dir_all(run_dir).map_err(io_error(run_dir))?;
        write_json(&run_dir.join(CANDIDATES_FILE), &candidates)?;
        let text = toml::to_string(&run)
            .map_err(|e| TrainError::Config(format!("writing {RUN_FILE}: {e}")))?;
        checkpoint::write_atomic(&run_dir.join(RUN_FILE), text.as_bytes())?;
        Ok(Self {
            run_dir: run_dir.to_path_buf(),
            run,
            candidates,
        })
    }

    /// Reopens the run in `run_dir`.
    ///
    /// # Errors
    /// [`TrainError::NoCheckpoint`] when `adapt.toml` is missing; parse errors naming the file.
    pub fn resume(run_dir: &Path) -> Result<Self> {
        let path = run_dir.join(RUN_FILE);
        if !path.is_file() {
            return Err(TrainError::NoCheckpoint { path });
        }
        let text = std::fs::read_to_string(&path).map_err(io_error(&path))?;
        let run: AdaptRun = toml::from_str(&text).map_err(|e| TrainError::ConfigFile {
            path: path.clone(),
            message: e.to_string(),
        })?;
        run.config.validate()?;
        let candidates = read_json(&run_dir.join(CANDIDATES_FILE))?;
        Ok(Self {
            run_dir: run_dir.to_path_buf(),
            run,
            candidates,
        })
    }

    /// The run's settings.
    pub fn run_settings(&self) -> &AdaptRun {
        &self.run
    }

    /// The candidate pairs.
    pub fn candidates(&self) -> &[Candidate] {
        &self.candidates
    }

    /// Folder of round `round`.
    pub fn round_dir(&self, round: usize) -> PathBuf {
        self.run_dir.join(format!("round_{round}"))
    }

    /// The model a round's teacher uses: the start, or the previous round's result.
    fn teacher_model(&self, round: usize) -> (PathBuf, PathBuf) {
        if round == 0 {
            (self.run.init_model.clone(), self.run.init_weights.clone())
        } else {
            let dir = self.round_dir(round - 1).join(TRAIN_DIR);
            (dir.join(MODEL_CONFIG_FILE), dir.join(WEIGHTS_FILE))
        }
    }

    /// Runs the remaining rounds, or until global step `stop_at`, or until `stop` is set
    /// (checked after every pair and every step). `gt` only adds `gt_report.json` (once per
    /// round).
    ///
    /// # Errors
    /// Teacher construction, file, training and config errors; a round without any kept label.
    pub fn run(
        &mut self,
        teacher: &mut TeacherFactory<'_>,
        gt: Option<&gt::GroundTruth>,
        stop_at: Option<usize>,
        stop: &AtomicBool,
        observer: &mut dyn AdaptObserver,
    ) -> Result<AdaptOutcome> {
        let steps = self.run.config.steps_per_round;
        for round in 0..self.run.config.rounds {
            let before = round * steps;
            let dir = self.round_dir(round);
            let train_dir = dir.join(TRAIN_DIR);
            let state = train_dir.join(checkpoint::STATE_FILE);
            if state.is_file() && checkpoint::read_state(&train_dir)?.step >= steps {
                continue;
            }
            if round > 0 && stop_at.is_some_and(|k| k <= before) {
                return Ok(AdaptOutcome::Stopped {
                    round,
                    step: before,
                });
            }
            std::fs::create_dir_all(&dir).map_err(io_error(&dir))?;
            let (model, weights) = self.teacher_model(round);
            if !dir.join(SUMMARY_FILE).is_file() {
                let Some(records) =
                    self.label_round(round, &model, &weights, teacher, stop, observer)?
                else {
                    return Ok(AdaptOutcome::Stopped {
                        round,
                        step: before,
                    });
                };
                let summary = self.filter_round(round, &records)?;
                write_json(&dir.join(SUMMARY_FILE), &summary)?;
            }
            let summary: RoundSummary = read_json(&dir.join(SUMMARY_FILE))?;
            let report = match gt {
                Some(_) if dir.join(GT_REPORT_FILE).is_file() => {
                    Some(read_json(&dir.join(GT_REPORT_FILE))?)
                }
                Some(gt) => Some(self.gt_report(round, gt)?),
                None => None,
            };
            observer.on_summary(&summary, report.as_ref());
            if summary.kept == 0 {
                return Err(TrainError::Config(format!(
                    "round {round}: the teacher kept no pseudo-label of {} pairs; nothing to train on",
                    summary.candidates
                )));
            }
            let mut trainer = if state.is_file() {
                Trainer::resume(&train_dir)?
            } else {
                let config = self.round_config(round, &model, &weights, &dir)?;
                Trainer::create(config, &train_dir)?
            };
            let local_stop = stop_at.map(|k| k.saturating_sub(before));
            match trainer.run(local_stop, stop, observer.trainer(round))? {
                RunOutcome::Finished { .. } => {}
                RunOutcome::Stopped { step } => {
                    return Ok(AdaptOutcome::Stopped {
                        round,
                        step: before + step,
                    });
                }
            }
        }
        Ok(AdaptOutcome::Finished {
            dir: self.round_dir(self.run.config.rounds - 1).join(TRAIN_DIR),
        })
    }

    /// The journal of a round so far; a torn last line (an interrupted write) is dropped.
    fn read_labels(&self, path: &Path) -> Result<Vec<LabelRecord>> {
        if !path.is_file() {
            return Ok(Vec::new());
        }
        let text = std::fs::read_to_string(path).map_err(io_error(path))?;
        let mut records = Vec::new();
        let lines: Vec<&str> = text.lines().collect();
        for (k, line) in lines.iter().enumerate() {
            match serde_json::from_str::<LabelRecord>(line) {
                Ok(r) if r.index == records.len() && r.index < self.candidates.len() => {
                    records.push(r);
                }
                Err(_) if k + 1 == lines.len() => break,
                Ok(_) | Err(_) => {
                    return Err(TrainError::Record {
                        path: path.to_path_buf(),
                        message: format!("line {}: not the next label of this run", k + 1),
                    });
                }
            }
        }
        Ok(records)
    }

    /// Labels the round's remaining candidates; `None` when stopped first.
    fn label_round(
        &self,
        round: usize,
        model: &Path,
        weights: &Path,
        teacher: &mut TeacherFactory<'_>,
        stop: &AtomicBool,
        observer: &mut dyn AdaptObserver,
    ) -> Result<Option<Vec<LabelRecord>>> {
        let path = self.round_dir(round).join(LABELS_FILE);
        let mut records = self.read_labels(&path)?;
        // Rewritten without a torn line before appending.
        let mut journal = std::fs::File::create(&path).map_err(io_error(&path))?;
        for r in &records {
            write_line(&mut journal, &path, r)?;
        }
        observer.on_labelling(round, records.len(), self.candidates.len());
        if records.len() < self.candidates.len() {
            let mut teacher = teacher(model, weights)?;
            for index in records.len()..self.candidates.len() {
                if stop.load(Ordering::SeqCst) {
                    return Ok(None);
                }
                let c = &self.candidates[index];
                let start = Instant::now();
                let answer = teacher.label(&c.ref_path, &c.src_path);
                let record = LabelRecord {
                    index,
                    time_ms: start.elapsed().as_secs_f64() * 1e3,
                    error: answer.as_ref().err().cloned(),
                    label: answer.ok(),
                };
                write_line(&mut journal, &path, &record)?;
                observer.on_label(round, &record);
                records.push(record);
            }
        }
        // As a resumed round would see them: the journal's text, not the in-memory values
        // (JSON floats do not round-trip to the last bit).
        Ok(Some(self.read_labels(&path)?))
    }

    /// Keeps the reliable labels their loops do not outvote; writes `pseudo_pairs.csv`.
    fn filter_round(&self, round: usize, records: &[LabelRecord]) -> Result<RoundSummary> {
        let mut reliable = Vec::new();
        for r in records {
            if let Some(label) = r.label.as_ref().filter(|l| l.reliable) {
                reliable.push((r.index, label, label.pose()?));
            }
        }
        let mut keep = vec![false; reliable.len()];
        let scenes: std::collections::BTreeSet<&str> = reliable
            .iter()
            .map(|(i, ..)| self.candidates[*i].scene.as_str())
            .collect();
        for scene in scenes {
            let members: Vec<usize> = (0..reliable.len())
                .filter(|&k| self.candidates[reliable[k].0].scene == scene)
                .collect();
            let edges: Vec<PoseEdge> = members
                .iter()
                .map(|&k| {
                    let c = &self.candidates[reliable[k].0];
                    PoseEdge {
                        a: c.ref_index,
                        b: c.src_index,
                        a_from_b: reliable[k].2,
                    }
                })
                .collect();
            let votes = cycle_votes(&edges, &self.run.config.cycles)?;
            for (&k, v) in members.iter().zip(&votes) {
                keep[k] = v.keep();
            }
        }
        let pairs: Vec<ListedPair> = reliable
            .iter()
            .zip(&keep)
            .filter(|(_, kept)| **kept)
            .map(|((index, label, pose), _)| {
                let c = &self.candidates[*index];
                ListedPair {
                    scene: c.scene.clone(),
                    ref_path: c.ref_path.clone(),
                    src_path: c.src_path.clone(),
                    source: label.source.clone(),
                    score: label.score,
                    overlap: label.overlap,
                    ref_from_src: *pose,
                }
            })
            .collect();
        write_pair_list(&self.round_dir(round).join(PSEUDO_PAIRS_FILE), &pairs)?;
        let mut times: Vec<f64> = records.iter().map(|r| r.time_ms).collect();
        times.sort_by(f64::total_cmp);
        Ok(RoundSummary {
            round,
            candidates: self.candidates.len(),
            answered: records.iter().filter(|r| r.label.is_some()).count(),
            reliable: reliable.len(),
            dropped_by_cycles: keep.iter().filter(|k| !**k).count(),
            kept: pairs.len(),
            median_label_ms: times.get(times.len() / 2).copied().unwrap_or(0.0),
            label_seconds: times.iter().sum::<f64>() / 1e3,
        })
    }

    /// Judges the round's labels against `gt` and writes `gt_report.json`. The true overlap is
    /// the share of source points within 1.5 voxels of a reference point under the true pose,
    /// on the scans voxelised at `voxel_size_m` of the teacher's model.
    fn gt_report(&self, round: usize, gt: &gt::GroundTruth) -> Result<gt::LabelReport> {
        let dir = self.round_dir(round);
        let records = self.read_labels(&dir.join(LABELS_FILE))?;
        let kept: std::collections::BTreeSet<(PathBuf, PathBuf)> =
            se3et_data::pair_list::read_pair_list(&dir.join(PSEUDO_PAIRS_FILE))?
                .into_iter()
                .map(|p| (p.ref_path, p.src_path))
                .collect();
        let (model, _) = self.teacher_model(round);
        let voxel = Se3etConfig::from_file(&model)?.backbone.init_voxel_size as f32;
        let load = |path: &Path| -> Result<Vec<[f32; 3]>> {
            Ok(se3et_cloud::voxel::voxel_subsample_points(
                &se3et_data::threedmatch::read_fragment(path)?,
                voxel,
                se3et_cloud::voxel::VoxelMode::NearestToCentroid,
            )?)
        };
        let mut judged = Vec::with_capacity(records.len());
        for r in &records {
            let c = &self.candidates[r.index];
            let truth = gt.pose(c);
            let overlap = match &truth {
                Some(t) => Some(se3et_data::synth::overlap_ratio(
                    &load(&c.ref_path)?,
                    &load(&c.src_path)?,
                    t,
                    1.5 * voxel,
                )?),
                None => None,
            };
            let right = match (&truth, &r.label) {
                (Some(t), Some(l)) => Some(gt::is_right(&l.pose()?, t)),
                _ => None,
            };
            judged.push(gt::Judged {
                overlap,
                right,
                kept: kept.contains(&(c.ref_path.clone(), c.src_path.clone())),
            });
        }
        let report = gt::report(&judged);
        write_json(&dir.join(GT_REPORT_FILE), &report)?;
        Ok(report)
    }

    /// The training config of a round: the kept pairs, from the teacher's model and weights.
    fn round_config(
        &self,
        round: usize,
        model: &Path,
        weights: &Path,
        dir: &Path,
    ) -> Result<TrainConfig> {
        let c = &self.run.config;
        let model_config = Se3etConfig::from_file(model)?;
        let voxel = model_config.backbone.init_voxel_size as f32;
        Ok(TrainConfig {
            seed: c.seed + round as u64,
            steps: c.steps_per_round,
            model: ModelSource::Inline(Box::new(model_config)),
            init: Some(InitConfig {
                weights: weights.to_path_buf(),
            }),
            calibration: c.calibration.clone(),
            data: DataConfig {
                source: PairSource::PairList {
                    pairs: dir.join(PSEUDO_PAIRS_FILE),
                    voxel_size_m: Some(voxel),
                },
                shuffle: true,
                point_limit: c.point_limit,
                augmentation: c.augmentation,
            },
            optimizer: c.optimizer.clone(),
            schedule: c.schedule.clone(),
            validation: c.validation.clone(),
            checkpoint: c.checkpoint.clone(),
        })
    }
}

fn write_line(file: &mut std::fs::File, path: &Path, record: &LabelRecord) -> Result<()> {
    let line = serde_json::to_string(record)
        .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
    writeln!(file, "{line}").map_err(io_error(path))?;
    file.sync_data().map_err(io_error(path))
}

#[cfg(test)]
mod tests;
