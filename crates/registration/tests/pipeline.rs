//! The global FPFH pipeline on the demo pair (ground truth in data/demo/ref_from_src.txt), on bad
//! input, and its automatic voxel size and plausibility checks on real and constructed scans: an
//! object scan, a plane, a line, scans that do not overlap.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix4, Translation3, UnitQuaternion, Vector3};
use se3et_cloud::PointCloud;
use se3et_registration::RegistrationError;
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

fn demo_gt() -> Isometry3<f64> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/demo/ref_from_src.txt");
    let values: Vec<f64> = std::fs::read_to_string(path)
        .unwrap()
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    se3et_geometry::se3::isometry_from_matrix(&Matrix4::from_row_slice(&values)).unwrap()
}

/// `<workspace>/../shared`, or `SE3ET_SHARED`.
fn shared_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("SE3ET_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared"));
    dir.is_dir().then_some(dir)
}

fn moved(cloud: &PointCloud, t: &Isometry3<f64>) -> PointCloud {
    PointCloud::from_points(se3et_geometry::se3::transform_points(t, &cloud.points))
}

#[test]
fn demo_pair_registers_within_a_few_degrees_and_centimetres_of_the_ground_truth() {
    let (ref_, src) = (demo("ref.npy"), demo("src.npy"));
    let result = register_fpfh(&ref_, &src, &FpfhPipelineConfig::default()).unwrap();
    let gt = demo_gt();
    let (rre, rte) = (
        rre_deg(&result.ref_from_src, &gt),
        rte_m(&result.ref_from_src, &gt),
    );
    eprintln!("demo: RRE {rre:.3} deg, RTE {rte:.4} m, {result:?}");
    assert!(rre < 3.0 && rte < 0.1, "RRE {rre} RTE {rte}");
    assert!(result.reliable, "{:?}", result.warnings);
    assert_eq!(result.method, "fpfh");
    for stage in [
        "voxel", "normals", "fpfh", "matching", "ransac", "icp", "total",
    ] {
        assert!(
            result.timings_ms.contains_key(stage),
            "missing timing {stage}"
        );
    }
    let corr = result.correspondences.as_ref().unwrap();
    assert_eq!(corr.ref_points.len(), result.num_correspondences);
}

#[test]
fn a_randomly_rotated_src_is_registered_as_well_since_fpfh_is_rotation_invariant() {
    let (ref_, src) = (demo("ref.npy"), demo("src.npy"));
    let rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 2.4)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -1.0);
    let motion = Isometry3::from_parts(Translation3::new(0.3, -1.0, 0.5), rotation);
    let src_moved = moved(&src, &motion);
    let result = register_fpfh(&ref_, &src_moved, &FpfhPipelineConfig::default()).unwrap();
    // p_ref = gt p_src = gt motion^-1 p_src_moved.
    let gt = demo_gt() * motion.inverse();
    let (rre, rte) = (
        rre_deg(&result.ref_from_src, &gt),
        rte_m(&result.ref_from_src, &gt),
    );
    assert!(rre < 3.0 && rte < 0.1, "RRE {rre} RTE {rte}");
}

#[test]
fn the_same_seed_gives_the_same_estimate() {
    let (ref_, src) = (demo("ref.npy"), demo("src.npy"));
    let config = FpfhPipelineConfig {
        seed: 7,
        icp_refine: false,
        ..FpfhPipelineConfig::default()
    };
    let a = register_fpfh(&ref_, &src, &config).unwrap();
    let b = register_fpfh(&ref_, &src, &config).unwrap();
    assert_eq!(a.ref_from_src, b.ref_from_src);
    assert_eq!(a.num_correspondences, b.num_correspondences);
    assert!(!a.timings_ms.contains_key("icp"));
}

#[test]
fn identical_clouds_give_the_identity_flagged_reliable_with_a_warning() {
    let ref_ = demo("ref.npy");
    let result = register_fpfh(&ref_, &ref_, &FpfhPipelineConfig::default()).unwrap();
    let id = Isometry3::identity();
    assert!(rre_deg(&result.ref_from_src, &id) < 0.1 && rte_m(&result.ref_from_src, &id) < 0.005);
    assert!(result.reliable && result.fitness > 0.99 && result.inlier_ratio > 0.9);
    assert!(result.warnings.iter().any(|w| w.contains("same cloud")));
}

#[test]
fn clouds_without_overlap_are_flagged_unreliable_not_silently_accepted() {
    // A flat floor patch against a sphere: nothing in common.
    let floor: Vec<[f32; 3]> = (0..4000)
        .map(|i| [(i % 80) as f32 * 0.025, (i / 80) as f32 * 0.025, 0.0])
        .collect();
    let sphere: Vec<[f32; 3]> = (0..4000)
        .map(|i| {
            let (u, v) = ((i % 80) as f32 / 80.0, (i / 80) as f32 / 50.0);
            let (theta, phi) = (u * std::f32::consts::TAU, v * std::f32::consts::PI);
            [
                0.3 * phi.sin() * theta.cos(),
                0.3 * phi.sin() * theta.sin() + 5.0,
                0.3 * phi.cos(),
            ]
        })
        .collect();
    let result = register_fpfh(
        &PointCloud::from_points(floor),
        &PointCloud::from_points(sphere),
        &FpfhPipelineConfig::default(),
    );
    match result {
        Ok(r) => {
            assert!(!r.reliable, "{r:?}");
            assert!(!r.warnings.is_empty());
        }
        Err(e) => assert!(
            matches!(e, RegistrationError::TooFewCorrespondences { .. }),
            "{e}"
        ),
    }
}

