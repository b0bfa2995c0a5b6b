//! Rigid transforms (SE(3)): validated conversion from 4x4 matrices, the relative translation error (RTE), point
//! transforms.
//!
//! Transforms are named `ref_from_src`: `p_ref = ref_from_src * p_src`.

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};

use crate::GeometryError;
use crate::so3;

/// Largest accepted deviation of a 4x4 matrix's last row from `[0, 0, 0, 1]`.
pub const LAST_ROW_TOLERANCE: f64 = 1e-6;

/// Largest accepted entry of `R^T R - I` for the rotation block; beyond it the matrix is reported, not projected.
///
/// Loose enough for the official 3DMatch `gt.log` rotations (worst measured error 5.1e-4 over all 3404 pairs in
/// ../shared) and f32 storage, tight enough to reject blocks scaled or sheared by more than about half a percent.
pub const ORTHOGONALITY_TOLERANCE: f64 = 1e-2;

/// A rigid transform from a homogeneous 4x4 matrix `[R t; 0 1]`, with `R` projected exactly onto SO(3).
///
/// # Errors
/// - [`GeometryError::NonFinite`] for NaN/inf (index: column-major entry);
/// - [`GeometryError::InvalidMatrix`] if the last row differs from `[0, 0, 0, 1]` by more than
///   [`LAST_ROW_TOLERANCE`], or the rotation block is a reflection or not orthogonal to [`ORTHOGONALITY_TOLERANCE`].
pub fn isometry_from_matrix(m: &Matrix4<f64>) -> Result<Isometry3<f64>, GeometryError> {
    if let Some(index) = m.iter().position(|x| !x.is_finite()) {
        return Err(GeometryError::NonFinite {
            what: "matrix",
            index,
        });
    }
    let last_row = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    let row_error = last_row
        .iter()
        .zip([0.0, 0.0, 0.0, 1.0])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    if row_error > LAST_ROW_TOLERANCE {
        return Err(GeometryError::InvalidMatrix {
            reason: format!("last row is {last_row:?}, expected [0, 0, 0, 1]"),
        });
    }
    let rotation: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let translation: Vector3<f64> = m.fixed_view::<3, 1>(0, 3).into_owned();
    isometry_from_parts(&rotation, &translation)
}

/// A rigid transform from a rotation block `r` and translation `t`, with `r` projected exactly onto SO(3).
///
/// # Errors
/// [`GeometryError::NonFinite`] for NaN/inf (index: column-major entry of `r`, then 9 + entry of `t`), and
/// [`GeometryError::InvalidMatrix`] if `r` is a reflection (det <= 0) or `R^T R - I` exceeds
/// [`ORTHOGONALITY_TOLERANCE`].
pub fn isometry_from_parts(
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
) -> Result<Isometry3<f64>, GeometryError> {
    if let Some(index) = r.iter().chain(t.iter()).position(|x| !x.is_finite()) {
        return Err(GeometryError::NonFinite {
            what: "matrix",
            index,
        });
    }
    let det = r.determinant();
    if det <= 0.0 {
        return Err(GeometryError::InvalidMatrix {
            reason: format!(
                "rotation block has determinant {det} (a reflection or singular), expected +1"
            ),
        });
    }
    let orthogonality_error = (r.transpose() * r - Matrix3::identity()).amax();
    if orthogonality_error > ORTHOGONALITY_TOLERANCE {
        return Err(GeometryError::InvalidMatrix {
            reason: format!(
                "rotation block is not orthogonal: max |R^T R - I| = {orthogonality_error:e} > {ORTHOGONALITY_TOLERANCE:e}"
            ),
        });
    }
    let rotation = so3::try_project_to_so3(r)?;
    Ok(isometry_from_rotation_translation(&rotation, t))
}

/// The rigid transform `p -> rotation * p + translation`.
pub fn isometry_from_rotation_translation(
    rotation: &Rotation3<f64>,
    translation: &Vector3<f64>,
) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(*translation),
        UnitQuaternion::from_rotation_matrix(rotation),
    )
}

/// The homogeneous 4x4 matrix `[R t; 0 1]` of `t`.
pub fn matrix_from_isometry(t: &Isometry3<f64>) -> Matrix4<f64> {
    t.to_homogeneous()
}

/// Relative translation error (RTE): `|t_est - t_gt|`, in the units of the input (metres; reference §7).
pub fn translation_error(est: &Isometry3<f64>, gt: &Isometry3<f64>) -> f64 {
    (est.translation.vector - gt.translation.vector).norm()
}

/// Relative rotation error (RRE) in degrees between the rotation parts of `est` and `gt`
/// (see [`so3::rotation_error_deg`]).
pub fn isometry_rotation_error_deg(est: &Isometry3<f64>, gt: &Isometry3<f64>) -> f64 {
    so3::rotation_error_deg(
        &est.rotation.to_rotation_matrix(),
        &gt.rotation.to_rotation_matrix(),
    )
}

/// The transform taking `b`'s frame to `a`'s: `a^-1 * b`.
pub fn relative_transform(a: &Isometry3<f64>, b: &Isometry3<f64>) -> Isometry3<f64> {
    a.inverse() * b
}

/// `t * p` for one f32 point, computed in f64 and rounded back to f32.
pub fn transform_point(t: &Isometry3<f64>, p: &[f32; 3]) -> [f32; 3] {
    let q = t * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    [q.x as f32, q.y as f32, q.z as f32]
}

