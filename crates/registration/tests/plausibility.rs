//! The automatic voxel size and the plausibility checks of the FPFH pipeline on real and
//! constructed scans: an object scan, a plane, a line, scans that do not overlap.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use se3et_cloud::PointCloud;
use se3et_registration::metrics::{rre_deg, rte_m};
use se3et_registration::pipeline::{
    FpfhPipelineConfig, RegistrationResult, VoxelSize, VoxelSource, register_fpfh,
};

fn demo(name: &str) -> PointCloud {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/demo")
        .join(name);
    se3et_cloud::io::read(&path).unwrap()
}

/// `<workspace>/../shared`, or `SE3ET_SHARED`.
fn shared_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("SE3ET_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared"));
    dir.is_dir().then_some(dir)
}

fn moved(points: &[[f32; 3]], t: &Isometry3<f64>) -> PointCloud {
    PointCloud::from_points(se3et_geometry::se3::transform_points(t, points))
}

fn motion() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.02, -0.01, 0.03),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.6)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -0.3),
    )
}

fn warned(result: &RegistrationResult, word: &str) -> bool {
    result.warnings.iter().any(|w| w.contains(word))
}

/// A closed bumpy surface about 15 cm across (an object), sampled on a `n` x `n` (θ, φ) grid.
fn bumpy_object(n: usize) -> Vec<[f32; 3]> {
    (0..n * n)
        .map(|k| {
            let theta = std::f64::consts::TAU * (k % n) as f64 / n as f64;
            let phi = std::f64::consts::PI * ((k / n) as f64 + 0.5) / n as f64;
            // Mixed harmonics: no rotation maps the surface onto itself.
            let r = 0.075
                * (1.0
                    + 0.2 * (3.0 * theta + 1.0).sin() * (2.0 * phi).sin()
                    + 0.15 * (theta - 0.5).cos() * phi.sin()
                    + 0.1 * (5.0 * phi + theta).sin());
            [
                (r * phi.sin() * theta.cos()) as f32,
                (r * phi.sin() * theta.sin()) as f32,
                (r * phi.cos()) as f32,
            ]
        })
        .collect()
}

#[test]
fn the_automatic_voxel_of_a_3dmatch_pair_is_near_the_tutorials_5_cm() {
    let result = register_fpfh(
        &demo("ref.npy"),
        &demo("src.npy"),
        &FpfhPipelineConfig::default(),
    )
    .unwrap();
    assert_eq!(result.voxel_size_source, VoxelSource::Auto);
    assert!(
        (0.03..=0.06).contains(&result.voxel_size_m),
        "{}",
        result.voxel_size_m
    );
    assert!(result.reliable, "{:?}", result.warnings);
    let p = result.plausibility.unwrap();
    assert!((p.spacing_m - 0.012).abs() < 0.002, "{p:?}");
}

#[test]
fn an_object_scan_registers_at_the_automatic_voxel_and_is_flagged_at_a_coarse_one() {
    let points = bumpy_object(70);
    // Two samplings of the object: every other point each, the src one moved.
    let ref_: Vec<[f32; 3]> = points.iter().step_by(2).copied().collect();
    let src: Vec<[f32; 3]> = points.iter().skip(1).step_by(2).copied().collect();
    let gt = motion();
    let ref_cloud = PointCloud::from_points(ref_);
    let src_cloud = moved(&src, &gt.inverse());
    let result = register_fpfh(&ref_cloud, &src_cloud, &FpfhPipelineConfig::default()).unwrap();
    let (rre, rte) = (
        rre_deg(&result.ref_from_src, &gt),
        rte_m(&result.ref_from_src, &gt),
    );
    assert!(
        rre < 3.0 && rte < 0.005,
        "RRE {rre} RTE {rte} {:?}",
        result.warnings
    );
    assert!(result.reliable, "{:?}", result.warnings);
    assert!(result.voxel_size_m < 0.01, "{}", result.voxel_size_m);

    let coarse = FpfhPipelineConfig {
        voxel_size: VoxelSize::Fixed(0.05),
        ..FpfhPipelineConfig::default()
    };
    let result = register_fpfh(&ref_cloud, &src_cloud, &coarse).unwrap();
    assert_eq!(result.voxel_size_source, VoxelSource::User);
    assert!(
        !result.reliable && warned(&result, "too coarse"),
        "{:?}",
        result.warnings
    );
}

