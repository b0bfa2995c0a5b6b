//! The training loop: per step draw the pair(s), build the pyramid, `forward_train` on
//! `Device::flex().autodiff()`, backward, global-norm clipping, Adam; checkpoints, validation,
//! the log and the plot on the way.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use se3et_cloud::pyramid::{PyramidConfig, build_pyramid, calibrate_neighbor_limits};
use se3et_model::config::Se3etConfig;
use se3et_model::se3et::{Se3et, StackedPyramid};

use crate::checkpoint::{
    self, CheckpointState, MODEL_CONFIG_FILE, STATE_FILE, TRAIN_CONFIG_FILE, fnv1a64,
};
use crate::config::TrainConfig;
use crate::data::{TrainingData, real_pairs, validation_pairs};
use crate::error::{Result, TrainError, io_error};
use crate::log::{LogRecord, RunLog, StepRecord, StepTimings, ValidationRecord};
use crate::plot::{self, PLOT_FILE};
use crate::schedule::LrSchedule;
use crate::validate::{self, PreparedPair};

/// RNG stream of the training coarse-target sampling.
const TARGET_STREAM: u64 = 2;
/// RNG stream of the validation coarse-target sampling.
const VALIDATION_STREAM: u64 = 3;

/// What the caller sees of a run while it goes (a progress bar, a test).
pub trait TrainObserver {
    /// Before the first step: the step the run starts from and the budget.
    fn on_start(&mut self, _start_step: usize, _total_steps: usize) {}
    /// After every optimiser step.
    fn on_step(&mut self, _record: &StepRecord) {}
    /// After each validation of a set.
    fn on_validation(&mut self, _record: &ValidationRecord) {}
    /// After each checkpoint, with the step it holds.
    fn on_checkpoint(&mut self, _step: usize) {}
}

/// An observer that ignores everything.
#[derive(Debug, Default)]
pub struct Quiet;

impl TrainObserver for Quiet {}

/// How [`Trainer::run`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunOutcome {
    /// The budget is done.
    Finished {
        /// Steps done.
        step: usize,
    },
    /// Stopped early (`stop_at` or the stop flag) with a checkpoint; resume continues.
    Stopped {
        /// Steps done.
        step: usize,
    },
}

/// What the pairs of one step leave for the update.
#[derive(Default)]
struct Accumulated {
    grads: GradientsParams,
    loss: f64,
    coarse_loss: f64,
    fine_loss: f64,
    metrics: BTreeMap<String, f64>,
    num_points: [usize; 2],
}

/// Serialises seeding burn's global RNG and drawing the initial weights, so trainers created
/// concurrently in one process (tests) still get the weights of their seed.
static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Where a model's starting parameters come from.
enum Start<'a> {
    /// Drawn after seeding the device (a fresh run).
    Seed(u64),
    /// Drawn unseeded, then replaced by the checkpoint's records (a resumed run).
    Checkpoint,
    /// Drawn unseeded, then replaced by these official-key weights (`[init]`).
    Weights(&'a Path),
}

/// A model built while holding [`INIT`]: every way of building it draws parameters first (a
/// load or a resume too, before the values are replaced), and those draws must not fall
/// between another trainer's seed and its parameters.
fn init_model(model_config: &Se3etConfig, device: &Device, start: Start<'_>) -> Result<Se3et> {
    let _guard = INIT
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    Ok(match start {
        Start::Seed(seed) => {
            device.seed(seed);
            Se3et::init(model_config, device)?
        }
        Start::Checkpoint => Se3et::init(model_config, device)?,
        Start::Weights(path) => Se3et::load(model_config, path, device)?,
    })
}

/// A training run in its run directory.
pub struct Trainer {
    run_dir: PathBuf,
    config: TrainConfig,
    meta: CheckpointState,
    pyramid_config: PyramidConfig,
    model: Option<Se3et>,
    optimizer: ModuleOptimizer,
    schedule: LrSchedule,
    data: TrainingData,
    validation: Vec<PreparedPair>,
    real: Vec<PreparedPair>,
    step: usize,
    lr: f64,
    device: Device,
    log: RunLog,
}

