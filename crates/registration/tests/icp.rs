//! ICP: recovery of known motions on a real fragment and on planar scenes, bad input.

use std::path::PathBuf;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use se3et_geometry::se3::transform_points;
use se3et_registration::RegistrationError;
use se3et_registration::icp::{Icp, IcpConfig, IcpMethod};
use se3et_registration::metrics::{rre_deg, rte_m};
use se3et_registration::normals::{NormalConfig, estimate_normals};

fn demo(name: &str) -> Vec<[f32; 3]> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/demo")
        .join(name);
    se3et_cloud::io::read(&path).unwrap().points
}

fn demo_gt() -> Isometry3<f64> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data/demo/ref_from_src.txt");
    let text = std::fs::read_to_string(path).unwrap();
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    let m = nalgebra::Matrix4::from_row_slice(&v);
    se3et_geometry::se3::isometry_from_matrix(&m).unwrap()
}

fn motion(axis_angle: [f64; 3], t: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_scaled_axis(Vector3::from(axis_angle)),
    )
}

/// The src points within 0.8 m (in x and y) of the cloud's centroid, every second one.
fn demo_crop() -> Vec<[f32; 3]> {
    let pts = demo("src.npy");
    let c = pts.iter().fold([0.0f64; 3], |a, p| {
        [a[0] + p[0] as f64, a[1] + p[1] as f64, a[2] + p[2] as f64]
    });
    let c = c.map(|v| v / pts.len() as f64);
    pts.into_iter()
        .filter(|p| (p[0] as f64 - c[0]).abs() < 0.8 && (p[1] as f64 - c[1]).abs() < 0.8)
        .step_by(2)
        .collect()
}

#[test]
fn icp_recovers_a_small_known_motion_on_a_real_fragment_crop() {
    let src = demo_crop();
    assert!(src.len() > 1000, "crop has {} points", src.len());
    // ref = T · src: ICP from the identity must find T (3 degrees, 4 cm).
    let truth = motion([0.03, -0.04, 0.02], [0.02, -0.03, 0.02]);
    let ref_ = transform_points(&truth, &src);
    let normals = estimate_normals(&ref_, &NormalConfig::default()).unwrap();
    for method in [IcpMethod::PointToPoint, IcpMethod::PointToPlane] {
        let icp = Icp::new(IcpConfig {
            max_correspondence_distance_m: 0.1,
            max_iterations: 60,
            method,
            ..IcpConfig::default()
        })
        .unwrap();
        let r = icp
            .run(&src, &ref_, Some(&normals), &Isometry3::identity())
            .unwrap();
        assert!(
            rre_deg(&r.ref_from_src, &truth) < 0.05,
            "{method:?}: RRE {}",
            rre_deg(&r.ref_from_src, &truth)
        );
        assert!(
            rte_m(&r.ref_from_src, &truth) < 2e-3,
            "{method:?}: RTE {}",
            rte_m(&r.ref_from_src, &truth)
        );
        assert!(r.fitness > 0.999 && r.inlier_rmse < 2e-3);
        assert!(r.converged);
        assert_eq!(r.history.len(), r.num_iterations + 1);
        assert!(r.history[0].fitness < r.fitness || r.history[0].inlier_rmse > r.inlier_rmse);
    }
}

#[test]
fn icp_on_the_demo_pair_matches_open3d_registration_icp() {
    let (src, ref_) = (demo("src.npy"), demo("ref.npy"));
    let gt = demo_gt();
    let init = gt * motion([0.02, 0.01, -0.02], [0.03, 0.0, -0.02]);
    let r = Icp::new(IcpConfig::default())
        .unwrap()
        .run(&src, &ref_, None, &init)
        .unwrap();
    // Second answer: Open3D 0.20.0 `registration_icp(src, ref, 0.05, init,
    // TransformationEstimationPointToPoint(False), ICPConvergenceCriteria(1e-6, 1e-6, 30))` on the
    // same float64-converted clouds and init gives fitness 0.4743308468626591, inlier RMSE
    // 0.02170838328124476, and against the GT RRE 1.254146758520764 deg, RTE 0.07158360986334793 m
    // (point-to-point ICP slides on this mostly planar pair; from the GT itself it drifts too).
    assert_eq!(r.num_iterations, 30);
    assert!(
        (r.fitness - 0.4743308468626591).abs() < 2e-4,
        "fitness {}",
        r.fitness
    );
    assert!(
        (r.inlier_rmse - 0.02170838328124476).abs() < 1e-5,
        "rmse {}",
        r.inlier_rmse
    );
    assert!((rre_deg(&r.ref_from_src, &gt) - 1.254146758520764).abs() < 1e-2);
    assert!((rte_m(&r.ref_from_src, &gt) - 0.07158360986334793).abs() < 1e-4);
}

/// Three orthogonal planes (a room corner) sampled every 2 cm, with their exact normals.
fn corner() -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut pts = Vec::new();
    let mut normals = Vec::new();
    for i in 0..50 {
        for j in 0..50 {
            let (a, b) = (i as f32 * 0.02, j as f32 * 0.02);
            pts.extend([[a, b, 0.0], [a, 0.0, b + 0.02], [0.0, a + 0.02, b + 0.02]]);
            normals.extend([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]);
        }
    }
    (pts, normals)
}

