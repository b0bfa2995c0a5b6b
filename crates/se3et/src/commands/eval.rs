//! `se3et eval`: registration over a benchmark's pairs, with the 3DMatch metrics (reference §7).
//!
//! Pairs come from a benchmark directory (`<scene>/gt.log` + `gt.info`, the official layout) or a
//! CSV of pairs with ground truth (`pairs.csv`, `3DMatch_pairs.csv`); fragments from
//! `<fragments>/<scene>/cloud_bin_<k>.<ext>`. Each pair runs as one or more trials: trial 0 as
//! given (both clouds rotated with `--rotated`), trials 1..=N with the src additionally rotated by
//! a seeded random rotation (`--rotations N`). Writes `results.md`, `pairs.csv`, `pairs.json` and
//! `report.html` (a picture per pair in `images/`, success against overlap).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use nalgebra::{Isometry3, Rotation3, UnitQuaternion};
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::Serialize;

use se3et::geometry::so3;
use se3et::registration::benchmark::{
    GroundTruthPair, attach_gt_info, read_benchmark_dir, read_pairs_csv,
};
use se3et::registration::metrics::{
    INLIER_RADIUS_3DMATCH_M, ThreeDMatchPairEvaluation, covariance_error, inlier_ratio, rre_deg,
    rte_m, summarize_3dmatch,
};
use se3et::registration::pipeline::matrix_rows;
use se3et::registration::plausibility::Plausibility;
use se3et::{PointCloud, PoseChoice, VoxelSize, load_fragment, trial_seed};

use super::register::{MethodArg, MethodArgs, Prepared, transform_cloud};

/// A trial succeeds when RRE is below this (degrees) ...
const SUCCESS_RRE_DEG: f64 = 15.0;
/// ... and RTE below this (metres).
const SUCCESS_RTE_M: f64 = 0.3;

/// How random rotations are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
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
    /// At most this many pairs (after the scene filter).
    #[arg(long)]
    pub limit: Option<usize>,
    /// (--method se3et) pose estimators to compare on each trial's one network forward,
    /// comma-separated: `lgr`, `ransac-N` (RANSAC on the N highest-scoring correspondences,
    /// e.g. `lgr,ransac-5000,ransac-1000`); default: the model config's estimator alone.
    #[arg(long, value_delimiter = ',')]
    pub poses: Vec<PoseChoice>,
    /// Output directory for results.md, pairs.csv, pairs.json and report.html (+ images/).
    #[arg(long, default_value = "eval-output")]
    pub output: PathBuf,
    /// Method flags.
    #[command(flatten)]
    pub method: MethodArgs,
}

