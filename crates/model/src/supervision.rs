//! Ground-truth supervision from the GT transform (reference §5 step 1 and the training branch
//! of step 2): the GT superpoint (node) correspondences with their patch overlaps (official
//! `modules/registration/matching.py::get_node_correspondences`) and the training coarse target
//! that replaces superpoint matching while training (official
//! `modules/geotransformer/superpoint_target.py::SuperPointTargetGenerator`).
//!
//! Distances that decide a label use the official float32 `pairwise_distance` form
//! `x² − 2x·y + y²` (clamped at 0), not `(x − y)²`: near the radius the two round differently
//! (fixtures README, "Distances elsewhere").

use nalgebra::Isometry3;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rayon::prelude::*;

use crate::ModelError;
use crate::matching::{CoarseMatchingConfig, NodePartition};

/// One cloud's superpoints and their patches, as the supervision reads them.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchSet {
    /// Superpoints `(M, 3)`.
    pub nodes: Vec<[f32; 3]>,
    /// Per node: true when its patch has at least one point.
    pub node_valid: Vec<bool>,
    /// Patch slots per node `K`.
    pub point_limit: usize,
    /// Row-major `[M, K]` patch points; padded slots hold `(0, 0, 0)` as in the official code.
    pub knn_points: Vec<[f32; 3]>,
    /// Row-major `[M, K]`: true where `knn_points` is a real point.
    pub knn_valid: Vec<bool>,
}

impl PatchSet {
    /// The patches of `partition` (of `points` among `nodes`).
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] if the partition does not fit the nodes or points.
    pub fn from_partition(
        nodes: &[[f32; 3]],
        points: &[[f32; 3]],
        partition: &NodePartition,
    ) -> Result<Self, ModelError> {
        let k = partition.point_limit;
        if partition.node_valid.len() != nodes.len()
            || partition.node_knn_indices.len() != nodes.len() * k
            || partition.node_knn_indices.iter().any(|&i| i > points.len())
        {
            return Err(ModelError::InvalidInput(format!(
                "patch set: a partition of {} nodes x {k} slots does not fit {} nodes and {} points",
                partition.node_valid.len(),
                nodes.len(),
                points.len()
            )));
        }
        Ok(Self {
            nodes: nodes.to_vec(),
            node_valid: partition.node_valid.clone(),
            point_limit: k,
            // The sentinel index `points.len()` is the padded zero point.
            knn_points: partition
                .node_knn_indices
                .iter()
                .map(|&i| points.get(i).copied().unwrap_or([0.0; 3]))
                .collect(),
            knn_valid: partition.node_knn_valid.clone(),
        })
    }

    fn check(&self, what: &str) -> Result<(), ModelError> {
        let m = self.nodes.len();
        let k = self.point_limit;
        if self.node_valid.len() != m
            || self.knn_points.len() != m * k
            || self.knn_valid.len() != m * k
        {
            return Err(ModelError::InvalidInput(format!(
                "{what} patch set: {m} nodes, {} node flags, {} patch points and {} patch flags for K = {k}",
                self.node_valid.len(),
                self.knn_points.len(),
                self.knn_valid.len()
            )));
        }
        Ok(())
    }

    /// The set with every node and patch point moved by `transform` (computed in `f64`, stored
    /// as `f32`); padded slots stay `(0, 0, 0)`, which no mask lets through.
    fn transformed(&self, transform: &Isometry3<f64>) -> Self {
        Self {
            nodes: transform_points(transform, &self.nodes),
            knn_points: transform_points(transform, &self.knn_points),
            ..self.clone()
        }
    }

    /// Enclosing-sphere radius of every node: the largest node-to-valid-patch-point distance.
    fn max_radii(&self) -> Vec<f32> {
        let k = self.point_limit;
        self.nodes
            .iter()
            .enumerate()
            .map(|(m, node)| {
                (0..k)
                    .filter(|&s| self.knn_valid[m * k + s])
                    .map(|s| {
                        let p = &self.knn_points[m * k + s];
                        (0..3).map(|d| (p[d] - node[d]).powi(2)).sum::<f32>().sqrt()
                    })
                    .fold(0.0f32, f32::max)
            })
            .collect()
    }
}

/// `transform · p` for every point, in `f64`, rounded to `f32`.
pub(crate) fn transform_points(transform: &Isometry3<f64>, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| {
            let q = crate::matching::procrustes::transform_point(transform, p);
            [q[0] as f32, q[1] as f32, q[2] as f32]
        })
        .collect()
}

/// The official squared distance `max(0, |x|² − 2 x·y + |y|²)` in `f32`.
pub(crate) fn squared_distance_expanded(x: &[f32; 3], y: &[f32; 3]) -> f32 {
    let x2 = x[0] * x[0] + x[1] * x[1] + x[2] * x[2];
    let y2 = y[0] * y[0] + y[1] * y[1] + y[2] * y[2];
    let xy = x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
    (x2 - 2.0 * xy + y2).max(0.0)
}

