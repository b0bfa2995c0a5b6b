//! Weighted Procrustes: the rigid transform (no scale) minimising a weighted sum of squared residuals.
//!
//! This is Kabsch's algorithm with the reflection fix `diag(1, 1, sign det)`, as in GeoTransformer's
//! `WeightedProcrustes` used by SE3ET's local-to-global registration (reference §5). Unlike the reference, the
//! weights are not thresholded or smoothed with an epsilon (se3et-model's `matching::procrustes` keeps that quirk for
//! parity); degenerate inputs are reported as typed errors instead.

use nalgebra::{Isometry3, Matrix3, Point3, SVD, Vector3};

use crate::GeometryError;
use crate::se3::isometry_from_rotation_translation;

/// A point cloud is "coincident" when its weighted RMS spread about the centroid is at most this fraction of its
/// largest coordinate magnitude (or exactly zero).
pub const COINCIDENCE_TOLERANCE: f64 = 1e-12;

/// The cross-covariance has rank < 2 (collinear input, rotation about the line undetermined) when its second
/// singular value is at most this fraction of the first.
pub const RANK_TOLERANCE: f64 = 1e-10;

/// Iteration cap for the 3x3 SVD (it converges in a few sweeps; the cap only guards against a hang).
const SVD_MAX_ITERATIONS: usize = 1000;

/// The transform `ref_from_src` minimising `sum_i w_i |ref_i - (R src_i + t)|^2` over rotations `R` and
/// translations `t` (weights default to 1).
///
/// # Shapes
/// `src: [N]`, `ref_: [N]`, `weights: [N]` (point `i` of `src` corresponds to point `i` of `ref_`).
///
/// # Errors
/// - [`GeometryError::LengthMismatch`] if `ref_` or `weights` differ in length from `src`;
/// - [`GeometryError::NonFinite`] for NaN/inf in `src`, `ref_` or `weights` (also where the weight is 0);
/// - [`GeometryError::NegativeWeight`] for a weight below 0;
/// - [`GeometryError::ZeroTotalWeight`] if all weights are 0;
/// - [`GeometryError::TooFewPoints`] if fewer than 3 points have positive weight;
/// - [`GeometryError::DegenerateInput`] if either cloud's weighted points coincide ([`COINCIDENCE_TOLERANCE`]) or
///   the weighted cross-covariance has rank < 2, e.g. collinear points ([`RANK_TOLERANCE`]).
pub fn weighted_procrustes(
    src: &[Point3<f64>],
    ref_: &[Point3<f64>],
    weights: Option<&[f64]>,
) -> Result<Isometry3<f64>, GeometryError> {
    let n = src.len();
    if ref_.len() != n {
        return Err(GeometryError::LengthMismatch {
            what: "ref_ points",
            expected: n,
            actual: ref_.len(),
        });
    }
    if let Some(w) = weights
        && w.len() != n
    {
        return Err(GeometryError::LengthMismatch {
            what: "weights",
            expected: n,
            actual: w.len(),
        });
    }
    check_finite_points(src, "src points")?;
    check_finite_points(ref_, "ref_ points")?;
    let weights = match weights {
        Some(w) => normalised_weights(w)?,
        None => vec![1.0; n],
    };
    let num_positive = weights.iter().filter(|&&w| w > 0.0).count();
    if num_positive < 3 {
        return Err(GeometryError::TooFewPoints {
            required: 3,
            actual: num_positive,
        });
    }
    let total: f64 = weights.iter().sum();

    let weighted_sum = |points: &[Point3<f64>]| -> Vector3<f64> {
        points
            .iter()
            .zip(&weights)
            .map(|(p, &w)| p.coords * w)
            .sum::<Vector3<f64>>()
    };
    let src_centroid = weighted_sum(src) / total;
    let ref_centroid = weighted_sum(ref_) / total;
    check_not_coincident(src, &weights, total, &src_centroid, "source")?;
    check_not_coincident(ref_, &weights, total, &ref_centroid, "reference")?;

    // H = sum_i w_i (src_i - c_src)(ref_i - c_ref)^T; then R = V diag(1, 1, d) U^T for H = U S V^T.
    let mut h = Matrix3::zeros();
    for ((s, r), &w) in src.iter().zip(ref_).zip(&weights) {
        if w > 0.0 {
            h += (s.coords - src_centroid) * (r.coords - ref_centroid).transpose() * w;
        }
    }
    let svd = SVD::try_new(h, true, true, f64::EPSILON, SVD_MAX_ITERATIONS).ok_or_else(|| {
        GeometryError::DegenerateInput {
            reason: "SVD of the weighted cross-covariance did not converge".into(),
        }
    })?;
    let s = svd.singular_values;
    if s[0] <= 0.0 || s[1] <= RANK_TOLERANCE * s[0] {
        return Err(GeometryError::DegenerateInput {
            reason: format!(
                "weighted cross-covariance has rank < 2 (singular values {:e}, {:e}, {:e}): points are collinear",
                s[0], s[1], s[2]
            ),
        });
    }
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        unreachable!("SVD was asked for both U and V^T")
    };
    let v = v_t.transpose();
    // Singular values are sorted descending, so the reflection fix flips the least significant direction.
    let d = (v * u.transpose()).determinant().signum();
    let rotation = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rotation = nalgebra::Rotation3::from_matrix_unchecked(rotation);
    let translation = ref_centroid - rotation * src_centroid;
    Ok(isometry_from_rotation_translation(&rotation, &translation))
}

