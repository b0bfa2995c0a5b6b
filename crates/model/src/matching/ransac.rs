//! The RANSAC alternative to LGR (reference §5 step 6; official `eval.py --method=ransac
//! --num_corr=N`): correspondence RANSAC on the top-N fine correspondences by score.

use nalgebra::Isometry3;
use se3et_registration::ransac::{CorrespondenceRansac, RansacConfig};

use super::FineMatches;
use crate::ModelError;
use crate::config::PoseSection;

/// The indices of the `num` highest-scoring correspondences, best first (ties by index, as a
/// stable `argsort(-scores)`).
pub fn top_correspondences(scores: &[f32], num: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    order.truncate(num);
    order
}

/// Correspondence RANSAC (se3et-registration) on the top `pose.ransac_num_correspondences`.
///
/// # Errors
/// [`ModelError::Registration`] if RANSAC rejects its config or has too few correspondences.
pub fn ransac_on_top_correspondences(
    matches: &FineMatches,
    pose: &PoseSection,
) -> Result<Isometry3<f64>, ModelError> {
    let top = top_correspondences(&matches.scores, pose.ransac_num_correspondences);
    let src: Vec<[f32; 3]> = top.iter().map(|&i| matches.src_points[i]).collect();
    let ref_: Vec<[f32; 3]> = top.iter().map(|&i| matches.ref_points[i]).collect();
    let ransac = CorrespondenceRansac::new(RansacConfig {
        distance_threshold_m: pose.ransac_distance_threshold,
        ransac_n: pose.ransac_n,
        max_iterations: pose.ransac_max_iterations,
        seed: pose.ransac_seed,
        ..RansacConfig::three_d_match()
    })?;
    Ok(ransac.run_paired(&src, &ref_)?.ref_from_src)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::procrustes::transform_point;

    #[test]
    fn ransac_on_top_correspondences_recovers_motion_despite_low_score_outliers() {
        let truth = Isometry3::new(
            nalgebra::Vector3::new(0.2, -0.1, 0.4),
            nalgebra::Vector3::new(0.3, 0.1, -0.2),
        );
        let mut src_points = Vec::new();
        let mut ref_points = Vec::new();
        let mut scores = Vec::new();
        for i in 0..60 {
            let f = i as f32 * 0.37;
            let s = [f.sin(), (1.3 * f).cos(), 0.05 * f];
            let r = transform_point(&truth, &s);
            src_points.push(s);
            if i % 3 == 0 {
                // Outliers, all scored below every inlier.
                ref_points.push([r.x as f32 + 0.8, r.y as f32 - 0.5, r.z as f32]);
                scores.push(0.1);
            } else {
                ref_points.push([r.x as f32, r.y as f32, r.z as f32]);
                scores.push(0.5 + i as f32 * 1e-3);
            }
        }
        assert_eq!(top_correspondences(&scores, 3), vec![59, 58, 56]);
        let matches = FineMatches {
            ref_points,
            src_points,
            scores,
            patch_indices: vec![0; 60],
            ref_from_src: Isometry3::identity(),
            used_fallback: false,
            num_inliers: 0,
        };
        let pose = PoseSection {
            ransac_num_correspondences: 40,
            ransac_max_iterations: 2000,
            ..PoseSection::default()
        };
        let estimate = ransac_on_top_correspondences(&matches, &pose).unwrap();
        let error = (estimate.to_homogeneous() - truth.to_homogeneous())
            .abs()
            .max();
        assert!(error < 1e-4, "error {error}");
    }
}
