//! Correspondence RANSAC with Open3D semantics.
//!
//! This is `registration_ransac_based_on_correspondence` as the reference calls it (reference §5
//! item 6): sample `ransac_n` correspondences, fit a rigid transform (Kabsch, no scaling), run the
//! optional checkers, score the hypothesis, keep the best by score count then RMSE, and stop early
//! with Open3D's confidence formula `ceil(log(1 − c) / log(1 − w^n))`.
//!
//! Scoring ([`RansacScoring`]): by default the inliers among the correspondences are counted
//! (Open3D <= 0.12, the version the reference's Docker image pins). Open3D >= 0.13 (0.20
//! checked) instead counts the src points whose nearest ref point lies within the threshold and
//! only uses the correspondence inlier ratio for the early stop; [`RansacScoring::NearestNeighbor`]
//! reproduces that. Deliberate differences, documented on the fields: samples are drawn without
//! replacement, the winner can be refitted on its inliers (Open3D does not), and a new best with
//! no correspondence inlier does not end the loop.
//!
//! Speed: residuals are evaluated in f32 over padded structure-of-arrays blocks (vectorised by the
//! compiler), and a hypothesis is abandoned as soon as it can no longer beat the current best
//! (exact: an abandoned hypothesis can never be kept). Fits and reported numbers are f64.
//!
//! Determinism: iteration `i` belongs to chunk `i / 32`, and every chunk draws its samples from
//! its own RNG seeded by `(seed, chunk)`. Chunks run in parallel in batches of a fixed schedule
//! and are merged in iteration order, replaying Open3D's sequential early-stop rule exactly. The
//! result therefore depends on the seed only, not on the number of rayon threads.

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::RegistrationError;

mod scoring;
use scoring::{Scorer, evaluate_f64};

/// Iterations per chunk; each chunk has its own RNG stream.
const ITERATIONS_PER_CHUNK: usize = 32;
/// Chunks in the first parallel batch; the batch size doubles up to [`MAX_CHUNKS_PER_BATCH`].
const FIRST_CHUNKS_PER_BATCH: usize = 8;
/// Largest batch, in chunks.
const MAX_CHUNKS_PER_BATCH: usize = 128;

/// How RANSAC scores a hypothesis; the best has the highest score count, ties broken by RMSE.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum RansacScoring {
    /// Count correspondences with residual `|T·src_i − ref_i|` below the threshold (Open3D <= 0.12,
    /// the Open3D the reference's Docker image pins). Fast: f32 SIMD-friendly kernel.
    #[default]
    Correspondences,
    /// Open3D >= 0.13 (0.20 included): count src correspondence points whose nearest ref
    /// correspondence point (KD-tree over all of them) lies within the threshold, and take the
    /// early-stop ratio from the correspondence inlier ratio of each new best. This is what the
    /// reference computes when run with a current Open3D.
    NearestNeighbor,
}

/// Settings of correspondence RANSAC.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RansacConfig {
    /// Inlier threshold on the residual `|T·src − ref|`, metres (3DMatch 0.05, KITTI 0.3).
    pub distance_threshold_m: f64,
    /// Correspondences per sample (3DMatch 3, KITTI 4); at least 3, as in Open3D.
    pub ransac_n: usize,
    /// Maximum number of sampled hypotheses (50,000 in the reference).
    pub max_iterations: usize,
    /// Early-stop confidence in (0, 1]. `None` runs every iteration: this is what the reference
    /// gets from Open3D >= 0.12, where its `RANSACConvergenceCriteria(50000, 50000)` is clamped
    /// to a confidence of 1.0.
    pub confidence: Option<f64>,
    /// Edge-length checker similarity in (0, 1] (Open3D's usual value is 0.9); `None` disables.
    pub edge_length_checker: Option<f64>,
    /// Distance checker: reject a hypothesis unless every sampled correspondence is an inlier of
    /// its own fit (Open3D `CorrespondenceCheckerBasedOnDistance(distance_threshold_m)`).
    pub distance_checker: bool,
    /// How a hypothesis is scored (default [`RansacScoring::Correspondences`]).
    pub scoring: RansacScoring,
    /// Refit the best hypothesis on all its inliers (kept only if that is not worse by inlier
    /// count then RMSE). Open3D 0.20 does not refit; it returns the best sample's fit.
    pub refit_on_inliers: bool,
    /// Seed of the sampler.
    pub seed: u64,
}

