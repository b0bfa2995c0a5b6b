//! `se3et map`: a folder of scans into one map (pairwise registration on neighbouring scans and
//! loop closures, a pose graph, the merged cloud; `se3et_registration::mapping`).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use nalgebra::Isometry3;
use se3et::PointCloud;
use se3et::registration::mapping::{
    MapConfig, MapEdge, MapObserver, SequenceMap, build_map, merged_map, placed_within,
};
use se3et::registration::pose_rows::matrix_rows;

use super::register::{MethodArgs, Prepared, read_cloud};

/// Arguments of `se3et map`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A folder of scans of one scene (PLY, PCD, NPY, XYZ, KITTI .bin, 3DMatch .pth), taken in
    /// file-name order with numbers compared as numbers (`scan_2` before `scan_10`).
    pub scans: PathBuf,
    /// Output folder: poses.log, poses.tum, edges.csv, map.ply, summary.json, and pairs.jsonl
    /// (every pairwise answer, appended as it comes).
    #[arg(long)]
    pub out: PathBuf,
    /// Reuse the pairwise answers of OUT/pairs.jsonl (an interrupted run, or one with other map
    /// settings on the same scans) and register only the pairs it lacks.
    #[arg(long)]
    pub resume: bool,
    /// Method flags of the pairwise registrations.
    #[command(flatten)]
    pub method: MethodArgs,
    /// Map settings (TOML: window, loop_closures, loop_min_overlap, ...; the defaults are
    /// those of `se3et_registration::mapping::MapConfig`); the flags below override it.
    #[arg(long, value_name = "FILE")]
    pub map_config: Option<PathBuf>,
    /// Each scan is registered onto this many scans before it.
    #[arg(long)]
    pub window: Option<usize>,
    /// Register neighbouring scans only (no loop closures).
    #[arg(long)]
    pub no_loops: bool,
    /// Only the first N scans of the folder.
    #[arg(long, value_name = "N")]
    pub max_scans: Option<usize>,
    /// Compare with the ground-truth poses of 3DMatch fragments: `<scan>.info.txt` beside each
    /// scan (`cloud_bin_3.pth` → `cloud_bin_3.info.txt`); prints the share of scans placed
    /// within 15° and 0.3 m, next to chaining the consecutive pairwise answers alone.
    #[arg(long)]
    pub gt_info: bool,
}

struct Progress {
    bar: Option<indicatif::ProgressBar>,
}

impl MapObserver for Progress {
    fn stage(&mut self, name: &str, total: usize) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
        let what = match name {
            "sequence" => "neighbouring scans",
            "bridges" => "unplaced and placed scans",
            _ => "loop closures",
        };
        eprintln!("registering {total} pairs of {what}");
        let bar = indicatif::ProgressBar::new(total as u64);
        if let Ok(style) =
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} pairs  eta {eta}  {msg}")
        {
            bar.set_style(style);
        }
        bar.enable_steady_tick(Duration::from_millis(500));
        self.bar = Some(bar);
    }

    fn pair_done(&mut self, edge: &MapEdge) {
        if let Some(bar) = &self.bar {
            let what = match &edge.result {
                Ok(r) if r.reliable => "reliable",
                Ok(_) => "not reliable",
                Err(_) => "failed",
            };
            bar.set_message(format!("{}–{}: {what}", edge.ref_scan, edge.src_scan));
            bar.inc(1);
        }
    }
}

