//! Helpers shared by the registration benches: the demo pair, medians, .npy inputs for the
//! Open3D peer, and finding the peer's Python.

// Each bench compiles this module separately and uses only part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix4};
use se3et_cloud::PointCloud;

/// The workspace root (benches run from the crate directory).
pub fn workspace_root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

/// Points of `data/demo/<name>`.
pub fn demo_points(name: &str) -> Vec<[f32; 3]> {
    let path = workspace_root().join("data/demo").join(name);
    se3et_cloud::io::read(&path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .points
}

/// The demo pair's ground truth `ref_from_src`.
pub fn demo_gt() -> Isometry3<f64> {
    let text =
        std::fs::read_to_string(workspace_root().join("data/demo/ref_from_src.txt")).unwrap();
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    se3et_geometry::se3::isometry_from_matrix(&Matrix4::from_row_slice(&v)).unwrap()
}

/// The median (upper median for an even count).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Writes points as a .npy file for the peer.
pub fn write_npy(path: &Path, points: &[[f32; 3]]) {
    se3et_cloud::io::write(path, &PointCloud::from_points(points.to_vec()))
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

/// The Python that runs the Open3D peer (`SE3ET_OPEN3D_PYTHON`, default
/// `/root/venv-o3d/bin/python`), or `None` (with a message) when `SE3ET_BENCH_SKIP_PEER` is set
/// or that Python does not exist.
pub fn open3d_python() -> Option<PathBuf> {
    if std::env::var_os("SE3ET_BENCH_SKIP_PEER").is_some() {
        eprintln!("peer comparison skipped (SE3ET_BENCH_SKIP_PEER)");
        return None;
    }
    let python = PathBuf::from(
        std::env::var_os("SE3ET_OPEN3D_PYTHON")
            .unwrap_or_else(|| "/root/venv-o3d/bin/python".into()),
    );
    if !python.exists() {
        eprintln!(
            "peer comparison skipped: {} not found (set SE3ET_OPEN3D_PYTHON)",
            python.display()
        );
        return None;
    }
    Some(python)
}