/// `t * p` for every point, computed in f64 and rounded back to f32.
///
/// # Shapes
/// `p: [N][3]` -> `[N][3]`.
pub fn transform_points(t: &Isometry3<f64>, p: &[[f32; 3]]) -> Vec<[f32; 3]> {
    // One 3x3 matrix instead of a quaternion per point.
    let rotation = t.rotation.to_rotation_matrix();
    let translation = t.translation.vector;
    p.iter()
        .map(|x| {
            let q = rotation * Vector3::new(f64::from(x[0]), f64::from(x[1]), f64::from(x[2]))
                + translation;
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    use super::*;
    use crate::so3::random_rotation;
    use crate::test_util::assert_near;

    fn random_isometry(rng: &mut StdRng) -> Isometry3<f64> {
        let t = Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        ) * 10.0;
        isometry_from_rotation_translation(&random_rotation(rng), &t)
    }

    #[test]
    fn isometry_from_matrix_roundtrips_matrix_from_isometry() {
        let mut rng = StdRng::seed_from_u64(1);
        for _ in 0..20 {
            let t = random_isometry(&mut rng);
            let m = matrix_from_isometry(&t);
            assert_near!(
                m.fixed_view::<1, 4>(3, 0).into_owned(),
                nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0),
                0.0
            );
            let back = isometry_from_matrix(&m).unwrap();
            assert_near!(matrix_from_isometry(&back), m, 1e-12);
        }
    }

    #[test]
    fn isometry_from_matrix_projects_an_f32_rounded_rotation() {
        let mut rng = StdRng::seed_from_u64(2);
        let t = random_isometry(&mut rng);
        let m32 = matrix_from_isometry(&t).map(|x| f64::from(x as f32));
        let back = isometry_from_matrix(&m32).unwrap();
        let r = back.rotation.to_rotation_matrix();
        assert_near!(
            r.matrix().transpose() * r.matrix(),
            Matrix3::identity(),
            1e-14
        );
        assert_near!(matrix_from_isometry(&back), m32, 1e-6);
    }

    #[test]
    fn isometry_from_matrix_rejects_bad_last_row_reflection_scale_and_nan() {
        let good = matrix_from_isometry(&random_isometry(&mut StdRng::seed_from_u64(3)));
        let mut bad_row = good;
        bad_row[(3, 1)] = 0.5;
        assert!(matches!(
            isometry_from_matrix(&bad_row),
            Err(GeometryError::InvalidMatrix { .. })
        ));
        let mut reflection = good;
        for i in 0..3 {
            reflection[(i, 2)] *= -1.0;
        }
        assert!(matches!(
            isometry_from_matrix(&reflection),
            Err(GeometryError::InvalidMatrix { .. })
        ));
        let mut scaled = good;
        for i in 0..3 {
            for j in 0..3 {
                scaled[(i, j)] *= 1.1;
            }
        }
        assert!(matches!(
            isometry_from_matrix(&scaled),
            Err(GeometryError::InvalidMatrix { .. })
        ));
        let mut nan = good;
        nan[(2, 3)] = f64::INFINITY;
        assert_eq!(
            isometry_from_matrix(&nan),
            Err(GeometryError::NonFinite {
                what: "matrix",
                index: 14
            })
        );
    }

    #[test]
    fn translation_error_and_rotation_error_match_hand_computed_values() {
        let gt = isometry_from_rotation_translation(
            &Rotation3::identity(),
            &Vector3::new(1.0, 2.0, 3.0),
        );
        let est = isometry_from_rotation_translation(
            &so3::axis_angle(&Vector3::z(), 10f64.to_radians()),
            &Vector3::new(1.0, 2.0 + 0.3, 3.0 - 0.4),
        );
        assert_near!(translation_error(&est, &gt), 0.5, 1e-12);
        assert_near!(isometry_rotation_error_deg(&est, &gt), 10.0, 1e-9);
    }

    #[test]
    fn transform_points_matches_the_homogeneous_matrix_product() {
        let mut rng = StdRng::seed_from_u64(4);
        let t = random_isometry(&mut rng);
        let m = matrix_from_isometry(&t);
        let points: Vec<[f32; 3]> = (0..50)
            .map(|_| {
                [
                    rng.random::<f32>() * 4.0 - 2.0,
                    rng.random::<f32>() * 4.0 - 2.0,
                    rng.random::<f32>() * 4.0 - 2.0,
                ]
            })
            .collect();
        let moved = transform_points(&t, &points);
        for (p, q) in points.iter().zip(&moved) {
            let h =
                m * nalgebra::Vector4::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]), 1.0);
            for i in 0..3 {
                assert!((f64::from(q[i]) - h[i]).abs() < 1e-5);
            }
            assert_eq!(*q, transform_point(&t, p));
        }
        assert!(transform_points(&t, &[]).is_empty());
    }

    #[test]
    fn relative_transform_composes_back() {
        let mut rng = StdRng::seed_from_u64(5);
        let (a, b) = (random_isometry(&mut rng), random_isometry(&mut rng));
        assert_near!(
            matrix_from_isometry(&(a * relative_transform(&a, &b))),
            matrix_from_isometry(&b),
            1e-12
        );
    }
}
