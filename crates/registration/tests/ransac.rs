//! Correspondence RANSAC: recovery under outliers, determinism, bad input.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use se3et_registration::RegistrationError;
use se3et_registration::ransac::{CorrespondenceRansac, RansacConfig};

/// `n` correspondences in a 2 m cube, a share `inlier_ratio` of them exact up to 1 cm noise
/// under `gt`, the rest pointing at uniform random positions.
fn problem(
    n: usize,
    inlier_ratio: f64,
    gt: &Isometry3<f64>,
    seed: u64,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let num_inliers = (n as f64 * inlier_ratio).round() as usize;
    let mut src = Vec::with_capacity(n);
    let mut ref_ = Vec::with_capacity(n);
    for k in 0..n {
        let p = nalgebra::Point3::new(
            rng.random::<f64>() * 2.0,
            rng.random::<f64>() * 2.0,
            rng.random::<f64>() * 2.0,
        );
        let q = if k < num_inliers {
            gt * p
                + Vector3::new(
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                ) * 0.02
        } else {
            nalgebra::Point3::new(
                rng.random::<f64>() * 4.0 - 1.0,
                rng.random::<f64>() * 4.0 - 1.0,
                rng.random::<f64>() * 4.0 - 1.0,
            )
        };
        src.push([p.x as f32, p.y as f32, p.z as f32]);
        ref_.push([q.x as f32, q.y as f32, q.z as f32]);
    }
    (src, ref_)
}

fn rre_deg(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    a.rotation.angle_to(&b.rotation).to_degrees()
}

fn rte_m(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

fn gt_from(axis_angle: [f64; 3], t: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_scaled_axis(Vector3::from(axis_angle)),
    )
}

fn ransac(max_iterations: usize, seed: u64) -> CorrespondenceRansac {
    CorrespondenceRansac::new(RansacConfig {
        max_iterations,
        seed,
        ..RansacConfig::three_d_match()
    })
    .unwrap()
}

proptest! {
    // Seeded like every other property test here: a random seed made this one a flaky gate.
    #![proptest_config(ProptestConfig { cases: 6, rng_seed: proptest::test_runner::RngSeed::Fixed(11), ..ProptestConfig::default() })]

    #[test]
    fn ransac_recovers_ground_truth_at_fifty_and_eighty_percent_outliers(
        aa in prop::array::uniform3(-2.0f64..2.0),
        t in prop::array::uniform3(-1.0f64..1.0),
        seed in 0u64..1000,
    ) {
        let gt = gt_from(aa, t);
        for (ratio, iterations) in [(0.5, 2_000), (0.2, 5_000)] {
            let (src, ref_) = problem(1000, ratio, &gt, seed);
            let result = ransac(iterations, seed).run_paired(&src, &ref_).unwrap();
            prop_assert!(rre_deg(&result.ref_from_src, &gt) < 1.0, "ratio {ratio}: RRE {}", rre_deg(&result.ref_from_src, &gt));
            prop_assert!(rte_m(&result.ref_from_src, &gt) < 0.02);
            // Every true inlier lies within 0.05 m of the truth, so the estimate finds most of them.
            prop_assert!(result.inlier_ratio >= ratio * 0.9 && result.inlier_ratio <= ratio + 0.02);
            prop_assert!(result.inlier_rmse > 0.0 && result.inlier_rmse < 0.05);
        }
    }

    #[test]
    fn ransac_recovers_ground_truth_at_ninety_five_percent_outliers(
        aa in prop::array::uniform3(-2.0f64..2.0),
        t in prop::array::uniform3(-1.0f64..1.0),
        seed in 0u64..1000,
    ) {
        // 25 inliers among 500: a clean sample has probability 1.25e-4, so 50k iterations
        // fail with probability e^-6 per case.
        let gt = gt_from(aa, t);
        let (src, ref_) = problem(500, 0.05, &gt, seed);
        let result = ransac(50_000, seed).run_paired(&src, &ref_).unwrap();
        prop_assert!(rre_deg(&result.ref_from_src, &gt) < 2.0);
        prop_assert!(rte_m(&result.ref_from_src, &gt) < 0.05);
        prop_assert!(result.num_inliers >= 20);
        prop_assert_eq!(result.num_iterations, 50_000);
        prop_assert!(!result.early_stopped);
    }
}

