//! Registration metrics as the reference evaluates them (reference §7).
//!
//! - RRE / RTE: `acos(clip((tr(R_estᵀ R_gt) − 1) / 2))` in degrees and `‖t_gt − t_est‖` in metres.
//! - 3DMatch registration recall: the pose error under the gt.info information matrix Σ,
//!   `err = erᵀ Σ er / Σ[0,0]` with `ΔT = T_gt⁻¹ T_est` and `er = [Δt, q_xyz(ΔR)]` (the
//!   quaternion with `w ≥ 0`, the convention of the official 3DMatch `dcm2quat`/`-q(2:4)` and of
//!   GeoTransformer's `transforms3d.mat2quat`), accepted if `err < 0.2²`, counted only on pairs with
//!   `src_id > ref_id + 1`, averaged per scene then over scenes.
//! - Inlier ratio (0.1 m) and feature-matching recall (IR ≥ 0.05), scene-averaged.
//! - KITTI: recall of `RRE < 5° ∧ RTE < 2 m`, pair-averaged; RRE/RTE over accepted pairs.
//! - The per-pair `Evaluator` RMSE: `mean ‖T_gt p − T_est p‖` over the raw src points.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Matrix3, Matrix4, Matrix6, Point3, UnitQuaternion, Vector6};
use se3et_geometry::so3;
use serde::{Deserialize, Serialize};

/// Acceptance threshold of the 3DMatch covariance error, `0.2²` (reference §7).
pub const COVARIANCE_ERROR_THRESHOLD: f64 = 0.2 * 0.2;
/// Residual below which a correspondence is an inlier on 3DMatch, metres.
pub const INLIER_RADIUS_3DMATCH_M: f64 = 0.1;
/// Residual below which a correspondence is an inlier on KITTI, metres.
pub const INLIER_RADIUS_KITTI_M: f64 = 1.0;
/// Inlier ratio at which a pair counts as a feature match (FMR).
pub const FMR_INLIER_RATIO_THRESHOLD: f64 = 0.05;
/// KITTI acceptance: RRE below this many degrees ...
pub const KITTI_RRE_THRESHOLD_DEG: f64 = 5.0;
/// ... and RTE below this many metres.
pub const KITTI_RTE_THRESHOLD_M: f64 = 2.0;

/// Relative rotation error in degrees, `acos(clip((tr(R_estᵀ R_gt) − 1) / 2, −1, 1))`.
///
/// Both rotations are unit quaternions, so a GT read from a file must already be projected onto
/// SO(3) (the benchmark readers do that); see [`rre_deg_from_matrices`] for raw matrices.
pub fn rre_deg(est: &Isometry3<f64>, gt: &Isometry3<f64>) -> f64 {
    so3::rotation_error_deg(
        &est.rotation.to_rotation_matrix(),
        &gt.rotation.to_rotation_matrix(),
    )
}

/// Relative translation error in metres, `‖t_gt − t_est‖`.
pub fn rte_m(est: &Isometry3<f64>, gt: &Isometry3<f64>) -> f64 {
    (gt.translation.vector - est.translation.vector).norm()
}

/// RRE in degrees between a raw estimated and a raw GT 4×4 matrix, both rotation blocks
/// projected onto SO(3) first (gt.log rotations are printed with 8 decimals and are not exactly
/// orthonormal; without the projection a perfect estimate shows an error floor of ~0.3–1°).
///
/// # Panics
/// If either matrix holds NaN or infinity.
pub fn rre_deg_from_matrices(est: &Matrix4<f64>, gt: &Matrix4<f64>) -> f64 {
    let block = |m: &Matrix4<f64>| -> Matrix3<f64> { m.fixed_view::<3, 3>(0, 0).into_owned() };
    so3::rotation_error_deg(
        &so3::project_to_so3(&block(est)),
        &so3::project_to_so3(&block(gt)),
    )
}

