//! The training configuration: one TOML file (`configs/train/*.toml`) naming the model config,
//! the data, the optimiser, the learning-rate schedule, validation, checkpointing and the seed.
//!
//! Relative paths are relative to the file they are written in. A run directory keeps the
//! resolved config (`train.toml`: absolute paths, the model inline) so a resume needs nothing else.

use std::path::{Path, PathBuf};

use se3et_cloud::pyramid::CalibrationConfig;
use se3et_data::stream::{Augmentation, PairSource};
use se3et_data::synth::indoor::IndoorConfig;
use se3et_data::threedmatch::ThreeDMatchAugmentation;
use se3et_model::config::Se3etConfig;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// Where the model config comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ModelSource {
    /// A model config file (`configs/*.toml`).
    Path(PathBuf),
    /// The model config written inline.
    Inline(Box<Se3etConfig>),
}

/// `[data]`: the training pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Where pairs come from (synthetic on the fly, a `se3et synth` directory, 3DMatch or KITTI
    /// metadata with fragments).
    pub source: PairSource,
    /// Shuffle the pairs each epoch (true).
    #[serde(default = "default_true")]
    pub shuffle: bool,
    /// Points kept per fragment, `[min, max]`: each step draws a limit uniformly in this range
    /// and keeps a random subset of that many points (reference `point_limit`; `None` keeps all).
    #[serde(default)]
    pub point_limit: Option<[usize; 2]>,
    /// Augmentation (the reference's 3DMatch augmentation: a random rotation of ref or src and
    /// 5 mm uniform noise).
    #[serde(default = "default_augmentation")]
    pub augmentation: Augmentation,
}

/// `[optimizer]`: Adam as torch's `Adam(lr, betas, eps, weight_decay)` (coupled L2 decay).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimizerConfig {
    /// Peak learning rate (1e-4, the reference).
    pub lr: f64,
    /// L2 penalty added to the gradient, as torch Adam's `weight_decay` (1e-6).
    pub weight_decay: f32,
    /// First-moment decay (0.9).
    pub beta_1: f32,
    /// Second-moment decay (0.999).
    pub beta_2: f32,
    /// Denominator epsilon (1e-8, torch's default; burn's default is 1e-5).
    pub epsilon: f32,
    /// Clip the global L2 norm of the gradient (over all parameters) to this (`None`: no
    /// clipping, the reference).
    pub grad_clip_norm: Option<f64>,
    /// Pairs whose gradients are averaged per optimiser step (1, the reference's batch).
    pub accumulation: usize,
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            weight_decay: 1e-6,
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: 1e-8,
            grad_clip_norm: None,
            accumulation: 1,
        }
    }
}

/// `[schedule]`: linear warm-up from `lr_min` to the peak over `warmup_steps`, then a cosine
/// down to `lr_min` at the last step of the budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Learning rate at the first and the last step (1e-5).
    pub lr_min: f64,
    /// Warm-up steps (300).
    pub warmup_steps: usize,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            lr_min: 1e-5,
            warmup_steps: 300,
        }
    }
}

/// Real pairs to validate on, in the layout `se3et eval --pairs/--fragments` reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RealPairsConfig {
    /// Pair CSV with ground truth (`scene, ref_id, src_id, ..., t00..t33`).
    pub pairs: PathBuf,
    /// Fragments root: `<root>/<scene>/cloud_bin_<k>.{npy,ply,pcd,pth}`.
    pub fragments: PathBuf,
    /// Random subset of at most this many points per fragment (`None`: full density).
    #[serde(default)]
    pub point_limit: Option<usize>,
}

/// `[validation]`: a fixed held-out synthetic set, and optionally real pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ValidationConfig {
    /// Validate every this many steps, and at the end of the budget (0: only at the end).
    pub every: usize,
    /// Pairs in the held-out synthetic set (0: no synthetic validation).
    pub num_pairs: usize,
    /// Seed of the held-out set (its scenes, subsets and rotations); must differ from the
    /// training data's seeds.
    pub seed: u64,
    /// Generator of the held-out scenes (`None`: the training generator's settings when it is
    /// a synthetic indoor source, else the default indoor generator).
    pub indoor: Option<IndoorConfig>,
    /// Scenes the held-out pairs are drawn from (4).
    pub num_scenes: usize,
    /// Points kept per fragment of the held-out pairs (`None`: all).
    pub point_limit: Option<usize>,
    /// Rotation and noise of the held-out pairs (one cloud uniformly rotated, as training).
    pub augmentation: Augmentation,
    /// Real pairs (`se3et train --val-pairs CSV --val-fragments DIR`).
    pub real: Option<RealPairsConfig>,
}