#[test]
fn ransac_is_deterministic_for_a_seed_across_runs_and_thread_counts() {
    let gt = gt_from([0.3, -0.5, 1.0], [0.2, 0.0, -0.4]);
    let (src, ref_) = problem(2000, 0.3, &gt, 7);
    for confidence in [None, Some(0.999)] {
        let r = CorrespondenceRansac::new(RansacConfig {
            max_iterations: 4000,
            confidence,
            seed: 42,
            ..RansacConfig::three_d_match()
        })
        .unwrap();
        let first = r.run_paired(&src, &ref_).unwrap();
        assert_eq!(first, r.run_paired(&src, &ref_).unwrap());
        for threads in [1, 2, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let in_pool = pool.install(|| r.run_paired(&src, &ref_).unwrap());
            assert_eq!(
                first, in_pool,
                "{threads} threads, confidence {confidence:?}"
            );
        }
    }
    // A different seed draws different samples: without the refit (which lands on the same
    // inlier set) the winning sample's fit differs in its bits.
    let unrefined = |seed| {
        CorrespondenceRansac::new(RansacConfig {
            max_iterations: 4000,
            refit_on_inliers: false,
            seed,
            ..RansacConfig::three_d_match()
        })
        .unwrap()
        .run_paired(&src, &ref_)
        .unwrap()
    };
    let (base, other) = (unrefined(42), unrefined(43));
    assert!(rre_deg(&other.ref_from_src, &gt) < 1.0);
    assert_ne!(other.ref_from_src, base.ref_from_src);
}

#[test]
fn early_stop_follows_the_open3d_confidence_rule() {
    let gt = gt_from([0.0, 0.8, 0.1], [1.0, 0.0, 0.0]);
    let (src, ref_) = problem(1000, 0.5, &gt, 3);
    let r = CorrespondenceRansac::new(RansacConfig {
        confidence: Some(0.999),
        refit_on_inliers: false,
        ..RansacConfig::three_d_match()
    })
    .unwrap();
    let result = r.run_paired(&src, &ref_).unwrap();
    assert!(result.early_stopped);
    // The loop ends at ceil(log(1 - c) / log(1 - w^3)) for the final best inlier ratio w.
    let w = result.inlier_ratio;
    let bound = ((1.0f64 - 0.999).ln() / (1.0 - w.powi(3)).ln()).ceil() as usize;
    assert_eq!(result.num_iterations, bound);
    assert!(rre_deg(&result.ref_from_src, &gt) < 1.0);
}

#[test]
fn refit_on_inliers_is_never_worse_than_the_best_sample() {
    let gt = gt_from([0.2, 0.2, 0.2], [0.0, 0.5, 0.0]);
    let (src, ref_) = problem(1500, 0.4, &gt, 9);
    let base = RansacConfig {
        max_iterations: 2000,
        ..RansacConfig::three_d_match()
    };
    let plain = CorrespondenceRansac::new(RansacConfig {
        refit_on_inliers: false,
        ..base.clone()
    })
    .unwrap()
    .run_paired(&src, &ref_)
    .unwrap();
    let refit = CorrespondenceRansac::new(base)
        .unwrap()
        .run_paired(&src, &ref_)
        .unwrap();
    assert!(
        refit.num_inliers > plain.num_inliers
            || (refit.num_inliers == plain.num_inliers && refit.inlier_rmse <= plain.inlier_rmse)
    );
    assert_eq!(refit.num_iterations, plain.num_iterations);
    // Under correspondence scoring the score is the inlier ratio itself.
    assert_eq!(refit.score_fitness, refit.inlier_ratio);
    assert_eq!(refit.score_rmse, refit.inlier_rmse);
}