/// The 3DMatch pose error under the gt.info information matrix (reference §7):
/// `ΔT = T_gt⁻¹ T_est`, `er = [Δt, q_xyz]` with `q` the unit quaternion of ΔR (sign chosen so
/// that `w ≥ 0`), `err = erᵀ Σ er / Σ[0,0]`.
///
/// `gt` is the matrix as read from gt.log (its inverse is taken in full, as numpy does); ΔR is
/// projected onto SO(3) before taking its quaternion. Returns NaN if `gt` is singular.
pub fn covariance_error(
    est: &Isometry3<f64>,
    gt: &Matrix4<f64>,
    information: &Matrix6<f64>,
) -> f64 {
    let Some(gt_inv) = gt.try_inverse() else {
        return f64::NAN;
    };
    let delta = gt_inv * est.to_homogeneous();
    let rotation = so3::project_to_so3(&delta.fixed_view::<3, 3>(0, 0).into_owned());
    let mut q = UnitQuaternion::from_rotation_matrix(&rotation).into_inner();
    if q.w < 0.0 {
        q = -q;
    }
    let er = Vector6::new(delta[(0, 3)], delta[(1, 3)], delta[(2, 3)], q.i, q.j, q.k);
    (er.transpose() * information * er)[(0, 0)] / information[(0, 0)]
}

/// Fraction of correspondences with `‖T_gt · src − ref‖ < radius_m` (strict, as in the reference).
/// Zero for an empty list.
///
/// # Shapes
/// `ref_corr`, `src_corr`: (C, 3), row `i` of both is correspondence `i` (shorter one decides C).
pub fn inlier_ratio(
    ref_corr: &[[f32; 3]],
    src_corr: &[[f32; 3]],
    gt: &Isometry3<f64>,
    radius_m: f64,
) -> f64 {
    let n = ref_corr.len().min(src_corr.len());
    if n == 0 {
        return 0.0;
    }
    let inliers = ref_corr
        .iter()
        .zip(src_corr)
        .filter(|(r, s)| (gt * point(s) - point(r)).norm() < radius_m)
        .count();
    inliers as f64 / n as f64
}

/// The per-pair `Evaluator` RMSE of the reference: `mean ‖(T_gt⁻¹ T_est) p − p‖` over the src
/// points, equal to `mean ‖T_gt p − T_est p‖`. Zero for an empty cloud.
///
/// # Shapes
/// `src_points`: (N, 3).
pub fn evaluator_rmse(src_points: &[[f32; 3]], est: &Isometry3<f64>, gt: &Isometry3<f64>) -> f64 {
    if src_points.is_empty() {
        return 0.0;
    }
    let delta = gt.inverse() * est;
    let sum: f64 = src_points
        .iter()
        .map(|p| {
            let p = point(p);
            (delta * p - p).norm()
        })
        .sum();
    sum / src_points.len() as f64
}

fn point(p: &[f32; 3]) -> Point3<f64> {
    Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

/// The evaluation of one 3DMatch/3DLoMatch pair, the input of [`summarize_3dmatch`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThreeDMatchPairEvaluation {
    /// Scene name.
    pub scene: String,
    /// Fragment id of the reference cloud (`frag_id0`).
    pub ref_id: usize,
    /// Fragment id of the source cloud (`frag_id1`).
    pub src_id: usize,
    /// Inlier ratio of the pair's correspondences ([`inlier_ratio`] at 0.1 m).
    pub inlier_ratio: f64,
    /// [`covariance_error`] of the estimate.
    pub covariance_error: f64,
    /// RRE of the estimate, degrees.
    pub rre_deg: f64,
    /// RTE of the estimate, metres.
    pub rte_m: f64,
}

impl ThreeDMatchPairEvaluation {
    /// Whether the pair enters registration recall: `src_id > ref_id + 1` (non-consecutive).
    pub fn counts_for_recall(&self) -> bool {
        self.src_id > self.ref_id + 1
    }

    /// Whether the pair counts for recall and its covariance error is below `0.2²`.
    pub fn is_registered(&self) -> bool {
        self.counts_for_recall() && self.covariance_error < COVARIANCE_ERROR_THRESHOLD
    }
}

/// Scene-averaged 3DMatch metrics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThreeDMatchSummary {
    /// Registration recall: mean over scenes of the accepted fraction of non-consecutive pairs.
    pub registration_recall: f64,
    /// Mean over scenes of the mean inlier ratio (all pairs).
    pub inlier_ratio: f64,
    /// Mean over scenes of the fraction of pairs with IR ≥ 0.05 (all pairs).
    pub feature_matching_recall: f64,
    /// Mean over scenes of the mean RRE of accepted pairs (scenes without one are skipped), degrees.
    pub rre_deg: f64,
    /// Mean over scenes of the mean RTE of accepted pairs, metres.
    pub rte_m: f64,
    /// Number of pairs evaluated.
    pub num_pairs: usize,
    /// Number of pairs that enter registration recall.
    pub num_recall_pairs: usize,
    /// Number of scenes.
    pub num_scenes: usize,
}