impl Default for ValidationConfig {
    fn default() -> Self {
        Self {
            every: 500,
            num_pairs: 16,
            seed: 9001,
            indoor: None,
            num_scenes: 4,
            point_limit: None,
            augmentation: default_augmentation(),
            real: None,
        }
    }
}

/// `[init]`: the weights a fresh run starts from instead of the seed's random draw (fine-tuning).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitConfig {
    /// Official-key safetensors of a model of the same shape as the run's model config (e.g.
    /// `models/se3et-i2-synth/model.safetensors` with `model = "models/se3et-i2-synth/model.toml"`).
    /// Only the weights are taken: the optimiser starts fresh, the schedule from step 0, and the
    /// neighbour limits are calibrated on the run's own data as in any fresh run.
    pub weights: PathBuf,
}

/// `[checkpoint]`: how often the run is saved (always also at the end and on interruption).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CheckpointConfig {
    /// Save every this many steps (500; 0: only at the end and on interruption).
    pub every: usize,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        Self { every: 500 }
    }
}

/// The whole training run: what `configs/train/*.toml` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Seeds the weight initialisation, the per-step draws (pair subset, augmentation, coarse
    /// target sampling) and the data order.
    #[serde(default)]
    pub seed: u64,
    /// Optimiser steps of the run (the schedule spans them).
    pub steps: usize,
    /// The model config.
    pub model: ModelSource,
    /// Start from trained weights (`None`: random weights drawn from `seed`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<InitConfig>,
    /// Neighbour-limit calibration on the training data at the start of a fresh run (reference:
    /// keep ratio 0.8, 2000 points per stage).
    #[serde(default)]
    pub calibration: CalibrationConfig,
    /// Training pairs.
    pub data: DataConfig,
    /// Adam.
    #[serde(default)]
    pub optimizer: OptimizerConfig,
    /// Learning-rate schedule.
    #[serde(default)]
    pub schedule: ScheduleConfig,
    /// Validation.
    #[serde(default)]
    pub validation: ValidationConfig,
    /// Checkpoints.
    #[serde(default)]
    pub checkpoint: CheckpointConfig,
}

fn default_true() -> bool {
    true
}

fn default_augmentation() -> Augmentation {
    Augmentation::ThreeDMatch(ThreeDMatchAugmentation::default())
}

fn absolute(base: &Path, path: &Path) -> PathBuf {
    if path.is_absolute() {
        path.to_path_buf()
    } else {
        base.join(path)
    }
}

impl TrainConfig {
    /// Parses a TOML training config; relative paths are resolved against `base` and the model
    /// config file is read and inlined.
    ///
    /// # Errors
    /// [`TrainError::ConfigFile`] naming `source` for bad TOML, [`TrainError::Model`] for the model
    /// config file, [`TrainError::Config`] for invalid values.
    pub fn from_toml_str(text: &str, source: &Path, base: &Path) -> Result<Self> {
        let mut config: Self = toml::from_str(text).map_err(|error| TrainError::ConfigFile {
            path: source.to_path_buf(),
            message: error.to_string(),
        })?;
        config.resolve(base)?;
        config.validate()?;
        Ok(config)
    }