#[test]
fn empty_tiny_and_non_finite_clouds_give_typed_errors() {
    let ref_ = demo("ref.npy");
    let config = FpfhPipelineConfig::default();
    let empty = PointCloud::default();
    assert!(matches!(
        register_fpfh(&ref_, &empty, &config),
        Err(RegistrationError::EmptyInput { .. })
    ));
    let two = PointCloud::from_points(vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
    assert!(matches!(
        register_fpfh(&two, &ref_, &config),
        Err(RegistrationError::TooFewPoints { got: 2, .. })
    ));
    let mut nan = ref_.clone();
    nan.points[10][1] = f32::NAN;
    assert!(matches!(
        register_fpfh(&ref_, &nan, &config),
        Err(RegistrationError::NonFinite { index: 10, .. })
    ));
    let bad_voxel = FpfhPipelineConfig {
        voxel_size: VoxelSize::Fixed(0.0),
        ..config
    };
    assert!(matches!(
        register_fpfh(&ref_, &ref_, &bad_voxel),
        Err(RegistrationError::InvalidConfig { .. })
    ));
}

#[test]
fn registration_result_json_has_the_contract_fields_and_round_trips() {
    let t = Isometry3::from_parts(
        Translation3::new(0.1, 0.2, 0.3),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.5),
    );
    let result = RegistrationResult {
        ref_from_src: t,
        method: "fpfh".into(),
        num_correspondences: 12,
        inlier_ratio: 0.25,
        timings_ms: [("total".to_string(), 3.5)].into_iter().collect(),
        reliable: true,
        warnings: vec![],
        fitness: 0.5,
        inlier_rmse_m: 0.01,
        voxel_size_m: 0.05,
        voxel_size_source: VoxelSource::User,
        scale_factor: 1.0,
        plausibility: None,
        correspondences: None,
        hypotheses: Vec::new(),
    };
    let json = serde_json::to_value(&result).unwrap();
    let rows = json["ref_from_src"].as_array().unwrap();
    assert_eq!(rows.len(), 4);
    assert!((rows[0][3].as_f64().unwrap() - 0.1).abs() < 1e-12);
    assert_eq!(rows[3], serde_json::json!([0.0, 0.0, 0.0, 1.0]));
    for key in [
        "method",
        "num_correspondences",
        "inlier_ratio",
        "timings_ms",
        "reliable",
    ] {
        assert!(json.get(key).is_some(), "{key}");
    }
    let back: RegistrationResult = serde_json::from_value(json).unwrap();
    assert!((back.ref_from_src.translation.vector - t.translation.vector).norm() < 1e-12);
    assert!(back.ref_from_src.rotation.angle_to(&t.rotation) < 1e-9);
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
    let src_cloud = moved(&PointCloud::from_points(src), &gt.inverse());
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
        &moved(&PointCloud::from_points(src), &motion()),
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
        &moved(&PointCloud::from_points(line.clone()), &motion()),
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
        &moved(&PointCloud::from_points(right), &motion()),
        &FpfhPipelineConfig::default(),
    )
    .unwrap();
    assert!(!result.reliable, "{:?}", result.plausibility);
    assert!(!result.warnings.is_empty());
}

#[test]
fn correspondence_indices_name_the_nearest_input_points_as_brute_force_does() {
    let ref_cloud = demo("ref.npy");
    let src_cloud = demo("src.npy");
    let result = register_fpfh(&ref_cloud, &src_cloud, &FpfhPipelineConfig::default()).unwrap();
    let matches = result.correspondences.as_ref().unwrap();
    let indices = matches
        .nearest_indices(&ref_cloud.points, &src_cloud.points)
        .unwrap();
    assert_eq!(indices.len(), matches.ref_points.len());
    assert!(indices.len() > 100, "{} correspondences", indices.len());
    let brute = |cloud: &[[f32; 3]], q: &[f32; 3]| {
        (0..cloud.len())
            .min_by(|&a, &b| {
                let d = |i: usize| se3et_cloud::neighbors::squared_distance(&cloud[i], q);
                d(a).total_cmp(&d(b)).then(a.cmp(&b))
            })
            .unwrap()
    };
    for (k, [r, s]) in indices.iter().enumerate().step_by(7) {
        assert_eq!(
            *r,
            brute(&ref_cloud.points, &matches.ref_points[k]),
            "ref side of {k}"
        );
        assert_eq!(
            *s,
            brute(&src_cloud.points, &matches.src_points[k]),
            "src side of {k}"
        );
    }
    // An empty cloud against existing correspondences is an error, not index 0.
    assert!(matches!(
        matches.nearest_indices(&[], &src_cloud.points),
        Err(RegistrationError::TooFewPoints { got: 0, .. })
    ));
}
