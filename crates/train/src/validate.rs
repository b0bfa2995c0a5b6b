//! Validation (reference §7, the per-pair `Evaluator`): the training loss on each pair, PIR of
//! superpoint matching, and the test-time forward's IR (0.1 m), FMR (IR ≥ 0.05), RR (RMSE of the
//! src points under estimate vs ground truth < 0.2 m), RRE and RTE (over registered pairs).
//! Pair-averaged.

use std::time::Instant;

use burn::tensor::Device;
use se3et_cloud::pyramid::{Pyramid, PyramidConfig, build_pyramid};
use se3et_data::stream::TrainingPair;
use se3et_model::ModelError;
use se3et_model::se3et::{Se3et, Se3etInput, StackedPyramid};
use se3et_registration::metrics::{
    FMR_INLIER_RATIO_THRESHOLD, INLIER_RADIUS_3DMATCH_M, evaluator_rmse, inlier_ratio, rre_deg,
    rte_m,
};
use serde::{Deserialize, Serialize};

use crate::error::Result;

/// RMSE below which a pair counts as registered (metres; reference `Evaluator`).
pub const RMSE_THRESHOLD_M: f64 = 0.2;

/// A validation pair with its pyramid, built once (the neighbour limits are fixed for a run).
#[derive(Debug, Clone)]
pub struct PreparedPair {
    /// The pair.
    pub pair: TrainingPair,
    /// Its stack-mode pyramid.
    pub pyramid: Pyramid,
}

/// Builds the pyramids of `pairs`.
///
/// # Errors
/// Pyramid errors (empty or non-finite clouds).
pub fn prepare(pairs: Vec<TrainingPair>, config: &PyramidConfig) -> Result<Vec<PreparedPair>> {
    pairs
        .into_iter()
        .map(|pair| {
            let pyramid = build_pyramid(&pair.ref_points, &pair.src_points, config)?;
            Ok(PreparedPair { pair, pyramid })
        })
        .collect()
}

/// The metrics of one validation set.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ValidationMetrics {
    /// Pairs evaluated.
    pub num_pairs: usize,
    /// Mean total loss.
    pub loss: f64,
    /// Mean coarse (circle) loss.
    pub coarse_loss: f64,
    /// Mean fine (point matching) loss.
    pub fine_loss: f64,
    /// Mean patch inlier ratio of superpoint matching.
    pub pir: f64,
    /// Mean inlier ratio (0.1 m) of the fine correspondences.
    pub ir: f64,
    /// Share of pairs with IR ≥ 0.05.
    pub fmr: f64,
    /// Share of pairs with RMSE < 0.2 m.
    pub rr: f64,
    /// Mean RRE over registered pairs, degrees (`None` when none registered).
    pub rre_deg: Option<f64>,
    /// Mean RTE over registered pairs, metres.
    pub rte_m: Option<f64>,
    /// Pairs where no correspondence survived fine matching (counted with IR 0, unregistered).
    pub num_failed: usize,
    /// Wall-clock time of the whole set, ms.
    pub time_ms: f64,
}

fn mean(values: &[f64]) -> Option<f64> {
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

/// Evaluates `model` (not on an autodiff device: pass `model.valid()`) on `pairs`.
///
/// # Errors
/// Loss errors of [`Se3et::forward_train`]; forward errors other than an empty correspondence set.
pub fn evaluate(
    model: &Se3et,
    pairs: &[PreparedPair],
    seed: u64,
    device: &Device,
) -> Result<ValidationMetrics> {
    let start = Instant::now();
    let mut m = ValidationMetrics {
        num_pairs: pairs.len(),
        ..ValidationMetrics::default()
    };
    if pairs.is_empty() {
        return Ok(m);
    }
    let (mut losses, mut coarse, mut fine, mut pir, mut ir) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut rre, mut rte) = (Vec::new(), Vec::new());
    let (mut matched, mut registered) = (0usize, 0usize);
    for (k, p) in pairs.iter().enumerate() {
        let gt = &p.pair.ref_from_src;
        let stacked = StackedPyramid::from_pyramid(&p.pyramid, device)?;
        let target_seed = crate::derive_seed(seed, &[k as u64]);
        let out = model.forward_train(&stacked, gt, target_seed)?;
        losses.push(f64::from(out.loss.into_scalar::<f32>()));
        coarse.push(out.coarse_loss);
        fine.push(out.fine_loss);
        pir.push(out.metrics.pir);
        match model.forward(Se3etInput::Pyramid(Box::new(stacked)), device) {
            Ok(o) => {
                let c = &o.correspondences;
                let pair_ir =
                    inlier_ratio(&c.ref_points, &c.src_points, gt, INLIER_RADIUS_3DMATCH_M);
                ir.push(pair_ir);
                matched += usize::from(pair_ir >= FMR_INLIER_RATIO_THRESHOLD);
                if evaluator_rmse(&p.pair.src_points, &o.ref_from_src, gt) < RMSE_THRESHOLD_M {
                    registered += 1;
                    rre.push(rre_deg(&o.ref_from_src, gt));
                    rte.push(rte_m(&o.ref_from_src, gt));
                }
            }
            Err(ModelError::Pose(_)) => {
                m.num_failed += 1;
                ir.push(0.0);
            }
            Err(e) => return Err(e.into()),
        }
    }
    let n = pairs.len() as f64;
    m.loss = mean(&losses).unwrap_or(0.0);
    m.coarse_loss = mean(&coarse).unwrap_or(0.0);
    m.fine_loss = mean(&fine).unwrap_or(0.0);
    m.pir = mean(&pir).unwrap_or(0.0);
    m.ir = mean(&ir).unwrap_or(0.0);
    m.fmr = matched as f64 / n;
    m.rr = registered as f64 / n;
    m.rre_deg = mean(&rre);
    m.rte_m = mean(&rte);
    m.time_ms = start.elapsed().as_secs_f64() * 1e3;
    Ok(m)
}
