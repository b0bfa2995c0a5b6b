//! `se3et._se3et`: the native module of the `se3et` Python package.
//!
//! Every computation runs with the GIL released, inside the thread pool set by
//! `set_num_threads` (rayon's global pool otherwise), and behind `catch_unwind`: a Rust error
//! becomes an `se3et.Se3etError` subclass carrying the error chain's message, and a panic the
//! base class, never an aborted interpreter. The Python layer (`python/se3et/__init__.py`)
//! turns Open3D clouds and paths into what these functions take and documents the public API.

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use nalgebra::{Isometry3, Matrix4};
use numpy::ndarray::Array2;
use numpy::{PyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use se3et::auto::{AutoConfig, register_auto};
use se3et::cloud::CloudError;
use se3et::cloud::voxel::{VoxelMode, voxel_subsample_points};
use se3et::network::{LoadedNetwork, NetworkOptions};
use se3et::registration::benchmark::{GroundTruthPair, read_pairs_csv};
use se3et::registration::metrics::{INLIER_RADIUS_3DMATCH_M, inlier_ratio, rre_deg, rte_m};
use se3et::registration::pipeline::{CorrespondencePoints, matrix_rows};
use se3et::registration::refine::refine_icp;
use se3et::render::{RenderConfig, render_registration};
use se3et::{InputScale, Method, PointCloud, RegisterOptions};

mod errors;
mod options;
mod sequence;

use errors::{
    BindingError, ConfigError, FormatError, InvalidInputError, IoError, RegistrationFailed,
    Se3etError, WeightsError, classify, to_py_err,
};
use options::{MethodOptions, check_weights};

/// The pool of `set_num_threads`; `None` runs in rayon's global pool.
static POOL: Mutex<Option<Arc<rayon::ThreadPool>>> = Mutex::new(None);

/// Runs `f` without the GIL, in the configured pool, turning a panic into `Se3etError`.
fn compute<T: Send>(py: Python<'_>, f: impl FnOnce() -> anyhow::Result<T> + Send) -> PyResult<T> {
    let pool = POOL.lock().ok().and_then(|p| p.clone());
    let outcome = py.detach(move || {
        let run = AssertUnwindSafe(move || match pool {
            Some(pool) => pool.install(f),
            None => f(),
        });
        std::panic::catch_unwind(run)
    });
    match outcome {
        Ok(result) => result.map_err(to_py_err),
        Err(panic) => {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Err(Se3etError::new_err(format!("internal error: {what}")))
        }
    }
}

/// Sets the number of threads of every later computation (a rayon pool of `n` threads);
/// `n = 0` goes back to rayon's global pool (one thread per core, or `RAYON_NUM_THREADS`).
#[pyfunction]
fn set_num_threads(n: usize) -> PyResult<()> {
    let pool = if n == 0 {
        None
    } else {
        Some(Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .map_err(|e| Se3etError::new_err(format!("cannot start {n} threads: {e}")))?,
        ))
    };
    *POOL
        .lock()
        .map_err(|_| Se3etError::new_err("thread pool lock poisoned"))? = pool;
    Ok(())
}

/// The shipped models as JSON: `[{"name", "summary", "default"}]`, the default first.
#[pyfunction]
fn shipped_models() -> String {
    let models: Vec<serde_json::Value> = se3et::models::SHIPPED_MODELS
        .iter()
        .map(|m| {
            serde_json::json!({
                "name": m.name,
                "summary": m.summary.split_whitespace().collect::<Vec<_>>().join(" "),
                "default": m.name == se3et::models::DEFAULT_MODEL,
            })
        })
        .collect();
    serde_json::Value::Array(models).to_string()
}

/// The number of threads computations run on.
#[pyfunction]
fn get_num_threads() -> usize {
    POOL.lock()
        .ok()
        .and_then(|p| p.as_ref().map(|p| p.current_num_threads()))
        .unwrap_or_else(rayon::current_num_threads)
}

