//! Scoring RANSAC hypotheses: the vectorised residual kernel over the correspondences in
//! blocks of [`LANES`], Open3D 0.20's nearest-neighbour score, and the exact f64 evaluation of
//! a final model.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Vector3;

use super::{Candidate, RansacConfig, RansacScoring, RigidModel};

/// Correspondences per SIMD lane block.
pub(super) const LANES: usize = 8;
/// Lane blocks between two "can this hypothesis still win" checks.
pub(super) const BLOCKS_PER_CHECK: usize = 32;

/// Scores hypotheses under the configured [`RansacScoring`].
pub(super) struct Scorer {
    blocks: LaneBlocks,
    thr2_f32: f32,
    threshold_m: f64,
    /// For [`RansacScoring::NearestNeighbor`]: src points in f64 and a KD-tree over ref points.
    nearest: Option<(Vec<[f64; 3]>, ImmutableKdTree<f64, 3>)>,
}

impl Scorer {
    pub(super) fn new(src: &[[f32; 3]], ref_: &[[f32; 3]], cfg: &RansacConfig) -> Self {
        let nearest = match cfg.scoring {
            RansacScoring::Correspondences => None,
            RansacScoring::NearestNeighbor => {
                let ref64: Vec<[f64; 3]> = ref_.iter().map(|p| p.map(f64::from)).collect();
                // Finite, non-empty input (checked by the caller) always builds.
                ImmutableKdTree::new_from_slice(&ref64)
                    .ok()
                    .map(|tree| (src.iter().map(|p| p.map(f64::from)).collect(), tree))
            }
        };
        Self {
            blocks: LaneBlocks::new(src, ref_),
            thr2_f32: (cfg.distance_threshold_m * cfg.distance_threshold_m) as f32,
            threshold_m: cfg.distance_threshold_m,
            nearest,
        }
    }

    /// `(count, squared-error sum)` of a hypothesis, `None` once it cannot reach `min_needed`.
    pub(super) fn score(&self, model: &RigidModel, min_needed: usize) -> Option<(usize, f64)> {
        match &self.nearest {
            None => self
                .blocks
                .count_inliers(&model.to_f32(), self.thr2_f32, min_needed),
            Some((src, tree)) => nearest_score(model, src, tree, self.threshold_m, min_needed),
        }
    }

    /// The correspondence inlier ratio of a new best, for the exit rule.
    pub(super) fn exit_ratio(&self, cand: &Candidate) -> f64 {
        let count = match self.nearest {
            None => cand.num_inliers,
            Some(_) => self
                .blocks
                .count_inliers(&cand.model.to_f32(), self.thr2_f32, 0)
                .map_or(0, |c| c.0),
        };
        count as f64 / self.blocks.len as f64
    }

    /// The f64 score of a final model, given its correspondence evaluation.
    pub(super) fn exact_score(&self, model: &RigidModel, eval: &Evaluation) -> Score {
        match &self.nearest {
            None => Score(eval.indices.len(), eval.sse),
            Some((src, tree)) => {
                let (count, sse) =
                    nearest_score(model, src, tree, self.threshold_m, 0).unwrap_or((0, 0.0));
                Score(count, sse)
            }
        }
    }
}

/// `(count, sse)` for comparing final models.
pub(super) struct Score(pub(super) usize, pub(super) f64);

impl Score {
    pub(super) fn beats(&self, other: &Score) -> bool {
        self.0 > other.0 || (self.0 == other.0 && self.0 > 0 && self.1 < other.1)
    }
}

/// Open3D 0.20's `GetRegistrationResultAndCorrespondences`: every moved src point whose nearest
/// ref point lies strictly within the threshold counts, with its squared distance.
fn nearest_score(
    model: &RigidModel,
    src: &[[f64; 3]],
    tree: &ImmutableKdTree<f64, 3>,
    threshold_m: f64,
    min_needed: usize,
) -> Option<(usize, f64)> {
    let thr2 = threshold_m * threshold_m;
    let mut count = 0usize;
    let mut sse = 0.0;
    for (k, p) in src.iter().enumerate() {
        let q = model.rotation * Vector3::from(*p) + model.translation;
        let nn = tree
            .query(&[q.x, q.y, q.z])
            .nearest_n::<SquaredEuclidean<f64>>(NonZeroUsize::MIN)
            .within(thr2)
            .exclusive_boundaries()
            .execute();
        if let Some(n) = nn.into_iter().next() {
            count += 1;
            sse += n.distance;
        }
        if k % (LANES * BLOCKS_PER_CHECK) == 0 && count + (src.len() - k - 1) < min_needed {
            return None;
        }
    }
    (count >= min_needed).then_some((count, sse))
}

