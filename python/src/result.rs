//! The result type of the module, and the one dispatch from a method's options to a registration.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::Isometry3;
use numpy::PyArray2;
use pyo3::prelude::*;
use se3et::auto::{AutoConfig, register_auto};
use se3et::network::LoadedNetwork;
use se3et::render::{Drawing, RenderConfig, caption, render_registration};
use se3et::{Method, PointCloud, RegisterOptions};

use crate::arrays::{matrix_to_array, points_to_array, rows_to_array, transform_from};
use crate::errors::Se3etError;
use crate::options::MethodOptions;
use crate::runtime::compute;

/// Registers with `options`; the se3et method uses `model` when given (one load for many pairs).
/// A guess `init` is one more hypothesis of `auto`; for the other methods it competes with their
/// answer on the clouds ([`se3et::guess::with_guess`]).
pub(crate) fn register_with(
    ref_: &PointCloud,
    src: &PointCloud,
    options: &MethodOptions,
    model: Option<&LoadedNetwork>,
    init: Option<&Isometry3<f64>>,
) -> anyhow::Result<se3et::RegistrationResult> {
    let answer = match (options, model) {
        (MethodOptions::Auto(c, o), Some(m)) => {
            return Ok(register_auto(m, ref_, src, o, c, init)?.result);
        }
        (MethodOptions::Auto(c, o), None) => {
            return Ok(register_auto(&LoadedNetwork::load(o)?, ref_, src, o, c, init)?.result);
        }
        (MethodOptions::Fpfh(config), _) => se3et::register(
            ref_,
            src,
            &RegisterOptions {
                method: Method::Fpfh,
                fpfh: (**config).clone(),
            },
        )?,
        (MethodOptions::Se3et(o), Some(m)) => m.register(ref_, src, o)?,
        (MethodOptions::Se3et(o), None) => se3et::network::register_se3et(ref_, src, o)?,
    };
    let Some(guess) = init else {
        return Ok(answer);
    };
    let config = match options {
        MethodOptions::Fpfh(fpfh) => AutoConfig {
            fpfh: (**fpfh).clone(),
            ..AutoConfig::default()
        },
        _ => AutoConfig::default(),
    };
    se3et::guess::with_guess(ref_, src, answer, guess, &config)
}

/// The result of a registration (see `se3et.RegistrationResult` in the stubs).
#[pyclass(frozen, module = "se3et")]
pub(crate) struct RegistrationResult {
    result: se3et::RegistrationResult,
    ref_points: Arc<Vec<[f32; 3]>>,
    src_points: Arc<Vec<[f32; 3]>>,
}

