//! Normals + FPFH on the demo cloud (data/demo/ref.npy, 18,977 points), ours against Open3D 0.20
//! in the same run, and feature matching by KD-tree against brute force.
//!
//! `cargo bench -p se3et-registration --bench fpfh`. The Open3D peer
//! (`benches/peers/open3d_fpfh.py bench`) runs when `SE3ET_OPEN3D_PYTHON` (default
//! `/root/venv-o3d/bin/python`) exists; the summary lines give medians of 10 runs and ratios.

mod common;

use common::{demo_points, open3d_python, workspace_root};

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

use criterion::{Criterion, criterion_group};
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};
use se3et_registration::fpfh::{FpfhConfig, compute_fpfh};
use se3et_registration::matching::{FeatureSearch, MatchConfig, match_features};
use se3et_registration::normals::{NeighborSearch, NormalConfig, estimate_normals};

const REPEATS: usize = 10;

fn normal_config() -> NormalConfig {
    NormalConfig {
        search: NeighborSearch::Hybrid {
            radius_m: 0.1,
            max_nn: 30,
        },
        ..NormalConfig::default()
    }
}

fn bench_fpfh(c: &mut Criterion) {
    let points = demo_points("ref.npy");
    let normals = estimate_normals(&points, &normal_config()).unwrap();
    let mut group = c.benchmark_group("demo_ref_18977");
    group.sample_size(10);
    group.bench_function("normals_hybrid_0.1_30", |b| {
        b.iter(|| estimate_normals(black_box(&points), &normal_config()).unwrap())
    });
    group.bench_function("fpfh_hybrid_0.25_100", |b| {
        b.iter(|| compute_fpfh(black_box(&points), &normals, &FpfhConfig::default()).unwrap())
    });
    group.finish();

    // Matching at the pipeline's 5 cm voxel, both clouds of the demo pair.
    let features = |name: &str| {
        let p = voxel_subsample_points(&demo_points(name), 0.05, VoxelMode::Centroid).unwrap();
        let n = estimate_normals(&p, &normal_config()).unwrap();
        compute_fpfh(&p, &n, &FpfhConfig::default()).unwrap()
    };
    let ref_feats = features("ref.npy");
    let src_feats = features("src.npy");
    let mut group = c.benchmark_group(format!(
        "mutual_matching_{}x{}",
        ref_feats.len(),
        src_feats.len()
    ));
    group.sample_size(10);
    for search in [FeatureSearch::KdTree, FeatureSearch::BruteForce] {
        let config = MatchConfig {
            search,
            ..MatchConfig::default()
        };
        group.bench_function(format!("{search:?}"), |b| {
            b.iter(|| match_features(&ref_feats, &src_feats, &config).unwrap())
        });
    }
    group.finish();
}

fn median_ms(mut f: impl FnMut()) -> f64 {
    let mut times: Vec<f64> = (0..REPEATS)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[REPEATS / 2]
}

/// Times ours and the Open3D peer back to back and prints the ratios.
fn compare_with_open3d() {
    let Some(python) = open3d_python() else {
        return;
    };
    let points = demo_points("ref.npy");
    let mut normals = Vec::new();
    let ours_normals = median_ms(|| normals = estimate_normals(&points, &normal_config()).unwrap());
    let ours_fpfh = median_ms(|| {
        black_box(compute_fpfh(&points, &normals, &FpfhConfig::default()).unwrap());
    });
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/peers/open3d_fpfh.py");
    let cloud = workspace_root().join("data/demo/ref.npy");
    let output = std::process::Command::new(&python)
        .arg(&script)
        .arg("bench")
        .arg(&cloud)
        .output()
        .expect("run the open3d peer");
    if !output.status.success() {
        eprintln!(
            "open3d peer failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        return;
    }
    let peer: serde_json::Value = serde_json::from_slice(&output.stdout).expect("peer JSON");
    let o3d_normals = peer["normals_ms_median"].as_f64().unwrap();
    let o3d_fpfh = peer["fpfh_ms_median"].as_f64().unwrap();
    eprintln!(
        "demo ref ({} points), median of {REPEATS}, {} rayon threads:",
        points.len(),
        rayon::current_num_threads()
    );
    eprintln!(
        "  normals: ours {ours_normals:.1} ms, open3d {o3d_normals:.1} ms, ours/open3d = {:.2}",
        ours_normals / o3d_normals
    );
    eprintln!(
        "  fpfh:    ours {ours_fpfh:.1} ms, open3d {o3d_fpfh:.1} ms, ours/open3d = {:.2}",
        ours_fpfh / o3d_fpfh
    );
}

criterion_group!(benches, bench_fpfh);

fn main() {
    benches();
    compare_with_open3d();
    Criterion::default().configure_from_args().final_summary();
}