/// One evaluated trial (a row of pairs.csv / an entry of pairs.json).
#[derive(Debug, Clone, Serialize)]
pub struct TrialRecord {
    /// Benchmark label.
    pub benchmark: String,
    /// Scene name.
    pub scene: String,
    /// Reference fragment id.
    pub ref_id: usize,
    /// Source fragment id.
    pub src_id: usize,
    /// Trial number (0 = as given or `--rotated`; 1.. = extra src rotations).
    pub trial: usize,
    /// The learned method's pose estimator (`lgr`, `ransac-N`) with `--poses`, else null.
    pub pose: Option<String>,
    /// Seed of the trial's rotations and of the method.
    pub seed: u64,
    /// Rotation applied to the ref cloud (row-major).
    pub ref_rotation: [[f64; 3]; 3],
    /// Rotation applied to the src cloud (row-major).
    pub src_rotation: [[f64; 3]; 3],
    /// Ground truth of the (rotated) pair.
    pub gt_ref_from_src: [[f64; 4]; 4],
    /// The estimate (identity when the method failed; see `error`).
    pub est_ref_from_src: [[f64; 4]; 4],
    /// Relative rotation error, degrees (null when the method failed).
    pub rre_deg: f64,
    /// Relative translation error, metres.
    pub rte_m: f64,
    /// Share of the method's correspondences within 0.1 m under the ground truth.
    pub inlier_ratio: f64,
    /// gt.info covariance error (null without gt.info).
    pub covariance_error: Option<f64>,
    /// The pair's gt.info information matrix (null without gt.info), for peers scoring their own
    /// estimates of the same trial (in the unrotated frame, as `covariance_error` uses it).
    pub information: Option<[[f64; 6]; 6]>,
    /// RRE < 15 deg and RTE < 0.3 m.
    pub success: bool,
    /// The method's reliability flag.
    pub reliable: bool,
    /// Number of putative correspondences.
    pub num_correspondences: usize,
    /// Wall-clock time of the method, ms.
    pub time_ms: f64,
    /// The method's error, when it failed.
    pub error: Option<String>,
    /// The voxel size the method worked at, metres (null when it failed).
    pub voxel_size_m: Option<f64>,
    /// The method's warnings (why a result is unreliable).
    pub warnings: Vec<String>,
    /// The plausibility checks behind `reliable` (FPFH).
    pub plausibility: Option<Plausibility>,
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
        args.poses.is_empty() || args.method.method == MethodArg::Se3et,
        "--poses chooses among the learned method's estimators: it needs --method se3et"
    );
    for (i, pose) in args.poses.iter().enumerate() {
        anyhow::ensure!(
            !args.poses[..i].contains(pose),
            "--poses names `{pose}` twice"
        );
    }

    let mut available = Vec::new();
    let mut num_skipped = 0usize;
    for pair in &pairs {
        let ref_cloud = load_fragment(&args.fragments, &pair.scene, pair.ref_id)
            .context("cannot read a fragment")?;
        let src_cloud = load_fragment(&args.fragments, &pair.scene, pair.src_id)
            .context("cannot read a fragment")?;
        match (ref_cloud, src_cloud) {
            (Some(r), Some(s)) => available.push((pair, r, s)),
            _ => num_skipped += 1,
        }
    }
    let mut err = std::io::stderr().lock();
    writeln!(
        err,
        "{} pairs listed, {} with both fragments under {}, {num_skipped} skipped (fragments absent)",
        pairs.len(),
        available.len(),
        args.fragments.display()
    )?;
    drop(err);
    anyhow::ensure!(
        !available.is_empty(),
        "no pair has both fragments under {}",
        args.fragments.display()
    );

    // One load for every trial: a model that does not load fails here, before any trial.
    let prepared = args.method.prepare()?;
    let num_trials = 1 + args.rotations;
    let progress = indicatif::ProgressBar::new((available.len() * num_trials) as u64);
    progress.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} trials, {elapsed} elapsed, eta {eta} {msg}",
        )
        .context("progress template")?,
    );
    let mut records = Vec::new();
    for (pair, ref_cloud, src_cloud) in &available {
        for trial in 0..num_trials {
            progress.set_message(format!(
                "{} {}-{} #{trial}",
                pair.scene, pair.ref_id, pair.src_id
            ));
            records.extend(run_trial(
                &args, &prepared, pair, ref_cloud, src_cloud, trial,
            ));
            progress.inc(1);
        }
    }
    progress.finish_and_clear();

    std::fs::create_dir_all(&args.output)
        .with_context(|| format!("cannot create {}", args.output.display()))?;
    let table = markdown_table(&records, &args, num_skipped);
    let write = |name: &str, text: String| -> anyhow::Result<()> {
        let path = args.output.join(name);
        std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))
    };
    write("results.md", table.clone())?;
    write("pairs.csv", csv_text(&records))?;
    write("pairs.json", serde_json::to_string_pretty(&records)? + "\n")?;
    // The pictures show the first pose estimator's results.
    let first_pose: Vec<TrialRecord> = records
        .iter()
        .filter(|r| r.pose == records[0].pose)
        .cloned()
        .collect();
    super::report::write(&args.output, &first_pose, &available, &table)?;
    let mut out = std::io::stdout().lock();
    write!(out, "{table}")?;
    writeln!(out, "per-trial results in {}", args.output.display())?;
    Ok(())
}

fn run_trial(
    args: &Args,
    prepared: &Prepared,
    pair: &GroundTruthPair,
    ref_cloud: &PointCloud,
    src_cloud: &PointCloud,
    trial: usize,
) -> Vec<TrialRecord> {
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
        .register_poses(prepared, &ref_moved, &src_moved, seed, poses);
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
    };
    let labels: Vec<Option<String>> = match poses {
        Some(poses) => poses.iter().map(|p| Some(p.to_string())).collect(),
        None => vec![None],
    };
    let results = match outcomes {
        Ok(results) => results.into_iter().map(Ok).collect(),
        Err(e) => vec![Err(format!("{e:#}")); labels.len()],
    };
    labels
        .into_iter()
        .zip(results)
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
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

