//! The `auto` method: the FPFH pipeline and one network forward on the same pair, every
//! hypothesis of both, and of a joint RANSAC over their pooled correspondences, refined by ICP
//! and scored by one verification on the two clouds; the best one is the answer.
//!
//! The two methods fail on different pairs (on a rotated sample of the 3DMatch test set, one of
//! them was right on 89 of 100 3DMatch-list trials where each alone got 79–80), and the
//! reliability flags alone cannot tell which is right: the choice between hypotheses is made on
//! the clouds instead ([`se3et_registration::verify`]).
//!
//! 1. The network forward (paper §III: backbone, transformer, matching) and its pose estimators
//!    on its fine correspondences (paper §III-D: LGR; RANSAC on the top N).
//! 2. The FPFH pipeline (its voxel, normals, FPFH, mutual matching, RANSAC, ICP).
//! 3. A joint RANSAC over the FPFH matches and the network's top correspondences pooled: a
//!    pose can be supported by a few correct matches of each method where neither alone has
//!    enough.
//! 4. Each hypothesis refined by point-to-plane ICP on the FPFH clouds, coarse then fine.
//! 5. Each refined hypothesis verified; the plausible ones rank first, among them those that at
//!    least `min_agreeing` hypotheses agree on, then the highest score wins.
//! 6. `reliable`: the winner passes the plausibility checks, and both methods found it (a
//!    hypothesis of FPFH and one of the network agree with it) or it scores at least
//!    `min_reliable_score`.

use std::time::Instant;

use anyhow::Context;
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use se3et_cloud::PointCloud;
use se3et_registration::pipeline::{
    CorrespondencePoints, FpfhPipelineConfig, PreparedClouds, RegistrationResult,
    register_fpfh_with_clouds,
};
use se3et_registration::ransac::{CorrespondenceRansac, RansacConfig};
use se3et_registration::refine::icp_stages;
use se3et_registration::verify::{CloudWithNormals, Hypothesis, Verifier, VerifyConfig};

use crate::PoseChoice;
use crate::network::{LoadedNetwork, NetworkOptions, forward_pair, results_of_forward};

/// Settings of [`register_auto`]; distances are multiples of the FPFH voxel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AutoConfig {
    /// The FPFH pipeline (step 2), whose subsampled clouds and normals steps 3–5 use too.
    pub fpfh: FpfhPipelineConfig,
    /// The network's pose estimators (step 1). Default `lgr`, `ransac-1000`, `ransac-5000`.
    pub network_poses: Vec<PoseChoice>,
    /// Network correspondences (highest-scoring first) pooled into the joint RANSAC. Default 1000.
    pub joint_network_correspondences: usize,
    /// Iterations of the joint RANSAC (its threshold is the FPFH pipeline's). Default 50,000.
    pub joint_max_iterations: usize,
    /// ICP distances of the refinement, coarse to fine, in voxels. Default `[1.5, 0.4]`.
    pub icp_distance_factors: Vec<f64>,
    /// ICP iteration cap per distance. Default 20.
    pub icp_max_iterations: usize,
    /// The verification of every hypothesis.
    pub verify: VerifyConfig,
    /// Two hypotheses agree when their rotations differ by less than this, degrees. Default 5.
    pub agreement_deg: f64,
    /// ... and their translations by less than this, in voxels. Default 2.
    pub agreement_voxels: f64,
    /// A plausible hypothesis that at least this many hypotheses agree on (itself included, at
    /// the tolerance above) ranks before a plausible one that fewer agree on, whatever their
    /// scores. Default 3 (of the five: FPFH, the network's three estimators and the joint
    /// RANSAC); 0 turns it off.
    pub min_agreeing: usize,
    /// Lowest verification score of a reliable answer that only one method found. Default 0.6.
    pub min_reliable_score: f64,
}

impl Candidate {
    pub(crate) fn to_refine(source: String, pose: Isometry3<f64>) -> Self {
        Self {
            source,
            pose,
            refine: true,
            refined: false,
        }
    }
}

