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
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use se3et::auto::{AutoConfig, register_auto};
use se3et::cloud::CloudError;
use se3et::cloud::voxel::{VoxelMode, voxel_subsample_points};
use se3et::data::DataError;
use se3et::model::ModelError;
use se3et::network::{LoadedNetwork, NetworkOptions};
use se3et::registration::RegistrationError;
use se3et::registration::benchmark::{GroundTruthPair, read_pairs_csv};
use se3et::registration::metrics::{INLIER_RADIUS_3DMATCH_M, inlier_ratio, rre_deg, rte_m};
use se3et::registration::pipeline::{CorrespondencePoints, matrix_rows};
use se3et::render::{RenderConfig, RenderError, render_registration};
use se3et::{FpfhPipelineConfig, InputScale, Method, PointCloud, RegisterOptions};

create_exception!(
    se3et,
    Se3etError,
    PyException,
    "Base class of every se3et error; the message is the Rust error chain's."
);
create_exception!(
    se3et,
    IoError,
    Se3etError,
    "A file could not be read or written."
);
create_exception!(
    se3et,
    FormatError,
    Se3etError,
    "A file's contents are malformed or in an unsupported format."
);
create_exception!(
    se3et,
    InvalidInputError,
    Se3etError,
    "Unusable input: wrong shape or dtype, empty, non-finite, too few points."
);
create_exception!(
    se3et,
    ConfigError,
    Se3etError,
    "A bad option, setting or model configuration."
);
create_exception!(
    se3et,
    WeightsError,
    Se3etError,
    "Network weights that do not match the configuration or cannot be read."
);
create_exception!(
    se3et,
    RegistrationFailed,
    Se3etError,
    "The method ran on valid input but could not produce an estimate."
);

/// The exception class name of an error chain: the first typed error found, from the outermost.
/// The exception class of a cloud reader's error.
fn cloud_error_kind(error: &CloudError) -> &'static str {
    match error {
        CloudError::Io { .. } => "IoError",
        CloudError::NonFinitePoint { .. }
        | CloudError::EmptyCloud { .. }
        | CloudError::InvalidVoxelSize { .. } => "InvalidInputError",
        CloudError::InvalidConfig { .. } => "ConfigError",
        _ => "FormatError",
    }
}

fn classify(error: &anyhow::Error) -> &'static str {
    for cause in error.chain() {
        if let Some(e) = cause.downcast_ref::<BindingError>() {
            return e.kind;
        }
        if let Some(e) = cause.downcast_ref::<CloudError>() {
            return cloud_error_kind(e);
        }
        if let Some(e) = cause.downcast_ref::<ModelError>() {
            return match e {
                ModelError::Io { .. } => "IoError",
                ModelError::Config(_) | ModelError::ConfigFile { .. } => "ConfigError",
                ModelError::Safetensors { .. }
                | ModelError::MissingKeys { .. }
                | ModelError::UnexpectedKeys { .. }
                | ModelError::ShapeMismatch { .. }
                | ModelError::DerivedTableMismatch { .. } => "WeightsError",
                ModelError::InvalidInput(_) | ModelError::Cloud(_) => "InvalidInputError",
                _ => "RegistrationFailed",
            };
        }
        if let Some(e) = cause.downcast_ref::<RegistrationError>() {
            return match e {
                RegistrationError::Io { .. } => "IoError",
                RegistrationError::Parse { .. } => "FormatError",
                RegistrationError::InvalidConfig { .. } => "ConfigError",
                RegistrationError::TooFewPoints { .. }
                | RegistrationError::NonFinite { .. }
                | RegistrationError::EmptyInput { .. }
                | RegistrationError::LengthMismatch { .. } => "InvalidInputError",
                _ => "RegistrationFailed",
            };
        }
        if let Some(e) = cause.downcast_ref::<DataError>() {
            return match e {
                DataError::Io { .. } => "IoError",
                // A cloud reader's error (`.pth` aside, `read_cloud` reads through the cloud crate).
                DataError::Cloud(inner) => cloud_error_kind(inner),
                _ => "FormatError",
            };
        }
        if let Some(e) = cause.downcast_ref::<RenderError>() {
            return match e {
                RenderError::EmptyCloud { .. } => "InvalidInputError",
                RenderError::InvalidConfig(_) => "ConfigError",
                RenderError::Draw { .. } => "IoError",
            };
        }
        if cause.downcast_ref::<serde_json::Error>().is_some() {
            return "ConfigError";
        }
        if cause.downcast_ref::<std::io::Error>().is_some() {
            return "IoError";
        }
    }
    "Se3etError"
}

