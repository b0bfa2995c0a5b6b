//! The training losses (reference §6; official `experiments/*/loss.py`,
//! `modules/loss/circle_loss.py`): the overlap-aware circle loss on the superpoint features and
//! the point-matching loss on the optimal-transport log assignment, `L = w_c·L_c + w_f·L_f`.
//!
//! Both are composed burn ops, so they differentiate on any autodiff device. The labels and the
//! circle-loss weights are host-side constants (the official weights are detached).

use burn::tensor::activation::softplus;
use burn::tensor::{Int, Tensor, TensorData};
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::matching::PatchPairs;
use crate::matching::optimal_transport::logsumexp;
use crate::supervision::{NodeCorrespondences, squared_distance_expanded, transform_points};

/// Loss settings (official `coarse_loss.*`, `fine_loss.*`, `loss.*`); the defaults are the
/// official 3DMatch values (KITTI: `log_scale` 40, `positive_radius` 0.6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossConfig {
    /// Circle-loss positive margin `Δp` (feature distance; 0.1).
    pub positive_margin: f32,
    /// Circle-loss negative margin `Δn` (1.4).
    pub negative_margin: f32,
    /// Positive optimum: positives closer than this get zero weight (0.1).
    pub positive_optimal: f32,
    /// Negative optimum: negatives farther than this get zero weight (1.4).
    pub negative_optimal: f32,
    /// Circle-loss scale `γ` (24; KITTI 40).
    pub log_scale: f32,
    /// Node overlap above which a superpoint pair is a positive (0.1).
    pub positive_overlap: f32,
    /// Fine loss: GT point pairs are closer than this under the GT transform (metres; 0.05,
    /// KITTI 0.6).
    pub positive_radius: f32,
    /// Weight of the coarse loss `w_c` (1.0).
    pub weight_coarse_loss: f32,
    /// Weight of the fine loss `w_f` (1.0).
    pub weight_fine_loss: f32,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            positive_margin: 0.1,
            negative_margin: 1.4,
            positive_optimal: 0.1,
            negative_optimal: 1.4,
            log_scale: 24.0,
            positive_overlap: 0.1,
            positive_radius: 0.05,
            weight_coarse_loss: 1.0,
            weight_fine_loss: 1.0,
        }
    }
}

impl LossConfig {
    /// The official KITTI values (`experiments/se3eti.kitti/config.py`).
    pub fn kitti() -> Self {
        Self {
            log_scale: 40.0,
            positive_radius: 0.6,
            ..Self::default()
        }
    }

    /// Checks the values, with errors naming the key.
    ///
    /// # Errors
    /// [`ModelError::Config`].
    pub fn validate(&self) -> Result<(), ModelError> {
        let positive = [
            ("log_scale", self.log_scale),
            ("positive_radius", self.positive_radius),
        ];
        let non_negative = [
            ("positive_margin", self.positive_margin),
            ("negative_margin", self.negative_margin),
            ("positive_optimal", self.positive_optimal),
            ("negative_optimal", self.negative_optimal),
            ("positive_overlap", self.positive_overlap),
            ("weight_coarse_loss", self.weight_coarse_loss),
            ("weight_fine_loss", self.weight_fine_loss),
        ];
        for (key, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ModelError::Config(format!(
                    "loss.{key} = {value} must be positive"
                )));
            }
        }
        for (key, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ModelError::Config(format!(
                    "loss.{key} = {value} must be finite and non-negative"
                )));
            }
        }
        Ok(())
    }
}

fn host_values<const D: usize>(tensor: &Tensor<D>, what: &str) -> Result<Vec<f32>, ModelError> {
    tensor
        .to_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|error| ModelError::InvalidInput(format!("{what}: {error:?}")))
}

fn index_tensor(indices: &[usize], device: &burn::tensor::Device) -> Tensor<1, Int> {
    let values: Vec<i64> = indices.iter().map(|&i| i as i64).collect();
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), device)
}

/// A zero that stays in `x`'s autodiff graph (the loss of an empty term), shape `[1]`.
fn graph_zero<const D: usize>(x: Tensor<D>) -> Tensor<1> {
    x.sum().mul_scalar(0.0)
}

/// Mean of `values` at `indices`, or a graph zero when there is none.
fn mean_at(values: Tensor<1>, indices: &[usize]) -> Tensor<1> {
    if indices.is_empty() {
        return graph_zero(values);
    }
    let device = values.device();
    values.select(0, index_tensor(indices, &device)).mean()
}

/// Feature distances `sqrt(max(2 − 2 f_ref·f_src, ε))` of L2-normalised features (official
/// `pairwise_distance(normalized=True)`, then `sqrt`). The official clamp is at 0; ε = 1e-12
/// keeps the square root's gradient finite for identical features and moves no distance above
/// 1e-6.
///
/// # Shapes
/// - `ref_feats`: `[N, C]`, `src_feats`: `[M, C]`; returns `[N, M]`
pub fn feature_distances(ref_feats: Tensor<2>, src_feats: Tensor<2>) -> Tensor<2> {
    ref_feats
        .matmul(src_feats.transpose())
        .mul_scalar(-2.0)
        .add_scalar(2.0)
        .clamp_min(1e-12)
        .sqrt()
}