#[test]
fn index_pairs_and_paired_points_give_the_same_result() {
    let gt = gt_from([0.1, 0.0, -0.3], [0.0, 0.0, 0.2]);
    let (src, ref_) = problem(600, 0.5, &gt, 1);
    // Shuffle the ref cloud and point into it by index.
    let perm: Vec<usize> = (0..ref_.len()).rev().collect();
    let ref_cloud: Vec<[f32; 3]> = perm.iter().map(|&k| ref_[k]).collect();
    let pairs: Vec<[usize; 2]> = (0..src.len()).map(|k| [k, ref_.len() - 1 - k]).collect();
    let r = ransac(1000, 2);
    assert_eq!(
        r.run_paired(&src, &ref_).unwrap(),
        r.run_indexed(&src, &ref_cloud, &pairs).unwrap()
    );
}

#[test]
fn checkers_reject_bad_samples_and_still_recover_the_truth() {
    let gt = gt_from([0.5, 0.5, -0.5], [0.1, 0.2, 0.3]);
    let (src, ref_) = problem(1000, 0.3, &gt, 4);
    let r = CorrespondenceRansac::new(RansacConfig {
        max_iterations: 3000,
        edge_length_checker: Some(0.9),
        distance_checker: true,
        ..RansacConfig::three_d_match()
    })
    .unwrap();
    let result = r.run_paired(&src, &ref_).unwrap();
    assert!(rre_deg(&result.ref_from_src, &gt) < 1.0);
    assert!(rte_m(&result.ref_from_src, &gt) < 0.02);
}

#[test]
fn too_few_correspondences_and_bad_input_give_typed_errors() {
    let r = ransac(100, 0);
    let two = [[0.0f32; 3]; 2];
    assert!(matches!(
        r.run_paired(&two, &two),
        Err(RegistrationError::TooFewCorrespondences { got: 2, need: 3 })
    ));
    assert!(matches!(
        r.run_paired(&[[0.0f32; 3]; 4], &[[0.0f32; 3]; 5]),
        Err(RegistrationError::LengthMismatch { .. })
    ));
    let mut bad = vec![[0.0f32, 1.0, 2.0]; 10];
    bad[6][1] = f32::NAN;
    assert!(matches!(
        r.run_paired(&[[0.0f32; 3]; 10], &bad),
        Err(RegistrationError::NonFinite {
            what: "ref_corr",
            index: 6
        })
    ));
    bad[6][1] = f32::INFINITY;
    assert!(matches!(
        r.run_paired(&bad, &[[0.0f32; 3]; 10]),
        Err(RegistrationError::NonFinite { .. })
    ));
    assert!(matches!(
        r.run_indexed(
            &[[0.0f32; 3]; 4],
            &[[0.0f32; 3]; 4],
            &[[0, 0], [1, 1], [2, 9]]
        ),
        Err(RegistrationError::IndexOutOfRange {
            what: "ref",
            index: 9,
            len: 4
        })
    ));
    for config in [
        RansacConfig {
            ransac_n: 2,
            ..RansacConfig::default()
        },
        RansacConfig {
            distance_threshold_m: 0.0,
            ..RansacConfig::default()
        },
        RansacConfig {
            distance_threshold_m: f64::NAN,
            ..RansacConfig::default()
        },
        RansacConfig {
            max_iterations: 0,
            ..RansacConfig::default()
        },
        RansacConfig {
            confidence: Some(1.5),
            ..RansacConfig::default()
        },
        RansacConfig {
            edge_length_checker: Some(0.0),
            ..RansacConfig::default()
        },
    ] {
        assert!(matches!(
            CorrespondenceRansac::new(config),
            Err(RegistrationError::InvalidConfig { .. })
        ));
    }
}

