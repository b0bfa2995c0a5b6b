//! Weighted Procrustes exactly as the official LGR uses it (reference §5 step 5; official
//! `modules/registration/procrustes.py::weighted_procrustes`).
//!
//! This differs from a textbook weighted Kabsch in one detail that parity needs: the weights are
//! normalised by `Σw + 1e-5`, so the centroids (and hence the translation) shrink by the factor
//! `Σw / (Σw + 1e-5)`. Degenerate inputs are not rejected: like the official code, the SVD of
//! whatever cross-covariance results is used (all-zero weights give the identity).

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The official normalisation epsilon.
pub const PROCRUSTES_EPS: f64 = 1e-5;

/// `ref_from_src` minimising `Σ w_i |ref_i - (R src_i + t)|²` with the official normalisation;
/// negative weights count as zero.
///
/// # Panics
/// If the three slices differ in length.
pub fn weighted_procrustes(src: &[[f32; 3]], ref_: &[[f32; 3]], weights: &[f32]) -> Isometry3<f64> {
    assert!(
        src.len() == ref_.len() && src.len() == weights.len(),
        "weighted_procrustes: {} src, {} ref, {} weights",
        src.len(),
        ref_.len(),
        weights.len()
    );
    let weights: Vec<f64> = weights.iter().map(|&w| f64::from(w.max(0.0))).collect();
    let total: f64 = weights.iter().sum();
    if total <= 0.0 {
        // The official code gets R = I, t = 0 from the SVD of the zero matrix.
        return Isometry3::identity();
    }
    let scale = 1.0 / (total + PROCRUSTES_EPS);
    let point = |p: &[f32; 3]| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    let mut src_centroid = Vector3::zeros();
    let mut ref_centroid = Vector3::zeros();
    for ((s, r), &w) in src.iter().zip(ref_).zip(&weights) {
        src_centroid += point(s) * (w * scale);
        ref_centroid += point(r) * (w * scale);
    }
    // H = src_cᵀ (w ⊙ ref_c)
    let mut h = Matrix3::zeros();
    for ((s, r), &w) in src.iter().zip(ref_).zip(&weights) {
        h += (point(s) - src_centroid) * ((point(r) - ref_centroid) * (w * scale)).transpose();
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Isometry3::identity();
    };
    let v = v_t.transpose();
    // Reflection fix: diag(1, 1, sign det(V Uᵀ)); torch.sign(0) = 0 is kept as in the official code.
    let det = (v * u.transpose()).determinant();
    let sign = if det > 0.0 {
        1.0
    } else if det < 0.0 {
        -1.0
    } else {
        0.0
    };
    let rotation = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign)) * u.transpose();
    let translation = ref_centroid - rotation * src_centroid;
    let rotation = Rotation3::from_matrix_unchecked(rotation);
    Isometry3::from_parts(
        Translation3::from(translation),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// `T · p` in f64.
pub fn transform_point(transform: &Isometry3<f64>, p: &[f32; 3]) -> Vector3<f64> {
    let p = nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    (transform * p).coords
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{Fixture, assert_close_slice};

    fn to_points(values: &[f32]) -> Vec<[f32; 3]> {
        values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    #[test]
    fn weighted_procrustes_matches_official_fixture_including_reflection_and_zero_weights() {
        let Some(fx) = Fixture::open_or_skip(
            "matching_procrustes",
            "weighted_procrustes_matches_official_fixture_including_reflection_and_zero_weights",
        ) else {
            return;
        };
        let (src, shape) = fx.f32_values("input.src_points");
        let (ref_, _) = fx.f32_values("input.ref_points");
        let (weights, _) = fx.f32_values("input.weights");
        let (expected, _) = fx.f32_values("output.transform");
        let (batch, n) = (shape[0], shape[1]);
        let (atol, rtol) = fx.tolerance("output.transform");
        for b in 0..batch {
            let t = weighted_procrustes(
                &to_points(&src[b * n * 3..(b + 1) * n * 3]),
                &to_points(&ref_[b * n * 3..(b + 1) * n * 3]),
                &weights[b * n..(b + 1) * n],
            );
            let m = t.to_homogeneous();
            let actual: Vec<f32> = (0..16).map(|k| m[(k / 4, k % 4)] as f32).collect();
            assert_close_slice(
                &actual,
                &expected[b * 16..(b + 1) * 16],
                atol,
                rtol,
                &format!("transform {b}"),
            );
        }
    }

    #[test]
    fn weighted_procrustes_recovers_a_known_motion_and_ignores_zero_weight_outliers() {
        let truth = Isometry3::new(Vector3::new(0.3, -1.2, 2.0), Vector3::new(0.4, -0.7, 1.1));
        let src: Vec<[f32; 3]> = (0..12)
            .map(|i| {
                let f = i as f32;
                [f.sin(), (1.7 * f).cos(), 0.1 * f]
            })
            .collect();
        let mut ref_: Vec<[f32; 3]> = src
            .iter()
            .map(|p| {
                let q = transform_point(&truth, p);
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect();
        ref_[3] = [9.0, 9.0, 9.0];
        let mut weights = vec![1000.0f32; 12];
        weights[3] = 0.0;
        let estimate = weighted_procrustes(&src, &ref_, &weights);
        let error = (estimate.to_homogeneous() - truth.to_homogeneous())
            .abs()
            .max();
        assert!(error < 1e-5, "max entry error {error}");
        assert_eq!(
            weighted_procrustes(&src, &ref_, &[0.0; 12]),
            Isometry3::identity()
        );
    }
}