impl RansacConfig {
    /// The reference's 3DMatch setting: 0.05 m, 3 points, 50,000 iterations, no early stop.
    pub fn three_d_match() -> Self {
        Self {
            distance_threshold_m: 0.05,
            ransac_n: 3,
            max_iterations: 50_000,
            confidence: None,
            edge_length_checker: None,
            distance_checker: false,
            scoring: RansacScoring::Correspondences,
            refit_on_inliers: true,
            seed: 0,
        }
    }

    /// The reference's KITTI setting: 0.3 m, 4 points, 50,000 iterations, no early stop.
    pub fn kitti() -> Self {
        Self {
            distance_threshold_m: 0.3,
            ransac_n: 4,
            ..Self::three_d_match()
        }
    }

    fn validate(&self) -> Result<(), RegistrationError> {
        let invalid = |field, reason: &str| {
            Err(RegistrationError::InvalidConfig {
                field,
                reason: reason.to_string(),
            })
        };
        if !(self.distance_threshold_m.is_finite() && self.distance_threshold_m > 0.0) {
            return invalid("distance_threshold_m", "must be finite and > 0");
        }
        if self.ransac_n < 3 {
            return invalid("ransac_n", "must be at least 3");
        }
        if self.max_iterations == 0 {
            return invalid("max_iterations", "must be at least 1");
        }
        if let Some(c) = self.confidence
            && !(c > 0.0 && c <= 1.0)
        {
            return invalid("confidence", "must be in (0, 1]");
        }
        if let Some(s) = self.edge_length_checker
            && !(s > 0.0 && s <= 1.0)
        {
            return invalid("edge_length_checker", "must be in (0, 1]");
        }
        Ok(())
    }
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self::three_d_match()
    }
}

/// Outcome of correspondence RANSAC.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacResult {
    /// The estimate, `p_ref = ref_from_src · p_src`. Identity when no hypothesis had an inlier.
    pub ref_from_src: Isometry3<f64>,
    /// Correspondences with residual below the threshold under `ref_from_src`.
    pub num_inliers: usize,
    /// `num_inliers / num_correspondences` (Open3D's `fitness`).
    pub inlier_ratio: f64,
    /// Root mean square residual of the inliers, metres (0 when there are none).
    pub inlier_rmse: f64,
    /// Hypotheses sampled (checker rejections included), as Open3D counts them.
    pub num_iterations: usize,
    /// Whether the confidence rule stopped the loop before `max_iterations`.
    pub early_stopped: bool,
    /// Indices (into the correspondence list) of the inliers, ascending.
    pub inlier_indices: Vec<usize>,
    /// The score of `ref_from_src` under [`RansacConfig::scoring`], divided by the number of
    /// correspondences: equal to `inlier_ratio` for `Correspondences`, Open3D 0.20's `fitness`
    /// for `NearestNeighbor`.
    pub score_fitness: f64,
    /// The RMSE that goes with `score_fitness` (Open3D 0.20's `inlier_rmse` for
    /// `NearestNeighbor`), metres.
    pub score_rmse: f64,
}

/// Correspondence RANSAC, configured once and run on many inputs.
#[derive(Debug, Clone)]
pub struct CorrespondenceRansac {
    config: RansacConfig,
}

impl CorrespondenceRansac {
    /// Checks the configuration.
    ///
    /// # Errors
    /// [`RegistrationError::InvalidConfig`] when a field is out of range.
    pub fn new(config: RansacConfig) -> Result<Self, RegistrationError> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The configuration.
    pub fn config(&self) -> &RansacConfig {
        &self.config
    }

