//! `se3et adapt`: self-trains the network on a folder of unlabeled scans (`se3et_train::adapt`),
//! with `auto` as the teacher. Ctrl-C or SIGTERM stops after the current pair or step with
//! everything saved; `--resume` continues.

use std::path::PathBuf;

/// Arguments of `se3et adapt`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Folder of scans: each subfolder one scene or sequence (pairs only within a folder), scans
    /// in name order (PLY, PCD, NPY, XYZ, KITTI .bin, 3DMatch .pth); or a CSV of the candidate
    /// pairs (`scene,ref,src`, paths relative to the CSV; --max-gap does not apply).
    #[arg(required_unless_present = "resume", conflicts_with = "resume")]
    pub scans: Option<PathBuf>,
    /// Run directory of a fresh run (must be empty or absent).
    #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
    pub out: Option<PathBuf>,
    /// Continue the run in this directory.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Adapt config (`configs/adapt/*.toml`); default: the built-in settings (2 rounds of 300
    /// steps, every pair).
    #[arg(long, conflicts_with = "resume")]
    pub config: Option<PathBuf>,
    /// Rounds of labelling and fine-tuning (overrides `rounds`).
    #[arg(long, conflicts_with = "resume")]
    pub rounds: Option<usize>,
    /// Optimiser steps per round (overrides `steps_per_round`).
    #[arg(long, conflicts_with = "resume")]
    pub steps: Option<usize>,
    /// Pair scans at most this many apart in name order (overrides `max_gap`; default every pair).
    #[arg(long, conflicts_with = "resume")]
    pub max_gap: Option<usize>,
    /// Start from this shipped model (`se3et models` lists them; default: se3et-i2-adapt3dm);
    /// with --init-weights, its config with those weights.
    #[arg(long, value_name = "NAME", conflicts_with_all = ["resume", "init_model"])]
    pub model: Option<String>,
    /// Start from these official-key weights (default: the shipped model's).
    #[arg(long, conflicts_with = "resume")]
    pub init_weights: Option<PathBuf>,
    /// The model config of `--init-weights` (default: the shipped model's).
    #[arg(long, requires = "init_weights", conflicts_with = "resume")]
    pub init_model: Option<PathBuf>,
    /// Ground truth for measurement only (`<DIR>/.../<scene>/gt.log`, scan ids from file names):
    /// writes each round's `gt_report.json`. Training never reads it.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// End after this many optimiser steps over all rounds, with everything saved.
    #[arg(long)]
    pub stop_at: Option<usize>,
}

#[cfg(feature = "network")]
mod imp {
    use std::io::Write as _;
    use std::time::Duration;

    use anyhow::Context as _;
    use indicatif::{ProgressBar, ProgressStyle};
    use se3et::adapt::{auto_teacher, initial_model};
    use se3et::auto::AutoConfig;
    use se3et_train::TrainObserver;
    use se3et_train::adapt::gt::{GroundTruth, LabelReport};
    use se3et_train::adapt::{
        AdaptConfig, AdaptObserver, AdaptOutcome, AdaptRun, Adapter, LabelRecord, RoundSummary,
    };

    use super::Args;
    use crate::commands::train::imp::{Bar, stop_on_signal, with_training_allocator};

    struct Progress {
        labels: Option<ProgressBar>,
        training: Option<Bar>,
        steps: usize,
        quiet: se3et_train::Quiet,
    }

    impl Progress {
        fn finish(&mut self) {
            if let Some(bar) = self.labels.take() {
                bar.finish_and_clear();
            }
            if let Some(bar) = self.training.take() {
                bar.bar.finish_and_clear();
            }
        }
    }

    impl AdaptObserver for Progress {
        fn on_labelling(&mut self, round: usize, done: usize, total: usize) {
            self.finish();
            eprintln!("round {round}: the teacher (auto) labels {total} candidate pairs");
            let bar = ProgressBar::new(total as u64);
            if let Ok(style) =
                ProgressStyle::with_template("{bar:30} {pos}/{len} pairs  eta {eta}  {msg}")
            {
                bar.set_style(style);
            }
            bar.set_position(done as u64);
            bar.enable_steady_tick(Duration::from_millis(500));
            self.labels = Some(bar);
        }

        fn on_label(&mut self, _round: usize, record: &LabelRecord) {
            if let Some(bar) = &self.labels {
                let what = match (&record.label, &record.error) {
                    (Some(l), _) if l.reliable => format!("reliable ({})", l.source),
                    (Some(l), _) => format!("not reliable ({})", l.source),
                    (None, Some(e)) => format!("failed: {e}"),
                    (None, None) => "no answer".into(),
                };
                bar.set_message(format!("{what}, {:.1} s", record.time_ms / 1e3));
                bar.inc(1);
            }
        }