#[test]
fn point_to_plane_converges_in_fewer_iterations_on_a_planar_scene() {
    let (ref_, normals) = corner();
    let truth = motion([0.02, 0.03, -0.02], [0.03, -0.02, 0.04]);
    // src sampled on the same planes but offset by half a grid step, then moved by T⁻¹.
    let shifted: Vec<[f32; 3]> = ref_
        .iter()
        .map(|p| p.map(|v| if v > 0.0 { v + 0.01 } else { v }))
        .collect();
    let src = transform_points(&truth.inverse(), &shifted);
    let run = |method| {
        Icp::new(IcpConfig {
            max_correspondence_distance_m: 0.15,
            max_iterations: 100,
            method,
            ..IcpConfig::default()
        })
        .unwrap()
        .run(&src, &ref_, Some(&normals), &Isometry3::identity())
        .unwrap()
    };
    let p2p = run(IcpMethod::PointToPoint);
    let p2l = run(IcpMethod::PointToPlane);
    assert!(p2l.converged);
    assert!(
        rre_deg(&p2l.ref_from_src, &truth) < 0.1,
        "RRE {}",
        rre_deg(&p2l.ref_from_src, &truth)
    );
    assert!(
        rte_m(&p2l.ref_from_src, &truth) < 0.01,
        "RTE {}",
        rte_m(&p2l.ref_from_src, &truth)
    );
    assert!(
        p2l.num_iterations < p2p.num_iterations,
        "point-to-plane {} vs point-to-point {} iterations",
        p2l.num_iterations,
        p2p.num_iterations
    );
}

#[test]
fn icp_is_deterministic_across_thread_counts() {
    let (ref_, normals) = corner();
    let src = transform_points(&motion([0.01, 0.0, 0.02], [0.01, 0.02, 0.0]), &ref_);
    let icp = Icp::new(IcpConfig {
        method: IcpMethod::PointToPlane,
        ..IcpConfig::default()
    })
    .unwrap();
    let run = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                icp.run(&src, &ref_, Some(&normals), &Isometry3::identity())
                    .unwrap()
            })
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
}

#[test]
fn empty_degenerate_and_bad_input_do_not_panic() {
    let icp = Icp::new(IcpConfig::default()).unwrap();
    let id = Isometry3::identity();
    let pts = vec![[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    assert!(matches!(
        icp.run(&[], &pts, None, &id),
        Err(RegistrationError::EmptyInput { what: "src_points" })
    ));
    assert!(matches!(
        icp.run(&pts, &[], None, &id),
        Err(RegistrationError::EmptyInput { what: "ref_points" })
    ));
    let mut bad = pts.clone();
    bad[1][2] = f32::NAN;
    assert!(matches!(
        icp.run(&bad, &pts, None, &id),
        Err(RegistrationError::NonFinite {
            what: "src_points",
            index: 1
        })
    ));
    let p2l = Icp::new(IcpConfig {
        method: IcpMethod::PointToPlane,
        ..IcpConfig::default()
    })
    .unwrap();
    assert!(matches!(
        p2l.run(&pts, &pts, None, &id),
        Err(RegistrationError::MissingNormals)
    ));
    assert!(matches!(
        p2l.run(&pts, &pts, Some(&[[0.0, 0.0, 1.0]]), &id),
        Err(RegistrationError::LengthMismatch { .. })
    ));
    let nan_init = Isometry3::translation(f64::NAN, 0.0, 0.0);
    assert!(matches!(
        icp.run(&pts, &pts, None, &nan_init),
        Err(RegistrationError::NonFinite { .. })
    ));
    assert!(matches!(
        Icp::new(IcpConfig {
            max_correspondence_distance_m: -1.0,
            ..IcpConfig::default()
        }),
        Err(RegistrationError::InvalidConfig { .. })
    ));

    // All src points identical: the fit is undetermined, the pose stays put, no panic.
    let same = vec![[0.01f32, 0.0, 0.0]; 20];
    let r = icp.run(&same, &pts, None, &id).unwrap();
    assert!(r.converged && r.fitness == 1.0);
    let r = p2l
        .run(&same, &pts, Some(&[[0.0, 0.0, 1.0]; 3]), &id)
        .unwrap();
    assert!(r.converged);
    // Nothing within the correspondence distance: fitness 0, identity, stops at once.
    let far = vec![
        [10.0f32, 10.0, 10.0],
        [11.0, 10.0, 10.0],
        [10.0, 11.0, 10.0],
    ];
    let r = icp.run(&far, &pts, None, &id).unwrap();
    assert_eq!((r.fitness, r.inlier_rmse, r.num_iterations), (0.0, 0.0, 1));
    assert_eq!(r.ref_from_src, id);
    // A single ref point and collinear src points.
    let line: Vec<[f32; 3]> = (0..10).map(|k| [k as f32 * 0.001, 0.0, 0.0]).collect();
    let r = icp.run(&line, &[[0.0, 0.0, 0.0]], None, &id).unwrap();
    assert!(
        r.ref_from_src
            .translation
            .vector
            .iter()
            .all(|v| v.is_finite())
    );
}