    /// Runs RANSAC on paired points: row `i` of both arrays is correspondence `i`.
    ///
    /// # Shapes
    /// `src_corr` and `ref_corr`: (C, 3), the same C.
    ///
    /// # Errors
    /// [`RegistrationError::LengthMismatch`] for different lengths,
    /// [`RegistrationError::TooFewCorrespondences`] when C < `ransac_n`,
    /// [`RegistrationError::NonFinite`] for a NaN or infinite coordinate.
    pub fn run_paired(
        &self,
        src_corr: &[[f32; 3]],
        ref_corr: &[[f32; 3]],
    ) -> Result<RansacResult, RegistrationError> {
        if src_corr.len() != ref_corr.len() {
            return Err(RegistrationError::LengthMismatch {
                what: "src_corr vs ref_corr",
                left: src_corr.len(),
                right: ref_corr.len(),
            });
        }
        if src_corr.len() < self.config.ransac_n {
            return Err(RegistrationError::TooFewCorrespondences {
                got: src_corr.len(),
                need: self.config.ransac_n,
            });
        }
        check_finite("src_corr", src_corr)?;
        check_finite("ref_corr", ref_corr)?;
        Ok(self.run_checked(src_corr, ref_corr))
    }

    /// Runs RANSAC on index pairs into two clouds, like Open3D's `corres`.
    ///
    /// # Shapes
    /// `src_points`: (N, 3); `ref_points`: (M, 3); `pairs`: (C, 2) as `[src_index, ref_index]`.
    ///
    /// # Errors
    /// [`RegistrationError::IndexOutOfRange`] for a bad index, and the errors of
    /// [`Self::run_paired`].
    pub fn run_indexed(
        &self,
        src_points: &[[f32; 3]],
        ref_points: &[[f32; 3]],
        pairs: &[[usize; 2]],
    ) -> Result<RansacResult, RegistrationError> {
        let mut src_corr = Vec::with_capacity(pairs.len());
        let mut ref_corr = Vec::with_capacity(pairs.len());
        for &[s, r] in pairs {
            let sp = src_points
                .get(s)
                .ok_or(RegistrationError::IndexOutOfRange {
                    what: "src",
                    index: s,
                    len: src_points.len(),
                })?;
            let rp = ref_points
                .get(r)
                .ok_or(RegistrationError::IndexOutOfRange {
                    what: "ref",
                    index: r,
                    len: ref_points.len(),
                })?;
            src_corr.push(*sp);
            ref_corr.push(*rp);
        }
        self.run_paired(&src_corr, &ref_corr)
    }

    fn run_checked(&self, src: &[[f32; 3]], ref_: &[[f32; 3]]) -> RansacResult {
        let cfg = &self.config;
        let scorer = Scorer::new(src, ref_, cfg);
        let max_iterations = cfg.max_iterations;
        let num_chunks = max_iterations.div_ceil(ITERATIONS_PER_CHUNK);

        let mut best: Option<Candidate> = None;
        let mut exit_iteration = max_iterations;
        let mut next_chunk = 0usize;
        let mut chunks_per_batch = FIRST_CHUNKS_PER_BATCH;
        while next_chunk < num_chunks && next_chunk * ITERATIONS_PER_CHUNK < exit_iteration {
            let batch_end = (next_chunk + chunks_per_batch).min(num_chunks);
            let floor = best.clone();
            let limit = exit_iteration;
            let outcomes: Vec<Vec<Candidate>> = (next_chunk..batch_end)
                .into_par_iter()
                .map(|chunk| self.run_chunk(chunk, limit, src, ref_, &scorer, &floor))
                .collect();
            // Replay Open3D's sequential loop over this batch in iteration order.
            'merge: for improvements in outcomes {
                for cand in improvements {
                    if cand.iteration >= exit_iteration {
                        break 'merge;
                    }
                    if cand.beats(best.as_ref()) {
                        exit_iteration =
                            exit_iteration.min(self.exit_bound(cand.exit_ratio, exit_iteration));
                        best = Some(cand);
                    }
                }
            }
            next_chunk = batch_end;
            chunks_per_batch = (chunks_per_batch * 2).min(MAX_CHUNKS_PER_BATCH);
        }
        let num_iterations = exit_iteration.min(max_iterations);
        let early_stopped = num_iterations < max_iterations;

