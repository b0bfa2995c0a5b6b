//! Superpoint (coarse) matching with dual normalisation (reference §5 step 2; official
//! `modules/geotransformer/superpoint_matching.py::SuperPointMatching`, eval mode).

use burn::tensor::{Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::ModelError;

/// Settings of [`superpoint_matching`] (official `coarse_matching.*`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoarseMatchingConfig {
    /// Patch pairs kept at test time (official `num_correspondences`, 256).
    pub num_correspondences: usize,
    /// Multiply the row- and column-normalised scores (official `dual_normalization`, true).
    pub dual_normalization: bool,
    /// GT patch pairs sampled in training (official `num_targets`, 128; unused at inference).
    pub num_targets: usize,
    /// Overlap above which a GT patch pair is positive in training (official
    /// `overlap_threshold`, 0.1; unused at inference).
    pub overlap_threshold: f32,
}

impl Default for CoarseMatchingConfig {
    fn default() -> Self {
        Self {
            num_correspondences: 256,
            dual_normalization: true,
            num_targets: 128,
            overlap_threshold: 0.1,
        }
    }
}

/// Selected superpoint pairs, best first.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CoarseMatches {
    /// Ref superpoint index of each pair (into all ref superpoints, masked ones included).
    pub ref_indices: Vec<usize>,
    /// Src superpoint index of each pair.
    pub src_indices: Vec<usize>,
    /// Dual-normalised score of each pair, descending.
    pub scores: Vec<f32>,
}

impl CoarseMatches {
    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.scores.len()
    }

    /// Whether no pair was selected.
    pub fn is_empty(&self) -> bool {
        self.scores.is_empty()
    }
}