/// Runs `se3et map`.
///
/// # Errors
/// On an unreadable folder, scan or config, a failing map, or unwritable outputs.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut config = match &args.map_config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            toml::from_str::<MapConfig>(&text)
                .with_context(|| format!("map config {}", path.display()))?
        }
        None => MapConfig::default(),
    };
    if let Some(window) = args.window {
        config.window = window;
    }
    if args.no_loops {
        config.loop_closures = false;
    }
    let mut files = se3et::data::scan_files::scans_in(&args.scans)
        .with_context(|| format!("cannot read the folder {}", args.scans.display()))?;
    if let Some(max) = args.max_scans {
        files.truncate(max);
    }
    anyhow::ensure!(
        files.len() >= 2,
        "{}: a map needs at least two scans ({}), found {}",
        args.scans.display(),
        se3et::data::scan_files::SCAN_EXTENSIONS.join(", "),
        files.len()
    );
    let truth = args
        .gt_info
        .then(|| {
            files
                .iter()
                .map(|f| info_pose(f))
                .collect::<anyhow::Result<Vec<_>>>()
        })
        .transpose()?;
    let scans = files
        .iter()
        .map(|f| read_cloud(f))
        .collect::<anyhow::Result<Vec<PointCloud>>>()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;

    let journal_path = args.out.join("pairs.jsonl");
    anyhow::ensure!(
        args.resume || std::fs::metadata(&journal_path).map_or(true, |m| m.len() == 0),
        "{} holds the pairwise answers of an earlier run: --resume reuses them, or choose \
         another --out",
        journal_path.display()
    );
    let mut known = if args.resume {
        read_journal(&journal_path, &files)?
    } else {
        BTreeMap::new()
    };
    if !known.is_empty() {
        eprintln!(
            "resuming: {} pairwise answers in {}",
            known.len(),
            journal_path.display()
        );
    }
    let mut journal = std::fs::OpenOptions::new()
        .create(true)
        .append(args.resume)
        .write(true)
        .truncate(!args.resume)
        .open(&journal_path)
        .with_context(|| format!("cannot write {}", journal_path.display()))?;
    let prepared = args.method.prepare()?;
    let method = &args.method;
    let mut journal_error = None;
    let mut registrar = |r: usize, s: usize, ref_: &PointCloud, src: &PointCloud| {
        if let Some(answer) = known.remove(&(r, s)) {
            return answer;
        }
        let answer = register_pair(method, &prepared, r, s, ref_, src);
        let line = JournalLine {
            ref_file: file_name(&files[r]),
            src_file: file_name(&files[s]),
            ref_scan: r,
            src_scan: s,
            answer: answer.clone(),
        };
        // Each answer on its own line, flushed: an interrupted run loses at most the pair it was on.
        if let Err(e) = serde_json::to_string(&line)
            .map_err(std::io::Error::other)
            .and_then(|text| writeln!(journal, "{text}"))
            .and_then(|()| journal.flush())
        {
            journal_error.get_or_insert(e);
        }
        answer
    };
    let mut progress = Progress { bar: None };
    let map = build_map(&scans, &mut registrar, &config, &mut progress)
        .with_context(|| format!("mapping {}", args.scans.display()))?;
    if let Some(bar) = progress.bar.take() {
        bar.finish_and_clear();
    }
    if let Some(e) = journal_error {
        return Err(e).with_context(|| format!("cannot write {}", journal_path.display()));
    }
    let cloud = merged_map(
        &scans,
        &map.map_from_scan,
        config.map_voxels * map.voxel_size,
    )?;
    // Scans placed within 15° and 0.3 m of their true poses: by the map, by chaining alone.
    let against_truth = truth.map(|truth| {
        let count = |poses: &[Option<Isometry3<f64>>], anchor| {
            placed_within(poses, anchor, &truth, 15.0, 0.3)
                .iter()
                .filter(|&&p| p)
                .count()
        };
        (
            count(&map.map_from_scan, map.anchor),
            count(&map.chained, 0),
        )
    });
    write_outputs(&args.out, &files, &map, &cloud, against_truth)?;
    print_summary(&args, &files, &map, against_truth, cloud.len())
}

/// One pairwise registration by the chosen method, seeded by the pair.
fn register_pair(
    method: &MethodArgs,
    prepared: &Prepared,
    r: usize,
    s: usize,
    ref_: &PointCloud,
    src: &PointCloud,
) -> Result<se3et::RegistrationResult, String> {
    let seed = se3et::trial_seed(method.seed, "map", r, s, 0, "method");
    let mut results = method
        .register_labelled(prepared, ref_, src, seed, None, None)
        .map_err(|e| format!("{e:#}"))?;
    results.remove(0).1
}

/// One pairwise answer of pairs.jsonl.
#[derive(serde::Serialize, serde::Deserialize)]
struct JournalLine {
    ref_file: String,
    src_file: String,
    ref_scan: usize,
    src_scan: usize,
    answer: Result<se3et::RegistrationResult, String>,
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned()
}

/// The answers of an earlier run's journal, by pair; a torn last line (a run killed while
/// writing) is dropped, a line about other scans is an error.
fn read_journal(
    path: &Path,
    files: &[PathBuf],
) -> anyhow::Result<BTreeMap<(usize, usize), Result<se3et::RegistrationResult, String>>> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(BTreeMap::new()),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    let lines: Vec<&str> = text.lines().collect();
    let mut known = BTreeMap::new();
    for (k, line) in lines.iter().enumerate() {
        let entry: JournalLine = match serde_json::from_str(line) {
            Ok(entry) => entry,
            Err(_) if k + 1 == lines.len() => break,
            Err(e) => anyhow::bail!("{}:{}: not a pairwise answer: {e}", path.display(), k + 1),
        };
        let (r, s) = (entry.ref_scan, entry.src_scan);
        let names = |i: usize| files.get(i).map(|f| file_name(f));
        anyhow::ensure!(
            names(r).as_deref() == Some(entry.ref_file.as_str())
                && names(s).as_deref() == Some(entry.src_file.as_str()),
            "{}:{}: pair {r}–{s} is {} and {}, not the scans of this folder; use another --out, \
             or leave out --resume to start over",
            path.display(),
            k + 1,
            entry.ref_file,
            entry.src_file
        );
        known.insert((r, s), entry.answer);
    }
    Ok(known)
}

fn info_pose(scan: &Path) -> anyhow::Result<Isometry3<f64>> {
    let info = scan.with_extension("info.txt");
    se3et::data::threedmatch::read_info_pose(&info)
        .with_context(|| format!("--gt-info: the pose of {}", scan.display()))
}