impl Default for AutoConfig {
    fn default() -> Self {
        Self {
            fpfh: FpfhPipelineConfig::default(),
            network_poses: vec![
                PoseChoice::Lgr,
                PoseChoice::Ransac(1000),
                PoseChoice::Ransac(5000),
            ],
            joint_network_correspondences: 1000,
            joint_max_iterations: 50_000,
            icp_distance_factors: vec![1.5, 0.4],
            icp_max_iterations: 20,
            verify: VerifyConfig::default(),
            agreement_deg: 5.0,
            agreement_voxels: 2.0,
            min_agreeing: 3,
            min_reliable_score: 0.6,
        }
    }
}

/// What [`register_auto`] returns: its answer, and the answers the methods would give alone.
#[derive(Debug, Clone)]
pub struct AutoOutcome {
    /// The answer (`method` = `auto`), with every hypothesis in `hypotheses`.
    pub result: RegistrationResult,
    /// The FPFH pipeline's own result, as `register_fpfh` returns it (`None` when it failed).
    pub fpfh: Option<RegistrationResult>,
    /// The network's own results, one per `network_poses` estimator (empty when it failed).
    pub network: Vec<RegistrationResult>,
}

/// A hypothesis before refinement and verification.
pub(crate) struct Candidate {
    pub(crate) source: String,
    pub(crate) pose: Isometry3<f64>,
    /// Refine it by ICP (step 4); a method's own refined answer is kept as it is.
    pub(crate) refine: bool,
    /// It was refined before (reported in its hypothesis when `refine` is false).
    pub(crate) refined: bool,
}