#[test]
fn degenerate_samples_of_identical_points_do_not_panic() {
    // All src points coincide and so do all ref points: any rotation fits, and the translation
    // must take the src point onto the ref point.
    let src = vec![[1.0f32, 2.0, 3.0]; 50];
    let ref_ = vec![[-1.0f32, 0.5, 0.0]; 50];
    let result = ransac(200, 0).run_paired(&src, &ref_).unwrap();
    assert_eq!(result.num_inliers, 50);
    let p = result.ref_from_src * nalgebra::Point3::new(1.0, 2.0, 3.0);
    assert!((p - nalgebra::Point3::new(-1.0, 0.5, 0.0)).norm() < 1e-5);
    // Collinear samples (a line of points) also fit without panicking.
    let line: Vec<[f32; 3]> = (0..30).map(|k| [k as f32 * 0.1, 0.0, 0.0]).collect();
    let result = ransac(200, 0).run_paired(&line, &line).unwrap();
    assert_eq!(result.num_inliers, 30);
    // src points 10 m apart all matched to one ref point: a rigid motion can bring at most one
    // of them within the threshold.
    let far: Vec<[f32; 3]> = (0..30).map(|k| [k as f32 * 10.0, 0.0, 0.0]).collect();
    let one = vec![[0.5f32, 0.5, 0.5]; 30];
    let result = ransac(50, 0).run_paired(&far, &one).unwrap();
    assert!(result.num_inliers <= 1);
}

#[test]
fn presets_match_the_reference_settings() {
    let m = RansacConfig::three_d_match();
    assert_eq!(
        (
            m.distance_threshold_m,
            m.ransac_n,
            m.max_iterations,
            m.confidence
        ),
        (0.05, 3, 50_000, None)
    );
    let k = RansacConfig::kitti();
    assert_eq!(
        (
            k.distance_threshold_m,
            k.ransac_n,
            k.max_iterations,
            k.confidence
        ),
        (0.3, 4, 50_000, None)
    );
    assert_eq!(RansacConfig::default(), m);
    let json = serde_json::to_string(&k).unwrap();
    assert_eq!(serde_json::from_str::<RansacConfig>(&json).unwrap(), k);
}

#[test]
fn nearest_neighbor_scoring_reports_the_open3d_fitness_checked_by_brute_force() {
    use se3et_registration::ransac::RansacScoring;
    let gt = gt_from([0.4, 0.1, -0.6], [0.3, -0.1, 0.2]);
    let (src, ref_) = problem(400, 0.3, &gt, 21);
    let result = CorrespondenceRansac::new(RansacConfig {
        max_iterations: 1500,
        scoring: RansacScoring::NearestNeighbor,
        ..RansacConfig::three_d_match()
    })
    .unwrap()
    .run_paired(&src, &ref_)
    .unwrap();
    assert!(rre_deg(&result.ref_from_src, &gt) < 1.0);
    // Brute force: a src point counts when any ref point lies strictly within 0.05 m of it.
    let (mut count, mut sse) = (0usize, 0.0f64);
    for s in &src {
        let q = result.ref_from_src * nalgebra::Point3::new(s[0] as f64, s[1] as f64, s[2] as f64);
        let d2 = ref_
            .iter()
            .map(|r| {
                (q - nalgebra::Point3::new(r[0] as f64, r[1] as f64, r[2] as f64)).norm_squared()
            })
            .fold(f64::INFINITY, f64::min);
        if d2 < 0.05 * 0.05 {
            count += 1;
            sse += d2;
        }
    }
    assert_eq!(result.score_fitness, count as f64 / src.len() as f64);
    assert!((result.score_rmse - (sse / count as f64).sqrt()).abs() < 1e-12);
    // Every correspondence inlier has its own ref point within the threshold.
    assert!(result.score_fitness >= result.inlier_ratio);
    // Early stop under nearest-neighbour scoring still finds the truth (a new best without any
    // correspondence inlier must not end the loop).
    let early = CorrespondenceRansac::new(RansacConfig {
        confidence: Some(0.999),
        scoring: RansacScoring::NearestNeighbor,
        ..RansacConfig::three_d_match()
    })
    .unwrap()
    .run_paired(&src, &ref_)
    .unwrap();
    assert!(early.early_stopped && early.num_iterations > 10);
    assert!(rre_deg(&early.ref_from_src, &gt) < 1.0);
}
