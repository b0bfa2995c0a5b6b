//! Correspondence RANSAC on 5,000 correspondences at 30 % inliers from a real fragment, ours
//! against Open3D 0.20 in the same run.
//!
//! Input: data/demo/src.npy (15,953 points) and its known `ref_from_src`; 1,500 inliers map a
//! random src point to its GT image plus uniform noise of ±1 cm per axis, 3,500 outliers map it to
//! the GT image of another random src point; order shuffled, seed 2024. (a) all 50,000
//! iterations (the reference's effective setting), (b) early stop at confidence 0.999. Ours runs
//! with both scorings: correspondence counting (default; Open3D <= 0.12) and nearest-neighbour
//! counting (`RansacScoring::NearestNeighbor`, what Open3D 0.20 computes).
//!
//! `cargo bench -p se3et-registration --bench ransac`. Criterion measures ours; then, only under
//! `cargo bench`, a comparison times ours (median of 5) and runs the Open3D peer
//! (`benches/peers/open3d_ransac_icp.py`) with `SE3ET_OPEN3D_PYTHON` (default
//! `/root/venv-o3d/bin/python`) on the same input written to .npy: once for (a) (about two
//! minutes), median of 5 for (b). It prints times, ratios and success (RRE < 15°, RTE < 0.3 m).
//! `SE3ET_BENCH_SKIP_PEER=1` skips the peer.

mod common;

use common::{demo_gt, demo_points, median, open3d_python, workspace_root, write_npy};

use std::hint::black_box;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

use criterion::Criterion;
use nalgebra::{Isometry3, Matrix4, Point3};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use se3et_registration::metrics::{rre_deg, rte_m};
use se3et_registration::ransac::{CorrespondenceRansac, RansacConfig, RansacResult, RansacScoring};

const NUM_CORRESPONDENCES: usize = 5000;
const INLIER_RATIO: f64 = 0.3;
const SEED: u64 = 2024;
const REPEATS: usize = 5;

struct Input {
    src_corr: Vec<[f32; 3]>,
    ref_corr: Vec<[f32; 3]>,
    gt: Isometry3<f64>,
}

fn build_input() -> Input {
    let src = demo_points("src.npy");
    let gt = demo_gt();
    let mut rng = StdRng::seed_from_u64(SEED);
    let num_inliers = (NUM_CORRESPONDENCES as f64 * INLIER_RATIO) as usize;
    let to_ref = |p: &[f32; 3]| gt * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let mut pairs: Vec<([f32; 3], [f32; 3])> = (0..NUM_CORRESPONDENCES)
        .map(|k| {
            let s = src[rng.random_range(0..src.len())];
            let r = if k < num_inliers {
                let q = to_ref(&s);
                [
                    q.x + rng.random_range(-0.01..0.01),
                    q.y + rng.random_range(-0.01..0.01),
                    q.z + rng.random_range(-0.01..0.01),
                ]
            } else {
                let q = to_ref(&src[rng.random_range(0..src.len())]);
                [q.x, q.y, q.z]
            };
            (s, r.map(|v| v as f32))
        })
        .collect();
    for i in (1..pairs.len()).rev() {
        pairs.swap(i, rng.random_range(0..=i));
    }
    Input {
        src_corr: pairs.iter().map(|p| p.0).collect(),
        ref_corr: pairs.iter().map(|p| p.1).collect(),
        gt,
    }
}

fn all_iterations() -> RansacConfig {
    RansacConfig::three_d_match()
}

fn early_stop() -> RansacConfig {
    RansacConfig {
        confidence: Some(0.999),
        ..RansacConfig::three_d_match()
    }
}

fn nearest_neighbor(config: RansacConfig) -> RansacConfig {
    RansacConfig {
        scoring: RansacScoring::NearestNeighbor,
        ..config
    }
}

fn success(t: &Isometry3<f64>, gt: &Isometry3<f64>) -> bool {
    rre_deg(t, gt) < 15.0 && rte_m(t, gt) < 0.3
}

fn main() {
    let input = build_input();
    let mut c = Criterion::default().configure_from_args();
    {
        let mut group = c.benchmark_group("ransac_5000_corr_30pct_inliers");
        group.sample_size(10);
        for (name, config) in [
            ("all_50k_iterations", all_iterations()),
            ("early_stop_0.999", early_stop()),
        ] {
            let ransac = CorrespondenceRansac::new(config).unwrap();
            group.bench_function(name, |b| {
                b.iter(|| black_box(ransac.run_paired(&input.src_corr, &input.ref_corr).unwrap()))
            });
        }
        group.finish();
    }
    c.final_summary();
    if std::env::args().any(|a| a == "--bench") {
        compare_with_open3d(&input);
    }
}

