//! `se3et eval`: registration over a benchmark's pairs, with the 3DMatch metrics (reference §7).
//!
//! Pairs come from a benchmark directory (`<scene>/gt.log` + `gt.info`, the official layout) or a
//! CSV of pairs with ground truth (`pairs.csv`, `3DMatch_pairs.csv`); fragments from
//! `<fragments>/<scene>/cloud_bin_<k>.<ext>`. Each pair runs as one or more trials: trial 0 as
//! given (both clouds rotated with `--rotated`), trials 1..=N with the src additionally rotated by
//! a seeded random rotation (`--rotations N`). Writes `results.md`, `pairs.csv`, `pairs.json` and
//! `report.html` (a picture per pair in `images/`, success against overlap).

use std::io::{BufRead as _, Write as _};
use std::path::{Path, PathBuf};

use anyhow::Context;
use nalgebra::{Isometry3, Rotation3, UnitQuaternion};
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use se3et::data::threedmatch::{ADAPT_SCENES, EVAL_SCENES};
use se3et::geometry::so3;
use se3et::registration::benchmark::{
    GroundTruthPair, attach_gt_info, read_benchmark_dir, read_pairs_csv,
};
use se3et::registration::metrics::{
    INLIER_RADIUS_3DMATCH_M, covariance_error, inlier_ratio, rre_deg, rte_m,
};
use se3et::registration::pose_rows::matrix_rows;
use se3et::{PointCloud, PoseChoice, fragment_path, load_fragment, trial_seed};

use super::eval_table::{csv_text, markdown_table};
use super::register::{MethodArg, MethodArgs, Prepared, transform_cloud};
use super::trial::{HypothesisTrial, TrialRecord};

/// A trial succeeds when RRE is below this (degrees) ...
const SUCCESS_RRE_DEG: f64 = 15.0;
/// ... and RTE below this (metres).
const SUCCESS_RTE_M: f64 = 0.3;

/// How random rotations are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationSampler {
    /// Uniform (Haar) on SO(3).
    Uniform,
    /// The official `random_sample_rotation_v2` (random axis, angle uniform in [0, pi]; not uniform on SO(3)).
    Reference,
}

/// Arguments of `se3et eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// CSV of pairs with ground truth (scene, ref_id, src_id, [benchmark], t00..t33).
    #[arg(
        long,
        conflicts_with = "benchmark",
        required_unless_present = "benchmark"
    )]
    pub pairs: Option<PathBuf>,
    /// Benchmark directory holding `<scene>/gt.log` and `gt.info` (e.g. `.../gt_logs/3DMatch`).
    #[arg(long)]
    pub benchmark: Option<PathBuf>,
    /// (with --pairs) root of the benchmark lists' `<list>/<scene>/gt.info` (e.g.
    /// `.../benchmark_lists/gt_logs`): each pair takes its information matrix from the list of
    /// its `benchmark` column, so that RR (gt.info) is reported for them.
    #[arg(long, requires = "pairs")]
    pub gt_info: Option<PathBuf>,
    /// Fragments root: `<root>/<scene>/cloud_bin_<k>.{npy,ply,pcd,pth}` (official: `data/3DMatch/data/test`).
    #[arg(long)]
    pub fragments: PathBuf,
    /// Benchmark label (default: the CSV's `benchmark` column, else the benchmark directory's name).
    #[arg(long)]
    pub name: Option<String>,
    /// Rotated protocol: rotate ref and src independently by random rotations (per-pair seeds).
    #[arg(long)]
    pub rotated: bool,
    /// Sampler of every random rotation.
    #[arg(long, value_enum, default_value_t = RotationSampler::Uniform)]
    pub rotation_sampler: RotationSampler,
    /// Extra trials per pair, each with the src rotated by a seeded random rotation.
    #[arg(long, default_value_t = 0)]
    pub rotations: usize,
    /// Only these scenes (repeatable).
    #[arg(long)]
    pub scene: Vec<String>,
    /// Only the scenes of one half of the 3DMatch test split: `adapt` (free for tuning and
    /// unlabeled training) or `eval` (for measurement only); with --scene, both filters apply.
    #[arg(long, value_enum)]
    pub half: Option<Half>,
    /// At most this many pairs (after the scene filter).
    #[arg(long)]
    pub limit: Option<usize>,
    /// (--method se3et) pose estimators to compare on each trial's one network forward,
    /// comma-separated: `lgr`, `ransac-N` (RANSAC on the N highest-scoring correspondences,
    /// e.g. `lgr,ransac-5000,ransac-1000`); default: the model config's estimator alone.
    #[arg(long, value_delimiter = ',')]
    pub poses: Vec<PoseChoice>,
    /// Output directory for results.md, pairs.csv, pairs.json and report.html (+ images/), and
    /// the journal `trials.jsonl` that an interrupted run resumes from.
    #[arg(long, default_value = "eval-output")]
    pub output: PathBuf,
    /// Continue the run in --output from its journal (`trials.jsonl`): trials already there
    /// are kept, the others run; the settings must be those of the interrupted run. Without
    /// it, a journal in --output is an error, so that no run is overwritten by accident.
    #[arg(long)]
    pub resume: bool,
    /// At most this many pictures in report.html (failures first).
    #[arg(long, default_value_t = 48)]
    pub pictures: usize,
    /// Method flags.
    #[command(flatten)]
    pub method: MethodArgs,
}