#[pymethods]
impl RegistrationResult {
    /// The estimate as a 4x4 float64 array: `p_ref = ref_from_src @ [p_src, 1]`.
    #[getter]
    fn ref_from_src<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix_to_array(py, &self.result.ref_from_src)
    }

    /// The method that produced it (`"fpfh"`, `"se3et"`).
    #[getter]
    fn method(&self) -> String {
        self.result.method.clone()
    }

    /// Number of putative correspondences given to the robust estimator.
    #[getter]
    fn num_correspondences(&self) -> usize {
        self.result.num_correspondences
    }

    /// The putative correspondences as `(ref_points, src_points)`, two (K, 3) float32 arrays
    /// (ref side in the ref frame, src side in the src frame), or `None`.
    #[getter]
    #[allow(clippy::type_complexity)]
    fn correspondences<'py>(
        &self,
        py: Python<'py>,
    ) -> Option<(Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<f32>>)> {
        self.result.correspondences.as_ref().map(|c| {
            (
                points_to_array(py, &c.ref_points),
                points_to_array(py, &c.src_points),
            )
        })
    }

    /// The putative correspondences as a (K, 2) int64 array of `[ref_index, src_index]` into
    /// the clouds given (the input point nearest each matched point: the methods match
    /// subsampled points), or `None`. Open3D's `correspondence_set` is `[source, target]`:
    /// `result.correspondence_indices[:, ::-1]`.
    #[getter]
    fn correspondence_indices<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<Option<Bound<'py, PyArray2<i64>>>> {
        let Some(matches) = self.result.correspondences.clone() else {
            return Ok(None);
        };
        let (ref_points, src_points) = (self.ref_points.clone(), self.src_points.clone());
        let pairs = compute(py, move || {
            Ok(matches.nearest_indices(&ref_points, &src_points)?)
        })?;
        let flat: Vec<i64> = pairs
            .iter()
            .flatten()
            .map(|&i| i64::try_from(i).unwrap_or(i64::MAX))
            .collect();
        Ok(Some(rows_to_array(py, flat, 2)))
    }

    /// Share of the correspondences within the inlier threshold under the estimate.
    #[getter]
    fn inlier_ratio(&self) -> f64 {
        self.result.inlier_ratio
    }

    /// Share of (subsampled) src points with a ref point within the inlier threshold.
    #[getter]
    fn fitness(&self) -> f64 {
        self.result.fitness
    }

    /// RMSE of those distances, metres.
    #[getter]
    fn inlier_rmse_m(&self) -> f64 {
        self.result.inlier_rmse_m
    }

    /// False when the estimate should not be trusted (see `warnings`).
    #[getter]
    fn reliable(&self) -> bool {
        self.result.reliable
    }

    /// Why the result may be unreliable, or what the method had to work around.
    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.result.warnings.clone()
    }

    /// Wall-clock milliseconds per stage, plus `"total"`.
    #[getter]
    fn timings_ms(&self) -> BTreeMap<String, f64> {
        self.result.timings_ms.clone()
    }

    /// The result as the JSON text `se3et register --json` writes (without `ref`/`src`).
    fn to_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.result).map_err(|e| Se3etError::new_err(e.to_string()))
    }

    /// The candidate poses the `auto` method chose among (empty for the other methods): dicts
    /// with `source`, `ref_from_src` (4x4 rows), `refined`, `chosen` and `score` (the
    /// verification: `score`, `overlap`, `normal_fit`, `plausibility`).
    #[getter]
    fn hypotheses<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(&self.result.hypotheses)
            .map_err(|e| Se3etError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (text,))
    }

    /// The result as a dict, the JSON of `se3et register --json` (without `ref`/`src`).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        py.import("json")?.call_method1("loads", (self.to_json()?,))
    }

    /// Draws the pair before and after alignment, from two viewpoints, into the PNG `path`,
    /// with a legend and a caption (method, chosen hypothesis, fitness; with `gt`, a 4x4
    /// ground-truth `ref_from_src`, the RRE and RTE against it) under the panels.
    #[pyo3(signature = (path, correspondences = true, panel_px = 360, legend = true, gt = None))]
    fn render(
        &self,
        py: Python<'_>,
        path: PathBuf,
        correspondences: bool,
        panel_px: u32,
        legend: bool,
        gt: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        let config = RenderConfig {
            correspondences,
            panel_px,
            legend,
            ..RenderConfig::default()
        };
        let gt = transform_from(gt, "gt")?;
        let lines = caption(&self.result, gt.as_ref());
        compute(py, || {
            let drawing = Drawing {
                ref_points: &self.ref_points,
                src_points: &self.src_points,
                ref_from_src: &self.result.ref_from_src,
                correspondences: self.result.correspondences.as_ref(),
                caption: &lines,
            };
            render_registration(&drawing, &config, &path).map_err(anyhow::Error::from)
        })
    }

    fn __repr__(&self) -> String {
        format!(
            "RegistrationResult(method={:?}, num_correspondences={}, inlier_ratio={:.3}, \
             fitness={:.3}, reliable={})",
            self.result.method,
            self.result.num_correspondences,
            self.result.inlier_ratio,
            self.result.fitness,
            if self.result.reliable {
                "True"
            } else {
                "False"
            }
        )
    }
}

/// A result with the clouds it was computed on (for `correspondences`, `render`).
pub(crate) fn result_with_clouds(
    result: se3et::RegistrationResult,
    ref_cloud: PointCloud,
    src_cloud: PointCloud,
) -> RegistrationResult {
    RegistrationResult {
        result,
        ref_points: Arc::new(ref_cloud.points),
        src_points: Arc::new(src_cloud.points),
    }
}
