//! Metrics against analytic cases.

use nalgebra::{Isometry3, Matrix4, Matrix6, Translation3, UnitQuaternion, Vector3};
use se3et_registration::metrics::{
    COVARIANCE_ERROR_THRESHOLD, ThreeDMatchPairEvaluation, covariance_error, evaluator_rmse,
    feature_matching_recall, inlier_ratio, rre_deg, rre_deg_from_matrices, rte_m,
    summarize_3dmatch, summarize_kitti,
};

fn iso(axis_angle: [f64; 3], t: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_scaled_axis(Vector3::from(axis_angle)),
    )
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn identity_estimates_have_zero_error_everywhere() {
    let gt = iso([0.3, -1.2, 0.4], [1.0, 2.0, -0.5]);
    assert!(rre_deg(&gt, &gt) < 1e-6);
    assert_eq!(rte_m(&gt, &gt), 0.0);
    let info = Matrix6::identity() * 3.0;
    assert!(covariance_error(&gt, &gt.to_homogeneous(), &info) < 1e-20);
    let src = [[0.1f32, 0.2, 0.3], [1.0, -1.0, 2.0]];
    assert!(evaluator_rmse(&src, &gt, &gt) < 1e-12);
}

#[test]
fn known_rotations_and_translations_give_their_angle_and_distance() {
    let gt = iso([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]);
    for deg in [0.5, 10.0, 90.0, 179.0] {
        let est = iso([0.0, 0.0, f64::to_radians(deg)], [0.0, 0.0, 0.0]);
        assert!(close(rre_deg(&est, &gt), deg, 1e-6), "{deg}");
    }
    let base = iso([0.1, 0.2, 0.3], [0.5, 0.5, 0.5]);
    let est = iso([0.1, 0.2, 0.3], [0.5, 0.8, 0.1]);
    assert!(close(rte_m(&est, &base), 0.5, 1e-12));
    // RRE of a relative rotation is the same whatever the common frame.
    let a = iso([0.4, 0.0, 0.0], [0.0; 3]);
    let r = iso([0.0, 0.3, 0.0], [0.0; 3]);
    assert!(close(rre_deg(&(a * r), &a), 0.3f64.to_degrees(), 1e-9));
}

#[test]
fn rre_from_raw_matrices_projects_the_slightly_non_orthonormal_ground_truth() {
    let est = iso([0.2, 0.1, -0.3], [0.0; 3]).to_homogeneous();
    // The gt.log situation: entries rounded, |RᵀR − I| ≈ 1e-5 (here a uniform 0.99998 scale).
    let mut gt = est;
    for r in 0..3 {
        for c in 0..3 {
            gt[(r, c)] *= 0.99998;
        }
    }
    assert!(rre_deg_from_matrices(&est, &gt) < 1e-6);
    // The unprojected formula on the same matrices has an error floor.
    let raw = ((est.fixed_view::<3, 3>(0, 0).transpose() * gt.fixed_view::<3, 3>(0, 0)).trace()
        - 1.0)
        / 2.0;
    assert!(raw.clamp(-1.0, 1.0).acos().to_degrees() > 0.3);
}

#[test]
fn covariance_error_matches_a_hand_computed_quadratic_form() {
    // ΔT = T_gt⁻¹ T_est = rotation θ about +y with translation (a, 0, 0):
    // q = (cos θ/2, 0, sin θ/2, 0), so er = [a, 0, 0, 0, sin θ/2, 0] and with Σ00 = s0,
    // Σ44 = s4, Σ04 = Σ40 = c: err = (s0 a² + 2 c a sin(θ/2) + s4 sin²(θ/2)) / s0.
    let (theta, a) = (0.1f64, 0.07f64);
    let (s0, s4, c) = (5000.0, 20000.0, 3000.0);
    let mut info = Matrix6::identity() * 7.0;
    info[(0, 0)] = s0;
    info[(4, 4)] = s4;
    info[(0, 4)] = c;
    info[(4, 0)] = c;
    let delta = Isometry3::from_parts(
        Translation3::new(a, 0.0, 0.0),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, theta, 0.0)),
    );
    let gt = iso([0.5, -0.4, 1.1], [0.3, -2.0, 1.0]);
    let est = gt * delta;
    let h = (theta / 2.0).sin();
    let expected = (s0 * a * a + 2.0 * c * a * h + s4 * h * h) / s0;
    let got = covariance_error(&est, &gt.to_homogeneous(), &info);
    assert!(close(got, expected, 1e-9 * expected), "{got} vs {expected}");
    // The opposite rotation flips the sign of the cross term (q_y = −sin θ/2, w stays ≥ 0).
    let est_neg = gt
        * Isometry3::from_parts(
            Translation3::new(a, 0.0, 0.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, -theta, 0.0)),
        );
    let expected_neg = (s0 * a * a - 2.0 * c * a * h + s4 * h * h) / s0;
    assert!(close(
        covariance_error(&est_neg, &gt.to_homogeneous(), &info),
        expected_neg,
        1e-9
    ));
    // A pure 0.2 m translation error along x gives exactly Σ00·0.04/Σ00 = 0.2², which is not
    // accepted (the test is strict).
    let shifted = gt * Isometry3::translation(0.2, 0.0, 0.0);
    let e = covariance_error(&shifted, &gt.to_homogeneous(), &info);
    assert!(close(e, COVARIANCE_ERROR_THRESHOLD, 1e-12));
    // A singular GT matrix gives NaN, never a spurious acceptance.
    assert!(covariance_error(&gt, &Matrix4::zeros(), &info).is_nan());
}