/// Copies an (N, 3) float32 or float64 array of any layout into points, naming `what` in errors.
fn points_from_array(array: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[f32; 3]>> {
    let copy = |shape: &[usize], values: &mut dyn Iterator<Item = f32>| -> PyResult<_> {
        if shape.len() != 2 || shape[1] != 3 {
            return Err(BindingError::invalid(format!(
                "{what}: expected an (N, 3) array of points, got shape {shape:?}"
            )));
        }
        let flat: Vec<f32> = values.collect();
        Ok(flat
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect::<Vec<_>>())
    };
    let points = if let Ok(a) = array.extract::<PyReadonlyArrayDyn<'_, f32>>() {
        copy(a.shape(), &mut a.as_array().iter().copied())?
    } else if let Ok(a) = array.extract::<PyReadonlyArrayDyn<'_, f64>>() {
        copy(a.shape(), &mut a.as_array().iter().map(|&v| v as f32))?
    } else {
        let dtype = array
            .getattr("dtype")
            .and_then(|d| d.str().map(|s| s.to_string()))
            .unwrap_or_else(|_| "not an array".into());
        return Err(BindingError::invalid(format!(
            "{what}: expected a float32 or float64 array, got dtype {dtype}"
        )));
    };
    if points.is_empty() {
        return Err(BindingError::invalid(format!("{what}: the cloud is empty")));
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(BindingError::invalid(format!(
            "{what}: point {index} has a non-finite coordinate {:?}",
            points[index]
        )));
    }
    Ok(points)
}

/// A cloud given as an array or a path (`str` or `os.PathLike`).
fn cloud_from(py: Python<'_>, obj: &Bound<'_, PyAny>, what: &str) -> PyResult<PointCloud> {
    if let Ok(path) = obj.extract::<PathBuf>() {
        return compute(py, move || {
            se3et::read_cloud(&path).map_err(anyhow::Error::from)
        });
    }
    Ok(PointCloud::from_points(points_from_array(obj, what)?))
}

fn points_to_array<'py>(py: Python<'py>, points: &[[f32; 3]]) -> Bound<'py, PyArray2<f32>> {
    let flat: Vec<f32> = points.iter().flatten().copied().collect();
    let array =
        Array2::from_shape_vec((points.len(), 3), flat).unwrap_or_else(|_| Array2::zeros((0, 3)));
    PyArray2::from_owned_array(py, array)
}

fn matrix_to_array<'py>(py: Python<'py>, t: &Isometry3<f64>) -> Bound<'py, PyArray2<f64>> {
    let rows = matrix_rows(t);
    let array = Array2::from_shape_fn((4, 4), |(i, j)| rows[i][j]);
    PyArray2::from_owned_array(py, array)
}

/// A 4x4 guess of `ref_from_src` (any numeric array-like), checked to be a rigid transform.
fn guess_from(init: Option<&Bound<'_, PyAny>>) -> PyResult<Option<Isometry3<f64>>> {
    let Some(init) = init else {
        return Ok(None);
    };
    let rows: Vec<Vec<f64>> = init
        .extract()
        .map_err(|e| BindingError::invalid(format!("init must be a 4x4 array of numbers: {e}")))?;
    if rows.len() != 4 || rows.iter().any(|r| r.len() != 4) {
        return Err(BindingError::invalid(format!(
            "init must be a 4x4 matrix, got {} rows of lengths {:?}",
            rows.len(),
            rows.iter().map(Vec::len).collect::<Vec<_>>()
        )));
    }
    let m = Matrix4::from_fn(|i, j| rows[i][j]);
    se3et::geometry::se3::isometry_from_matrix(&m)
        .map(Some)
        .map_err(|e| BindingError::invalid(format!("init is not a rigid transform: {e}")))
}