#[test]
fn the_real_bunny_pair_registers_by_default_and_is_unreliable_at_5_cm() {
    let Some(dir) = shared_dir().map(|d| d.join("data/bunny_pcl")) else {
        eprintln!(
            "SKIPPED the_real_bunny_pair_registers_by_default_and_is_unreliable_at_5_cm: ../shared not found"
        );
        return;
    };
    let ref_ = se3et_cloud::io::read(dir.join("bun4.pcd")).unwrap();
    let src = se3et_cloud::io::read(dir.join("bun0.pcd")).unwrap();
    let values: Vec<f64> = std::fs::read_to_string(dir.join("T_bun4_bun0.txt"))
        .unwrap()
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    let gt = se3et_geometry::se3::isometry_from_matrix(&nalgebra::Matrix4::from_row_slice(&values))
        .unwrap();
    let result = register_fpfh(&ref_, &src, &FpfhPipelineConfig::default()).unwrap();
    let (rre, rte) = (
        rre_deg(&result.ref_from_src, &gt),
        rte_m(&result.ref_from_src, &gt),
    );
    assert!(rre < 5.0 && rte < 0.01, "RRE {rre} RTE {rte}");
    assert!(result.reliable, "{:?}", result.warnings);
    let coarse = FpfhPipelineConfig {
        voxel_size: VoxelSize::Fixed(0.05),
        ..FpfhPipelineConfig::default()
    };
    let result = register_fpfh(&ref_, &src, &coarse).unwrap();
    assert!(
        !result.reliable && warned(&result, "too coarse"),
        "{:?}",
        result.warnings
    );
}

#[test]
fn two_patches_of_one_plane_are_degenerate() {
    let plane: Vec<[f32; 3]> = (0..80 * 60)
        .map(|k| [(k % 80) as f32 * 0.01, (k / 80) as f32 * 0.01, 0.0])
        .collect();
    let ref_: Vec<[f32; 3]> = plane.iter().filter(|p| p[0] < 0.6).copied().collect();
    let src: Vec<[f32; 3]> = plane.iter().filter(|p| p[0] >= 0.2).copied().collect();
    let result = register_fpfh(
        &PointCloud::from_points(ref_),
        &moved(&src, &motion()),
        &FpfhPipelineConfig::default(),
    )
    .unwrap();
    assert!(
        !result.reliable && warned(&result, "plane"),
        "{:?} {:?}",
        result.warnings,
        result.plausibility
    );
}

#[test]
fn a_line_is_degenerate() {
    let line: Vec<[f32; 3]> = (0..400).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
    let result = register_fpfh(
        &PointCloud::from_points(line.clone()),
        &moved(&line, &motion()),
        &FpfhPipelineConfig::default(),
    )
    .unwrap();
    assert!(
        !result.reliable && warned(&result, "line"),
        "{:?} {:?}",
        result.warnings,
        result.plausibility
    );
}

#[test]
fn scans_that_do_not_overlap_are_unreliable() {
    // Two halves of the demo scan, far apart in it: no overlap whatever the pose.
    let cloud = demo("ref.npy");
    let mid = {
        let mut x: Vec<f32> = cloud.points.iter().map(|p| p[0]).collect();
        x.sort_by(f32::total_cmp);
        x[x.len() / 2]
    };
    let left: Vec<[f32; 3]> = cloud
        .points
        .iter()
        .filter(|p| p[0] < mid - 0.5)
        .copied()
        .collect();
    let right: Vec<[f32; 3]> = cloud
        .points
        .iter()
        .filter(|p| p[0] > mid + 0.5)
        .copied()
        .collect();
    let result = register_fpfh(
        &PointCloud::from_points(left),
        &moved(&right, &motion()),
        &FpfhPipelineConfig::default(),
    )
    .unwrap();
    assert!(!result.reliable, "{:?}", result.plausibility);
    assert!(!result.warnings.is_empty());
}