/// The detached weights and masks of the overlap-aware circle loss (official
/// `weighted_circle_loss` with `pos_scales = sqrt(overlap)`), computed on the host from the
/// distances' values.
#[derive(Debug, Clone, PartialEq)]
pub struct CircleWeights {
    /// Rows `N`.
    pub num_rows: usize,
    /// Columns `M`.
    pub num_cols: usize,
    /// Row-major `[N, M]`: `max(0, d − positive_optimal)·sqrt(overlap)` on positives, else 0.
    pub positive: Vec<f32>,
    /// Row-major `[N, M]`: `max(0, negative_optimal − d)` on negatives, else 0.
    pub negative: Vec<f32>,
    /// Rows with at least one positive and one negative.
    pub rows: Vec<usize>,
    /// Columns with at least one positive and one negative.
    pub cols: Vec<usize>,
}

impl CircleWeights {
    /// Weights for `distances` (row-major `[N, M]`) and the GT pairs: positives have overlap >
    /// `positive_overlap`, negatives overlap 0 (not a GT pair); pairs in between are neither.
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] if a GT index is out of range or the sizes disagree.
    pub fn new(
        distances: &[f32],
        [num_rows, num_cols]: [usize; 2],
        gt: &NodeCorrespondences,
        config: &LossConfig,
    ) -> Result<Self, ModelError> {
        if distances.len() != num_rows * num_cols {
            return Err(ModelError::InvalidInput(format!(
                "circle loss: {} distances for [{num_rows}, {num_cols}]",
                distances.len()
            )));
        }
        let mut overlaps = vec![0.0f32; num_rows * num_cols];
        for ((&i, &j), &o) in gt.ref_indices.iter().zip(&gt.src_indices).zip(&gt.overlaps) {
            if i >= num_rows || j >= num_cols {
                return Err(ModelError::InvalidInput(format!(
                    "circle loss: GT pair ({i}, {j}) outside the [{num_rows}, {num_cols}] superpoints"
                )));
            }
            overlaps[i * num_cols + j] = o;
        }
        let is_positive = |o: f32| o > config.positive_overlap;
        let positive = distances
            .iter()
            .zip(&overlaps)
            .map(|(&d, &o)| {
                if is_positive(o) {
                    (d - config.positive_optimal).max(0.0) * o.sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        let negative = distances
            .iter()
            .zip(&overlaps)
            .map(|(&d, &o)| {
                if o == 0.0 {
                    (config.negative_optimal - d).max(0.0)
                } else {
                    0.0
                }
            })
            .collect();
        let informative = |entries: &mut dyn Iterator<Item = f32>| {
            let (mut pos, mut neg) = (false, false);
            for o in entries {
                pos |= is_positive(o);
                neg |= o == 0.0;
            }
            pos && neg
        };
        let rows = (0..num_rows)
            .filter(|&i| informative(&mut (0..num_cols).map(|j| overlaps[i * num_cols + j])))
            .collect();
        let cols = (0..num_cols)
            .filter(|&j| informative(&mut (0..num_rows).map(|i| overlaps[i * num_cols + j])))
            .collect();
        Ok(Self {
            num_rows,
            num_cols,
            positive,
            negative,
            rows,
            cols,
        })
    }
}

/// The weighted circle loss on `distances` with fixed `weights`:
/// `L_row = softplus(LSE_j[γ(d − Δp)w⁺] + LSE_j[γ(Δn − d)w⁻]) / γ`, likewise per column, and
/// `L = ½(mean over informative rows + mean over informative columns)`; a side without an
/// informative row (column) contributes 0 (the official mean of nothing would be NaN).
///
/// # Shapes
/// - `distances`: `[N, M]`; returns `[1]`
///
/// # Errors
/// [`ModelError::InvalidInput`] if the weights are for another shape.
pub fn weighted_circle_loss(
    distances: Tensor<2>,
    weights: &CircleWeights,
    config: &LossConfig,
) -> Result<Tensor<1>, ModelError> {
    let shape = [weights.num_rows, weights.num_cols];
    if distances.dims() != shape {
        return Err(ModelError::InvalidInput(format!(
            "circle loss: distances {:?}, weights for {shape:?}",
            distances.dims()
        )));
    }
    let device = distances.device();
    let constant = |values: &[f32]| -> Tensor<2> {
        Tensor::from_data(TensorData::new(values.to_vec(), shape), &device)
    };
    let scale = f64::from(config.log_scale);
    let positive = distances
        .clone()
        .sub_scalar(config.positive_margin)
        .mul(constant(&weights.positive))
        .mul_scalar(scale);
    let negative = distances
        .neg()
        .add_scalar(config.negative_margin)
        .mul(constant(&weights.negative))
        .mul_scalar(scale);
    let side = |dim: usize, indices: &[usize]| -> Tensor<1> {
        let terms = logsumexp(positive.clone(), dim) + logsumexp(negative.clone(), dim);
        mean_at(
            softplus(terms, 1.0).div_scalar(scale).flatten(0, 1),
            indices,
        )
    };
    Ok((side(1, &weights.rows) + side(0, &weights.cols)).mul_scalar(0.5))
}

/// The coarse loss (official `CoarseMatchingLoss`): the overlap-aware circle loss over all
/// `N × M` superpoint pairs of L2-normalised features, positives weighted by `sqrt(overlap)`.
///
/// # Shapes
/// - `ref_feats`: `[N, C]`, `src_feats`: `[M, C]`; returns `[1]`
///
/// # Errors
/// [`ModelError::InvalidInput`] if a GT index is out of range.
pub fn coarse_matching_loss(
    ref_feats: Tensor<2>,
    src_feats: Tensor<2>,
    gt: &NodeCorrespondences,
    config: &LossConfig,
) -> Result<Tensor<1>, ModelError> {
    let distances = feature_distances(ref_feats, src_feats);
    let weights = CircleWeights::new(
        &host_values(&distances, "circle loss")?,
        distances.dims(),
        gt,
        config,
    )?;
    weighted_circle_loss(distances, &weights, config)
}

/// Flat indices into the `[P, K + 1, K + 1]` log assignment of the fine-loss labels (official
/// `FineMatchingLoss`): `(p, i, j)` where valid ref point `i` and valid src point `j` are closer
/// than `positive_radius` after `ref_from_src` (squared distance in the official expanded form),
/// `(p, i, K)` for a valid ref point without such a partner (slack row), `(p, K, j)` likewise
/// for src (slack column). Ascending order.
///
/// # Errors
/// [`ModelError::InvalidInput`] if the patch tables are inconsistent.
pub fn fine_matching_labels(
    patches: &PatchPairs,
    ref_from_src: &Isometry3<f64>,
    positive_radius: f32,
) -> Result<Vec<usize>, ModelError> {
    let k = patches.num_points;
    let num_pairs = patches.num_pairs();
    if [
        patches.ref_points.len(),
        patches.src_points.len(),
        patches.ref_valid.len(),
        patches.src_valid.len(),
    ] != [num_pairs * k; 4]
    {
        return Err(ModelError::InvalidInput(format!(
            "fine loss: patch tables do not all hold {num_pairs} pairs x {k} points"
        )));
    }
    let src_points = transform_points(ref_from_src, &patches.src_points);
    let radius2 = positive_radius * positive_radius;
    let k1 = k + 1;
    let mut labels = Vec::new();
    let mut col_matched = vec![false; k];
    for p in 0..num_pairs {
        col_matched.fill(false);
        let base = p * k1 * k1;
        for i in 0..k {
            if !patches.ref_valid[p * k + i] {
                continue;
            }
            let r = &patches.ref_points[p * k + i];
            let mut matched = false;
            for j in 0..k {
                if patches.src_valid[p * k + j]
                    && squared_distance_expanded(r, &src_points[p * k + j]) < radius2
                {
                    labels.push(base + i * k1 + j);
                    matched = true;
                    col_matched[j] = true;
                }
            }
            if !matched {
                labels.push(base + i * k1 + k);
            }
        }
        for (j, &col) in col_matched.iter().enumerate() {
            if patches.src_valid[p * k + j] && !col {
                labels.push(base + k * k1 + j);
            }
        }
    }
    Ok(labels)
}

/// The fine loss (official `FineMatchingLoss`): minus the mean of the log assignment at the
/// labels of [`fine_matching_labels`] (a graph zero when there is none).
///
/// # Shapes
/// - `log_assignment`: `[P, K + 1, K + 1]` (OT output with the dustbin); returns `[1]`
///
/// # Errors
/// [`ModelError::InvalidInput`] if the patches do not fit the log assignment.
pub fn fine_matching_loss(
    log_assignment: Tensor<3>,
    patches: &PatchPairs,
    ref_from_src: &Isometry3<f64>,
    config: &LossConfig,
) -> Result<Tensor<1>, ModelError> {
    let [num_pairs, rows, cols] = log_assignment.dims();
    let k = patches.num_points;
    if num_pairs != patches.num_pairs() || rows != k + 1 || cols != k + 1 {
        return Err(ModelError::InvalidInput(format!(
            "fine loss: log assignment {:?} for {} pairs of {k}-point patches",
            log_assignment.dims(),
            patches.num_pairs()
        )));
    }
    let labels = fine_matching_labels(patches, ref_from_src, config.positive_radius)?;
    Ok(mean_at(log_assignment.flatten(0, 2), &labels).neg())
}