/// Registers with `options`; the se3et method uses `model` when given (one load for many pairs).
/// A guess `init` is one more hypothesis of `auto`; for the other methods it competes with their
/// answer on the clouds ([`se3et::guess::with_guess`]).
fn register_with(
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
struct RegistrationResult {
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

    /// Draws the pair before and after alignment, from two viewpoints, into the PNG `path`.
    #[pyo3(signature = (path, correspondences = true, panel_px = 360))]
    fn render(
        &self,
        py: Python<'_>,
        path: PathBuf,
        correspondences: bool,
        panel_px: u32,
    ) -> PyResult<()> {
        let config = RenderConfig {
            correspondences,
            panel_px,
            ..RenderConfig::default()
        };
        let (ref_points, src_points) = (self.ref_points.clone(), self.src_points.clone());
        let (estimate, matches) = (
            self.result.ref_from_src,
            self.result.correspondences.clone(),
        );
        compute(py, move || {
            render_registration(
                &ref_points,
                &src_points,
                &estimate,
                matches.as_ref(),
                &config,
                &path,
            )
            .map_err(anyhow::Error::from)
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
fn result_with_clouds(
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

/// The options of `method` with their defaults, as a JSON object.
#[pyfunction]
fn default_options(method: &str) -> PyResult<String> {
    options::default_options(method)
        .map(|v| v.to_string())
        .map_err(to_py_err)
}

/// Registers `src` onto `ref`: `method` is "auto", "fpfh" or "se3et", `options_json` a JSON
/// object of the method's options, `init` an optional 4x4 guess of `ref_from_src`.
#[pyfunction]
#[pyo3(signature = (ref_, src, method, options_json, init = None))]
fn register(
    py: Python<'_>,
    ref_: &Bound<'_, PyAny>,
    src: &Bound<'_, PyAny>,
    method: &str,
    options_json: &str,
    init: Option<&Bound<'_, PyAny>>,
) -> PyResult<RegistrationResult> {
    let options = MethodOptions::parse(method, options_json).map_err(to_py_err)?;
    let guess = guess_from(init)?;
    let ref_cloud = cloud_from(py, ref_, "ref")?;
    let src_cloud = cloud_from(py, src, "src")?;
    let result = compute(py, || {
        register_with(&ref_cloud, &src_cloud, &options, None, guess.as_ref())
    })?;
    Ok(result_with_clouds(result, ref_cloud, src_cloud))
}

/// Refines the 4x4 guess `init` of `ref_from_src` by point-to-plane ICP alone
/// (`se3et::registration::refine`); `options_json` holds fields of `RefineConfig`.
#[pyfunction]
fn refine(
    py: Python<'_>,
    ref_: &Bound<'_, PyAny>,
    src: &Bound<'_, PyAny>,
    init: &Bound<'_, PyAny>,
    options_json: &str,
) -> PyResult<RegistrationResult> {
    let config = options::refine_config(options_json).map_err(to_py_err)?;
    let guess = guess_from(Some(init))?.unwrap_or_else(Isometry3::identity);
    let ref_cloud = cloud_from(py, ref_, "ref")?;
    let src_cloud = cloud_from(py, src, "src")?;
    let result = compute(py, || {
        Ok(refine_icp(&ref_cloud, &src_cloud, &guess, &config)?)
    })?;
    Ok(result_with_clouds(result, ref_cloud, src_cloud))
}

/// Reads a cloud file (format by extension) into an (N, 3) float32 array.
#[pyfunction]
fn read_cloud<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let cloud = compute(py, move || {
        se3et::read_cloud(&path).map_err(anyhow::Error::from)
    })?;
    Ok(points_to_array(py, &cloud.points))
}

/// Writes (N, 3) points to a cloud file (format by extension).
#[pyfunction]
fn write_cloud(py: Python<'_>, path: PathBuf, points: &Bound<'_, PyAny>) -> PyResult<()> {
    let cloud = PointCloud::from_points(points_from_array(points, "points")?);
    compute(py, move || {
        se3et::cloud::io::write(&path, &cloud).map_err(anyhow::Error::from)
    })
}

/// Voxel-grid subsampling of (N, 3) points; `mode` "nearest" (the real point nearest each
/// voxel's centroid) or "centroid".
#[pyfunction]
fn voxel_downsample<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    voxel_size: f32,
    mode: &str,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let mode = match mode {
        "nearest" => VoxelMode::NearestToCentroid,
        "centroid" => VoxelMode::Centroid,
        other => {
            return Err(ConfigError::new_err(format!(
                "unknown voxel mode {other:?}: expected 'nearest' or 'centroid'"
            )));
        }
    };
    let points = points_from_array(points, "points")?;
    let kept = compute(py, move || {
        voxel_subsample_points(&points, voxel_size, mode).map_err(anyhow::Error::from)
    })?;
    Ok(points_to_array(py, &kept))
}

/// One pair of a pair table: its identity and ground truth (row-major 4x4).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct PairSpec {
    scene: String,
    ref_id: usize,
    src_id: usize,
    gt_ref_from_src: Option<[[f64; 4]; 4]>,
    overlap: Option<f64>,
    benchmark: Option<String>,
}

/// The pairs of a pairs CSV (as `se3et eval --pairs` reads it), as a JSON list of pair dicts.
#[pyfunction]
fn read_pairs(py: Python<'_>, path: PathBuf) -> PyResult<String> {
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
struct PairRecord {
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
fn evaluate_one(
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
fn evaluate_pair(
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

/// The SE3ET network, loaded once for many registrations.
#[pyclass(frozen, module = "se3et")]
struct Model {
    loaded: Mutex<LoadedNetwork>,
    options: NetworkOptions,
}

impl Model {
    /// The options of a registration with this model: its own network options, and for
    /// "auto" the rest parsed from `options_json` (network keys there are ignored: the model
    /// is this one).
    fn method_options(&self, method: &str, options_json: &str) -> PyResult<MethodOptions> {
        match MethodOptions::parse(method, options_json).map_err(to_py_err)? {
            MethodOptions::Auto(config, _) => Ok(MethodOptions::Auto(config, self.options.clone())),
            MethodOptions::Se3et(_) => Ok(MethodOptions::Se3et(self.options.clone())),
            MethodOptions::Fpfh(_) => Err(ConfigError::new_err(
                "a Model registers with method 'se3et' or 'auto'; use se3et.register(..., method='fpfh') for FPFH alone",
            )),
        }
    }

    fn with_model<T>(&self, f: impl FnOnce(&LoadedNetwork) -> T) -> PyResult<T> {
        let guard = self
            .loaded
            .lock()
            .map_err(|_| Se3etError::new_err("model lock poisoned by an earlier panic"))?;
        Ok(f(&guard))
    }
}

#[pymethods]
impl Model {
    /// Loads the shipped model `model` (the default one when `None`), or the model of `config`
    /// (TOML) with `weights` (safetensors), or random weights seeded by `seed` when `random_init`
    /// (the estimates are then meaningless, and every result says so); `weights` alone go with
    /// the shipped model's config.
    #[new]
    #[pyo3(signature = (config = None, weights = None, *, model = None, random_init = false, seed = 0))]
    fn new(
        py: Python<'_>,
        config: Option<PathBuf>,
        weights: Option<PathBuf>,
        model: Option<String>,
        random_init: bool,
        seed: u64,
    ) -> PyResult<Self> {
        let options = NetworkOptions {
            model,
            config_path: config,
            weights_path: weights,
            random_init,
            seed,
            profile: false,
            scale: InputScale::Auto,
        };
        let load_options = options.clone();
        let loaded = compute(py, move || {
            check_weights(&load_options)?;
            LoadedNetwork::load(&load_options)
        })?;
        Ok(Self {
            loaded: Mutex::new(loaded),
            options,
        })
    }

    /// Registers `src` onto `ref` with this model: `method` "se3et" (the network alone) or
    /// "auto" (with the FPFH pipeline; `options_json` its options, as `register`'s); `init` as
    /// `register`'s.
    #[pyo3(signature = (ref_, src, method = "se3et", options_json = "{}", init = None))]
    fn register(
        &self,
        py: Python<'_>,
        ref_: &Bound<'_, PyAny>,
        src: &Bound<'_, PyAny>,
        method: &str,
        options_json: &str,
        init: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<RegistrationResult> {
        let options = self.method_options(method, options_json)?;
        let guess = guess_from(init)?;
        let ref_cloud = cloud_from(py, ref_, "ref")?;
        let src_cloud = cloud_from(py, src, "src")?;
        let result = compute(py, || {
            self.with_model(|m| {
                register_with(&ref_cloud, &src_cloud, &options, Some(m), guess.as_ref())
            })
            .map_err(|e| anyhow::anyhow!("{e}"))?
        })?;
        Ok(result_with_clouds(result, ref_cloud, src_cloud))
    }

    /// Backbone features of one cloud: a dict of `points_f` (N_f, 3), `feats_f` (N_f, D_f),
    /// `points_c` (N_c, 3) and `feats_c` (N_c, D_c), all float32.
    fn features<'py>(
        &self,
        py: Python<'py>,
        cloud: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let cloud = cloud_from(py, cloud, "cloud")?;
        let features = compute(py, || {
            self.with_model(|m| se3et::network::cloud_features(&m.model, &m.device, &cloud))
                .map_err(|e| anyhow::anyhow!("{e}"))?
        })?;
        let matrix = |values: Vec<f32>, width: usize| {
            let rows = values.len() / width.max(1);
            let array = Array2::from_shape_vec((rows, width), values)
                .unwrap_or_else(|_| Array2::zeros((0, width)));
            PyArray2::from_owned_array(py, array)
        };
        let dict = pyo3::types::PyDict::new(py);
        dict.set_item("points_f", points_to_array(py, &features.points_f))?;
        dict.set_item("feats_f", matrix(features.feats_f, features.dim_f))?;
        dict.set_item("points_c", points_to_array(py, &features.points_c))?;
        dict.set_item("feats_c", matrix(features.feats_c, features.dim_c))?;
        Ok(dict)
    }

    /// Evaluates one pair (a JSON pair dict) with this model, as `evaluate_pair`; `method` and
    /// `options_json` as in [`Model::register`].
    #[pyo3(signature = (fragments, pair_json, method = "se3et", options_json = "{}"))]
    fn evaluate_pair(
        &self,
        py: Python<'_>,
        fragments: PathBuf,
        pair_json: &str,
        method: &str,
        options_json: &str,
    ) -> PyResult<String> {
        let pair: PairSpec = serde_json::from_str(pair_json)
            .map_err(|e| InvalidInputError::new_err(format!("bad pair record: {e}")))?;
        let options = self.method_options(method, options_json)?;
        compute(py, || {
            let record = self
                .with_model(|m| evaluate_one(&fragments, pair, &options, Some(m)))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            Ok(serde_json::to_string(&record)?)
        })
    }

    /// Whether the weights are random (`random_init=True`).
    #[getter]
    fn random_init(&self) -> bool {
        self.options.random_init
    }
}

/// The native module.
#[pymodule]
fn _se3et(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // The library's warnings go to Python's `logging` (loggers `se3et`, `se3et_registration`, ...).
    pyo3_log::init();
    let py = m.py();
    m.add("Se3etError", py.get_type::<Se3etError>())?;
    m.add("IoError", py.get_type::<IoError>())?;
    m.add("FormatError", py.get_type::<FormatError>())?;
    m.add("InvalidInputError", py.get_type::<InvalidInputError>())?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add("WeightsError", py.get_type::<WeightsError>())?;
    m.add("RegistrationFailed", py.get_type::<RegistrationFailed>())?;
    m.add_class::<RegistrationResult>()?;
    m.add_class::<Model>()?;
    m.add_function(wrap_pyfunction!(register, m)?)?;
    m.add_function(wrap_pyfunction!(refine, m)?)?;
    m.add_function(wrap_pyfunction!(sequence::register_sequence, m)?)?;
    m.add_function(wrap_pyfunction!(default_options, m)?)?;
    m.add_function(wrap_pyfunction!(read_cloud, m)?)?;
    m.add_function(wrap_pyfunction!(write_cloud, m)?)?;
    m.add_function(wrap_pyfunction!(voxel_downsample, m)?)?;
    m.add_function(wrap_pyfunction!(read_pairs, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate_pair, m)?)?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(get_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(shipped_models, m)?)?;
    Ok(())
}