    /// Reads a TOML training config file (see [`Self::from_toml_str`]).
    ///
    /// # Errors
    /// As [`Self::from_toml_str`], and [`TrainError::Io`].
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(crate::error::io_error(path))?;
        // Absolute, so that the paths written into a run's train.toml do not depend on the
        // directory `se3et train --resume` is run from.
        let absolute_path = std::path::absolute(path).map_err(crate::error::io_error(path))?;
        let base = absolute_path.parent().unwrap_or(Path::new("/"));
        Self::from_toml_str(&text, path, base)
    }

    /// The config as TOML (after [`Self::from_file`]: absolute paths, the model inline).
    ///
    /// # Errors
    /// [`TrainError::Config`] if serialisation fails.
    pub fn to_toml_string(&self) -> Result<String> {
        toml::to_string(self).map_err(|error| TrainError::Config(error.to_string()))
    }

    /// The model config (inlined by [`Self::from_file`]).
    ///
    /// # Errors
    /// [`TrainError::Config`] if the model is still a path (a config not read through
    /// [`Self::from_file`] / [`Self::from_toml_str`]).
    pub fn model_config(&self) -> Result<&Se3etConfig> {
        match &self.model {
            ModelSource::Inline(config) => Ok(config),
            ModelSource::Path(path) => Err(TrainError::Config(format!(
                "model config {} was not loaded",
                path.display()
            ))),
        }
    }

    fn resolve(&mut self, base: &Path) -> Result<()> {
        if let ModelSource::Path(path) = &self.model {
            let path = absolute(base, path);
            self.model = ModelSource::Inline(Box::new(Se3etConfig::from_file(&path)?));
        }
        match &mut self.data.source {
            PairSource::ThreeDMatch {
                metadata,
                data_root,
            }
            | PairSource::Kitti {
                metadata,
                data_root,
            } => {
                *metadata = absolute(base, metadata);
                *data_root = absolute(base, data_root);
            }
            PairSource::SynthDir { dir } => *dir = absolute(base, dir),
            PairSource::PairList { pairs, .. } => *pairs = absolute(base, pairs),
            PairSource::SyntheticIndoor { .. } | PairSource::SyntheticOutdoor { .. } => {}
        }
        if let Some(init) = &mut self.init {
            init.weights = absolute(base, &init.weights);
        }
        if let Some(real) = &mut self.validation.real {
            real.pairs = absolute(base, &real.pairs);
            real.fragments = absolute(base, &real.fragments);
        }
        Ok(())
    }

    /// Checks the values, with errors naming the key.
    ///
    /// # Errors
    /// [`TrainError::Config`].
    pub fn validate(&self) -> Result<()> {
        let bad = |message: String| Err(TrainError::Config(message));
        if self.steps == 0 {
            return bad("steps must be positive".into());
        }
        if let Some([lo, hi]) = self.data.point_limit
            && (lo == 0 || lo > hi)
        {
            return bad(format!(
                "data.point_limit [{lo}, {hi}] must be a range of positive counts"
            ));
        }
        let o = &self.optimizer;
        if !(o.lr.is_finite() && o.lr > 0.0) {
            return bad(format!("optimizer.lr {} must be positive", o.lr));
        }
        if !(o.weight_decay.is_finite() && o.weight_decay >= 0.0) {
            return bad(format!(
                "optimizer.weight_decay {} must be non-negative",
                o.weight_decay
            ));
        }
        for (name, beta) in [("beta_1", o.beta_1), ("beta_2", o.beta_2)] {
            if !(0.0..1.0).contains(&beta) {
                return bad(format!("optimizer.{name} {beta} must be in [0, 1)"));
            }
        }
        if !(o.epsilon.is_finite() && o.epsilon > 0.0) {
            return bad(format!("optimizer.epsilon {} must be positive", o.epsilon));
        }
        if o.grad_clip_norm
            .is_some_and(|c| !(c.is_finite() && c > 0.0))
        {
            return bad("optimizer.grad_clip_norm must be positive".into());
        }
        if o.accumulation == 0 {
            return bad("optimizer.accumulation must be at least 1".into());
        }
        let s = &self.schedule;
        if !(s.lr_min.is_finite() && s.lr_min >= 0.0 && s.lr_min <= o.lr) {
            return bad(format!(
                "schedule.lr_min {} must be in [0, optimizer.lr = {}]",
                s.lr_min, o.lr
            ));
        }
        let v = &self.validation;
        if v.num_pairs > 0 && v.num_scenes == 0 {
            return bad("validation.num_scenes must be positive".into());
        }
        let training_seed = match &self.data.source {
            PairSource::SyntheticIndoor { seed, .. }
            | PairSource::SyntheticOutdoor { seed, .. } => Some(*seed),
            _ => None,
        };
        if v.num_pairs > 0 && training_seed == Some(v.seed) {
            return bad(format!(
                "validation.seed {} is the training generator's seed: the held-out set would be training data",
                v.seed
            ));
        }
        Ok(())
    }

    /// The generator of the held-out synthetic set.
    pub fn validation_source(&self) -> PairSource {
        let config = self
            .validation
            .indoor
            .clone()
            .unwrap_or_else(|| match &self.data.source {
                PairSource::SyntheticIndoor { config, .. } => config.clone(),
                _ => IndoorConfig::default(),
            });
        PairSource::SyntheticIndoor {
            config,
            seed: self.validation.seed,
            num_scenes: self.validation.num_scenes,
        }
    }
}