        let Some(best) = best else {
            tracing::debug!(num_iterations, "RANSAC found no hypothesis with an inlier");
            return RansacResult {
                ref_from_src: Isometry3::identity(),
                num_inliers: 0,
                inlier_ratio: 0.0,
                inlier_rmse: 0.0,
                num_iterations,
                early_stopped,
                inlier_indices: Vec::new(),
                score_fitness: 0.0,
                score_rmse: 0.0,
            };
        };
        let mut model = best.model;
        let mut eval = evaluate_f64(&model, src, ref_, cfg.distance_threshold_m);
        let mut score = scorer.exact_score(&model, &eval);
        if cfg.refit_on_inliers
            && eval.indices.len() >= 3
            && let Some(refit) = fit_rigid(src, ref_, eval.indices.iter().copied())
        {
            let refit_eval = evaluate_f64(&refit, src, ref_, cfg.distance_threshold_m);
            let refit_score = scorer.exact_score(&refit, &refit_eval);
            if !score.beats(&refit_score) {
                model = refit;
                eval = refit_eval;
                score = refit_score;
            }
        }
        let num_inliers = eval.indices.len();
        let inlier_rmse = if num_inliers == 0 {
            0.0
        } else {
            (eval.sse / num_inliers as f64).sqrt()
        };
        tracing::debug!(
            num_iterations,
            num_inliers,
            inlier_rmse,
            early_stopped,
            "RANSAC finished"
        );
        RansacResult {
            ref_from_src: model.to_isometry(),
            num_inliers,
            inlier_ratio: num_inliers as f64 / src.len() as f64,
            inlier_rmse,
            num_iterations,
            early_stopped,
            inlier_indices: eval.indices,
            score_fitness: score.0 as f64 / src.len() as f64,
            score_rmse: if score.0 == 0 {
                0.0
            } else {
                (score.1 / score.0 as f64).sqrt()
            },
        }
    }

    /// Open3D's exit rule after an improvement with inlier ratio `fitness`:
    /// `ceil(log(1 − confidence) / log(1 − fitness^n))` when below `max_iterations`. A ratio of 0
    /// says nothing and keeps the bound (Open3D computes `ceil(−inf)` there, undefined in C++;
    /// it matters under nearest-neighbour scoring, where a new best can have no correspondence
    /// inlier).
    fn exit_bound(&self, fitness: f64, current: usize) -> usize {
        let Some(confidence) = self.config.confidence else {
            return current;
        };
        if fitness <= 0.0 {
            return current;
        }
        let bound =
            (1.0 - confidence).ln() / (1.0 - fitness.powi(self.config.ransac_n as i32)).ln();
        if bound < self.config.max_iterations as f64 {
            bound.ceil().max(0.0) as usize
        } else {
            current
        }
    }

    /// Evaluates the iterations of one chunk below `limit`, returning every hypothesis that beat
    /// the running best of this chunk (started from `floor`, the best of earlier batches).
    fn run_chunk(
        &self,
        chunk: usize,
        limit: usize,
        src: &[[f32; 3]],
        ref_: &[[f32; 3]],
        scorer: &Scorer,
        floor: &Option<Candidate>,
    ) -> Vec<Candidate> {
        let cfg = &self.config;
        let n = src.len();
        let start = chunk * ITERATIONS_PER_CHUNK;
        let end = (start + ITERATIONS_PER_CHUNK)
            .min(cfg.max_iterations)
            .min(limit);
        let mut rng = chunk_rng(cfg.seed, chunk);
        let mut sample = Vec::with_capacity(cfg.ransac_n);
        let mut local_best = floor.clone();
        let mut improvements = Vec::new();
        for iteration in start..end {
            sample.clear();
            while sample.len() < cfg.ransac_n {
                let k = rng.random_range(0..n);
                if !sample.contains(&k) {
                    sample.push(k);
                }
            }
            if let Some(sim) = cfg.edge_length_checker
                && !edge_lengths_agree(src, ref_, &sample, sim)
            {
                continue;
            }
            let Some(model) = fit_rigid(src, ref_, sample.iter().copied()) else {
                continue;
            };
            if cfg.distance_checker
                && !sample.iter().all(|&k| {
                    model.residual2(&src[k], &ref_[k]) <= cfg.distance_threshold_m.powi(2)
                })
            {
                continue;
            }
            let min_needed = local_best.as_ref().map_or(1, |b| b.num_inliers);
            let Some((num_inliers, sse)) = scorer.score(&model, min_needed) else {
                continue;
            };
            let mut cand = Candidate {
                iteration,
                num_inliers,
                sse,
                exit_ratio: 0.0,
                model,
            };
            if cand.beats(local_best.as_ref()) {
                cand.exit_ratio = scorer.exit_ratio(&cand);
                local_best = Some(cand.clone());
                improvements.push(cand);
            }
        }
        improvements
    }
}