#[test]
fn inlier_ratio_counts_residuals_strictly_below_the_radius() {
    let gt = iso([0.0, 0.0, 0.5], [1.0, 0.0, 0.0]);
    let src = [
        [0.0f32, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [2.0, 2.0, 2.0],
    ];
    let mut ref_: Vec<[f32; 3]> = src
        .iter()
        .map(|p| {
            let q = gt * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    ref_[1][2] += 0.05; // inlier at 0.1 m
    ref_[2][2] += 0.15; // outlier
    ref_[3][0] += 5.0; // outlier
    assert!(close(inlier_ratio(&ref_, &src, &gt, 0.1), 0.5, 1e-12));
    assert!(close(inlier_ratio(&ref_, &src, &gt, 0.2), 0.75, 1e-12));
    assert_eq!(inlier_ratio(&[], &[], &gt, 0.1), 0.0);
    assert!(close(
        feature_matching_recall(&[0.0, 0.05, 0.049, 0.3], 0.05),
        0.5,
        1e-12
    ));
}

#[test]
fn evaluator_rmse_of_a_pure_offset_is_the_offset_length() {
    let gt = iso([0.2, 0.3, 0.4], [1.0, -1.0, 0.5]);
    // T_gt⁻¹ T_est = translation d: every point moves by exactly |d|.
    let d = Vector3::new(0.03, -0.04, 0.0);
    let est = gt * Isometry3::translation(d.x, d.y, d.z);
    let src = [[0.0f32, 0.0, 0.0], [3.0, 1.0, -2.0], [10.0, 0.0, 0.0]];
    assert!(close(evaluator_rmse(&src, &est, &gt), 0.05, 1e-9));
    // A rotation about the origin moves points in proportion to their distance from the axis.
    let est = gt * iso([0.0, 0.0, 0.01], [0.0; 3]);
    let src = [[1.0f32, 0.0, 0.0], [3.0, 0.0, 0.0]];
    let chord = |r: f64| 2.0 * r * (0.005f64).sin();
    assert!(close(
        evaluator_rmse(&src, &est, &gt),
        (chord(1.0) + chord(3.0)) / 2.0,
        1e-9
    ));
}

fn pair(
    scene: &str,
    ref_id: usize,
    src_id: usize,
    ir: f64,
    err: f64,
    rre: f64,
) -> ThreeDMatchPairEvaluation {
    ThreeDMatchPairEvaluation {
        scene: scene.to_string(),
        ref_id,
        src_id,
        inlier_ratio: ir,
        covariance_error: err,
        rre_deg: rre,
        rte_m: rre / 100.0,
    }
}

#[test]
fn threedmatch_summary_averages_per_scene_and_skips_consecutive_pairs_for_recall() {
    let pairs = vec![
        // Scene a: 3 recall pairs, 2 accepted; the consecutive pair 0-1 is ignored by RR even
        // though it failed, but it counts for IR and FMR.
        pair("a", 0, 1, 0.01, 1.0, 50.0),
        pair("a", 0, 2, 0.20, 0.01, 2.0),
        pair("a", 0, 3, 0.10, 0.03, 4.0),
        pair("a", 1, 5, 0.30, 0.5, 30.0),
        // Scene b: one recall pair, accepted.
        pair("b", 2, 7, 0.04, 0.0399, 1.0),
    ];
    let s = summarize_3dmatch(&pairs);
    assert_eq!((s.num_pairs, s.num_recall_pairs, s.num_scenes), (5, 4, 2));
    assert!(close(s.registration_recall, (2.0 / 3.0 + 1.0) / 2.0, 1e-12));
    assert!(close(
        s.inlier_ratio,
        ((0.01 + 0.2 + 0.1 + 0.3) / 4.0 + 0.04) / 2.0,
        1e-12
    ));
    assert!(close(
        s.feature_matching_recall,
        (3.0 / 4.0 + 0.0) / 2.0,
        1e-12
    ));
    assert!(close(s.rre_deg, (3.0 + 1.0) / 2.0, 1e-12));
    assert!(close(s.rte_m, (0.03 + 0.01) / 2.0, 1e-12));
    // The pair-averaged recall would differ (3/4), which is what scene averaging guards against.
    assert!(!close(s.registration_recall, 0.75, 1e-3));
}

#[test]
fn kitti_summary_accepts_below_five_degrees_and_two_metres() {
    let s = summarize_kitti(&[(1.0, 0.1), (4.9, 1.9), (5.0, 0.1), (0.5, 2.5)]);
    assert_eq!((s.num_pairs, s.num_accepted), (4, 2));
    assert!(close(s.registration_recall, 0.5, 1e-12));
    assert!(close(s.rre_deg, 2.95, 1e-12));
    assert!(close(s.rte_m, 1.0, 1e-12));
    assert!(summarize_kitti(&[]).registration_recall.is_nan());
}