/// [`weighted_procrustes`] for f32 points and weights (converted to f64 before solving).
///
/// # Shapes
/// `src: [N][3]`, `ref_: [N][3]`, `weights: [N]`.
///
/// # Errors
/// As [`weighted_procrustes`].
pub fn weighted_procrustes_f32(
    src: &[[f32; 3]],
    ref_: &[[f32; 3]],
    weights: Option<&[f32]>,
) -> Result<Isometry3<f64>, GeometryError> {
    let to_points = |p: &[[f32; 3]]| -> Vec<Point3<f64>> {
        p.iter()
            .map(|x| Point3::new(f64::from(x[0]), f64::from(x[1]), f64::from(x[2])))
            .collect()
    };
    let weights: Option<Vec<f64>> = weights.map(|w| w.iter().map(|&x| f64::from(x)).collect());
    weighted_procrustes(&to_points(src), &to_points(ref_), weights.as_deref())
}

fn check_finite_points(points: &[Point3<f64>], what: &'static str) -> Result<(), GeometryError> {
    match points
        .iter()
        .position(|p| !p.coords.iter().all(|x| x.is_finite()))
    {
        Some(index) => Err(GeometryError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Validates the weights and divides them by their maximum, so that any positive scale works, even a subnormal one.
fn normalised_weights(weights: &[f64]) -> Result<Vec<f64>, GeometryError> {
    if let Some(index) = weights.iter().position(|w| !w.is_finite()) {
        return Err(GeometryError::NonFinite {
            what: "weights",
            index,
        });
    }
    if let Some(index) = weights.iter().position(|&w| w < 0.0) {
        return Err(GeometryError::NegativeWeight {
            index,
            value: weights[index],
        });
    }
    let max = weights.iter().copied().fold(0.0, f64::max);
    if max <= 0.0 {
        return Err(GeometryError::ZeroTotalWeight {
            total: weights.iter().sum(),
        });
    }
    Ok(weights.iter().map(|w| w / max).collect())
}

fn check_not_coincident(
    points: &[Point3<f64>],
    weights: &[f64],
    total: f64,
    centroid: &Vector3<f64>,
    which: &str,
) -> Result<(), GeometryError> {
    let mut spread_sq = 0.0;
    let mut magnitude: f64 = 0.0;
    for (p, &w) in points.iter().zip(weights) {
        if w > 0.0 {
            spread_sq += w * (p.coords - centroid).norm_squared();
            magnitude = magnitude.max(p.coords.amax());
        }
    }
    let spread = (spread_sq / total).sqrt();
    if spread == 0.0 || spread <= COINCIDENCE_TOLERANCE * magnitude {
        return Err(GeometryError::DegenerateInput {
            reason: format!(
                "the weighted {which} points coincide (RMS spread {spread:e} about their centroid)"
            ),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use nalgebra::Rotation3;
    use proptest::prelude::*;
    use proptest::test_runner::{Config, RngSeed};
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    use super::*;
    use crate::se3::{isometry_rotation_error_deg, matrix_from_isometry, translation_error};
    use crate::so3::{self, random_rotation};
    use crate::test_util::assert_near;

    fn random_points(rng: &mut StdRng, n: usize, scale: f64) -> Vec<Point3<f64>> {
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                ) * scale
            })
            .collect()
    }

    fn random_motion(rng: &mut StdRng) -> Isometry3<f64> {
        let t = Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        ) * 20.0;
        isometry_from_rotation_translation(&random_rotation(rng), &t)
    }

    fn cost(t: &Isometry3<f64>, src: &[Point3<f64>], ref_: &[Point3<f64>], w: &[f64]) -> f64 {
        src.iter()
            .zip(ref_)
            .zip(w)
            .map(|((s, r), w)| w * (r - t * s).norm_squared())
            .sum()
    }

    fn seeded(cases: u32) -> Config {
        Config {
            cases,
            failure_persistence: None,
            rng_seed: RngSeed::Fixed(0x5e3e7),
            ..Config::default()
        }
    }

    proptest! {
        #![proptest_config(seeded(64))]

        #[test]
        fn weighted_procrustes_recovers_random_motions_exactly(seed in any::<u64>(), n in 3usize..60) {
            let mut rng = StdRng::seed_from_u64(seed);
            let src = random_points(&mut rng, n, 2.0);
            let gt = random_motion(&mut rng);
            let ref_: Vec<Point3<f64>> = src.iter().map(|p| gt * p).collect();
            let weights: Vec<f64> = (0..n).map(|_| 0.1 + rng.random::<f64>()).collect();
            for w in [None, Some(weights.as_slice())] {
                let est = weighted_procrustes(&src, &ref_, w).unwrap();
                // RRE (acos near 1) resolves only ~1e-6 deg, so compare the matrices; 1e-7 leaves room for
                // thin random triangles at n = 3 (error ~ eps / second singular value).
                let d = (matrix_from_isometry(&est) - matrix_from_isometry(&gt)).amax();
                prop_assert!(d < 1e-7, "max |T_est - T_gt| = {d:e}");
            }
        }

        #[test]
        fn weighted_procrustes_with_noise_is_optimal_and_close(seed in any::<u64>(), n in 20usize..80) {
            let mut rng = StdRng::seed_from_u64(seed);
            let src = random_points(&mut rng, n, 2.0);
            let gt = random_motion(&mut rng);
            let ref_: Vec<Point3<f64>> =
                src.iter().map(|p| gt * p + (random_points(&mut rng, 1, 0.02)[0].coords)).collect();
            let w: Vec<f64> = (0..n).map(|_| 0.1 + rng.random::<f64>()).collect();
            let est = weighted_procrustes(&src, &ref_, Some(&w)).unwrap();
            prop_assert!(isometry_rotation_error_deg(&est, &gt) < 1.0);
            prop_assert!(translation_error(&est, &gt) < 0.05);
            // Second answer: the solution is a minimiser, so neither the ground truth nor any small perturbation of
            // the estimate may have a lower cost.
            let best = cost(&est, &src, &ref_, &w);
            prop_assert!(best <= cost(&gt, &src, &ref_, &w) + 1e-12);
            for _ in 0..20 {
                let delta = isometry_from_rotation_translation(
                    &so3::exp(&(random_points(&mut rng, 1, 1e-3)[0].coords)),
                    &(random_points(&mut rng, 1, 1e-3)[0].coords),
                );
                prop_assert!(best <= cost(&(delta * est), &src, &ref_, &w) + 1e-12);
            }
        }

        #[test]
        fn weighted_procrustes_ignores_outliers_with_zero_weight(seed in any::<u64>(), n in 3usize..30) {
            let mut rng = StdRng::seed_from_u64(seed);
            let mut src = random_points(&mut rng, n, 2.0);
            let gt = random_motion(&mut rng);
            let mut ref_: Vec<Point3<f64>> = src.iter().map(|p| gt * p).collect();
            let mut w = vec![1.0; n];
            for _ in 0..n {
                src.push(random_points(&mut rng, 1, 50.0)[0]);
                ref_.push(random_points(&mut rng, 1, 50.0)[0]);
                w.push(0.0);
            }
            let est = weighted_procrustes(&src, &ref_, Some(&w)).unwrap();
            let d = (matrix_from_isometry(&est) - matrix_from_isometry(&gt)).amax();
            prop_assert!(d < 1e-7, "max |T_est - T_gt| = {d:e}");
        }
    }

    #[test]
    fn integer_weights_equal_repeated_points() {
        let mut rng = StdRng::seed_from_u64(8);
        let src = random_points(&mut rng, 10, 1.0);
        let ref_ = random_points(&mut rng, 10, 1.0);
        let w: Vec<f64> = (0..10).map(|i| (i % 3 + 1) as f64).collect();
        let (mut src_rep, mut ref_rep) = (Vec::new(), Vec::new());
        for i in 0..10 {
            for _ in 0..(i % 3 + 1) {
                src_rep.push(src[i]);
                ref_rep.push(ref_[i]);
            }
        }
        let a = weighted_procrustes(&src, &ref_, Some(&w)).unwrap();
        let b = weighted_procrustes(&src_rep, &ref_rep, None).unwrap();
        assert_near!(matrix_from_isometry(&a), matrix_from_isometry(&b), 1e-12);
        // Scaling all weights changes nothing, down to subnormal scales.
        let tiny: Vec<f64> = w.iter().map(|x| x * 1e-310).collect();
        let c = weighted_procrustes(&src, &ref_, Some(&tiny)).unwrap();
        assert_near!(matrix_from_isometry(&a), matrix_from_isometry(&c), 1e-12);
    }

    #[test]
    fn mirrored_target_yields_the_best_proper_rotation_not_a_reflection() {
        let mut rng = StdRng::seed_from_u64(12);
        let src = random_points(&mut rng, 30, 2.0);
        let mirror = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let ref_: Vec<Point3<f64>> = src
            .iter()
            .map(|p| Point3::from(mirror * p.coords))
            .collect();
        let w = vec![1.0; src.len()];
        let est = weighted_procrustes(&src, &ref_, None).unwrap();
        let r = est.rotation.to_rotation_matrix();
        assert_near!(r.matrix().determinant(), 1.0, 1e-12);
        // Optimality among rotations: brute-force sampling and local perturbation never do better.
        let best = cost(&est, &src, &ref_, &w);
        let n = src.len() as f64;
        let src_centroid = src.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
        let ref_centroid = ref_.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
        for _ in 0..3000 {
            // For a fixed rotation the optimal translation aligns the centroids.
            let candidate = random_rotation(&mut rng);
            let t = isometry_from_rotation_translation(
                &candidate,
                &(ref_centroid - candidate * src_centroid),
            );
            assert!(best <= cost(&t, &src, &ref_, &w) + 1e-9);
        }
        for _ in 0..50 {
            let delta = Rotation3::from_scaled_axis(random_points(&mut rng, 1, 1e-3)[0].coords);
            let t = isometry_from_rotation_translation(&(delta * r), &est.translation.vector);
            assert!(best <= cost(&t, &src, &ref_, &w) + 1e-12);
        }
    }

    #[test]
    fn planar_input_is_solved_exactly() {
        // Rank-2 cross-covariance: the reflection fix is what makes the answer unique and proper.
        let mut rng = StdRng::seed_from_u64(13);
        let src: Vec<Point3<f64>> = random_points(&mut rng, 12, 2.0)
            .iter()
            .map(|p| Point3::new(p.x, p.y, 0.0))
            .collect();
        let gt = random_motion(&mut rng);
        let ref_: Vec<Point3<f64>> = src.iter().map(|p| gt * p).collect();
        let est = weighted_procrustes(&src, &ref_, None).unwrap();
        assert_near!(matrix_from_isometry(&est), matrix_from_isometry(&gt), 1e-9);
    }

    #[test]
    fn f32_entry_point_matches_f64() {
        let mut rng = StdRng::seed_from_u64(14);
        let src = random_points(&mut rng, 20, 2.0);
        let gt = random_motion(&mut rng);
        let src32: Vec<[f32; 3]> = src
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        let ref32: Vec<[f32; 3]> = crate::se3::transform_points(&gt, &src32);
        let est = weighted_procrustes_f32(&src32, &ref32, Some(&[1.0f32; 20])).unwrap();
        assert!(isometry_rotation_error_deg(&est, &gt) < 1e-3);
        assert!(translation_error(&est, &gt) < 1e-5);
    }

    #[test]
    fn bad_inputs_give_typed_errors() {
        let mut rng = StdRng::seed_from_u64(15);
        let src = random_points(&mut rng, 5, 1.0);
        let ref_ = random_points(&mut rng, 5, 1.0);
        let err = |s: &[Point3<f64>], r: &[Point3<f64>], w: Option<&[f64]>| {
            weighted_procrustes(s, r, w).unwrap_err()
        };

        assert_eq!(
            err(&src, &ref_[..4], None),
            GeometryError::LengthMismatch {
                what: "ref_ points",
                expected: 5,
                actual: 4
            }
        );
        assert_eq!(
            err(&src, &ref_, Some(&[1.0; 3])),
            GeometryError::LengthMismatch {
                what: "weights",
                expected: 5,
                actual: 3
            }
        );
        assert_eq!(
            err(&src[..2], &ref_[..2], None),
            GeometryError::TooFewPoints {
                required: 3,
                actual: 2
            }
        );
        assert_eq!(
            err(&[], &[], None),
            GeometryError::TooFewPoints {
                required: 3,
                actual: 0
            }
        );
        assert_eq!(
            err(&src, &ref_, Some(&[1.0, 1.0, 0.0, 0.0, 0.0])),
            GeometryError::TooFewPoints {
                required: 3,
                actual: 2
            }
        );
        let mut nan_src = src.clone();
        nan_src[3].y = f64::NAN;
        assert_eq!(
            err(&nan_src, &ref_, None),
            GeometryError::NonFinite {
                what: "src points",
                index: 3
            }
        );
        let mut inf_ref = ref_.clone();
        inf_ref[1].z = f64::NEG_INFINITY;
        assert_eq!(
            err(&src, &inf_ref, None),
            GeometryError::NonFinite {
                what: "ref_ points",
                index: 1
            }
        );
        assert_eq!(
            err(&src, &ref_, Some(&[1.0, f64::NAN, 1.0, 1.0, 1.0])),
            GeometryError::NonFinite {
                what: "weights",
                index: 1
            }
        );
        assert_eq!(
            err(&src, &ref_, Some(&[1.0, 1.0, -0.5, 1.0, 1.0])),
            GeometryError::NegativeWeight {
                index: 2,
                value: -0.5
            }
        );
        assert_eq!(
            err(&src, &ref_, Some(&[0.0; 5])),
            GeometryError::ZeroTotalWeight { total: 0.0 }
        );

        let coincident = vec![Point3::new(1.0, 2.0, 3.0); 5];
        assert!(matches!(
            err(&coincident, &ref_, None),
            GeometryError::DegenerateInput { .. }
        ));
        assert!(matches!(
            err(&src, &coincident, None),
            GeometryError::DegenerateInput { .. }
        ));
        let collinear: Vec<Point3<f64>> = (0..5)
            .map(|i| Point3::new(1.0, 2.0, 3.0) * (i as f64 * 0.37 - 1.0))
            .collect();
        let gt = random_motion(&mut rng);
        let collinear_ref: Vec<Point3<f64>> = collinear.iter().map(|p| gt * p).collect();
        assert!(matches!(
            err(&collinear, &collinear_ref, None),
            GeometryError::DegenerateInput { .. }
        ));
        // Coincidence among the positively weighted points only.
        let mut mixed = coincident.clone();
        mixed[4] = Point3::new(-5.0, 0.0, 1.0);
        assert!(matches!(
            err(&mixed, &ref_, Some(&[1.0, 1.0, 1.0, 1.0, 0.0])),
            GeometryError::DegenerateInput { .. }
        ));
    }
}