/// A half of the 3DMatch test split ([`ADAPT_SCENES`], [`EVAL_SCENES`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Half {
    /// Free for tuning, validation and unlabeled training.
    Adapt,
    /// For measurement only.
    Eval,
}

impl Half {
    /// The half's scenes.
    pub fn scenes(self) -> &'static [&'static str; 4] {
        match self {
            Self::Adapt => &ADAPT_SCENES,
            Self::Eval => &EVAL_SCENES,
        }
    }
}

fn sample_rotation(sampler: RotationSampler, seed: u64) -> Rotation3<f64> {
    let mut rng = StdRng::seed_from_u64(seed);
    match sampler {
        RotationSampler::Uniform => so3::random_rotation(&mut rng),
        RotationSampler::Reference => so3::reference_random_rotation_v2(&mut rng),
    }
}

fn rotation_rows(r: &Rotation3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]))
}

fn label_of(pair: &GroundTruthPair, args: &Args) -> String {
    args.name
        .clone()
        .or_else(|| pair.benchmark.clone())
        .or_else(|| {
            args.benchmark
                .as_ref()
                .and_then(|b| b.file_name())
                .map(|n| n.to_string_lossy().into_owned())
        })
        .unwrap_or_else(|| "pairs".into())
}

/// The settings a journal belongs to: everything that changes a trial's outcome.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
struct JournalSettings {
    method: String,
    rotated: bool,
    rotations: usize,
    rotation_sampler: RotationSampler,
    poses: Vec<PoseChoice>,
    name: Option<String>,
    gt_info: bool,
}

impl JournalSettings {
    fn of(args: &Args) -> Self {
        Self {
            method: format!("{:?}", args.method),
            rotated: args.rotated,
            rotations: args.rotations,
            rotation_sampler: args.rotation_sampler,
            poses: args.poses.clone(),
            name: args.name.clone(),
            gt_info: args.gt_info.is_some(),
        }
    }
}

/// The journal of a run: `settings.json` and one JSON line per finished trial in
/// `trials.jsonl`, appended (and flushed) as trials finish, so that a killed run loses at most
/// the trial it was on.
struct Journal {
    file: std::fs::File,
    path: PathBuf,
}