fn fmt(value: f64, digits: usize) -> String {
    if value.is_nan() {
        "–".into()
    } else {
        format!("{value:.digits$}")
    }
}

/// One table row over `records` (already one benchmark, one or all scenes).
fn table_row(label: &str, records: &[&TrialRecord], scene_averaged: bool) -> String {
    let by_scene: BTreeMap<&str, Vec<&TrialRecord>> =
        records.iter().fold(BTreeMap::new(), |mut m, r| {
            m.entry(r.scene.as_str()).or_insert_with(Vec::new).push(*r);
            m
        });
    let successes = records.iter().filter(|r| r.success).count();
    // Success rate, RRE and RTE of successes: per scene, then over scenes (the reference's rule).
    let per_scene = |f: &dyn Fn(&[&TrialRecord]) -> f64| -> f64 {
        if scene_averaged {
            mean(by_scene.values().map(|v| f(v)).filter(|v| !v.is_nan()))
        } else {
            f(records)
        }
    };
    let success_rate = per_scene(&|v| mean(v.iter().map(|r| f64::from(u8::from(r.success)))));
    let rre = per_scene(&|v| mean(v.iter().filter(|r| r.success).map(|r| r.rre_deg)));
    let rte = per_scene(&|v| mean(v.iter().filter(|r| r.success).map(|r| r.rte_m)));
    let time = mean(records.iter().map(|r| r.time_ms).filter(|t| !t.is_nan()));
    // IR, FMR and the gt.info RR through the reference aggregation (scene-averaged).
    let evaluations: Vec<ThreeDMatchPairEvaluation> = records
        .iter()
        .map(|r| ThreeDMatchPairEvaluation {
            scene: r.scene.clone(),
            ref_id: r.ref_id,
            src_id: r.src_id,
            inlier_ratio: r.inlier_ratio,
            covariance_error: r.covariance_error.unwrap_or(f64::NAN),
            rre_deg: r.rre_deg,
            rte_m: r.rte_m,
        })
        .collect();
    let summary = summarize_3dmatch(&evaluations);
    let rr_cov =
        if records.iter().all(|r| r.covariance_error.is_some()) && summary.num_recall_pairs > 0 {
            fmt(100.0 * summary.registration_recall, 1)
        } else {
            "–".into()
        };
    let failures = records.iter().filter(|r| r.error.is_some()).count();
    format!(
        "| {label} | {} | {successes}/{} | {} | {rr_cov} | {} | {} | {} | {} | {} | {failures} |\n",
        by_scene.len(),
        records.len(),
        fmt(100.0 * success_rate, 1),
        fmt(rre, 2),
        fmt(rte, 3),
        fmt(100.0 * summary.inlier_ratio, 1),
        fmt(100.0 * summary.feature_matching_recall, 1),
        fmt(time, 0),
    )
}

/// The results table: per benchmark, one row per scene and a scene-averaged row.
fn markdown_table(records: &[TrialRecord], args: &Args, num_skipped: usize) -> String {
    let mut s = String::new();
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
    let voxel = match args.method.voxel_size {
        VoxelSize::Auto => "auto".to_string(),
        VoxelSize::Fixed(m) => format!("{m} m"),
    };
    let _ = writeln!(
        s,
        "method `{:?}`, voxel {voxel}, seed {}, protocol: {protocol}; {num_skipped} pairs skipped (fragments absent)\n",
        args.method.method, args.method.seed
    );
    // One block per pose estimator, in the order of --poses.
    let mut poses: Vec<(Option<&str>, Vec<&TrialRecord>)> = Vec::new();
    for r in records {
        let pose = r.pose.as_deref();
        match poses.iter_mut().find(|(p, _)| *p == pose) {
            Some((_, recs)) => recs.push(r),
            None => poses.push((pose, vec![r])),
        }
    }
    for (pose, recs) in &poses {
        if let Some(pose) = pose {
            let _ = writeln!(s, "### pose by `{pose}`\n");
        }
        pose_block(&mut s, recs, args.rotations > 0);
    }
    s.push_str(
        "\nRRE/RTE are over successful trials; RR (gt.info) uses the 3DMatch covariance criterion on non-consecutive pairs \
         (with rotations the gt.info covariance stays in the unrotated frame, as in the reference); IR at 0.1 m, FMR at IR ≥ 5 %.\n",
    );
    s
}