/// The exception of class `kind` (a name [`classify`] returns) with `message`.
fn exception(kind: &str, message: String) -> PyErr {
    match kind {
        "IoError" => IoError::new_err(message),
        "FormatError" => FormatError::new_err(message),
        "InvalidInputError" => InvalidInputError::new_err(message),
        "ConfigError" => ConfigError::new_err(message),
        "WeightsError" => WeightsError::new_err(message),
        "RegistrationFailed" => RegistrationFailed::new_err(message),
        _ => Se3etError::new_err(message),
    }
}

fn to_py_err(error: anyhow::Error) -> PyErr {
    exception(classify(&error), format!("{error:#}"))
}

/// An error of the bindings themselves (bad options), with its exception class.
#[derive(Debug)]
struct BindingError {
    kind: &'static str,
    message: String,
}

impl BindingError {
    fn invalid(message: impl Into<String>) -> PyErr {
        InvalidInputError::new_err(message.into())
    }

    fn config(message: impl Into<String>) -> anyhow::Error {
        anyhow::Error::new(Self {
            kind: "ConfigError",
            message: message.into(),
        })
    }
}

impl std::fmt::Display for BindingError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for BindingError {}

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

/// Keys of `json` (an options object) that `template` (a serialised config) lacks.
fn unknown_keys(json: &serde_json::Value, template: &serde_json::Value) -> Vec<String> {
    match (json, template) {
        (serde_json::Value::Object(given), serde_json::Value::Object(known)) => given
            .keys()
            .filter(|k| !known.contains_key(*k))
            .cloned()
            .collect(),
        _ => Vec::new(),
    }
}

/// The option keys of the network (methods "se3et" and "auto").
const NETWORK_KEYS: [&str; 7] = [
    "model",
    "config",
    "weights",
    "random_init",
    "seed",
    "profile",
    "scale",
];

/// The network options of an options object (its other keys are ignored here).
fn network_options(
    object: &serde_json::Map<String, serde_json::Value>,
) -> anyhow::Result<NetworkOptions> {
    let options = NetworkOptions {
        model: object
            .get("model")
            .and_then(|v| v.as_str())
            .map(String::from),
        config_path: object
            .get("config")
            .and_then(|v| v.as_str())
            .map(PathBuf::from),
        weights_path: object
            .get("weights")
            .and_then(|v| v.as_str())
            .map(PathBuf::from),
        random_init: object
            .get("random_init")
            .and_then(serde_json::Value::as_bool)
            .unwrap_or(false),
        seed: object
            .get("seed")
            .and_then(serde_json::Value::as_u64)
            .unwrap_or(0),
        profile: object
            .get("profile")
            .and_then(serde_json::Value::as_bool)
            .unwrap_or(false),
        scale: match object.get("scale") {
            None => InputScale::Auto,
            Some(serde_json::Value::Number(f)) => {
                InputScale::Factor(f.as_f64().unwrap_or(f64::NAN))
            }
            Some(other) => other
                .as_str()
                .unwrap_or_default()
                .parse()
                .map_err(BindingError::config)?,
        },
    };
    check_weights(&options)?;
    Ok(options)
}