impl Journal {
    /// Opens the journal of `dir`: a fresh one, or with `resume` the records of the interrupted
    /// run, after checking that it ran with `settings`.
    fn open(
        dir: &Path,
        settings: &JournalSettings,
        resume: bool,
    ) -> anyhow::Result<(Self, Vec<TrialRecord>)> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let path = dir.join("trials.jsonl");
        let settings_path = dir.join("settings.json");
        let mut records = Vec::new();
        if resume {
            let text = std::fs::read_to_string(&settings_path).with_context(|| {
                format!(
                    "--resume: cannot read {} (no run to resume there)",
                    settings_path.display()
                )
            })?;
            let old: JournalSettings = serde_json::from_str(&text)
                .with_context(|| format!("--resume: {} is malformed", settings_path.display()))?;
            anyhow::ensure!(
                &old == settings,
                "--resume: {} was written with other settings ({old:?}) than these ({settings:?})",
                settings_path.display()
            );
            if path.is_file() {
                let file = std::fs::File::open(&path)
                    .with_context(|| format!("cannot read {}", path.display()))?;
                for (n, line) in std::io::BufReader::new(file).lines().enumerate() {
                    let line = line.with_context(|| format!("cannot read {}", path.display()))?;
                    match serde_json::from_str::<TrialRecord>(&line) {
                        Ok(record) => records.push(record),
                        // A run killed mid-write leaves a torn last line: that trial runs again.
                        Err(e) => tracing::warn!(
                            "{} line {}: {e}; the trial runs again",
                            path.display(),
                            n + 1
                        ),
                    }
                }
            }
        } else {
            anyhow::ensure!(
                !path.exists(),
                "{} holds the journal of an earlier run: pass --resume to continue it, or choose \
                 another --output",
                path.display()
            );
        }
        std::fs::write(
            &settings_path,
            serde_json::to_string_pretty(settings)? + "\n",
        )
        .with_context(|| format!("cannot write {}", settings_path.display()))?;
        // The journal is rewritten from the records kept, dropping a torn line.
        let file = std::fs::File::create(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        let mut journal = Self { file, path };
        journal.append(&records)?;
        Ok((journal, records))
    }

    fn append(&mut self, records: &[TrialRecord]) -> anyhow::Result<()> {
        let mut text = String::new();
        for r in records {
            text += &serde_json::to_string(r)?;
            text.push('\n');
        }
        self.file
            .write_all(text.as_bytes())
            .and_then(|()| self.file.flush())
            .with_context(|| format!("cannot write {}", self.path.display()))
    }
}