fn check_finite(what: &'static str, points: &[[f32; 3]]) -> Result<(), RegistrationError> {
    match points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        Some(index) => Err(RegistrationError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// The RNG of one chunk: ChaCha12 keyed by the seed and the chunk index.
fn chunk_rng(seed: u64, chunk: usize) -> StdRng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&(chunk as u64).to_le_bytes());
    StdRng::from_seed(key)
}

/// Open3D's `CorrespondenceCheckerBasedOnEdgeLength`: every pair of sampled points spans edges
/// whose lengths agree within the similarity ratio in both clouds.
fn edge_lengths_agree(
    src: &[[f32; 3]],
    ref_: &[[f32; 3]],
    sample: &[usize],
    similarity: f64,
) -> bool {
    for (a, &i) in sample.iter().enumerate() {
        for &j in &sample[a + 1..] {
            let ds = dist(&src[i], &src[j]);
            let dr = dist(&ref_[i], &ref_[j]);
            if ds < dr * similarity || dr < ds * similarity {
                return false;
            }
        }
    }
    true
}

fn dist(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    let d = Vector3::new(
        a[0] as f64 - b[0] as f64,
        a[1] as f64 - b[1] as f64,
        a[2] as f64 - b[2] as f64,
    );
    d.norm()
}

/// A rigid model `p ↦ R p + t` in f64.
#[derive(Debug, Clone, Copy, PartialEq)]
struct RigidModel {
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
}

impl RigidModel {
    fn residual2(&self, s: &[f32; 3], r: &[f32; 3]) -> f64 {
        let p = Vector3::new(s[0] as f64, s[1] as f64, s[2] as f64);
        let q = Vector3::new(r[0] as f64, r[1] as f64, r[2] as f64);
        (self.rotation * p + self.translation - q).norm_squared()
    }

    /// Row-major R followed by t, in f32, for the residual kernel.
    fn to_f32(self) -> [f32; 12] {
        let r = &self.rotation;
        let t = &self.translation;
        [
            r[(0, 0)] as f32,
            r[(0, 1)] as f32,
            r[(0, 2)] as f32,
            r[(1, 0)] as f32,
            r[(1, 1)] as f32,
            r[(1, 2)] as f32,
            r[(2, 0)] as f32,
            r[(2, 1)] as f32,
            r[(2, 2)] as f32,
            t[0] as f32,
            t[1] as f32,
            t[2] as f32,
        ]
    }