fn time_ours(config: RansacConfig, input: &Input, repeats: usize) -> (f64, RansacResult) {
    let ransac = CorrespondenceRansac::new(config).unwrap();
    let mut seconds = Vec::new();
    let mut result = None;
    for _ in 0..repeats {
        let start = Instant::now();
        result = Some(ransac.run_paired(&input.src_corr, &input.ref_corr).unwrap());
        seconds.push(start.elapsed().as_secs_f64());
    }
    (median(seconds), result.unwrap())
}

struct PeerResult {
    seconds: f64,
    ref_from_src: Isometry3<f64>,
    fitness: f64,
    version: String,
}

fn run_peer(python: &Path, args: &[String]) -> Option<PeerResult> {
    let script = workspace_root().join("crates/registration/benches/peers/open3d_ransac_icp.py");
    let out = Command::new(python).arg(script).args(args).output().ok()?;
    if !out.status.success() {
        eprintln!("peer failed: {}", String::from_utf8_lossy(&out.stderr));
        return None;
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
    let seconds: Vec<f64> = v["seconds"]
        .as_array()?
        .iter()
        .filter_map(|s| s.as_f64())
        .collect();
    let rows: Vec<f64> = v["ref_from_src"]
        .as_array()?
        .iter()
        .flat_map(|r| {
            r.as_array()
                .into_iter()
                .flatten()
                .filter_map(|x| x.as_f64())
        })
        .collect();
    Some(PeerResult {
        seconds: median(seconds),
        ref_from_src: se3et_geometry::se3::isometry_from_matrix(&Matrix4::from_row_slice(&rows))
            .ok()?,
        fitness: v["fitness"].as_f64()?,
        version: v["open3d_version"].as_str()?.to_string(),
    })
}

fn compare_with_open3d(input: &Input) {
    let Some(python) = open3d_python() else {
        return;
    };
    let dir = std::env::temp_dir().join("se3et-bench-ransac");
    std::fs::create_dir_all(&dir).unwrap();
    let (src_path, ref_path) = (dir.join("src_corr.npy"), dir.join("ref_corr.npy"));
    write_npy(&src_path, &input.src_corr);
    write_npy(&ref_path, &input.ref_corr);
    eprintln!(
        "\nRANSAC, {NUM_CORRESPONDENCES} correspondences at {:.0} % inliers, input in {}; {} rayon threads",
        INLIER_RATIO * 100.0,
        dir.display(),
        rayon::current_num_threads()
    );
    for (name, config, confidence, repeat) in [
        ("all 50k iterations", all_iterations(), 1.0, 1),
        ("early stop 0.999", early_stop(), 0.999, REPEATS),
    ] {
        let args: Vec<String> = [
            "ransac",
            "--src",
            src_path.to_str().unwrap(),
            "--ref",
            ref_path.to_str().unwrap(),
            "--threshold",
            &config.distance_threshold_m.to_string(),
            "--ransac-n",
            &config.ransac_n.to_string(),
            "--max-iterations",
            &config.max_iterations.to_string(),
            "--confidence",
            &confidence.to_string(),
            "--repeat",
            &repeat.to_string(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let peer = run_peer(&python, &args);
        match &peer {
            Some(peer) => eprintln!(
                "  {name}: Open3D {} {:.4} s (median of {repeat}), fitness {:.4}, RRE {:.3} deg, RTE {:.4} m, success {}",
                peer.version,
                peer.seconds,
                peer.fitness,
                rre_deg(&peer.ref_from_src, &input.gt),
                rte_m(&peer.ref_from_src, &input.gt),
                success(&peer.ref_from_src, &input.gt),
            ),
            None => eprintln!("  {name}: Open3D peer gave no result"),
        }
        // Ours with both scorings: correspondence counting (Open3D <= 0.12, the brief's
        // definition) and nearest-neighbour counting (what Open3D 0.20 computes).
        for (scoring, config, repeats) in [
            ("correspondence scoring", config.clone(), REPEATS),
            (
                "nearest-neighbour scoring",
                nearest_neighbor(config.clone()),
                repeat.min(3),
            ),
        ] {
            let (ours_s, ours) = time_ours(config, input, repeats);
            eprintln!(
                "  {name}: ours, {scoring}: {ours_s:.4} s (median of {repeats}), {} iterations, inlier ratio {:.4}, score {:.4}, RRE {:.3} deg, RTE {:.4} m, success {}{}",
                ours.num_iterations,
                ours.inlier_ratio,
                ours.score_fitness,
                rre_deg(&ours.ref_from_src, &input.gt),
                rte_m(&ours.ref_from_src, &input.gt),
                success(&ours.ref_from_src, &input.gt),
                peer.as_ref()
                    .map(|p| format!("; Open3D / ours = {:.1}x", p.seconds / ours_s))
                    .unwrap_or_default(),
            );
        }
    }
}