/// Runs `se3et eval`.
///
/// # Errors
/// On unreadable pair lists, an empty selection, unreadable fragments, or unwritable outputs.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut pairs = match (&args.pairs, &args.benchmark) {
        (Some(csv), _) => {
            read_pairs_csv(csv).with_context(|| format!("reading pairs {}", csv.display()))?
        }
        (None, Some(dir)) => read_benchmark_dir(dir)
            .with_context(|| format!("reading benchmark {}", dir.display()))?,
        (None, None) => anyhow::bail!("give --pairs CSV or --benchmark DIR"),
    };
    if !args.scene.is_empty() {
        pairs.retain(|p| args.scene.contains(&p.scene));
    }
    if let Some(half) = args.half {
        pairs.retain(|p| half.scenes().contains(&p.scene.as_str()));
    }
    if let Some(limit) = args.limit {
        pairs.truncate(limit);
    }
    anyhow::ensure!(!pairs.is_empty(), "no pairs selected");
    if let Some(root) = &args.gt_info {
        let attached = attach_gt_info(&mut pairs, root)
            .with_context(|| format!("reading gt.info under {}", root.display()))?;
        writeln!(
            std::io::stderr(),
            "{attached} of {} pairs have a gt.info record under {}",
            pairs.len(),
            root.display()
        )?;
    }
    anyhow::ensure!(
        args.poses.is_empty() || args.method.method != MethodArg::Fpfh,
        "--poses chooses among the learned method's estimators: it needs --method se3et or auto"
    );
    for (i, pose) in args.poses.iter().enumerate() {
        anyhow::ensure!(
            !args.poses[..i].contains(pose),
            "--poses names `{pose}` twice"
        );
    }

    // Fragments are read pair by pair, so memory stays flat over the whole benchmark.
    let (available, missing): (Vec<&GroundTruthPair>, Vec<&GroundTruthPair>) =
        pairs.iter().partition(|p| {
            fragment_path(&args.fragments, &p.scene, p.ref_id).is_some()
                && fragment_path(&args.fragments, &p.scene, p.src_id).is_some()
        });
    let num_skipped = missing.len();
    writeln!(
        std::io::stderr(),
        "{} pairs listed, {} with both fragments under {}, {num_skipped} skipped (fragments absent)",
        pairs.len(),
        available.len(),
        args.fragments.display()
    )?;
    anyhow::ensure!(
        !available.is_empty(),
        "no pair has both fragments under {}",
        args.fragments.display()
    );

    // One load for every trial: a model that does not load fails here, before anything is
    // written.
    let prepared = args.method.prepare()?;
    let (mut journal, mut records) =
        Journal::open(&args.output, &JournalSettings::of(&args), args.resume)?;
    let done: std::collections::BTreeSet<_> = records.iter().map(TrialRecord::key).collect();
    let poses = (!args.poses.is_empty()).then_some(args.poses.as_slice());
    let labels = args.method.labels(poses);
    let num_trials = 1 + args.rotations;
    let progress = indicatif::ProgressBar::new((available.len() * num_trials) as u64);
    progress.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} trials, {elapsed} elapsed, eta {eta} {msg}",
        )
        .context("progress template")?,
    );
    if !records.is_empty() {
        writeln!(
            std::io::stderr(),
            "resuming: {} records of finished trials in {}",
            records.len(),
            journal.path.display()
        )?;
    }
    for pair in &available {
        let todo: Vec<usize> = (0..num_trials)
            .filter(|&trial| {
                labels.iter().any(|label| {
                    !done.contains(&(
                        label_of(pair, &args),
                        pair.scene.clone(),
                        pair.ref_id,
                        pair.src_id,
                        trial,
                        label.clone(),
                    ))
                })
            })
            .collect();
        progress.inc((num_trials - todo.len()) as u64);
        if todo.is_empty() {
            continue;
        }
        let (ref_cloud, src_cloud) = load_pair(&args.fragments, pair)?;
        for trial in todo {
            progress.set_message(format!(
                "{} {}-{} #{trial}",
                pair.scene, pair.ref_id, pair.src_id
            ));
            // A trial's records replace any partial set the journal had for it.
            if !done.is_empty() {
                records.retain(|r| {
                    !(r.scene == pair.scene
                        && r.ref_id == pair.ref_id
                        && r.src_id == pair.src_id
                        && r.trial == trial)
                });
            }
            let new = run_trial(
                &args, &prepared, &labels, pair, &ref_cloud, &src_cloud, trial,
            );
            for r in &new {
                if let Some(e) = &r.error {
                    // Printed above the bar, also when stderr is not a terminal.
                    progress.suspend(|| {
                        eprintln!(
                            "{} {}-{} #{trial} {}: {e}",
                            pair.scene,
                            pair.ref_id,
                            pair.src_id,
                            r.pose.as_deref().unwrap_or("")
                        );
                    });
                }
            }
            journal.append(&new)?;
            records.extend(new);
            progress.inc(1);
        }
    }
    progress.finish_and_clear();
    // The order of the pair list, whatever order the trials ran or resumed in.
    let position: std::collections::BTreeMap<_, usize> = available
        .iter()
        .enumerate()
        .map(|(i, p)| ((p.scene.clone(), p.ref_id, p.src_id), i))
        .collect();
    records.retain(|r| position.contains_key(&(r.scene.clone(), r.ref_id, r.src_id)));
    records.sort_by_key(|r| {
        let label = labels
            .iter()
            .position(|l| *l == r.pose)
            .unwrap_or(usize::MAX);
        (
            label,
            position[&(r.scene.clone(), r.ref_id, r.src_id)],
            r.trial,
        )
    });

    let table = markdown_table(
        &records,
        &table_header(&args, num_skipped),
        args.rotations > 0,
    );
    let write = |name: &str, text: String| -> anyhow::Result<()> {
        let path = args.output.join(name);
        std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))
    };
    write("results.md", table.clone())?;
    write("pairs.csv", csv_text(&records))?;
    write("pairs.json", serde_json::to_string_pretty(&records)? + "\n")?;
    super::report::write(
        &args.output,
        &records,
        &|scene: &str, ref_id, src_id| {
            let pair = available
                .iter()
                .find(|p| p.scene == scene && p.ref_id == ref_id && p.src_id == src_id)
                .context("a record of a pair not in the list")?;
            load_pair(&args.fragments, pair)
        },
        &table,
        args.pictures,
    )?;
    let mut out = std::io::stdout().lock();
    write!(out, "{table}")?;
    writeln!(out, "per-trial results in {}", args.output.display())?;
    Ok(())
}