/// Registers `src` onto `ref_` with both methods and returns the best-verified hypothesis (module
/// documentation). `options` are the network's (input scale, profiling); `init`, a guess of
/// `ref_from_src`, is one more hypothesis (source `init`), refined and verified with the others.
///
/// # Errors
/// When neither method produces an estimate (the error of each is named), or a setting is invalid.
pub fn register_auto(
    network: &LoadedNetwork,
    ref_: &PointCloud,
    src: &PointCloud,
    options: &NetworkOptions,
    config: &AutoConfig,
    init: Option<&Isometry3<f64>>,
) -> anyhow::Result<AutoOutcome> {
    anyhow::ensure!(
        !config.network_poses.is_empty(),
        "auto: no network pose estimator given (network_poses)"
    );
    let start = Instant::now();
    let mut warnings = Vec::new();
    let mut timings = std::collections::BTreeMap::new();
    let mut lap = |name: &str, since: Instant| {
        timings.insert(name.to_string(), since.elapsed().as_secs_f64() * 1e3);
        Instant::now()
    };

    // 1. The network forward and its estimators.
    let network_out =
        forward_pair(&network.model, &network.device, ref_, src, options).and_then(|forward| {
            let results = results_of_forward(
                network.model.config(),
                &forward,
                ref_,
                src,
                options,
                &config.network_poses,
            )?;
            Ok((forward, results))
        });
    let t = lap("network", start);

    // 2. The FPFH pipeline.
    let fpfh_out = register_fpfh_with_clouds(ref_, src, &config.fpfh);
    let t = lap("fpfh", t);

    let (forward, network_results) = match network_out {
        Ok(out) => (Some(out.0), out.1),
        Err(e) => {
            warnings.push(format!("the network gave no estimate: {e:#}"));
            (None, Vec::new())
        }
    };
    let (fpfh_result, clouds) = match fpfh_out {
        Ok((result, clouds)) => (result, clouds),
        Err(e) => {
            let Some(mut first) = network_results.first().cloned() else {
                // FPFH's typed error (bad input is bad for both), the network's in the context.
                return Err(anyhow::Error::from(e).context(format!(
                    "auto: neither method gave an estimate ({})",
                    warnings.join("; ")
                )));
            };
            // Without the FPFH clouds there is nothing to verify on: the network's answer.
            first.method = "auto".into();
            first.reliable = false;
            first.warnings.push(format!(
                "FPFH gave no estimate ({e}): the network's {} estimate is returned unverified",
                config.network_poses[0]
            ));
            return Ok(AutoOutcome {
                result: first,
                fpfh: None,
                network: network_results,
            });
        }
    };

    // FPFH's own estimate is already refined by its pipeline's ICP.
    let mut candidates = vec![Candidate {
        source: "fpfh".into(),
        pose: fpfh_result.ref_from_src,
        refine: false,
        refined: fpfh_result.timings_ms.contains_key("icp"),
    }];
    for (choice, result) in config.network_poses.iter().zip(&network_results) {
        candidates.push(Candidate::to_refine(
            format!("se3et/{choice}"),
            result.ref_from_src,
        ));
    }

    // 3. The joint RANSAC over the pooled correspondences.
    if let Some(forward) = &forward {
        match joint_ransac(&clouds, forward, config) {
            Ok(pose) => candidates.push(Candidate::to_refine("joint".into(), pose)),
            Err(e) => warnings.push(format!("joint RANSAC gave no estimate: {e:#}")),
        }
    }
    if let Some(guess) = init {
        candidates.push(Candidate::to_refine("init".into(), *guess));
    }
    let t = lap("joint", t);

    // 4.–5. Refinement and verification.
    let (mut hypotheses, best) =
        refine_and_verify(ref_, src, &clouds, candidates, config, &mut warnings)?;
    hypotheses[best].chosen = true;
    lap("verify", t);

    // 6. The answer and its reliability: plausible, and either found by both methods (FPFH
    // and the network independently) or scored high on its own.
    let winner = &hypotheses[best];
    let plausibility = winner.score.plausibility.clone();
    let found_by = |prefix: &str| {
        std::iter::once(&winner.source)
            .chain(&winner.support)
            .any(|s| s.starts_with(prefix))
    };
    let both_methods = found_by("fpfh") && found_by("se3et/");
    let reliable =
        plausibility.passed() && (both_methods || winner.score.score >= config.min_reliable_score);
    if !both_methods && winner.score.score < config.min_reliable_score {
        warnings.push(format!(
            "only one method found the answer ({}), and it scores {:.3}, below {:.3}",
            winner.source, winner.score.score, config.min_reliable_score
        ));
    }
    warnings.extend(plausibility.failures.iter().cloned());
    let correspondences = if winner.source.starts_with("se3et/") {
        network_results
            .first()
            .and_then(|r| r.correspondences.clone())
    } else {
        fpfh_result.correspondences.clone()
    };
    let threshold = config.fpfh.distance_threshold_factor * clouds.voxel_size_m;
    let inlier_ratio = correspondences
        .as_ref()
        .map_or(0.0, |c| agreeing_share(c, &winner.ref_from_src, threshold));
    timings.insert("total".into(), start.elapsed().as_secs_f64() * 1e3);
    let result = RegistrationResult {
        ref_from_src: winner.ref_from_src,
        method: "auto".into(),
        num_correspondences: correspondences.as_ref().map_or(0, |c| c.ref_points.len()),
        inlier_ratio,
        timings_ms: timings,
        reliable,
        warnings,
        fitness: plausibility.fitness,
        inlier_rmse_m: plausibility.inlier_rmse_m,
        voxel_size_m: clouds.voxel_size_m,
        voxel_size_source: fpfh_result.voxel_size_source,
        scale_factor: 1.0,
        plausibility: Some(plausibility),
        correspondences,
        hypotheses,
    };
    Ok(AutoOutcome {
        result,
        fpfh: Some(fpfh_result),
        network: network_results,
    })
}

/// Whether two poses are within 1° and half a voxel of each other: ICP from either ends in the
/// same basin, so one refinement serves both.
fn same_pose(a: &Isometry3<f64>, b: &Isometry3<f64>, voxel_size_m: f64) -> bool {
    within(a, b, (1f64.to_radians(), 0.5 * voxel_size_m))
}

/// Whether `b` is within `(angle in radians, distance)` of `a`: the rotation between them and
/// the distance between their translations.
fn within(a: &Isometry3<f64>, b: &Isometry3<f64>, (angle, distance): (f64, f64)) -> bool {
    let delta = a.inverse() * b;
    delta.rotation.angle() < angle
        && (a.translation.vector - b.translation.vector).norm() < distance
}