/// The options of one method, parsed from the JSON object the Python layer builds.
#[derive(Debug, Clone)]
enum MethodOptions {
    Auto(Box<AutoConfig>, NetworkOptions),
    Fpfh(Box<FpfhPipelineConfig>),
    Se3et(NetworkOptions),
}

impl MethodOptions {
    fn parse(method: &str, options_json: &str) -> anyhow::Result<Self> {
        let json: serde_json::Value = serde_json::from_str(options_json)?;
        match method {
            "fpfh" => {
                let template = serde_json::to_value(FpfhPipelineConfig::default())?;
                let unknown = unknown_keys(&json, &template);
                if !unknown.is_empty() {
                    return Err(BindingError::config(format!(
                        "unknown fpfh option(s) {unknown:?}; the options are the fields of \
                         FpfhPipelineConfig: {:?}",
                        template.as_object().map(|o| o.keys().collect::<Vec<_>>())
                    )));
                }
                Ok(Self::Fpfh(Box::new(serde_json::from_value(json)?)))
            }
            "se3et" => {
                let object = json.as_object().cloned().unwrap_or_default();
                let unknown: Vec<&String> = object
                    .keys()
                    .filter(|k| !NETWORK_KEYS.contains(&k.as_str()))
                    .collect();
                if !unknown.is_empty() {
                    return Err(BindingError::config(format!(
                        "unknown se3et option(s) {unknown:?}; known: {NETWORK_KEYS:?}"
                    )));
                }
                Ok(Self::Se3et(network_options(&object)?))
            }
            "auto" => {
                // The network's keys, the auto method's own, and the FPFH pipeline's fields
                // (flat, as for method="fpfh"); `seed` seeds both methods.
                let object = json.as_object().cloned().unwrap_or_default();
                let network = network_options(&object)?;
                let auto_template = serde_json::to_value(AutoConfig::default())?;
                let fpfh_template = serde_json::to_value(FpfhPipelineConfig::default())?;
                let (mut auto, mut fpfh) = (serde_json::Map::new(), serde_json::Map::new());
                let mut unknown = Vec::new();
                for (key, value) in object {
                    if key == "seed" {
                        fpfh.insert(key, value);
                        continue;
                    }
                    if NETWORK_KEYS.contains(&key.as_str()) {
                        continue;
                    }
                    if key != "fpfh" && auto_template.get(&key).is_some() {
                        auto.insert(key, value);
                    } else if fpfh_template.get(&key).is_some() {
                        fpfh.insert(key, value);
                    } else {
                        unknown.push(key);
                    }
                }
                if !unknown.is_empty() {
                    return Err(BindingError::config(format!(
                        "unknown auto option(s) {unknown:?}; the options are the network's \
                         {NETWORK_KEYS:?}, the fields of AutoConfig {:?} and those of \
                         FpfhPipelineConfig {:?}",
                        auto_template
                            .as_object()
                            .map(|o| o.keys().filter(|k| *k != "fpfh").collect::<Vec<_>>()),
                        fpfh_template
                            .as_object()
                            .map(|o| o.keys().collect::<Vec<_>>())
                    )));
                }
                let mut config: AutoConfig =
                    serde_json::from_value(serde_json::Value::Object(auto))?;
                config.fpfh = serde_json::from_value(serde_json::Value::Object(fpfh))?;
                Ok(Self::Auto(Box::new(config), network))
            }
            other => Err(BindingError::config(format!(
                "unknown method {other:?}: expected 'auto', 'fpfh' or 'se3et'"
            ))),
        }
    }

    /// The same options with the random choices seeded by `seed`.
    fn with_seed(&self, seed: u64) -> Self {
        match self {
            Self::Fpfh(c) => Self::Fpfh(Box::new(FpfhPipelineConfig {
                seed,
                ..(**c).clone()
            })),
            Self::Se3et(o) => Self::Se3et(NetworkOptions { seed, ..o.clone() }),
            Self::Auto(c, o) => {
                let mut config = (**c).clone();
                config.fpfh.seed = seed;
                Self::Auto(Box::new(config), o.clone())
            }
        }
    }