/// The first line of the results: method, voxel, seed and protocol.
fn table_header(args: &Args, num_skipped: usize) -> String {
    let protocol = match (args.rotated, args.rotations) {
        (false, 0) => "as given".to_string(),
        (rotated, n) => format!(
            "{}{}, {:?} sampler",
            if rotated {
                "ref and src rotated"
            } else {
                "trial 0 as given"
            },
            if n > 0 {
                format!(", {n} extra src rotations per pair")
            } else {
                String::new()
            },
            args.rotation_sampler
        ),
    };
    format!(
        "method `{:?}`, voxel {}, seed {}, protocol: {protocol}; {num_skipped} pairs skipped (fragments absent)",
        args.method.method, args.method.voxel_size, args.method.seed
    )
}

/// The two fragments of `pair` under `root`.
fn load_pair(root: &Path, pair: &GroundTruthPair) -> anyhow::Result<(PointCloud, PointCloud)> {
    let load = |id| -> anyhow::Result<PointCloud> {
        load_fragment(root, &pair.scene, id)
            .context("cannot read a fragment")?
            .with_context(|| {
                format!(
                    "fragment {} {id} is absent under {}",
                    pair.scene,
                    root.display()
                )
            })
    };
    Ok((load(pair.ref_id)?, load(pair.src_id)?))
}