/// Step 3: RANSAC over the FPFH matches and the network's top correspondences, at the FPFH
/// pipeline's threshold and with its checkers.
fn joint_ransac(
    clouds: &PreparedClouds,
    forward: &crate::network::NetworkForward,
    config: &AutoConfig,
) -> anyhow::Result<Isometry3<f64>> {
    let network = forward.top_correspondences(config.joint_network_correspondences);
    let mut src_corr: Vec<[f32; 3]> = clouds
        .pairs
        .iter()
        .map(|p| clouds.src_points[p[0]])
        .collect();
    let mut ref_corr: Vec<[f32; 3]> = clouds
        .pairs
        .iter()
        .map(|p| clouds.ref_points[p[1]])
        .collect();
    src_corr.extend(network.src_points);
    ref_corr.extend(network.ref_points);
    let ransac = CorrespondenceRansac::new(RansacConfig {
        distance_threshold_m: config.fpfh.distance_threshold_factor * clouds.voxel_size_m,
        max_iterations: config.joint_max_iterations,
        seed: config.fpfh.seed,
        ..config.fpfh.ransac.clone()
    })?;
    Ok(ransac.run_paired(&src_corr, &ref_corr)?.ref_from_src)
}

/// Steps 4–5: each candidate to refine refined by ICP on the prepared clouds, all verified on the
/// clouds and given the sources of the others that agree with them; also the index of the best
/// (plausible first, then the highest score, the earliest on ties).
pub(crate) fn refine_and_verify(
    ref_: &PointCloud,
    src: &PointCloud,
    clouds: &PreparedClouds,
    candidates: Vec<Candidate>,
    config: &AutoConfig,
    warnings: &mut Vec<String>,
) -> anyhow::Result<(Vec<Hypothesis>, usize)> {
    // 4. A hypothesis next to an earlier one (the estimators often agree) takes that one's result.
    let mut refined: Vec<(Isometry3<f64>, bool)> = Vec::with_capacity(candidates.len());
    for (k, c) in candidates.iter().enumerate() {
        let twin = (0..k).find(|&j| same_pose(&candidates[j].pose, &c.pose, clouds.voxel_size_m));
        let outcome = match twin {
            Some(j) => refined[j],
            None if !c.refine => (c.pose, c.refined),
            None => match icp_stages(
                clouds,
                &c.pose,
                &config.icp_distance_factors,
                config.icp_max_iterations,
            ) {
                Ok((pose, _)) => (pose, true),
                Err(e) => {
                    warnings.push(format!(
                        "ICP could not refine the {} hypothesis: {e:#}",
                        c.source
                    ));
                    (c.pose, false)
                }
            },
        };
        refined.push(outcome);
    }

    // 5. Verification.
    let verifier = Verifier::new(
        &ref_.points,
        &src.points,
        CloudWithNormals {
            points: &clouds.ref_points,
            normals: &clouds.ref_normals,
            voxel_size_m: clouds.voxel_size_m,
        },
        CloudWithNormals {
            points: &clouds.src_points,
            normals: &clouds.src_normals,
            voxel_size_m: clouds.voxel_size_m,
        },
        clouds.spacing_m,
        &config.verify,
    )?;
    let mut hypotheses: Vec<Hypothesis> = Vec::with_capacity(refined.len());
    for (c, (pose, was_refined)) in candidates.into_iter().zip(refined) {
        let score = match hypotheses.iter().find(|h| h.ref_from_src == pose) {
            Some(twin) => twin.score.clone(),
            None => verifier.score(&pose)?,
        };
        hypotheses.push(Hypothesis {
            score,
            source: c.source,
            ref_from_src: pose,
            refined: was_refined,
            support: Vec::new(),
            chosen: false,
        });
    }
    let tolerance = (
        config.agreement_deg.to_radians(),
        config.agreement_voxels * clouds.voxel_size_m,
    );
    for k in 0..hypotheses.len() {
        hypotheses[k].support = (0..hypotheses.len())
            .filter(|&j| {
                j != k
                    && within(
                        &hypotheses[j].ref_from_src,
                        &hypotheses[k].ref_from_src,
                        tolerance,
                    )
            })
            .map(|j| hypotheses[j].source.clone())
            .collect();
    }
    let best = best_hypothesis(&hypotheses, config.min_agreeing).context("auto: no hypothesis")?;
    Ok((hypotheses, best))
}

