//! An initial guess for the `fpfh` and `se3et` methods (`auto` takes it as one more hypothesis,
//! [`crate::auto::register_auto`]): the guess, refined by ICP, competes with the method's answer
//! on the clouds, scored by `auto`'s verification, and the better-verified pose is returned.
//!
//! A guess never replaces a method's answer unchecked: a wrong guess loses to a right answer, and
//! a right guess (odometry, the previous frame's pose) rescues a pair the method got wrong.
//!
//! 1. Both clouds subsampled with normals as the FPFH pipeline prepares them.
//! 2. The guess refined by point-to-plane ICP, coarse then fine (`auto`'s step 4); the method's
//!    answer kept as it is.
//! 3. Both verified on the clouds (`auto`'s step 5); the better one wins.
//! 4. `reliable`: the method's own flag when its answer wins; for the guess, plausible and either
//!    agreeing with the method's answer or scoring at least `min_reliable_score`.

use nalgebra::Isometry3;

use se3et_cloud::PointCloud;
use se3et_registration::pipeline::{RegistrationResult, prepare_clouds};

use crate::auto::{AutoConfig, Candidate, agreeing_share, refine_and_verify};

/// The better-verified of `answer` (a method's result on `ref_` and `src`) and the refined guess
/// `init` of `ref_from_src` (module documentation); `result.hypotheses` lists both.
///
/// # Errors
/// When the clouds cannot be prepared or verified (bad clouds, bad settings).
pub fn with_guess(
    ref_: &PointCloud,
    src: &PointCloud,
    answer: RegistrationResult,
    init: &Isometry3<f64>,
    config: &AutoConfig,
) -> anyhow::Result<RegistrationResult> {
    // 1. The clouds.
    let clouds = prepare_clouds(ref_, src, &config.fpfh.preparation())?;

    // 2.–3. Refinement and verification.
    let candidates = vec![
        Candidate {
            source: answer.method.clone(),
            pose: answer.ref_from_src,
            refine: false,
            refined: answer.timings_ms.contains_key("icp"),
        },
        Candidate::to_refine("init".into(), *init),
    ];
    let mut warnings = Vec::new();
    let (mut hypotheses, best) =
        refine_and_verify(ref_, src, &clouds, candidates, config, &mut warnings)?;
    hypotheses[best].chosen = true;

    // 4. The answer.
    let mut result = answer;
    result.warnings.extend(warnings);
    if best == 1 {
        let winner = &hypotheses[1];
        let plausibility = winner.score.plausibility.clone();
        let agrees = !winner.support.is_empty();
        result.ref_from_src = winner.ref_from_src;
        result.reliable =
            plausibility.passed() && (agrees || winner.score.score >= config.min_reliable_score);
        result.warnings.push(format!(
            "the guess (init), refined by ICP, verified better than the {} answer ({:.3} against \
             {:.3}) and is returned",
            result.method, winner.score.score, hypotheses[0].score.score
        ));
        result
            .warnings
            .extend(plausibility.failures.iter().cloned());
        let threshold = config.fpfh.distance_threshold_factor * clouds.voxel_size_m;
        result.inlier_ratio = result
            .correspondences
            .as_ref()
            .map_or(0.0, |c| agreeing_share(c, &winner.ref_from_src, threshold));
        result.fitness = plausibility.fitness;
        result.inlier_rmse_m = plausibility.inlier_rmse_m;
        result.plausibility = Some(plausibility);
    }
    result.hypotheses = hypotheses;
    Ok(result)
}
