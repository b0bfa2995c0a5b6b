//! Fine matching and local-to-global registration (reference §5 step 5; official
//! `modules/geotransformer/local_global_registration.py::LocalGlobalRegistration`, eval mode).

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use super::procrustes::{transform_point, weighted_procrustes};
use crate::ModelError;

/// Settings of fine matching and LGR (official `fine_matching.*`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FineMatchingConfig {
    /// Top-k per row and column (official `topk`: 3 for 3DMatch, 2 for KITTI).
    pub topk: usize,
    /// LGR inlier radius in metres (official `acceptance_radius`: 0.1; KITTI 0.6).
    pub acceptance_radius: f32,
    /// Keep an entry only if it is in the top-k of both its row and its column.
    pub mutual: bool,
    /// Minimum `exp(score)` of a correspondence (official `confidence_threshold`, 0.05).
    pub confidence_threshold: f32,
    /// Minimum correspondences of a patch for a local hypothesis (official
    /// `correspondence_threshold`, 3).
    pub correspondence_threshold: usize,
    /// Weighted Procrustes solves in the global refinement (official `num_refinement_steps`, 5).
    pub num_refinement_steps: usize,
    /// Keep the dustbin row/column (official `use_dustbin`; only `false` is supported).
    pub use_dustbin: bool,
    /// Weight scores by the coarse scores (official `use_global_score`; only `false` is supported).
    pub use_global_score: bool,
}

impl Default for FineMatchingConfig {
    fn default() -> Self {
        Self {
            topk: 3,
            acceptance_radius: 0.1,
            mutual: true,
            confidence_threshold: 0.05,
            correspondence_threshold: 3,
            num_refinement_steps: 5,
            use_dustbin: false,
            use_global_score: false,
        }
    }
}

/// Patch pairs as seen by fine matching: `P` pairs of `K`-point patches.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchPairs {
    /// Points per patch (`K`).
    pub num_points: usize,
    /// Row-major `[P, K]` ref patch points (padded slots hold the zero point).
    pub ref_points: Vec<[f32; 3]>,
    /// Row-major `[P, K]` src patch points.
    pub src_points: Vec<[f32; 3]>,
    /// Row-major `[P, K]`: true where the ref slot is a real point.
    pub ref_valid: Vec<bool>,
    /// Row-major `[P, K]`: true where the src slot is a real point.
    pub src_valid: Vec<bool>,
}

impl PatchPairs {
    /// Number of patch pairs (`P`).
    pub fn num_pairs(&self) -> usize {
        self.ref_valid
            .len()
            .checked_div(self.num_points)
            .unwrap_or(0)
    }
}

/// The output of fine matching and LGR.
#[derive(Debug, Clone, PartialEq)]
pub struct FineMatches {
    /// Ref point of every correspondence, in (patch, ref slot, src slot) row-major order.
    pub ref_points: Vec<[f32; 3]>,
    /// Src point of every correspondence.
    pub src_points: Vec<[f32; 3]>,
    /// `exp(score)` of every correspondence.
    pub scores: Vec<f32>,
    /// The patch pair each correspondence comes from.
    pub patch_indices: Vec<usize>,
    /// The LGR estimate, `ref_from_src`.
    pub ref_from_src: Isometry3<f64>,
    /// Whether no patch had enough correspondences and the initial fit used all of them.
    pub used_fallback: bool,
    /// Inliers of the final estimate among all correspondences.
    pub num_inliers: usize,
}