/// Top-`num_correspondences` superpoint pairs by `exp(-(2 - 2 f_ref·f_src))`, dual-normalised
/// (row-normalised times column-normalised), among valid superpoints only.
///
/// Features must be L2-normalised. Ties in the score are broken by the row-major index.
///
/// # Shapes
/// - `ref_feats`: `[N, C]`, `src_feats`: `[M, C]`
/// - `ref_valid`: `N` flags, `src_valid`: `M` flags (true = the superpoint has a patch)
///
/// # Errors
/// [`ModelError::InvalidInput`] if the mask lengths do not match the features or the feature
/// widths differ.
pub fn superpoint_matching(
    ref_feats: &Tensor<2>,
    src_feats: &Tensor<2>,
    ref_valid: &[bool],
    src_valid: &[bool],
    config: &CoarseMatchingConfig,
) -> Result<CoarseMatches, ModelError> {
    let [num_ref, ref_dim] = ref_feats.dims();
    let [num_src, src_dim] = src_feats.dims();
    if ref_valid.len() != num_ref || src_valid.len() != num_src || ref_dim != src_dim {
        return Err(ModelError::InvalidInput(format!(
            "superpoint matching: features [{num_ref}, {ref_dim}] / [{num_src}, {src_dim}] with \
             {} / {} mask entries",
            ref_valid.len(),
            src_valid.len()
        )));
    }
    let valid_indices = |valid: &[bool]| -> Vec<usize> {
        valid
            .iter()
            .enumerate()
            .filter_map(|(i, &v)| v.then_some(i))
            .collect()
    };
    let ref_kept = valid_indices(ref_valid);
    let src_kept = valid_indices(src_valid);
    if ref_kept.is_empty() || src_kept.is_empty() {
        return Ok(CoarseMatches::default());
    }
    let device = ref_feats.device();
    let select = |feats: &Tensor<2>, kept: &[usize]| {
        let indices: Vec<i64> = kept.iter().map(|&i| i as i64).collect();
        let count = indices.len();
        feats.clone().select(
            0,
            Tensor::<1, Int>::from_data(TensorData::new(indices, [count]), &device),
        )
    };
    let dots = select(ref_feats, &ref_kept)
        .matmul(select(src_feats, &src_kept).transpose())
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|error| ModelError::InvalidInput(format!("superpoint matching: {error:?}")))?;
    let (rows, cols) = (ref_kept.len(), src_kept.len());

    // S = exp(-(2 - 2 f_ref·f_src)), squared distance clamped at 0 as the official code does.
    let mut scores: Vec<f64> = dots
        .iter()
        .map(|&d| (-(2.0 - 2.0 * f64::from(d)).max(0.0)).exp())
        .collect();
    if config.dual_normalization {
        let row_sums: Vec<f64> = (0..rows)
            .map(|i| scores[i * cols..(i + 1) * cols].iter().sum())
            .collect();
        let col_sums: Vec<f64> = (0..cols)
            .map(|j| (0..rows).map(|i| scores[i * cols + j]).sum())
            .collect();
        for i in 0..rows {
            for j in 0..cols {
                let s = scores[i * cols + j];
                scores[i * cols + j] = (s / row_sums[i]) * (s / col_sums[j]);
            }
        }
    }
    let mut order: Vec<usize> = (0..rows * cols).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    order.truncate(config.num_correspondences.min(rows * cols));
    Ok(CoarseMatches {
        ref_indices: order.iter().map(|&k| ref_kept[k / cols]).collect(),
        src_indices: order.iter().map(|&k| src_kept[k % cols]).collect(),
        scores: order.iter().map(|&k| scores[k] as f32).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{Fixture, assert_close_slice};
    use burn::tensor::Device;

    #[test]
    fn superpoint_matching_reproduces_official_top_pairs_with_masks() {
        let Some(fx) = Fixture::open_or_skip(
            "matching_superpoint",
            "superpoint_matching_reproduces_official_top_pairs_with_masks",
        ) else {
            return;
        };
        let device = Device::flex();
        let config = CoarseMatchingConfig {
            num_correspondences: fx.config("num_correspondences").as_u64().unwrap() as usize,
            ..CoarseMatchingConfig::default()
        };
        let matches = superpoint_matching(
            &fx.float::<2>("input.ref_feats", &device),
            &fx.float::<2>("input.src_feats", &device),
            &fx.bool_values("input.ref_masks").0,
            &fx.bool_values("input.src_masks").0,
            &config,
        )
        .unwrap();
        let as_usize = |name: &str| -> Vec<usize> {
            fx.i64_values(name).0.iter().map(|&i| i as usize).collect()
        };
        assert_eq!(matches.ref_indices, as_usize("output.ref_corr_indices"));
        assert_eq!(matches.src_indices, as_usize("output.src_corr_indices"));
        let (atol, rtol) = fx.tolerance("output.corr_scores");
        assert_close_slice(
            &matches.scores,
            &fx.f32_values("output.corr_scores").0,
            atol,
            rtol,
            "corr_scores",
        );
    }

    #[test]
    fn superpoint_matching_matches_brute_force_and_skips_invalid_nodes() {
        let device = Device::flex();
        // Unit features on a circle: pair (i, j) is best when the angles agree.
        let feats = |angles: &[f32]| {
            let values: Vec<f32> = angles.iter().flat_map(|a| [a.cos(), a.sin()]).collect();
            Tensor::<2>::from_data(TensorData::new(values, [angles.len(), 2]), &device)
        };
        let ref_angles = [0.0, 0.5, 1.0, 2.0, 3.0];
        let src_angles = [0.05, 1.02, 2.9, 0.49];
        let ref_valid = [true, true, false, true, true];
        let src_valid = [true, true, true, true];
        let config = CoarseMatchingConfig {
            num_correspondences: 3,
            dual_normalization: false,
            ..CoarseMatchingConfig::default()
        };
        let matches = superpoint_matching(
            &feats(&ref_angles),
            &feats(&src_angles),
            &ref_valid,
            &src_valid,
            &config,
        )
        .unwrap();
        let mut brute: Vec<(f64, usize, usize)> = Vec::new();
        for (i, &a) in ref_angles.iter().enumerate().filter(|(i, _)| ref_valid[*i]) {
            for (j, &b) in src_angles.iter().enumerate() {
                brute.push((f64::from((a - b).cos()), i, j));
            }
        }
        brute.sort_by(|x, y| y.0.total_cmp(&x.0));
        let expected: Vec<(usize, usize)> = brute.iter().take(3).map(|e| (e.1, e.2)).collect();
        let got: Vec<(usize, usize)> = matches
            .ref_indices
            .iter()
            .copied()
            .zip(matches.src_indices.iter().copied())
            .collect();
        assert_eq!(got, expected);
        assert!(!matches.ref_indices.contains(&2));
        assert!(
            superpoint_matching(
                &feats(&ref_angles),
                &feats(&src_angles),
                &[true],
                &src_valid,
                &config
            )
            .is_err()
        );
    }
}