/// Aggregates per-pair evaluations the way the reference's `eval.py` does: every meter is averaged
/// per scene first, then over scenes. Means of empty sets are NaN (e.g. RRE with no accepted pair).
pub fn summarize_3dmatch(pairs: &[ThreeDMatchPairEvaluation]) -> ThreeDMatchSummary {
    let mut scenes: BTreeMap<&str, Vec<&ThreeDMatchPairEvaluation>> = BTreeMap::new();
    for p in pairs {
        scenes.entry(p.scene.as_str()).or_default().push(p);
    }
    let mut rr = Vec::new();
    let mut ir = Vec::new();
    let mut fmr = Vec::new();
    let mut rre = Vec::new();
    let mut rte = Vec::new();
    for scene in scenes.values() {
        ir.push(mean(scene.iter().map(|p| p.inlier_ratio)));
        fmr.push(mean(scene.iter().map(|p| {
            f64::from(u8::from(p.inlier_ratio >= FMR_INLIER_RATIO_THRESHOLD))
        })));
        let recall_pairs: Vec<_> = scene.iter().filter(|p| p.counts_for_recall()).collect();
        if !recall_pairs.is_empty() {
            rr.push(mean(
                recall_pairs
                    .iter()
                    .map(|p| f64::from(u8::from(p.is_registered()))),
            ));
        }
        let accepted: Vec<_> = scene.iter().filter(|p| p.is_registered()).collect();
        if !accepted.is_empty() {
            rre.push(mean(accepted.iter().map(|p| p.rre_deg)));
            rte.push(mean(accepted.iter().map(|p| p.rte_m)));
        }
    }
    ThreeDMatchSummary {
        registration_recall: mean(rr.into_iter()),
        inlier_ratio: mean(ir.into_iter()),
        feature_matching_recall: mean(fmr.into_iter()),
        rre_deg: mean(rre.into_iter()),
        rte_m: mean(rte.into_iter()),
        num_pairs: pairs.len(),
        num_recall_pairs: pairs.iter().filter(|p| p.counts_for_recall()).count(),
        num_scenes: scenes.len(),
    }
}

/// KITTI metrics over pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KittiSummary {
    /// Fraction of pairs with RRE < 5° and RTE < 2 m (pair-averaged).
    pub registration_recall: f64,
    /// Mean RRE over accepted pairs, degrees (NaN if none).
    pub rre_deg: f64,
    /// Mean RTE over accepted pairs, metres (NaN if none).
    pub rte_m: f64,
    /// Number of pairs.
    pub num_pairs: usize,
    /// Number of accepted pairs.
    pub num_accepted: usize,
}

/// KITTI recall from per-pair `(rre_deg, rte_m)` (reference §7, `se3eti.kitti/eval.py`).
pub fn summarize_kitti(errors: &[(f64, f64)]) -> KittiSummary {
    let accepted: Vec<(f64, f64)> = errors
        .iter()
        .copied()
        .filter(|&(rre, rte)| rre < KITTI_RRE_THRESHOLD_DEG && rte < KITTI_RTE_THRESHOLD_M)
        .collect();
    KittiSummary {
        registration_recall: if errors.is_empty() {
            f64::NAN
        } else {
            accepted.len() as f64 / errors.len() as f64
        },
        rre_deg: mean(accepted.iter().map(|e| e.0)),
        rte_m: mean(accepted.iter().map(|e| e.1)),
        num_pairs: errors.len(),
        num_accepted: accepted.len(),
    }
}

/// Fraction of pairs whose inlier ratio is at least `threshold` (FMR; 0.05 in the reference).
/// NaN for no pairs.
pub fn feature_matching_recall(inlier_ratios: &[f64], threshold: f64) -> f64 {
    mean(
        inlier_ratios
            .iter()
            .map(|&ir| f64::from(u8::from(ir >= threshold))),
    )
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}