fn adam(config: &TrainConfig) -> ModuleOptimizer {
    let o = &config.optimizer;
    let weight_decay = (o.weight_decay > 0.0).then(|| WeightDecayConfig::new(o.weight_decay));
    AdamConfig::new()
        .with_beta_1(o.beta_1)
        .with_beta_2(o.beta_2)
        .with_epsilon(o.epsilon)
        .with_weight_decay(weight_decay)
        .init()
}

fn ms(start: Instant) -> f64 {
    start.elapsed().as_secs_f64() * 1e3
}

fn is_empty_dir(dir: &Path) -> Result<bool> {
    match std::fs::read_dir(dir) {
        Ok(mut entries) => Ok(entries.next().is_none()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(true),
        Err(source) => Err(TrainError::Io {
            path: dir.to_path_buf(),
            source,
        }),
    }
}

/// Sum of squares of the gradients of every float parameter.
struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    sum: f64,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.sum += g.into_data().iter::<f64>().map(|v| v * v).sum::<f64>();
        }
    }
}

/// Multiplies every gradient by `scale`.
struct Scale<'a> {
    grads: &'a mut GradientsParams,
    scale: f64,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, g.mul_scalar(self.scale));
        }
    }
}

/// The global L2 norm of `grads` over the parameters of `model` (torch `clip_grad_norm_`'s
/// `total_norm`; burn's `GradientClipping::Norm` clips each tensor on its own instead).
pub fn global_grad_norm(model: &Se3et, grads: &GradientsParams) -> f64 {
    let mut visitor = SquaredNorm { grads, sum: 0.0 };
    model.visit(&mut visitor);
    visitor.sum.sqrt()
}

/// Scales `grads` by `max_norm / (norm + 1e-6)` when `norm > max_norm` (torch's rule); returns
/// whether it did.
pub fn clip_grad_norm(
    model: &Se3et,
    grads: &mut GradientsParams,
    norm: f64,
    max_norm: f64,
) -> bool {
    if norm <= max_norm {
        return false;
    }
    let mut visitor = Scale {
        grads,
        scale: max_norm / (norm + 1e-6),
    };
    model.visit(&mut visitor);
    true
}

/// Neighbour limits calibrated on the first training draws (the reference calibrates on its
/// training loader; draws go on until every stage has counted enough points).
fn calibrate(
    config: &TrainConfig,
    data: &mut TrainingData,
    model: &Se3etConfig,
) -> Result<Vec<usize>> {
    let pyramid = model.pyramid_config();
    let mut failure = None;
    let pairs = (0..)
        .map_while(|index| match data.draw(index) {
            Ok(p) => Some((p.ref_points, p.src_points)),
            Err(e) => {
                failure = Some(e);
                None
            }
        })
        .take(10_000);
    let limits = calibrate_neighbor_limits(pairs, &pyramid, &config.calibration);
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(limits?)
}

impl Trainer {
    /// Starts a fresh run of `config` in `run_dir` (created; must be empty): calibrates the
    /// neighbour limits on the training data, initialises the model from the seed or loads the
    /// `[init]` weights, writes `train.toml` and `model.toml`, prepares the validation sets and
    /// writes the step-0 checkpoint.
    ///
    /// # Errors
    /// [`TrainError::RunDirNotEmpty`], and the errors of the data, the model and the checkpoint.
    pub fn create(config: TrainConfig, run_dir: &Path) -> Result<Self> {
        config.validate()?;
        if !is_empty_dir(run_dir)? {
            return Err(TrainError::RunDirNotEmpty {
                dir: run_dir.to_path_buf(),
            });
        }
        std::fs::create_dir_all(run_dir).map_err(io_error(run_dir))?;
        let mut data = TrainingData::new(&config)?;
        let mut model_config = config.model_config()?.clone();
        model_config.neighbors.neighbor_limits = calibrate(&config, &mut data, &model_config)?;
        tracing::info!(limits = ?model_config.neighbors.neighbor_limits, "calibrated neighbour limits");
        let device = Device::flex().autodiff();
        // Before any file is written: weights that do not fit leave the run directory reusable.
        let start = match &config.init {
            Some(init) => Start::Weights(&init.weights),
            None => Start::Seed(config.seed),
        };
        let model = init_model(&model_config, &device, start)?;
        let config_text = config.to_toml_string()?;
        checkpoint::write_atomic(&run_dir.join(TRAIN_CONFIG_FILE), config_text.as_bytes())?;
        checkpoint::write_atomic(
            &run_dir.join(MODEL_CONFIG_FILE),
            model_config.to_toml_string()?.as_bytes(),
        )?;
        let meta = CheckpointState {
            format: checkpoint::FORMAT.into(),
            version: checkpoint::VERSION,
            step: 0,
            total_steps: config.steps,
            seed: config.seed,
            lr: 0.0,
            neighbor_limits: model_config.neighbors.neighbor_limits.clone(),
            config_hash: format!("{:016x}", fnv1a64(config_text.as_bytes())),
            files: BTreeMap::new(),
        };
        let trainer = Self::assemble(
            run_dir,
            config,
            meta,
            model_config,
            model,
            adam,
            0,
            0.0,
            data,
        )?;
        trainer.checkpoint()?;
        Ok(trainer)
    }

