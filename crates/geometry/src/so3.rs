//! Rotations (SO(3)): axis-angle, exp/log, uniform sampling, projection onto SO(3), the relative rotation error,
//! scipy-compatible Euler angles and the official rotated-benchmark sampler.

use std::f64::consts::PI;

use nalgebra::{Matrix3, Rotation3, SVD, Unit, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, RngExt, SeedableRng};

use crate::GeometryError;

/// Iteration cap for the 3x3 SVD; it converges in a handful of sweeps, the cap only guards against a hang.
const SVD_MAX_ITERATIONS: usize = 1000;

/// Rotation by `angle` radians about `axis` (normalised here; right-hand rule).
///
/// An axis of zero length yields the identity. Non-finite input gives a non-finite matrix.
pub fn axis_angle(axis: &Vector3<f64>, angle: f64) -> Rotation3<f64> {
    match Unit::try_new(*axis, 0.0) {
        Some(unit) => Rotation3::from_axis_angle(&unit, angle),
        None => Rotation3::identity(),
    }
}

/// Exponential map: the rotation with rotation vector `rotvec` (axis times angle in radians).
pub fn exp(rotvec: &Vector3<f64>) -> Rotation3<f64> {
    Rotation3::from_scaled_axis(*rotvec)
}

/// Logarithm map: the rotation vector (unit axis times angle, angle in [0, pi]) of `r`.
///
/// Goes through a unit quaternion (Shepperd's branch selection), so it stays accurate near angle pi where the
/// skew-symmetric part of `r` vanishes. At exactly pi either of the two opposite axes may be returned.
pub fn log(r: &Rotation3<f64>) -> Vector3<f64> {
    let q = UnitQuaternion::from_rotation_matrix(r);
    let (w, v) = if q.w < 0.0 {
        (-q.w, -q.imag())
    } else {
        (q.w, q.imag())
    };
    let sin_half = v.norm();
    if sin_half < 1e-12 {
        // angle = 2 asin(|v|) ~ 2|v| and the axis is v/|v|, so the rotation vector is 2v to first order.
        return 2.0 * v;
    }
    let angle = 2.0 * sin_half.atan2(w);
    v * (angle / sin_half)
}

/// A rotation drawn uniformly (Haar measure) from SO(3).
///
/// Uses Shoemake's subgroup algorithm: three uniforms give a uniform unit quaternion.
pub fn random_rotation<R: Rng + ?Sized>(rng: &mut R) -> Rotation3<f64> {
    let u1: f64 = rng.random();
    let u2: f64 = rng.random();
    let u3: f64 = rng.random();
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (t2, t3) = (2.0 * PI * u2, 2.0 * PI * u3);
    let q = nalgebra::Quaternion::new(b * t3.cos(), a * t2.sin(), a * t2.cos(), b * t3.sin());
    UnitQuaternion::new_normalize(q).to_rotation_matrix()
}

/// A uniform random rotation from a fresh `StdRng::seed_from_u64(seed)`: the same seed gives the same rotation.
pub fn random_rotation_from_seed(seed: u64) -> Rotation3<f64> {
    random_rotation(&mut StdRng::seed_from_u64(seed))
}

/// The rotation nearest to `m` in Frobenius norm: `U diag(1, 1, det(U V^T)) V^T` from the SVD `m = U S V^T`.
///
/// # Errors
/// [`GeometryError::NonFinite`] if `m` holds NaN or infinity (index: column-major entry), and
/// [`GeometryError::InvalidMatrix`] if the SVD does not converge.
pub fn try_project_to_so3(m: &Matrix3<f64>) -> Result<Rotation3<f64>, GeometryError> {
    if let Some(index) = m.iter().position(|x| !x.is_finite()) {
        return Err(GeometryError::NonFinite {
            what: "matrix",
            index,
        });
    }
    let svd = SVD::try_new(*m, true, true, f64::EPSILON, SVD_MAX_ITERATIONS).ok_or_else(|| {
        GeometryError::InvalidMatrix {
            reason: "SVD did not converge".to_string(),
        }
    })?;
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        unreachable!("SVD was asked for both U and V^T")
    };
    // Singular values are sorted descending, so the sign fix goes on the last one.
    let sign = (u * v_t).determinant().signum();
    let rotation = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign)) * v_t;
    Ok(Rotation3::from_matrix_unchecked(rotation))
}

/// The rotation nearest to `m` in Frobenius norm (SVD with determinant fix); see [`try_project_to_so3`].
///
/// # Panics
/// If `m` holds NaN or infinity; use [`try_project_to_so3`] for a typed error instead.
pub fn project_to_so3(m: &Matrix3<f64>) -> Rotation3<f64> {
    match try_project_to_so3(m) {
        Ok(r) => r,
        Err(e) => panic!("project_to_so3: {e}"),
    }
}

