//! `se3et train`: trains SE3ET from a training config into a run directory, or resumes one
//! (see `se3et_train`). Ctrl-C or SIGTERM finishes the current step, writes a checkpoint and
//! exits cleanly.

use std::path::PathBuf;

/// Arguments of `se3et train`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Training config (`configs/train/*.toml`).
    #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
    pub config: Option<PathBuf>,
    /// Run directory of a fresh run (must be empty or absent).
    #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
    pub out: Option<PathBuf>,
    /// Continue the run in this directory from its last checkpoint to its budget.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// The run's step budget (overrides `steps`; the schedule spans it).
    #[arg(long, conflicts_with = "resume")]
    pub steps: Option<usize>,
    /// End after this step with a checkpoint, exactly as an interruption would.
    #[arg(long)]
    pub stop_at: Option<usize>,
    /// Seed (overrides `seed`).
    #[arg(long, conflicts_with = "resume")]
    pub seed: Option<u64>,
    /// Start from these official-key weights instead of random ones (fine-tuning; overrides
    /// `[init] weights`). They must fit the config's model, e.g. the shipped
    /// `models/se3et-i2-synth/model.safetensors` with `model = ".../se3et-i2-synth/model.toml"`.
    #[arg(long, conflicts_with = "resume")]
    pub init_weights: Option<PathBuf>,
    /// Also validate on these real pairs (CSV as `se3et eval --pairs` reads).
    #[arg(long, requires = "val_fragments", conflicts_with = "resume")]
    pub val_pairs: Option<PathBuf>,
    /// Fragments root of `--val-pairs` (as `se3et eval --fragments`).
    #[arg(long, requires = "val_pairs", conflicts_with = "resume")]
    pub val_fragments: Option<PathBuf>,
}

#[cfg(feature = "network")]
pub(crate) mod imp {
    use std::io::Write as _;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Duration;

    use anyhow::Context as _;
    use indicatif::{ProgressBar, ProgressStyle};
    use se3et_train::config::{InitConfig, RealPairsConfig};
    use se3et_train::log::{StepRecord, ValidationRecord};
    use se3et_train::{RunOutcome, TrainConfig, TrainObserver, Trainer};

    use super::Args;

    /// Draws the bar: loss (running mean), steps/s and ETA; validations print above it.
    pub(crate) struct Bar {
        pub(crate) bar: ProgressBar,
        pub(crate) mean_loss: Option<f64>,
    }