    fn seed(&self) -> u64 {
        match self {
            Self::Fpfh(c) => c.seed,
            Self::Se3et(o) => o.seed,
            Self::Auto(c, _) => c.fpfh.seed,
        }
    }
}

/// [`NetworkOptions::validate`] and the shipped model's name as a `ConfigError`, before anything
/// is loaded.
fn check_weights(options: &NetworkOptions) -> anyhow::Result<()> {
    options
        .validate()
        .and_then(|()| se3et::models::shipped_model(options.model.as_deref()).map(|_| ()))
        .map_err(|error| BindingError::config(error.to_string()))
}

/// Registers with `options`; the se3et method uses `model` when given (one load for many pairs).
fn register_with(
    ref_: &PointCloud,
    src: &PointCloud,
    options: &MethodOptions,
    model: Option<&LoadedNetwork>,
) -> anyhow::Result<se3et::RegistrationResult> {
    match (options, model) {
        (MethodOptions::Fpfh(config), _) => Ok(se3et::register(
            ref_,
            src,
            &RegisterOptions {
                method: Method::Fpfh,
                fpfh: (**config).clone(),
            },
        )?),
        (MethodOptions::Se3et(o), Some(m)) => m.register(ref_, src, o),
        (MethodOptions::Se3et(o), None) => se3et::network::register_se3et(ref_, src, o),
        (MethodOptions::Auto(c, o), Some(m)) => Ok(register_auto(m, ref_, src, o, c)?.result),
        (MethodOptions::Auto(c, o), None) => {
            Ok(register_auto(&LoadedNetwork::load(o)?, ref_, src, o, c)?.result)
        }
    }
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

fn run_registration(
    py: Python<'_>,
    ref_: &Bound<'_, PyAny>,
    src: &Bound<'_, PyAny>,
    options: MethodOptions,
    model: Option<&LoadedNetwork>,
) -> PyResult<RegistrationResult> {
    let ref_cloud = cloud_from(py, ref_, "ref")?;
    let src_cloud = cloud_from(py, src, "src")?;
    let result = compute(py, || {
        register_with(&ref_cloud, &src_cloud, &options, model)
    })?;
    Ok(RegistrationResult {
        result,
        ref_points: Arc::new(ref_cloud.points),
        src_points: Arc::new(src_cloud.points),
    })
}

/// Registers `src` onto `ref`: `method` is "auto", "fpfh" or "se3et", `options_json` a JSON
/// object of the method's options.
#[pyfunction]
fn register(
    py: Python<'_>,
    ref_: &Bound<'_, PyAny>,
    src: &Bound<'_, PyAny>,
    method: &str,
    options_json: &str,
) -> PyResult<RegistrationResult> {
    let options = MethodOptions::parse(method, options_json).map_err(to_py_err)?;
    run_registration(py, ref_, src, options, None)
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
        .and_then(|(r, s)| register_with(&r, &s, &options.with_seed(seed), model));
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
    /// "auto" (with the FPFH pipeline; `options_json` its options, as `register`'s).
    #[pyo3(signature = (ref_, src, method = "se3et", options_json = "{}"))]
    fn register(
        &self,
        py: Python<'_>,
        ref_: &Bound<'_, PyAny>,
        src: &Bound<'_, PyAny>,
        method: &str,
        options_json: &str,
    ) -> PyResult<RegistrationResult> {
        let ref_cloud = cloud_from(py, ref_, "ref")?;
        let src_cloud = cloud_from(py, src, "src")?;
        let options = self.method_options(method, options_json)?;
        let result = compute(py, || {
            self.with_model(|m| register_with(&ref_cloud, &src_cloud, &options, Some(m)))
                .map_err(|e| anyhow::anyhow!("{e}"))?
        })?;
        Ok(RegistrationResult {
            result,
            ref_points: Arc::new(ref_cloud.points),
            src_points: Arc::new(src_cloud.points),
        })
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