        fn on_summary(&mut self, s: &RoundSummary, gt: Option<&LabelReport>) {
            self.finish();
            eprintln!(
                "round {}: {} pairs, {} answered, {} reliable, {} dropped by loops, {} pseudo-labels kept (teacher {:.0} s, median {:.1} s a pair)",
                s.round,
                s.candidates,
                s.answered,
                s.reliable,
                s.dropped_by_cycles,
                s.kept,
                s.label_seconds,
                s.median_label_ms / 1e3
            );
            if let Some(r) = gt {
                let bins: Vec<String> = r
                    .bins
                    .iter()
                    .map(|b| {
                        format!(
                            "overlap {:.0}–{:.0} %: {} of {} kept right (teacher right on {})",
                            100.0 * b.overlap[0],
                            100.0 * b.overlap[1].min(1.0),
                            b.kept_right,
                            b.pairs,
                            b.teacher_right
                        )
                    })
                    .collect();
                eprintln!(
                    "round {} against --gt: precision {} ({} of {} kept right; {} kept without ground truth); {}",
                    s.round,
                    r.precision
                        .map_or("-".into(), |p| format!("{:.1} %", 100.0 * p)),
                    r.kept_right,
                    r.kept,
                    r.kept_unknown,
                    bins.join("; ")
                );
            }
        }

        fn trainer(&mut self, round: usize) -> &mut dyn TrainObserver {
            if self.training.is_none() {
                eprintln!("round {round}: fine-tuning on the kept pairs");
                self.training = Bar::new(self.steps).ok();
            }
            match &mut self.training {
                Some(bar) => bar,
                None => &mut self.quiet,
            }
        }
    }

    fn new_run(args: &Args) -> anyhow::Result<(Adapter, std::path::PathBuf)> {
        let (Some(scans), Some(out)) = (&args.scans, &args.out) else {
            anyhow::bail!("give SCANS and --out, or --resume");
        };
        let mut config = match &args.config {
            Some(path) => AdaptConfig::from_file(path)?,
            None => AdaptConfig::default(),
        };
        if let Some(rounds) = args.rounds {
            config.rounds = rounds;
        }
        if let Some(steps) = args.steps {
            config.steps_per_round = steps;
        }
        if args.max_gap.is_some() {
            anyhow::ensure!(
                !se3et_train::adapt::scans::is_csv(scans),
                "--max-gap thins the pairs of a scan folder; {} lists its pairs itself",
                scans.display()
            );
            config.max_gap = args.max_gap;
        }
        if std::fs::read_dir(out).is_ok_and(|mut d| d.next().is_some()) {
            anyhow::bail!(
                "run directory {} is not empty: resume it with --resume, or pick a new --out",
                out.display()
            );
        }
        // The scans are checked before the starting model is written.
        se3et_train::adapt::scans::candidates(scans, config.max_gap)?;
        let (init_model, init_weights) = initial_model(
            out,
            args.model.as_deref(),
            args.init_model.as_deref(),
            args.init_weights.as_deref(),
        )?;
        let run = AdaptRun {
            scans: std::path::absolute(scans)?,
            init_model,
            init_weights,
            config,
        };
        let adapter = Adapter::create(run, out)
            .with_context(|| format!("starting a run in {}", out.display()))?;
        Ok((adapter, out.clone()))
    }

    pub fn run(args: Args) -> anyhow::Result<()> {
        with_training_allocator()?;
        let stop = stop_on_signal()?;
        let (mut adapter, run_dir) = match &args.resume {
            Some(dir) => (
                Adapter::resume(dir).with_context(|| format!("resuming {}", dir.display()))?,
                dir.clone(),
            ),
            None => new_run(&args)?,
        };
        let gt = args
            .gt
            .as_deref()
            .map(GroundTruth::read)
            .transpose()
            .context("reading --gt")?;
        let mut observer = Progress {
            labels: None,
            training: None,
            steps: adapter.run_settings().config.steps_per_round,
            quiet: se3et_train::Quiet,
        };
        let mut teacher = auto_teacher(AutoConfig::default());
        let outcome = adapter.run(
            &mut teacher,
            gt.as_ref(),
            args.stop_at,
            &stop,
            &mut observer,
        );
        observer.finish();
        let outcome = outcome?;
        let mut stdout = std::io::stdout().lock();
        match outcome {
            AdaptOutcome::Finished { dir } => writeln!(
                stdout,
                "adapted: --config {} --weights {}",
                dir.join("model.toml").display(),
                dir.join("model.safetensors").display()
            )?,
            AdaptOutcome::Stopped { round, step } => writeln!(
                stdout,
                "stopped in round {round} after {step} steps with everything saved; continue with: se3et adapt --resume {}",
                run_dir.display()
            )?,
        }
        Ok(())
    }
}

/// Runs `se3et adapt`.
///
/// # Errors
/// Bad settings, a non-empty run directory without `--resume`, unreadable scans, a failing round.
pub fn run(args: Args) -> anyhow::Result<()> {
    #[cfg(feature = "network")]
    {
        imp::run(args)
    }
    #[cfg(not(feature = "network"))]
    {
        let _ = args;
        anyhow::bail!("`se3et adapt` needs the `network` feature")
    }
}