/// Relative rotation error (RRE) in degrees: `acos(clip((tr(est^T gt) - 1) / 2, -1, 1))` (reference §7).
pub fn rotation_error_deg(est: &Rotation3<f64>, gt: &Rotation3<f64>) -> f64 {
    let trace = (est.matrix().transpose() * gt.matrix()).trace();
    (0.5 * (trace - 1.0)).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Rotation about one coordinate axis (0 = x, 1 = y, 2 = z).
fn elementary(axis: usize, angle: f64) -> Rotation3<f64> {
    let mut v = Vector3::zeros();
    v[axis] = 1.0;
    Rotation3::from_axis_angle(&Unit::new_unchecked(v), angle)
}

/// scipy's `Rotation.from_euler(seq, angles)` for a 3-axis sequence (angles in radians).
///
/// Lowercase `seq` (e.g. `"zyx"`) means extrinsic rotations about the fixed axes, applied in order, so
/// `R = R_seq[2](angles[2]) R_seq[1](angles[1]) R_seq[0](angles[0])`; uppercase (e.g. `"ZYX"`) means intrinsic
/// rotations about the moving axes, `R = R_seq[0](angles[0]) R_seq[1](angles[1]) R_seq[2](angles[2])`.
///
/// # Errors
/// [`GeometryError::InvalidEulerSequence`] unless `seq` is 3 characters, all from `xyz` or all from `XYZ`, with no
/// two consecutive axes equal (scipy's rule).
pub fn from_euler(seq: &str, angles: &[f64; 3]) -> Result<Rotation3<f64>, GeometryError> {
    let invalid = || GeometryError::InvalidEulerSequence {
        seq: seq.to_string(),
    };
    let bytes = seq.as_bytes();
    if bytes.len() != 3 {
        return Err(invalid());
    }
    let extrinsic = bytes.iter().all(|b| b"xyz".contains(b));
    let intrinsic = bytes.iter().all(|b| b"XYZ".contains(b));
    if !(extrinsic || intrinsic) || bytes[0] == bytes[1] || bytes[1] == bytes[2] {
        return Err(invalid());
    }
    let axes: Vec<usize> = bytes
        .iter()
        .map(|b| usize::from(b.to_ascii_lowercase() - b'x'))
        .collect();
    let r: Vec<Rotation3<f64>> = (0..3).map(|i| elementary(axes[i], angles[i])).collect();
    Ok(if extrinsic {
        r[2] * r[1] * r[0]
    } else {
        r[0] * r[1] * r[2]
    })
}

/// scipy's `Rotation.from_euler('zyx', angles)` (extrinsic): `R = Rx(angles[2]) Ry(angles[1]) Rz(angles[0])`.
///
/// This is the official training augmentation's and rotated benchmark's parametrisation (reference §2.3).
pub fn euler_zyx_to_rotation(angles: &[f64; 3]) -> Rotation3<f64> {
    elementary(0, angles[2]) * elementary(1, angles[1]) * elementary(2, angles[0])
}

/// The official `random_sample_rotation_v2` of the rotated benchmark (reference §2.3), draw for draw.
///
/// `axis = rand(3) - 0.5; axis = axis / |axis| + 1e-8; theta = pi * rand(); from_euler('zyx', axis * theta)`, with
/// the four uniforms drawn from `rng` in that order. Note (reference §2.3, CODE≠EXPECTED): these are Euler angles
/// `theta * axis`, not an axis-angle, so the distribution is not uniform on SO(3). Use [`random_rotation`] for a
/// uniform one.
pub fn reference_random_rotation_v2<R: Rng + ?Sized>(rng: &mut R) -> Rotation3<f64> {
    let raw = Vector3::new(
        rng.random::<f64>() - 0.5,
        rng.random::<f64>() - 0.5,
        rng.random::<f64>() - 0.5,
    );
    // The official code adds 1e-8 after normalising (not inside the norm); kept for draw-for-draw fidelity.
    let axis = raw / raw.norm() + Vector3::repeat(1e-8);
    let theta = PI * rng.random::<f64>();
    let angles = axis * theta;
    euler_zyx_to_rotation(&[angles[0], angles[1], angles[2]])
}

#[cfg(test)]
mod tests {
    use crate::test_util::assert_near;
    use nalgebra::Matrix3;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    use super::*;

    fn mat(rows: [[f64; 3]; 3]) -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| rows[i][j])
    }

    #[test]
    fn from_euler_matches_scipy_test_suite_values() {
        // Expected matrices from scipy's own tests (scipy/spatial/transform/tests/test_rotation.py,
        // test_from_euler_{extrinsic,intrinsic}_rotation_{312,313}, angles [30, 60, 45] degrees).
        let angles = [30f64.to_radians(), 60f64.to_radians(), 45f64.to_radians()];
        let cases = [
            (
                "zxy",
                [
                    [0.91855865, 0.1767767, 0.35355339],
                    [0.25000000, 0.4330127, -0.8660254],
                    [-0.30618622, 0.88388348, 0.35355339],
                ],
            ),
            (
                "zxz",
                [
                    [0.43559574, -0.65973961, 0.61237244],
                    [0.78914913, -0.04736717, -0.61237244],
                    [0.4330127, 0.75000000, 0.500000],
                ],
            ),
            (
                "ZXY",
                [
                    [0.3061862, -0.2500000, 0.9185587],
                    [0.8838835, 0.4330127, -0.1767767],
                    [-0.3535534, 0.8660254, 0.3535534],
                ],
            ),
            (
                "ZXZ",
                [
                    [0.43559574, -0.78914913, 0.4330127],
                    [0.65973961, -0.04736717, -0.750000],
                    [0.61237244, 0.61237244, 0.500000],
                ],
            ),
        ];
        for (seq, expected) in cases {
            let r = from_euler(seq, &angles).unwrap();
            assert_near!(*r.matrix(), mat(expected), 1e-6);
        }
        // scipy test_from_euler_elementary_extrinsic_rotation uses 'zx' [90, 90]; with a third zero angle:
        let r = from_euler("zxy", &[PI / 2.0, PI / 2.0, 0.0]).unwrap();
        assert_near!(
            *r.matrix(),
            mat([[0., -1., 0.], [0., 0., -1.], [1., 0., 0.]]),
            1e-12
        );
    }

    #[test]
    fn euler_zyx_equals_general_extrinsic_zyx_and_reversed_intrinsic_xyz() {
        let mut rng = StdRng::seed_from_u64(7);
        for _ in 0..20 {
            let a = [
                rng.random::<f64>() * 6.0,
                rng.random::<f64>() * 6.0,
                rng.random::<f64>() * 6.0,
            ];
            let r = euler_zyx_to_rotation(&a);
            assert_near!(*r.matrix(), *from_euler("zyx", &a).unwrap().matrix(), 1e-14);
            // scipy test_from_euler_rotation_order: extrinsic 'xyz' a == intrinsic 'ZYX' reversed a.
            let reversed = [a[2], a[1], a[0]];
            assert_near!(
                *r.matrix(),
                *from_euler("XYZ", &reversed).unwrap().matrix(),
                1e-14
            );
        }
        // Extrinsic zyx [90deg, 0, 90deg]: e_x -z-> e_y -x-> e_z.
        let r = euler_zyx_to_rotation(&[PI / 2.0, 0.0, PI / 2.0]);
        assert_near!(r * Vector3::x(), Vector3::z(), 1e-12);
    }

    #[test]
    fn from_euler_rejects_malformed_sequences() {
        for seq in ["zy", "zyxz", "zYx", "zzx", "abc", "xyy"] {
            assert_eq!(
                from_euler(seq, &[0.0; 3]),
                Err(GeometryError::InvalidEulerSequence {
                    seq: seq.to_string()
                })
            );
        }
        assert!(from_euler("xyx", &[0.1, 0.2, 0.3]).is_ok());
    }

    #[test]
    fn log_inverts_exp_including_angles_near_pi_and_zero() {
        let mut rng = StdRng::seed_from_u64(11);
        let mut angles: Vec<f64> = (0..50).map(|_| rng.random::<f64>() * PI).collect();
        angles.extend([0.0, 1e-14, 1e-7, PI - 1e-9, PI - 1e-6]);
        for angle in angles {
            let axis = random_rotation(&mut rng) * Vector3::x();
            let rotvec = axis * angle;
            let back = log(&exp(&rotvec));
            assert_near!(back, rotvec, 1e-9);
        }
        // At exactly pi the axis is defined up to sign.
        let back = log(&axis_angle(&Vector3::new(1.0, 2.0, 2.0), PI));
        assert_near!(back.norm(), PI, 1e-12);
        assert_near!(
            back.normalize()
                .dot(&Vector3::new(1.0, 2.0, 2.0).normalize())
                .abs(),
            1.0,
            1e-12
        );
    }

    #[test]
    fn axis_angle_rotates_by_the_right_hand_rule_and_zero_axis_is_identity() {
        let r = axis_angle(&Vector3::new(0.0, 0.0, 5.0), PI / 2.0);
        assert_near!(r * Vector3::x(), Vector3::y(), 1e-15);
        assert_eq!(axis_angle(&Vector3::zeros(), 1.0), Rotation3::identity());
    }

    #[test]
    fn random_rotation_is_haar_distributed() {
        // Haar: E[R] = 0 (every entry), and the angle CDF is (t - sin t) / pi.
        let mut rng = StdRng::seed_from_u64(2024);
        let n = 20_000;
        let mut mean = Matrix3::zeros();
        let checkpoints = [PI / 4.0, PI / 2.0, 3.0 * PI / 4.0];
        let mut below = [0usize; 3];
        for _ in 0..n {
            let r = random_rotation(&mut rng);
            assert_near!(r.matrix().determinant(), 1.0, 1e-12);
            mean += r.matrix();
            let angle = log(&r).norm();
            for (count, t) in below.iter_mut().zip(checkpoints) {
                *count += usize::from(angle <= t);
            }
        }
        mean /= n as f64;
        // Each entry has variance 1/3, so the standard error of the mean is 0.004.
        assert!(mean.amax() < 0.02, "mean of R = {mean}");
        for (count, t) in below.iter().zip(checkpoints) {
            let expected = (t - t.sin()) / PI;
            let got = *count as f64 / n as f64;
            assert!(
                (got - expected).abs() < 0.015,
                "P(angle <= {t}) = {got}, Haar gives {expected}"
            );
        }
    }

    #[test]
    fn random_rotation_from_seed_is_deterministic_and_seed_dependent() {
        assert_eq!(random_rotation_from_seed(5), random_rotation_from_seed(5));
        assert_ne!(random_rotation_from_seed(5), random_rotation_from_seed(6));
    }

    #[test]
    fn project_to_so3_recovers_a_rotation_from_a_perturbed_one_and_fixes_reflections() {
        let mut rng = StdRng::seed_from_u64(3);
        for _ in 0..20 {
            let r = random_rotation(&mut rng);
            assert_near!(*project_to_so3(r.matrix()).matrix(), *r.matrix(), 1e-12);
            // Scaling does not change the nearest rotation.
            assert_near!(
                *project_to_so3(&(r.matrix() * 3.5)).matrix(),
                *r.matrix(),
                1e-12
            );
            // A reflection R diag(1,1,-1) maps to a proper rotation with det +1.
            let reflected = r.matrix() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
            let p = project_to_so3(&reflected);
            assert_near!(p.matrix().determinant(), 1.0, 1e-12);
        }
        // Nearest rotation to diag(2, 1, -0.5): diag(1, 1, -1) flipped on the smallest singular value = identity.
        let p = project_to_so3(&Matrix3::from_diagonal(&Vector3::new(2.0, 1.0, -0.5)));
        assert_near!(*p.matrix(), Matrix3::identity(), 1e-12);
    }

    #[test]
    fn project_to_so3_is_closer_than_random_rotations() {
        // Brute-force second answer: no sampled rotation is nearer in Frobenius norm than the projection.
        let mut rng = StdRng::seed_from_u64(9);
        let m = Matrix3::from_fn(|_, _| rng.random::<f64>() - 0.5);
        let best = (project_to_so3(&m).matrix() - m).norm();
        for _ in 0..5000 {
            let candidate = random_rotation(&mut rng);
            assert!((candidate.matrix() - m).norm() >= best - 1e-12);
        }
    }

    #[test]
    fn try_project_to_so3_reports_non_finite_entries() {
        let mut m = Matrix3::identity();
        m[(1, 2)] = f64::NAN;
        assert_eq!(
            try_project_to_so3(&m),
            Err(GeometryError::NonFinite {
                what: "matrix",
                index: 7
            })
        );
    }

    #[test]
    fn rotation_error_deg_matches_the_known_angle() {
        let mut rng = StdRng::seed_from_u64(4);
        for angle_deg in [0.0, 1.0, 45.0, 90.0, 179.0, 180.0] {
            let gt = random_rotation(&mut rng);
            let est = gt * axis_angle(&Vector3::new(1.0, -2.0, 0.5), f64::to_radians(angle_deg));
            assert_near!(rotation_error_deg(&est, &gt), angle_deg, 1e-5);
            assert_near!(rotation_error_deg(&gt, &est), angle_deg, 1e-5);
        }
    }

    #[test]
    fn reference_random_rotation_v2_follows_the_official_recipe_draw_for_draw() {
        // Second answer: replay the same four uniforms by hand through the general from_euler.
        let mut a = StdRng::seed_from_u64(77);
        let mut b = StdRng::seed_from_u64(77);
        for _ in 0..10 {
            let r = reference_random_rotation_v2(&mut a);
            let u: Vec<f64> = (0..4).map(|_| b.random::<f64>()).collect();
            let raw = Vector3::new(u[0] - 0.5, u[1] - 0.5, u[2] - 0.5);
            let e = (raw / raw.norm() + Vector3::repeat(1e-8)) * (PI * u[3]);
            let expected = from_euler("zyx", &[e[0], e[1], e[2]]).unwrap();
            assert_near!(*r.matrix(), *expected.matrix(), 1e-14);
        }
    }
}