/// Step 5's ranking: plausible hypotheses first; among them, those that at least
/// `min_agreeing` hypotheses agree on (the hypothesis and its `support`); then the highest
/// score; the earliest on ties (FPFH first, then the network's in order).
fn best_hypothesis(hypotheses: &[Hypothesis], min_agreeing: usize) -> Option<usize> {
    let rank = |h: &Hypothesis| {
        let plausible = h.score.plausibility.passed();
        (
            plausible,
            plausible && 1 + h.support.len() >= min_agreeing,
            h.score.score,
        )
    };
    (0..hypotheses.len()).rev().max_by(|&a, &b| {
        let (pa, ca, sa) = rank(&hypotheses[a]);
        let (pb, cb, sb) = rank(&hypotheses[b]);
        pa.cmp(&pb).then(ca.cmp(&cb)).then(sa.total_cmp(&sb))
    })
}

/// The share of `correspondences` that `ref_from_src` maps within `threshold` metres.
pub(crate) fn agreeing_share(
    correspondences: &CorrespondencePoints,
    ref_from_src: &Isometry3<f64>,
    threshold: f64,
) -> f64 {
    let agree = correspondences
        .ref_points
        .iter()
        .zip(&correspondences.src_points)
        .filter(|(r, s)| {
            let moved = se3et_geometry::se3::transform_point(ref_from_src, s);
            let d2: f32 = (0..3).map(|i| (moved[i] - r[i]).powi(2)).sum();
            f64::from(d2.sqrt()) < threshold
        })
        .count();
    agree as f64 / correspondences.ref_points.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use se3et_registration::plausibility::Plausibility;
    use se3et_registration::verify::HypothesisScore;

    use super::*;

    fn hypothesis(source: &str, score: f64, plausible: bool, support: &[&str]) -> Hypothesis {
        Hypothesis {
            source: source.into(),
            ref_from_src: Isometry3::identity(),
            refined: true,
            score: HypothesisScore {
                score,
                overlap: [0.0; 3],
                normal_fit: score,
                plausibility: Plausibility {
                    spacing_m: 0.01,
                    threshold_m: 0.03,
                    num_sampled: 100,
                    num_inliers: 50,
                    fitness: 0.5,
                    inlier_rmse_m: 0.01,
                    coverage: 0.8,
                    thickness: [0.5, 0.2],
                    failures: if plausible {
                        Vec::new()
                    } else {
                        vec!["coverage".into()]
                    },
                },
            },
            support: support.iter().map(|s| (*s).into()).collect(),
            chosen: false,
        }
    }

    #[test]
    fn agreement_ranks_before_score_among_plausible_hypotheses_only() {
        let net = ["se3et/lgr", "se3et/ransac-1000", "joint"];
        let hypotheses = vec![
            hypothesis("fpfh", 0.9, true, &[]),
            hypothesis("se3et/lgr", 0.5, true, &net[1..]),
            hypothesis("se3et/ransac-1000", 0.5, true, &[net[0], net[2]]),
            hypothesis("joint", 0.5, true, &net[..2]),
        ];
        // Three agree on the network's pose: it wins over a lone higher score; the earliest of
        // the tied ones.
        assert_eq!(best_hypothesis(&hypotheses, 3), Some(1));
        // Without the rule, or when more must agree than do, the score decides.
        assert_eq!(best_hypothesis(&hypotheses, 0), Some(0));
        assert_eq!(best_hypothesis(&hypotheses, 4), Some(0));
        // Agreement does not make an implausible hypothesis rank first.
        let mut implausible = hypotheses.clone();
        for h in &mut implausible[1..] {
            h.score.plausibility.failures.push("rmse".into());
        }
        assert_eq!(best_hypothesis(&implausible, 3), Some(0));
        // With none plausible, the score decides.
        implausible[0]
            .score
            .plausibility
            .failures
            .push("rmse".into());
        assert_eq!(best_hypothesis(&implausible, 3), Some(0));
        assert_eq!(best_hypothesis(&[], 3), None);
    }
}