    impl Bar {
        /// A bar over `total` steps.
        pub(crate) fn new(total: usize) -> anyhow::Result<Self> {
            let bar = ProgressBar::new(total as u64);
            bar.set_style(
                ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} steps  {per_sec}  eta {eta}  {msg}",
                )
                .context("progress template")?,
            );
            bar.enable_steady_tick(Duration::from_millis(500));
            Ok(Self {
                bar,
                mean_loss: None,
            })
        }
    }

    impl TrainObserver for Bar {
        fn on_start(&mut self, start_step: usize, total_steps: usize) {
            self.bar.set_length(total_steps as u64);
            self.bar.set_position(start_step as u64);
            self.bar.reset_eta();
        }

        fn on_step(&mut self, r: &StepRecord) {
            let mean = self.mean_loss.map_or(r.loss, |m| 0.95 * m + 0.05 * r.loss);
            self.mean_loss = Some(mean);
            self.bar.set_message(format!(
                "loss {:.3} (mean {mean:.3})  lr {:.2e}  |g| {:.2e}  {:.1} s/step",
                r.loss,
                r.lr,
                r.grad_norm,
                r.timings.total_ms / 1e3
            ));
            self.bar.set_position(r.step as u64);
        }

        fn on_validation(&mut self, r: &ValidationRecord) {
            let m = &r.metrics;
            // `println` is dropped when stderr is not a terminal (a log file): suspend instead.
            let line = format!(
                "step {} validation ({}, {} pairs): loss {:.3}  PIR {:.3}  IR {:.3}  FMR {:.3}  RR {:.3}  RRE {}  RTE {}",
                r.step,
                r.set,
                m.num_pairs,
                m.loss,
                m.pir,
                m.ir,
                m.fmr,
                m.rr,
                m.rre_deg.map_or("-".into(), |v| format!("{v:.2} deg")),
                m.rte_m.map_or("-".into(), |v| format!("{v:.3} m")),
            );
            self.bar.suspend(|| eprintln!("{line}"));
        }
    }

    /// jemalloc's settings for a training process, on top of `.cargo/config.toml`'s: one arena
    /// for every thread, and freed pages kept for a minute (several steps) before they go back
    /// to the system. A step allocates and frees the same large buffers from several threads;
    /// with the defaults about a tenth of the step went to the kernel zeroing fresh pages.
    /// Measured on the real run (the same 5 steps resumed from one checkpoint, two A/B pairs
    /// against the defaults): 4–7 % shorter steps, peak RSS 6.3 against 6.6 GB. Keeping freed
    /// pages forever gave 8–9 % but let the RSS of a long run climb past 10 GB. Inference
    /// keeps the defaults.
    const TRAINING_MALLOC_CONF: &str = "narenas:1,dirty_decay_ms:60000,muzzy_decay_ms:0";
    /// The variable jemalloc (as built by tikv-jemalloc-sys, prefixed) reads its settings from.
    const MALLOC_CONF_VAR: &str = "_RJEM_MALLOC_CONF";

    /// Runs this process again with [`TRAINING_MALLOC_CONF`] unless the variable is set (by an
    /// earlier run of this function, or by a user who wants other settings): jemalloc reads
    /// it once, before `main`.
    #[cfg(all(unix, not(target_env = "msvc")))]
    pub(crate) fn with_training_allocator() -> anyhow::Result<()> {
        use std::os::unix::process::CommandExt as _;
        if std::env::var_os(MALLOC_CONF_VAR).is_some() {
            return Ok(());
        }
        let exe = std::env::current_exe().context("locating the se3et binary")?;
        let error = std::process::Command::new(&exe)
            .args(std::env::args_os().skip(1))
            .env(MALLOC_CONF_VAR, TRAINING_MALLOC_CONF)
            .exec();
        Err(error).with_context(|| format!("re-running {} for training", exe.display()))
    }

    #[cfg(not(all(unix, not(target_env = "msvc"))))]
    pub(crate) fn with_training_allocator() -> anyhow::Result<()> {
        Ok(())
    }

    /// The flag Ctrl-C and SIGTERM set: a long run finishes its current step (or pair), saves
    /// and exits cleanly.
    pub(crate) fn stop_on_signal() -> anyhow::Result<Arc<AtomicBool>> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
            .context("installing the Ctrl-C / SIGTERM handler")?;
        Ok(stop)
    }

    pub fn run(args: Args) -> anyhow::Result<()> {
        with_training_allocator()?;
        let stop = stop_on_signal()?;

        let (mut trainer, run_dir) = match (&args.resume, &args.config, &args.out) {
            (Some(dir), _, _) => (
                Trainer::resume(dir).with_context(|| format!("resuming {}", dir.display()))?,
                dir.clone(),
            ),
            (None, Some(config_path), Some(out)) => {
                let mut config = TrainConfig::from_file(config_path)?;
                if let Some(steps) = args.steps {
                    config.steps = steps;
                }
                if let Some(seed) = args.seed {
                    config.seed = seed;
                }
                if let Some(weights) = &args.init_weights {
                    config.init = Some(InitConfig {
                        weights: std::path::absolute(weights)?,
                    });
                }
                if let (Some(pairs), Some(fragments)) = (&args.val_pairs, &args.val_fragments) {
                    config.validation.real = Some(RealPairsConfig {
                        pairs: std::path::absolute(pairs)?,
                        fragments: std::path::absolute(fragments)?,
                        point_limit: None,
                    });
                }
                eprintln!(
                    "calibrating neighbour limits and preparing {}",
                    out.display()
                );
                (
                    Trainer::create(config, out)
                        .with_context(|| format!("starting a run in {}", out.display()))?,
                    out.clone(),
                )
            }
            _ => anyhow::bail!("give --config and --out, or --resume"),
        };
        let mut observer = Bar::new(trainer.config().steps)?;
        let outcome = trainer.run(args.stop_at, &stop, &mut observer);
        observer.bar.finish_and_clear();
        let outcome = outcome?;
        let mut stdout = std::io::stdout().lock();
        match outcome {
            RunOutcome::Finished { step } => writeln!(
                stdout,
                "finished {step} steps; weights {}",
                run_dir.join("model.safetensors").display()
            )?,
            RunOutcome::Stopped { step } => writeln!(
                stdout,
                "stopped after step {step} with a checkpoint; continue with: se3et train --resume {}",
                run_dir.display()
            )?,
        }
        Ok(())
    }
}

/// Runs `se3et train`.
///
/// # Errors
/// A bad config, a non-empty run directory without `--resume`, a bad checkpoint, a failing step.
pub fn run(args: Args) -> anyhow::Result<()> {
    #[cfg(feature = "network")]
    {
        imp::run(args)
    }
    #[cfg(not(feature = "network"))]
    {
        let _ = args;
        anyhow::bail!("`se3et train` needs the `network` feature")
    }
}
