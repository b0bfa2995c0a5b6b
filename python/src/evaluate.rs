//! Evaluation of benchmark pairs from Python (`se3et.evaluate`, the Ray workers): the pair
//! table, and one pair registered and scored as `se3et eval` does it.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;
use pyo3::prelude::*;
use se3et::PointCloud;
use se3et::cloud::CloudError;
use se3et::network::LoadedNetwork;
use se3et::registration::benchmark::{GroundTruthPair, read_pairs_csv};
use se3et::registration::metrics::{INLIER_RADIUS_3DMATCH_M, inlier_ratio, rre_deg, rte_m};
use se3et::registration::pipeline::CorrespondencePoints;
use se3et::registration::pose_rows::matrix_rows;

use crate::errors::{InvalidInputError, classify, to_py_err};
use crate::options::MethodOptions;
use crate::result::register_with;
use crate::runtime::compute;

/// One pair of a pair table: its identity and ground truth (row-major 4x4).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub(crate) struct PairSpec {
    scene: String,
    ref_id: usize,
    src_id: usize,
    gt_ref_from_src: Option<[[f64; 4]; 4]>,
    overlap: Option<f64>,
    benchmark: Option<String>,
}

/// The pairs of a pairs CSV (as `se3et eval --pairs` reads it), as a JSON list of pair dicts.
#[pyfunction]
pub(crate) fn read_pairs(py: Python<'_>, path: PathBuf) -> PyResult<String> {
    compute(py, move || {
        let pairs: Vec<PairSpec> = read_pairs_csv(&path)?
            .iter()
            .map(|p: &GroundTruthPair| PairSpec {
                scene: p.scene.clone(),
                ref_id: p.ref_id,
                src_id: p.src_id,
                gt_ref_from_src: Some(matrix_rows(&p.ref_from_src)),
                overlap: p.overlap,
                benchmark: p.benchmark.clone(),
            })
            .collect();
        Ok(serde_json::to_string(&pairs)?)
    })
}

/// The evaluation record of one pair (trial 0 of `se3et eval`, the pair as given).
#[derive(Debug, Clone, serde::Serialize)]
pub(crate) struct PairRecord {
    #[serde(flatten)]
    pair: PairSpec,
    seed: u64,
    est_ref_from_src: Option<[[f64; 4]; 4]>,
    rre_deg: Option<f64>,
    rte_m: Option<f64>,
    success: Option<bool>,
    inlier_ratio_gt: Option<f64>,
    reliable: bool,
    num_correspondences: usize,
    time_ms: Option<f64>,
    error: Option<String>,
    error_type: Option<String>,
}

/// A trial succeeds when RRE < 15° and RTE < 0.3 m (`se3et eval`'s rule).
const SUCCESS_RRE_DEG: f64 = 15.0;
const SUCCESS_RTE_M: f64 = 0.3;

fn load_pair_clouds(fragments: &Path, pair: &PairSpec) -> anyhow::Result<(PointCloud, PointCloud)> {
    let load = |id: usize| -> anyhow::Result<PointCloud> {
        se3et::load_fragment(fragments, &pair.scene, id)?.ok_or_else(|| {
            anyhow::Error::new(CloudError::Io {
                path: fragments
                    .join(&pair.scene)
                    .join(format!("cloud_bin_{id}.*")),
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "no cloud_bin file with extension npy, ply, pcd or pth",
                ),
            })
        })
    };
    Ok((load(pair.ref_id)?, load(pair.src_id)?))
}

/// Registers one pair of a table with the seed `se3et eval` gives it and scores it against its
/// ground truth. A failing pair gives a record with `error` set rather than an exception, so
/// one bad pair never loses the others.
pub(crate) fn evaluate_one(
    fragments: &Path,
    pair: PairSpec,
    options: &MethodOptions,
    model: Option<&LoadedNetwork>,
) -> PairRecord {
    let seed = se3et::trial_seed(
        options.seed(),
        &pair.scene,
        pair.ref_id,
        pair.src_id,
        0,
        "method",
    );
    let mut record = PairRecord {
        pair,
        seed,
        est_ref_from_src: None,
        rre_deg: None,
        rte_m: None,
        success: None,
        inlier_ratio_gt: None,
        reliable: false,
        num_correspondences: 0,
        time_ms: None,
        error: None,
        error_type: None,
    };
    let outcome = load_pair_clouds(fragments, &record.pair)
        .and_then(|(r, s)| register_with(&r, &s, &options.with_seed(seed), model, None));
    match outcome {
        Ok(result) => {
            record.est_ref_from_src = Some(matrix_rows(&result.ref_from_src));
            record.reliable = result.reliable;
            record.num_correspondences = result.num_correspondences;
            record.time_ms = result.timings_ms.get("total").copied();
            if let Some(gt) = record.pair.gt_ref_from_src.as_ref().and_then(|rows| {
                let m = Matrix4::from_fn(|i, j| rows[i][j]);
                se3et::geometry::se3::isometry_from_matrix(&m).ok()
            }) {
                let (rre, rte) = (
                    rre_deg(&result.ref_from_src, &gt),
                    rte_m(&result.ref_from_src, &gt),
                );
                record.rre_deg = Some(rre);
                record.rte_m = Some(rte);
                record.success = Some(rre < SUCCESS_RRE_DEG && rte < SUCCESS_RTE_M);
                record.inlier_ratio_gt =
                    result
                        .correspondences
                        .as_ref()
                        .map(|c: &CorrespondencePoints| {
                            inlier_ratio(&c.ref_points, &c.src_points, &gt, INLIER_RADIUS_3DMATCH_M)
                        });
            }
        }
        Err(e) => {
            record.error_type = Some(classify(&e).to_string());
            record.error = Some(format!("{e:#}"));
        }
    }
    record
}

/// Evaluates one pair (a JSON pair dict): the record as JSON. See [`evaluate_one`].
#[pyfunction]
pub(crate) fn evaluate_pair(
    py: Python<'_>,
    fragments: PathBuf,
    pair_json: &str,
    method: &str,
    options_json: &str,
) -> PyResult<String> {
    let options = MethodOptions::parse(method, options_json).map_err(to_py_err)?;
    let pair: PairSpec = serde_json::from_str(pair_json)
        .map_err(|e| InvalidInputError::new_err(format!("bad pair record: {e}")))?;
    compute(py, move || {
        Ok(serde_json::to_string(&evaluate_one(
            &fragments, pair, &options, None,
        ))?)
    })
}