fn run_trial(
    args: &Args,
    prepared: &Prepared,
    labels: &[Option<String>],
    pair: &GroundTruthPair,
    ref_cloud: &PointCloud,
    src_cloud: &PointCloud,
    trial: usize,
) -> Vec<TrialRecord> {
    // Warnings of the methods (logged, not returned) say which pair and trial they are about.
    let _span = tracing::warn_span!(
        "pair",
        scene = %pair.scene,
        ref_id = pair.ref_id,
        src_id = pair.src_id,
        trial
    )
    .entered();
    let base = args.method.seed;
    let seed = trial_seed(base, &pair.scene, pair.ref_id, pair.src_id, trial, "method");
    let draw = |role| {
        sample_rotation(
            args.rotation_sampler,
            trial_seed(base, &pair.scene, pair.ref_id, pair.src_id, trial, role),
        )
    };
    let ref_rotation = if args.rotated {
        draw("ref")
    } else {
        Rotation3::identity()
    };
    let src_rotation = if args.rotated || trial > 0 {
        draw("src")
    } else {
        Rotation3::identity()
    };
    let to_iso = |r: &Rotation3<f64>| {
        Isometry3::from_parts(
            nalgebra::Translation3::identity(),
            UnitQuaternion::from_rotation_matrix(r),
        )
    };
    let (ref_iso, src_iso) = (to_iso(&ref_rotation), to_iso(&src_rotation));
    // ref' = R_ref ref, src' = R_src src, so T' = R_ref T R_src^-1.
    let gt = ref_iso * pair.ref_from_src * src_iso.inverse();
    let gt_matrix = ref_rotation.to_homogeneous()
        * pair.ref_from_src_matrix
        * src_rotation.inverse().to_homogeneous();
    let ref_moved = transform_cloud(ref_cloud, &ref_iso);
    let src_moved = transform_cloud(src_cloud, &src_iso);
    let poses = (!args.poses.is_empty()).then_some(args.poses.as_slice());
    let outcomes = args
        .method
        .register_labelled(prepared, &ref_moved, &src_moved, seed, poses, None);
    let blank = TrialRecord {
        benchmark: label_of(pair, args),
        scene: pair.scene.clone(),
        ref_id: pair.ref_id,
        src_id: pair.src_id,
        trial,
        seed,
        pose: None,
        ref_rotation: rotation_rows(&ref_rotation),
        src_rotation: rotation_rows(&src_rotation),
        gt_ref_from_src: matrix_rows(&gt),
        est_ref_from_src: matrix_rows(&Isometry3::identity()),
        rre_deg: f64::NAN,
        rte_m: f64::NAN,
        inlier_ratio: 0.0,
        covariance_error: None,
        information: pair
            .information
            .map(|m| std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))),
        success: false,
        reliable: false,
        num_correspondences: 0,
        time_ms: f64::NAN,
        error: None,
        voxel_size_m: None,
        warnings: Vec::new(),
        plausibility: None,
        hypotheses: Vec::new(),
        overlap: pair.overlap,
    };
    let labelled = match outcomes {
        Ok(labelled) => labelled,
        Err(e) => {
            let e = format!("{e:#}");
            labels.iter().map(|l| (l.clone(), Err(e.clone()))).collect()
        }
    };
    labelled
        .into_iter()
        .map(|(pose, outcome)| {
            let mut record = TrialRecord {
                pose,
                ..blank.clone()
            };
            match outcome {
                Ok(result) => fill_record(&mut record, result, pair, &gt, &gt_matrix),
                Err(e) => record.error = Some(e),
            }
            record
        })
        .collect()
}

/// `record`'s estimate, metrics and diagnostics from the method's `result` on a pair with
/// ground truth `gt` (`gt_matrix` as a matrix, for the gt.info covariance error).
fn fill_record(
    record: &mut TrialRecord,
    result: se3et::RegistrationResult,
    pair: &GroundTruthPair,
    gt: &Isometry3<f64>,
    gt_matrix: &nalgebra::Matrix4<f64>,
) {
    let est = result.ref_from_src;
    record.est_ref_from_src = matrix_rows(&est);
    record.rre_deg = rre_deg(&est, gt);
    record.rte_m = rte_m(&est, gt);
    record.success = record.rre_deg < SUCCESS_RRE_DEG && record.rte_m < SUCCESS_RTE_M;
    record.inlier_ratio = result.correspondences.as_ref().map_or(0.0, |c| {
        inlier_ratio(&c.ref_points, &c.src_points, gt, INLIER_RADIUS_3DMATCH_M)
    });
    record.covariance_error = pair
        .information
        .as_ref()
        .map(|info| covariance_error(&est, gt_matrix, info));
    record.reliable = result.reliable;
    record.num_correspondences = result.num_correspondences;
    record.time_ms = result.timings_ms.get("total").copied().unwrap_or(f64::NAN);
    record.voxel_size_m = Some(result.voxel_size_m);
    record.warnings = result.warnings;
    record.plausibility = result.plausibility;
    record.hypotheses = result
        .hypotheses
        .iter()
        .map(|h| HypothesisTrial {
            source: h.source.clone(),
            score: h.score.score,
            overlap: h.score.overlap,
            normal_fit: h.score.normal_fit,
            coverage: h.score.plausibility.coverage,
            plausible: h.score.plausibility.passed(),
            chosen: h.chosen,
            rre_deg: rre_deg(&h.ref_from_src, gt),
            rte_m: rte_m(&h.ref_from_src, gt),
            ref_from_src: matrix_rows(&h.ref_from_src),
        })
        .collect();
}