/// Fine matching then LGR.
///
/// `log_scores` is the OT log assignment without the dustbin. An entry is a correspondence iff
/// it is among the top-k of its row and (mutual) of its column, `exp(score) > threshold`, and both
/// points are valid. Every patch with at least `correspondence_threshold` correspondences gives a
/// weighted Procrustes hypothesis; the one with the most inliers among all correspondences
/// (first on a tie) seeds the global refinement; without any, the seed is a fit on all of them.
/// Then `num_refinement_steps` solves re-weight by `score · [residual < radius]` of the latest
/// estimate.
///
/// # Shapes
/// - `log_scores`: row-major `[P, K, K]` (ref slot, src slot)
///
/// # Errors
/// [`ModelError::InvalidInput`] on inconsistent sizes or unsupported options,
/// [`ModelError::Pose`] if there is no correspondence at all.
pub fn fine_matching_and_lgr(
    patches: &PatchPairs,
    log_scores: &[f32],
    config: &FineMatchingConfig,
) -> Result<FineMatches, ModelError> {
    let k = patches.num_points;
    let num_pairs = patches.num_pairs();
    if config.use_dustbin || config.use_global_score {
        return Err(ModelError::InvalidInput(
            "fine matching: use_dustbin and use_global_score are not supported (all official configs have them off)".into(),
        ));
    }
    if patches.ref_points.len() != num_pairs * k
        || patches.src_points.len() != num_pairs * k
        || patches.src_valid.len() != num_pairs * k
        || log_scores.len() != num_pairs * k * k
    {
        return Err(ModelError::InvalidInput(format!(
            "fine matching: {num_pairs} patch pairs of {k} points but {} scores",
            log_scores.len()
        )));
    }
    let topk = config.topk.min(k);
    let mut ref_corr = Vec::new();
    let mut src_corr = Vec::new();
    let mut scores = Vec::new();
    let mut patch_indices = Vec::new();
    let mut selected = vec![false; k * k];
    let mut order: Vec<usize> = Vec::with_capacity(k);
    for p in 0..num_pairs {
        let s: Vec<f32> = log_scores[p * k * k..(p + 1) * k * k]
            .iter()
            .map(|v| v.exp())
            .collect();
        let threshold = config.confidence_threshold;
        // Row side: top-k of each row above the threshold.
        let mut row_ok = vec![false; k * k];
        for i in 0..k {
            order.clear();
            order.extend(0..k);
            order.sort_by(|&a, &b| s[i * k + b].total_cmp(&s[i * k + a]).then(a.cmp(&b)));
            for &j in &order[..topk] {
                row_ok[i * k + j] = s[i * k + j] > threshold;
            }
        }
        // Column side.
        let mut col_ok = vec![false; k * k];
        for j in 0..k {
            order.clear();
            order.extend(0..k);
            order.sort_by(|&a, &b| s[b * k + j].total_cmp(&s[a * k + j]).then(a.cmp(&b)));
            for &i in &order[..topk] {
                col_ok[i * k + j] = s[i * k + j] > threshold;
            }
        }
        for i in 0..k {
            for j in 0..k {
                let side = if config.mutual {
                    row_ok[i * k + j] && col_ok[i * k + j]
                } else {
                    row_ok[i * k + j] || col_ok[i * k + j]
                };
                selected[i * k + j] =
                    side && patches.ref_valid[p * k + i] && patches.src_valid[p * k + j];
                if selected[i * k + j] {
                    ref_corr.push(patches.ref_points[p * k + i]);
                    src_corr.push(patches.src_points[p * k + j]);
                    scores.push(s[i * k + j]);
                    patch_indices.push(p);
                }
            }
        }
    }
    if scores.is_empty() {
        return Err(ModelError::Pose(
            "fine matching found no correspondence above the confidence threshold".into(),
        ));
    }

    let radius = f64::from(config.acceptance_radius);
    let inlier_flags = |transform: &Isometry3<f64>| -> Vec<bool> {
        ref_corr
            .iter()
            .zip(&src_corr)
            .map(|(r, s)| {
                let aligned = transform_point(transform, s);
                let residual = (0..3)
                    .map(|d| (f64::from(r[d]) - aligned[d]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                residual < radius
            })
            .collect()
    };
    let masked_scores = |flags: &[bool]| -> Vec<f32> {
        scores
            .iter()
            .zip(flags)
            .map(|(&s, &inlier)| if inlier { s } else { 0.0 })
            .collect()
    };

    // Local hypotheses, one per patch with enough correspondences.
    let mut best: Option<(usize, Vec<bool>)> = None;
    let mut start = 0;
    while start < patch_indices.len() {
        let p = patch_indices[start];
        let end = start
            + patch_indices[start..]
                .iter()
                .take_while(|&&q| q == p)
                .count();
        if end - start >= config.correspondence_threshold {
            let hypothesis = weighted_procrustes(
                &src_corr[start..end],
                &ref_corr[start..end],
                &scores[start..end],
            );
            let flags = inlier_flags(&hypothesis);
            let count = flags.iter().filter(|&&f| f).count();
            if best.as_ref().is_none_or(|(c, _)| count > *c) {
                best = Some((count, flags));
            }
        }
        start = end;
    }
    let used_fallback = best.is_none();
    let mut current_scores = match best {
        Some((_, flags)) => masked_scores(&flags),
        None => {
            let initial = weighted_procrustes(&src_corr, &ref_corr, &scores);
            masked_scores(&inlier_flags(&initial))
        }
    };

    // Global refinement.
    let mut estimate = weighted_procrustes(&src_corr, &ref_corr, &current_scores);
    for _ in 1..config.num_refinement_steps {
        current_scores = masked_scores(&inlier_flags(&estimate));
        estimate = weighted_procrustes(&src_corr, &ref_corr, &current_scores);
    }
    let num_inliers = inlier_flags(&estimate).iter().filter(|&&f| f).count();
    Ok(FineMatches {
        ref_points: ref_corr,
        src_points: src_corr,
        scores,
        patch_indices,
        ref_from_src: estimate,
        used_fallback,
        num_inliers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{Fixture, assert_close_slice};

    fn run_fixture(case: &str, test_name: &str, expect_fallback: bool) {
        let Some(fx) = Fixture::open_or_skip(case, test_name) else {
            return;
        };
        let points = |name: &str| -> Vec<[f32; 3]> {
            fx.f32_values(name)
                .0
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect()
        };
        let shape = fx.shape("input.ref_knn_points");
        let patches = PatchPairs {
            num_points: shape[1],
            ref_points: points("input.ref_knn_points"),
            src_points: points("input.src_knn_points"),
            ref_valid: fx.bool_values("input.ref_knn_masks").0,
            src_valid: fx.bool_values("input.src_knn_masks").0,
        };
        let config = FineMatchingConfig {
            topk: fx.config("k").as_u64().unwrap() as usize,
            acceptance_radius: fx.config("acceptance_radius").as_f64().unwrap() as f32,
            ..FineMatchingConfig::default()
        };
        let result =
            fine_matching_and_lgr(&patches, &fx.f32_values("input.score_mat").0, &config).unwrap();
        assert_eq!(result.used_fallback, expect_fallback);
        let flat = |p: &[[f32; 3]]| -> Vec<f32> { p.iter().flatten().copied().collect() };
        for (name, actual) in [
            ("output.ref_corr_points", flat(&result.ref_points)),
            ("output.src_corr_points", flat(&result.src_points)),
            ("output.corr_scores", result.scores.clone()),
        ] {
            let (atol, rtol) = fx.tolerance(name);
            assert_close_slice(&actual, &fx.f32_values(name).0, atol, rtol, name);
        }
        let m = result.ref_from_src.to_homogeneous();
        let actual: Vec<f32> = (0..16).map(|k| m[(k / 4, k % 4)] as f32).collect();
        let (atol, rtol) = fx.tolerance("output.estimated_transform");
        assert_close_slice(
            &actual,
            &fx.f32_values("output.estimated_transform").0,
            atol,
            rtol,
            "estimated_transform",
        );
    }

    #[test]
    fn lgr_matches_official_fixture_with_outlier_patches() {
        run_fixture(
            "matching_lgr",
            "lgr_matches_official_fixture_with_outlier_patches",
            false,
        );
    }

    #[test]
    fn lgr_fallback_branch_matches_official_fixture() {
        run_fixture(
            "matching_lgr_fallback",
            "lgr_fallback_branch_matches_official_fixture",
            true,
        );
    }

    #[test]
    fn lgr_recovers_a_known_motion_and_rejects_empty_matches() {
        // Two patches of 4 points each; src = truth⁻¹ · ref, perfect diagonal scores.
        let truth = Isometry3::new(
            nalgebra::Vector3::new(0.5, 0.2, -0.3),
            nalgebra::Vector3::new(0.1, 0.2, 0.3),
        );
        let ref_points: Vec<[f32; 3]> = (0..8)
            .map(|i| {
                let f = i as f32;
                [f.cos(), (2.0 * f).sin(), 0.3 * f]
            })
            .collect();
        let src_points: Vec<[f32; 3]> = ref_points
            .iter()
            .map(|p| {
                let q = transform_point(&truth.inverse(), p);
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect();
        let k = 4;
        let log_scores: Vec<f32> = (0..2 * k * k)
            .map(|e| {
                if (e % (k * k)) / k == e % k {
                    -0.1
                } else {
                    -8.0
                }
            })
            .collect();
        let patches = PatchPairs {
            num_points: k,
            ref_points,
            src_points,
            ref_valid: vec![true; 8],
            src_valid: vec![true; 8],
        };
        let result =
            fine_matching_and_lgr(&patches, &log_scores, &FineMatchingConfig::default()).unwrap();
        assert_eq!(result.scores.len(), 8);
        assert_eq!(result.num_inliers, 8);
        let error = (result.ref_from_src.to_homogeneous() - truth.to_homogeneous())
            .abs()
            .max();
        assert!(error < 1e-4, "error {error}");
        let hopeless = vec![-9.0f32; 2 * k * k];
        assert!(matches!(
            fine_matching_and_lgr(&patches, &hopeless, &FineMatchingConfig::default()),
            Err(ModelError::Pose(_))
        ));
    }
}