/// The table of one pose estimator's `records`: per benchmark, one row per scene and a
/// scene-averaged row, with `protocols` the original (trial 0) and rotated (trials 1..) rows
/// apart; then how well its `reliable` flag sorts correct from wrong results.
fn pose_block(s: &mut String, records: &[&TrialRecord], protocols: bool) {
    s.push_str(
        "| benchmark / scene | scenes | successes | success % (RRE<15°, RTE<0.3 m) | RR % (gt.info) | RRE ° | RTE m | IR % | FMR % | time ms | errors |\n",
    );
    s.push_str("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
    let mut benchmarks: BTreeMap<&str, Vec<&TrialRecord>> = BTreeMap::new();
    for r in records {
        benchmarks.entry(r.benchmark.as_str()).or_default().push(r);
    }
    for (benchmark, recs) in &benchmarks {
        let mut scenes: BTreeMap<&str, Vec<&TrialRecord>> = BTreeMap::new();
        for r in recs {
            scenes.entry(r.scene.as_str()).or_default().push(r);
        }
        for (scene, srecs) in &scenes {
            s.push_str(&table_row(&format!("{benchmark} / {scene}"), srecs, false));
        }
        s.push_str(&table_row(
            &format!("**{benchmark}** (scene mean)"),
            recs,
            true,
        ));
        if protocols {
            let (original, rotated): (Vec<&TrialRecord>, Vec<&TrialRecord>) =
                recs.iter().partition(|r| r.trial == 0);
            s.push_str(&table_row(
                &format!("{benchmark}, original (trial 0)"),
                &original,
                true,
            ));
            s.push_str(&table_row(
                &format!("{benchmark}, rotated (trials 1..)"),
                &rotated,
                true,
            ));
        }
    }
    if benchmarks.len() > 1 {
        s.push_str(&table_row("**all** (scene mean)", records, true));
    }
    let flagged = records.iter().filter(|r| r.reliable).count();
    let correct = records.iter().filter(|r| r.success).count();
    let both = records.iter().filter(|r| r.reliable && r.success).count();
    let share = |k: usize, n: usize| fmt(100.0 * k as f64 / n as f64, 1);
    let _ = writeln!(
        s,
        "\nReliable flag: {flagged} trials flagged reliable, {both} of them correct (precision {} %); \
         {correct} correct, {both} of them flagged reliable ({} %).\n",
        share(both, flagged),
        share(both, correct)
    );
}

fn csv_text(records: &[TrialRecord]) -> String {
    let mut s = String::from(
        "benchmark,scene,ref_id,src_id,trial,pose,seed,success,rre_deg,rte_m,inlier_ratio,covariance_error,reliable,num_correspondences,time_ms,error",
    );
    for i in 0..3 {
        for j in 0..3 {
            let _ = write!(s, ",src_rot{i}{j}");
        }
    }
    for i in 0..3 {
        for j in 0..3 {
            let _ = write!(s, ",ref_rot{i}{j}");
        }
    }
    for i in 0..4 {
        for j in 0..4 {
            let _ = write!(s, ",est{i}{j}");
        }
    }
    s.push('\n');
    for r in records {
        let _ = write!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.benchmark,
            r.scene,
            r.ref_id,
            r.src_id,
            r.trial,
            r.pose.as_deref().unwrap_or(""),
            r.seed,
            r.success,
            r.rre_deg,
            r.rte_m,
            r.inlier_ratio,
            r.covariance_error.map_or(String::new(), |c| c.to_string()),
            r.reliable,
            r.num_correspondences,
            r.time_ms,
            r.error.as_deref().unwrap_or("").replace([',', '\n'], ";"),
        );
        for row in &r.src_rotation {
            for v in row {
                let _ = write!(s, ",{v}");
            }
        }
        for row in &r.ref_rotation {
            for v in row {
                let _ = write!(s, ",{v}");
            }
        }
        for row in &r.est_ref_from_src {
            for v in row {
                let _ = write!(s, ",{v}");
            }
        }
        s.push('\n');
    }
    s
}