/// The 16 entries of a pose's 4x4 matrix, row by row, to 9 decimals (poses.log, edges.csv).
fn pose_entries(pose: &Isometry3<f64>) -> Vec<String> {
    matrix_rows(pose)
        .iter()
        .flatten()
        .map(|v| format!("{v:.9}"))
        .collect()
}

fn write_outputs(
    out: &Path,
    files: &[PathBuf],
    map: &SequenceMap,
    cloud: &PointCloud,
    against_truth: Option<(usize, usize)>,
) -> anyhow::Result<()> {
    let write = |name: &str, text: String| {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))
    };
    // The trajectory as the 3DMatch / Redwood .log (`id id count`, then the 4x4 pose) and as TUM
    // (`index tx ty tz qx qy qz qw`); unplaced scans are left out of both.
    let placed: Vec<(usize, Isometry3<f64>)> = map
        .map_from_scan
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.map(|p| (i, p)))
        .collect();
    let mut log = String::new();
    let mut tum = String::from("# index tx ty tz qx qy qz qw (map_from_scan)\n");
    for (i, pose) in &placed {
        let _ = writeln!(log, "{i}\t{i}\t{}", files.len());
        for row in pose_entries(pose).chunks(4) {
            let _ = writeln!(log, "{}", row.join("\t"));
        }
        let (t, q) = (pose.translation.vector, pose.rotation);
        let _ = writeln!(
            tum,
            "{i} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            t.x, t.y, t.z, q.i, q.j, q.k, q.w
        );
    }
    write("poses.log", log)?;
    write("poses.tum", tum)?;
    // The pose columns as in a pairs CSV (`t00..t33`, row-major `ref_from_src`).
    let pose_header: Vec<String> = (0..16).map(|k| format!("t{}{}", k / 4, k % 4)).collect();
    let mut csv = format!(
        "ref,src,ref_file,src_file,kind,reliable,fitness,weight,inlier,residual_sigmas,{},error\n",
        pose_header.join(",")
    );
    let name = |i: usize| file_name(&files[i]);
    for e in &map.edges {
        let (reliable, fitness, pose, error) = match &e.result {
            Ok(r) => (
                r.reliable.to_string(),
                format!("{:.4}", r.fitness),
                pose_entries(&r.ref_from_src).join(","),
                String::new(),
            ),
            Err(err) => (
                String::new(),
                String::new(),
                ",".repeat(15),
                err.replace([',', '\n'], " "),
            ),
        };
        let residual = e
            .residual_sigmas
            .map_or_else(String::new, |r| format!("{r:.3}"));
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{reliable},{fitness},{},{},{residual},{pose},{error}",
            e.ref_scan,
            e.src_scan,
            name(e.ref_scan),
            name(e.src_scan),
            serde_json::to_value(e.kind)?.as_str().unwrap_or_default(),
            e.weight,
            e.inlier
        );
    }
    write("edges.csv", csv)?;
    let path = out.join("map.ply");
    se3et::cloud::io::write(&path, cloud)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let summary = serde_json::json!({
        "scans": files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
        "anchor": map.anchor,
        "placed": map.map_from_scan.iter().map(Option::is_some).collect::<Vec<_>>(),
        "voxel_size": map.voxel_size,
        "edges": map.edges.len(),
        "edges_used": map.edges.iter().filter(|e| e.weight > 0.0).count(),
        "edges_kept": map.edges.iter().filter(|e| e.inlier).count(),
        "map_points": cloud.len(),
        "placed_within_15deg_0.3m": against_truth.map(|(map, _)| map),
        "chained_within_15deg_0.3m": against_truth.map(|(_, chained)| chained),
    });
    write("summary.json", serde_json::to_string_pretty(&summary)?)
}

fn print_summary(
    args: &Args,
    files: &[PathBuf],
    map: &SequenceMap,
    against_truth: Option<(usize, usize)>,
    map_points: usize,
) -> anyhow::Result<()> {
    let n = files.len();
    let placed = map.map_from_scan.iter().filter(|p| p.is_some()).count();
    let used: Vec<&MapEdge> = map.edges.iter().filter(|e| e.weight > 0.0).collect();
    let placed_scan = |i: usize| map.map_from_scan[i].is_some();
    // Edges of scans the map could not place were not judged: counted apart from rejections.
    let used_count = used.len();
    let (judged, unjudged): (Vec<&MapEdge>, Vec<&MapEdge>) = used
        .into_iter()
        .partition(|e| placed_scan(e.ref_scan) && placed_scan(e.src_scan));
    let rejected = judged.iter().filter(|e| !e.inlier).count();
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "{placed}/{n} scans placed in the frame of {} ({} pairs registered, {} used, {rejected} rejected by the pose graph, {} among unplaced scans); map of {map_points} points in {}",
        files[map.anchor].display(),
        map.edges.len(),
        used_count,
        unjudged.len(),
        args.out.display()
    )?;
    if let Some((by_map, chained)) = against_truth {
        writeln!(
            out,
            "against the .info.txt poses: {by_map}/{n} scans within 15° and 0.3 m (chaining the consecutive pairwise answers alone: {chained}/{n})"
        )?;
    }
    Ok(())
}