    /// Reopens the run in `run_dir` at its last checkpoint, checking every file against it.
    ///
    /// # Errors
    /// [`TrainError::NoCheckpoint`], [`TrainError::ForeignCheckpoint`],
    /// [`TrainError::CorruptCheckpoint`], [`TrainError::ConfigMismatch`], [`TrainError::Record`],
    /// each naming the file.
    pub fn resume(run_dir: &Path) -> Result<Self> {
        let state = checkpoint::read_state(run_dir)?;
        let config_path = run_dir.join(TRAIN_CONFIG_FILE);
        let config_text = std::fs::read_to_string(&config_path).map_err(io_error(&config_path))?;
        let hash = format!("{:016x}", fnv1a64(config_text.as_bytes()));
        if hash != state.config_hash {
            return Err(TrainError::ConfigMismatch {
                path: config_path,
                reason: format!(
                    "its hash {hash} is not the {} the checkpoint was written under",
                    state.config_hash
                ),
            });
        }
        let config = TrainConfig::from_toml_str(&config_text, &config_path, run_dir)?;
        if (config.seed, config.steps) != (state.seed, state.total_steps) {
            return Err(TrainError::ConfigMismatch {
                path: run_dir.join(STATE_FILE),
                reason: format!(
                    "seed/steps {}/{} against {}/{} in {TRAIN_CONFIG_FILE}",
                    state.seed, state.total_steps, config.seed, config.steps
                ),
            });
        }
        let model_path = run_dir.join(MODEL_CONFIG_FILE);
        let model_text = checkpoint::read_checked(run_dir, &state, MODEL_CONFIG_FILE)?;
        let model_config =
            Se3etConfig::from_toml_str(&String::from_utf8_lossy(&model_text), &model_path)?;
        if model_config.neighbors.neighbor_limits != state.neighbor_limits {
            return Err(TrainError::ConfigMismatch {
                path: model_path,
                reason: format!(
                    "neighbour limits {:?}, the checkpoint trained with {:?}",
                    model_config.neighbors.neighbor_limits, state.neighbor_limits
                ),
            });
        }
        let device = Device::flex().autodiff();
        let model = init_model(&model_config, &device, Start::Checkpoint)?;
        let (model, optimizer) = checkpoint::load_records(run_dir, &state, model, adam(&config))?;
        let data = TrainingData::new(&config)?;
        let (step, lr) = (state.step, state.lr);
        let meta = CheckpointState {
            files: BTreeMap::new(),
            ..state
        };
        Self::assemble(
            run_dir,
            config,
            meta,
            model_config,
            model,
            move |_| optimizer,
            step,
            lr,
            data,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        run_dir: &Path,
        config: TrainConfig,
        meta: CheckpointState,
        model_config: Se3etConfig,
        model: Se3et,
        optimizer: impl FnOnce(&TrainConfig) -> ModuleOptimizer,
        step: usize,
        lr: f64,
        data: TrainingData,
    ) -> Result<Self> {
        let pyramid_config = model_config.pyramid_config();
        let validation = validate::prepare(validation_pairs(&config)?, &pyramid_config)?;
        let voxel = model_config.backbone.init_voxel_size as f32;
        let real = match &config.validation.real {
            Some(real) => validate::prepare(
                real_pairs(real, voxel, config.validation.seed)?,
                &pyramid_config,
            )?,
            None => Vec::new(),
        };
        let schedule = LrSchedule::new(&config.schedule, config.optimizer.lr, config.steps);
        Ok(Self {
            run_dir: run_dir.to_path_buf(),
            optimizer: optimizer(&config),
            log: RunLog::open(run_dir, step)?,
            config,
            meta,
            pyramid_config,
            model: Some(model),
            schedule,
            data,
            validation,
            real,
            step,
            lr,
            device: Device::flex().autodiff(),
        })
    }

    /// Steps done.
    pub fn step(&self) -> usize {
        self.step
    }

    /// The resolved training config.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The model being trained.
    pub fn model(&self) -> &Se3et {
        self.model
            .as_ref()
            .unwrap_or_else(|| unreachable!("the model is only taken inside a step"))
    }

    /// The run's log so far.
    pub fn log(&self) -> &RunLog {
        &self.log
    }

    /// Writes the checkpoint of the current step.
    ///
    /// # Errors
    /// Checkpoint write errors.
    pub fn checkpoint(&self) -> Result<()> {
        checkpoint::save(
            &self.run_dir,
            self.model(),
            &self.optimizer,
            self.step,
            self.lr,
            &self.meta,
        )
    }

    /// Forward and backward over the step's `optimizer.accumulation` pairs.
    fn forward_backward(
        &mut self,
        model: &Se3et,
        step: usize,
        timings: &mut StepTimings,
    ) -> Result<Accumulated> {
        let accumulation = self.config.optimizer.accumulation;
        let share = 1.0 / accumulation as f64;
        let mut accumulator = GradientsAccumulator::<Se3et>::new();
        let mut acc = Accumulated::default();
        for micro in 0..accumulation {
            let index = step * accumulation + micro;
            let start = Instant::now();
            let pair = self.data.draw(index)?;
            timings.data_ms += ms(start);
            acc.num_points = [pair.ref_points.len(), pair.src_points.len()];

            let start = Instant::now();
            let pyramid = build_pyramid(&pair.ref_points, &pair.src_points, &self.pyramid_config)?;
            let stacked = StackedPyramid::from_pyramid(&pyramid, &self.device)?;
            timings.pyramid_ms += ms(start);

            let start = Instant::now();
            let seed = crate::derive_seed(self.config.seed, &[TARGET_STREAM, index as u64]);
            let out = model.forward_train(&stacked, &pair.ref_from_src, seed)?;
            let value = f64::from(out.loss.clone().into_scalar::<f32>());
            timings.forward_ms += ms(start);
            if !value.is_finite() {
                return Err(TrainError::NonFinite {
                    step: step + 1,
                    what: "loss",
                    value,
                });
            }
            acc.loss += value * share;
            acc.coarse_loss += out.coarse_loss * share;
            acc.fine_loss += out.fine_loss * share;
            for (name, v) in crate::train_metrics(&out.metrics) {
                *acc.metrics.entry(name.to_string()).or_default() += v * share;
            }

            let start = Instant::now();
            let loss = if accumulation > 1 {
                out.loss.mul_scalar(share)
            } else {
                out.loss
            };
            accumulator.accumulate(model, GradientsParams::from_grads(loss.backward(), model));
            timings.backward_ms += ms(start);
        }
        acc.grads = accumulator.grads();
        Ok(acc)
    }

    /// One optimiser step (over `optimizer.accumulation` pairs); logs and returns its record.
    ///
    /// # Errors
    /// Data, pyramid and model errors; [`TrainError::NonFinite`] for a NaN/inf loss or gradient.
    pub fn train_step(&mut self) -> Result<StepRecord> {
        let total = Instant::now();
        let step = self.step;
        let lr = self.schedule.lr(step);
        let model = self
            .model
            .take()
            .unwrap_or_else(|| unreachable!("the model is put back after every step"));
        let mut timings = StepTimings::default();
        let mut acc = match self.forward_backward(&model, step, &mut timings) {
            Ok(acc) => acc,
            Err(e) => {
                self.model = Some(model);
                return Err(e);
            }
        };

        let start = Instant::now();
        let grad_norm = global_grad_norm(&model, &acc.grads);
        if !grad_norm.is_finite() {
            self.model = Some(model);
            return Err(TrainError::NonFinite {
                step: step + 1,
                what: "gradient norm",
                value: grad_norm,
            });
        }
        let clipped = self
            .config
            .optimizer
            .grad_clip_norm
            .is_some_and(|max| clip_grad_norm(&model, &mut acc.grads, grad_norm, max));
        self.model = Some(self.optimizer.step(lr, model, acc.grads));
        timings.optimizer_ms = ms(start);
        timings.total_ms = ms(total);

        self.step += 1;
        self.lr = lr;
        let record = StepRecord {
            step: self.step,
            loss: acc.loss,
            coarse_loss: acc.coarse_loss,
            fine_loss: acc.fine_loss,
            lr,
            grad_norm,
            clipped,
            num_points: acc.num_points,
            timings,
            metrics: acc.metrics,
        };
        self.log.append(LogRecord::Step(record.clone()))?;
        Ok(record)
    }

    /// Validates the current weights on the held-out synthetic set and the real pairs, logs the
    /// results and redraws the plot.
    ///
    /// # Errors
    /// Model errors; log and plot errors.
    pub fn validate(&mut self) -> Result<Vec<ValidationRecord>> {
        let model = self.model().valid();
        let device = Device::flex();
        let seed = crate::derive_seed(self.config.validation.seed, &[VALIDATION_STREAM]);
        let mut records = Vec::new();
        for (set, pairs) in [("synthetic", &self.validation), ("real", &self.real)] {
            if pairs.is_empty() {
                continue;
            }
            let metrics = validate::evaluate(&model, pairs, seed, &device)?;
            records.push(ValidationRecord {
                step: self.step,
                set: set.to_string(),
                metrics,
            });
        }
        for r in &records {
            self.log.append(LogRecord::Validation(r.clone()))?;
        }
        self.plot()?;
        Ok(records)
    }

    /// Redraws `curves.png` from the log.
    ///
    /// # Errors
    /// [`TrainError::Plot`].
    pub fn plot(&self) -> Result<()> {
        plot::draw(
            &self.run_dir.join(PLOT_FILE),
            &self.log.records,
            self.config.steps,
        )
    }

    /// Runs to the budget, or until step `stop_at`, or until `stop` is set (checked after each
    /// step: the current step is finished first). Validates the initial weights of a fresh run
    /// (step 0, once), then every `validation.every` steps and at the end of the budget;
    /// checkpoints every `checkpoint.every` steps and whenever it returns.
    ///
    /// # Errors
    /// The errors of [`Self::train_step`], [`Self::validate`] and [`Self::checkpoint`].
    pub fn run(
        &mut self,
        stop_at: Option<usize>,
        stop: &AtomicBool,
        observer: &mut dyn TrainObserver,
    ) -> Result<RunOutcome> {
        let total = self.config.steps;
        observer.on_start(self.step, total);
        // The initial weights' validation: the baseline every curve starts from.
        let has_sets = !(self.validation.is_empty() && self.real.is_empty());
        let baseline_logged = self
            .log
            .records
            .iter()
            .any(|r| matches!(r, LogRecord::Validation(v) if v.step == 0));
        if self.step == 0 && has_sets && !baseline_logged {
            for r in self.validate()? {
                observer.on_validation(&r);
            }
        }
        if self.step < total && stop_at.is_some_and(|k| self.step >= k) {
            return Ok(RunOutcome::Stopped { step: self.step });
        }
        let every = |n: usize, step: usize| n > 0 && step.is_multiple_of(n);
        while self.step < total {
            let record = self.train_step()?;
            observer.on_step(&record);
            let step = self.step;
            if every(self.config.validation.every, step) || step == total {
                for r in self.validate()? {
                    observer.on_validation(&r);
                }
            }
            let stopping = stop_at.is_some_and(|k| step >= k) || stop.load(Ordering::SeqCst);
            if every(self.config.checkpoint.every, step) || step == total || stopping {
                self.checkpoint()?;
                observer.on_checkpoint(step);
            }
            if stopping && step < total {
                return Ok(RunOutcome::Stopped { step });
            }
        }
        Ok(RunOutcome::Finished { step: self.step })
    }
}