/// Exact f64 evaluation of a model over all correspondences.
pub(super) struct Evaluation {
    pub(super) indices: Vec<usize>,
    pub(super) sse: f64,
}

pub(super) fn evaluate_f64(
    model: &RigidModel,
    src: &[[f32; 3]],
    ref_: &[[f32; 3]],
    threshold_m: f64,
) -> Evaluation {
    let thr2 = threshold_m * threshold_m;
    let mut indices = Vec::new();
    let mut sse = 0.0;
    for (k, (s, r)) in src.iter().zip(ref_).enumerate() {
        let d2 = model.residual2(s, r);
        if d2 < thr2 {
            indices.push(k);
            sse += d2;
        }
    }
    Evaluation { indices, sse }
}

/// Correspondences in blocks of [`LANES`], coordinates split per axis, for the residual kernel.
/// The tail block is padded with src = 0 and ref = +inf, whose residual is +inf (never an inlier).
pub(super) struct LaneBlocks {
    blocks: Vec<LaneBlock>,
    len: usize,
}

#[derive(Clone, Copy)]
struct LaneBlock {
    sx: [f32; LANES],
    sy: [f32; LANES],
    sz: [f32; LANES],
    rx: [f32; LANES],
    ry: [f32; LANES],
    rz: [f32; LANES],
}

impl LaneBlocks {
    pub(super) fn new(src: &[[f32; 3]], ref_: &[[f32; 3]]) -> Self {
        let pad = LaneBlock {
            sx: [0.0; LANES],
            sy: [0.0; LANES],
            sz: [0.0; LANES],
            rx: [f32::INFINITY; LANES],
            ry: [f32::INFINITY; LANES],
            rz: [f32::INFINITY; LANES],
        };
        let mut blocks = vec![pad; src.len().div_ceil(LANES)];
        for (k, (s, r)) in src.iter().zip(ref_).enumerate() {
            let (b, l) = (&mut blocks[k / LANES], k % LANES);
            b.sx[l] = s[0];
            b.sy[l] = s[1];
            b.sz[l] = s[2];
            b.rx[l] = r[0];
            b.ry[l] = r[1];
            b.rz[l] = r[2];
        }
        Self {
            blocks,
            len: src.len(),
        }
    }

    /// Counts residuals `|R s + t − r|² < thr2` and sums them; returns `None` as soon as the count
    /// cannot reach `min_needed` any more.
    pub(super) fn count_inliers(
        &self,
        m: &[f32; 12],
        thr2: f32,
        min_needed: usize,
    ) -> Option<(usize, f64)> {
        let mut count = 0usize;
        let mut sse = 0.0f64;
        let mut done = 0usize;
        for group in self.blocks.chunks(BLOCKS_PER_CHECK) {
            let mut cnt = [0u32; LANES];
            let mut acc = [0.0f32; LANES];
            for b in group {
                for l in 0..LANES {
                    let (x, y, z) = (b.sx[l], b.sy[l], b.sz[l]);
                    let dx = m[0] * x + m[1] * y + m[2] * z + m[9] - b.rx[l];
                    let dy = m[3] * x + m[4] * y + m[5] * z + m[10] - b.ry[l];
                    let dz = m[6] * x + m[7] * y + m[8] * z + m[11] - b.rz[l];
                    let d2 = dx * dx + dy * dy + dz * dz;
                    let inlier = d2 < thr2;
                    cnt[l] += inlier as u32;
                    acc[l] += if inlier { d2 } else { 0.0 };
                }
            }
            count += cnt.iter().map(|&c| c as usize).sum::<usize>();
            sse += acc.iter().map(|&a| a as f64).sum::<f64>();
            done = (done + group.len() * LANES).min(self.len);
            if count + (self.len - done) < min_needed {
                return None;
            }
        }
        Some((count, sse))
    }
}