/// Superpoint pairs with their overlap ratios, in a fixed order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct NodeCorrespondences {
    /// Ref superpoint index of each pair.
    pub ref_indices: Vec<usize>,
    /// Src superpoint index of each pair.
    pub src_indices: Vec<usize>,
    /// Overlap of each pair, in `(0, 1]`.
    pub overlaps: Vec<f32>,
}

impl NodeCorrespondences {
    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.overlaps.len()
    }

    /// Whether there is no pair.
    pub fn is_empty(&self) -> bool {
        self.overlaps.is_empty()
    }

    fn subset(&self, keep: impl IntoIterator<Item = usize>) -> Self {
        let mut out = Self::default();
        for i in keep {
            out.ref_indices.push(self.ref_indices[i]);
            out.src_indices.push(self.src_indices[i]);
            out.overlaps.push(self.overlaps[i]);
        }
        out
    }
}

/// The GT superpoint correspondences (official `get_node_correspondences`).
///
/// The src nodes and patches are moved by `ref_from_src`. A pair of valid nodes is a candidate
/// when the enclosing spheres of their patches, grown by `radius`, reach each other:
/// `r_ref + r_src + radius − |c_ref − c_src| > 0`. Its overlap is the mean of the fraction of
/// valid ref patch points with a valid src patch point closer than `radius` and the same
/// fraction the other way. Pairs with overlap > 0 are returned in row-major (ref, src) order
/// (official `torch.nonzero` order).
///
/// # Shapes
/// - `ref_patches`: `N` nodes × `K` slots, `src_patches`: `M` nodes × `K'` slots
///
/// # Errors
/// [`ModelError::InvalidInput`] if a patch set is inconsistent or `radius` is not positive.
pub fn node_correspondences(
    ref_patches: &PatchSet,
    src_patches: &PatchSet,
    ref_from_src: &Isometry3<f64>,
    radius: f32,
) -> Result<NodeCorrespondences, ModelError> {
    ref_patches.check("ref")?;
    src_patches.check("src")?;
    if !(radius.is_finite() && radius > 0.0) {
        return Err(ModelError::InvalidInput(format!(
            "GT node correspondences: the matching radius must be positive, got {radius}"
        )));
    }
    let src = src_patches.transformed(ref_from_src);
    let ref_radii = ref_patches.max_radii();
    let src_radii = src.max_radii();
    let (n, m) = (ref_patches.nodes.len(), src.nodes.len());
    let (k_ref, k_src) = (ref_patches.point_limit, src.point_limit);
    let radius2 = radius * radius;
    let overlaps: Vec<(usize, usize, f32)> = (0..n * m)
        .into_par_iter()
        .filter_map(|index| {
            let (i, j) = (index / m, index % m);
            if !(ref_patches.node_valid[i] && src.node_valid[j]) {
                return None;
            }
            let center = squared_distance_expanded(&ref_patches.nodes[i], &src.nodes[j]).sqrt();
            if ref_radii[i] + src_radii[j] + radius - center <= 0.0 {
                return None;
            }
            let mut src_hit = vec![false; k_src];
            let (mut ref_valid, mut ref_hits) = (0usize, 0usize);
            for a in (0..k_ref).filter(|&a| ref_patches.knn_valid[i * k_ref + a]) {
                ref_valid += 1;
                let p = &ref_patches.knn_points[i * k_ref + a];
                let mut hit = false;
                for (b, src_hit) in src_hit.iter_mut().enumerate() {
                    if src.knn_valid[j * k_src + b]
                        && squared_distance_expanded(p, &src.knn_points[j * k_src + b]) < radius2
                    {
                        hit = true;
                        *src_hit = true;
                    }
                }
                ref_hits += usize::from(hit);
            }
            let src_valid = (0..k_src).filter(|&b| src.knn_valid[j * k_src + b]).count();
            let src_hits = src_hit.iter().filter(|&&h| h).count();
            if ref_valid == 0 || src_valid == 0 {
                return None;
            }
            let overlap =
                (ref_hits as f32 / ref_valid as f32 + src_hits as f32 / src_valid as f32) / 2.0;
            (overlap > 0.0).then_some((i, j, overlap))
        })
        .collect();
    Ok(NodeCorrespondences {
        ref_indices: overlaps.iter().map(|c| c.0).collect(),
        src_indices: overlaps.iter().map(|c| c.1).collect(),
        overlaps: overlaps.iter().map(|c| c.2).collect(),
    })
}

/// The training coarse target (official `SuperPointTargetGenerator`): the GT pairs with
/// overlap > `config.overlap_threshold`; when more than `config.num_targets` remain, that many
/// of them drawn without replacement by an RNG seeded with `seed` (in draw order), else all in
/// their GT order.
pub fn training_targets(
    gt: &NodeCorrespondences,
    config: &CoarseMatchingConfig,
    seed: u64,
) -> NodeCorrespondences {
    let positive: Vec<usize> = (0..gt.len())
        .filter(|&i| gt.overlaps[i] > config.overlap_threshold)
        .collect();
    if positive.len() <= config.num_targets {
        return gt.subset(positive);
    }
    let mut rng = StdRng::seed_from_u64(seed);
    let drawn = rand::seq::index::sample(&mut rng, positive.len(), config.num_targets);
    gt.subset(drawn.into_iter().map(|d| positive[d]))
}