    fn to_isometry(self) -> Isometry3<f64> {
        let rotation = nalgebra::Rotation3::from_matrix_unchecked(self.rotation);
        Isometry3::from_parts(
            Translation3::from(self.translation),
            UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }
}

/// Least-squares rigid fit (Kabsch, no scaling) of `ref ≈ R src + t` on the given indices.
/// Returns `None` when the SVD fails or the result is not finite; degenerate (collinear or
/// coincident) samples still give a proper rotation.
fn fit_rigid(
    src: &[[f32; 3]],
    ref_: &[[f32; 3]],
    indices: impl Iterator<Item = usize> + Clone,
) -> Option<RigidModel> {
    let to64 = |p: &[f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let mut count = 0usize;
    let mut cs = Vector3::zeros();
    let mut cr = Vector3::zeros();
    for k in indices.clone() {
        cs += to64(&src[k]);
        cr += to64(&ref_[k]);
        count += 1;
    }
    if count == 0 {
        return None;
    }
    cs /= count as f64;
    cr /= count as f64;
    let mut h = Matrix3::zeros();
    for k in indices {
        h += (to64(&src[k]) - cs) * (to64(&ref_[k]) - cr).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let rotation = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let translation = cr - rotation * cs;
    (rotation.iter().all(|x| x.is_finite()) && translation.iter().all(|x| x.is_finite())).then_some(
        RigidModel {
            rotation,
            translation,
        },
    )
}

/// A scored hypothesis.
#[derive(Debug, Clone)]
struct Candidate {
    iteration: usize,
    num_inliers: usize,
    /// Sum of squared inlier residuals (f32 kernel, accumulated in f64).
    sse: f64,
    /// Inlier ratio among correspondences, for the early-stop rule (set on improvements).
    exit_ratio: f64,
    model: RigidModel,
}

impl Candidate {
    /// Open3D's `IsBetterRANSACThan`: higher fitness, or equal fitness and lower inlier RMSE
    /// (with equal counts, lower squared-error sum); against no best, at least one inlier.
    fn beats(&self, other: Option<&Candidate>) -> bool {
        match other {
            None => self.num_inliers > 0,
            Some(o) => {
                self.num_inliers > o.num_inliers
                    || (self.num_inliers == o.num_inliers && self.sse < o.sse)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::scoring::LaneBlocks;
    use super::*;

    #[test]
    fn exit_bound_matches_open3d_formula() {
        let r = CorrespondenceRansac::new(RansacConfig {
            confidence: Some(0.999),
            ..RansacConfig::three_d_match()
        })
        .unwrap();
        // log(0.001) / log(1 - 0.3^3) = 252.3 -> 253
        assert_eq!(r.exit_bound(0.3, 50_000), 253);
        // A perfect hypothesis stops at once; a hopeless one keeps the current bound.
        assert_eq!(r.exit_bound(1.0, 50_000), 0);
        assert_eq!(r.exit_bound(1e-4, 50_000), 50_000);
        assert_eq!(r.exit_bound(0.0, 50_000), 50_000);
        assert_eq!(r.exit_bound(0.0, 70), 70);
    }

    #[test]
    fn lane_kernel_counts_match_f64_evaluation_on_random_data() {
        let mut rng = StdRng::seed_from_u64(3);
        let src: Vec<[f32; 3]> = (0..1003)
            .map(|_| [rng.random(), rng.random(), rng.random()])
            .collect();
        let ref_: Vec<[f32; 3]> = src
            .iter()
            .map(|p| [p[0] + rng.random::<f32>() * 0.1, p[1], p[2]])
            .collect();
        let model = RigidModel {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        };
        let blocks = LaneBlocks::new(&src, &ref_);
        let (count, sse) = blocks
            .count_inliers(&model.to_f32(), 0.05 * 0.05, 0)
            .unwrap();
        let exact = evaluate_f64(&model, &src, &ref_, 0.05);
        assert_eq!(count, exact.indices.len());
        assert!((sse - exact.sse).abs() < 1e-4 * exact.sse.max(1e-9));
        // A hypothesis that needs more inliers than exist is abandoned.
        assert!(
            blocks
                .count_inliers(&model.to_f32(), 0.05 * 0.05, 1004)
                .is_none()
        );
    }

    /// The textbook sequential loop over the same sample streams: no pruning, no batches.
    fn naive_sequential(
        r: &CorrespondenceRansac,
        src: &[[f32; 3]],
        ref_: &[[f32; 3]],
    ) -> (Option<Candidate>, usize) {
        let cfg = r.config();
        let scorer = Scorer::new(src, ref_, cfg);
        let mut best: Option<Candidate> = None;
        let mut exit = cfg.max_iterations;
        let mut rng = chunk_rng(cfg.seed, 0);
        let mut iteration = 0;
        while iteration < exit {
            if iteration % ITERATIONS_PER_CHUNK == 0 {
                rng = chunk_rng(cfg.seed, iteration / ITERATIONS_PER_CHUNK);
            }
            let mut sample = Vec::new();
            while sample.len() < cfg.ransac_n {
                let k = rng.random_range(0..src.len());
                if !sample.contains(&k) {
                    sample.push(k);
                }
            }
            if let Some(model) = fit_rigid(src, ref_, sample.iter().copied()) {
                let (num_inliers, sse) = scorer.score(&model, 0).unwrap();
                let mut cand = Candidate {
                    iteration,
                    num_inliers,
                    sse,
                    exit_ratio: 0.0,
                    model,
                };
                if cand.beats(best.as_ref()) {
                    cand.exit_ratio = scorer.exit_ratio(&cand);
                    exit = r.exit_bound(cand.exit_ratio, exit);
                    best = Some(cand);
                }
            }
            iteration += 1;
        }
        (best, exit.min(cfg.max_iterations))
    }

    fn noisy_problem(n: usize, inlier_ratio: f64, seed: u64) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let mut rng = StdRng::seed_from_u64(seed);
        let rot = nalgebra::Rotation3::from_scaled_axis(Vector3::new(0.4, -0.2, 0.9));
        let t = Vector3::new(0.5, 0.1, -0.3);
        let mut src = Vec::new();
        let mut ref_ = Vec::new();
        for _ in 0..n {
            let p = Vector3::new(
                rng.random::<f64>(),
                rng.random::<f64>(),
                rng.random::<f64>(),
            );
            let q = if rng.random::<f64>() < inlier_ratio {
                rot * p
                    + t
                    + Vector3::new(
                        rng.random::<f64>(),
                        rng.random::<f64>(),
                        rng.random::<f64>(),
                    ) * 0.02
            } else {
                Vector3::new(
                    rng.random::<f64>(),
                    rng.random::<f64>(),
                    rng.random::<f64>(),
                ) * 2.0
            };
            src.push([p[0] as f32, p[1] as f32, p[2] as f32]);
            ref_.push([q[0] as f32, q[1] as f32, q[2] as f32]);
        }
        (src, ref_)
    }

    #[test]
    fn chunked_parallel_run_matches_a_naive_sequential_loop() {
        let (src, ref_) = noisy_problem(700, 0.3, 11);
        for (confidence, scoring) in [
            (None, RansacScoring::Correspondences),
            (Some(0.99), RansacScoring::Correspondences),
            (Some(0.999), RansacScoring::Correspondences),
            (None, RansacScoring::NearestNeighbor),
            (Some(0.999), RansacScoring::NearestNeighbor),
        ] {
            let r = CorrespondenceRansac::new(RansacConfig {
                max_iterations: if scoring == RansacScoring::NearestNeighbor {
                    600
                } else {
                    3000
                },
                confidence,
                scoring,
                refit_on_inliers: false,
                seed: 5,
                ..RansacConfig::three_d_match()
            })
            .unwrap();
            let (best, num_iterations) = naive_sequential(&r, &src, &ref_);
            let best = best.unwrap();
            let got = r.run_paired(&src, &ref_).unwrap();
            assert_eq!(
                got.num_iterations, num_iterations,
                "confidence {confidence:?}"
            );
            assert_eq!(
                got.early_stopped,
                num_iterations < r.config().max_iterations
            );
            assert_eq!(
                got.ref_from_src,
                best.model.to_isometry(),
                "confidence {confidence:?}"
            );
        }
    }

    #[test]
    fn rigid_fit_recovers_an_exact_transform_from_three_points() {
        let rot = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), 0.7);
        let t = Vector3::new(0.3, -1.0, 2.0);
        let src = [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.5]];
        let ref_: Vec<[f32; 3]> = src
            .iter()
            .map(|p| {
                let q = rot * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + t;
                [q[0] as f32, q[1] as f32, q[2] as f32]
            })
            .collect();
        let m = fit_rigid(&src, &ref_, 0..3).unwrap();
        assert!((m.rotation - rot.matrix()).abs().max() < 1e-6);
        assert!((m.translation - t).abs().max() < 1e-6);
    }
}
