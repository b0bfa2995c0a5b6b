//! `se3et._se3et`: the native module of the `se3et` Python package.
//!
//! Every computation runs with the GIL released, inside the thread pool set by
//! `set_num_threads` (rayon's global pool otherwise), and behind `catch_unwind`: a Rust error
//! becomes an `se3et.Se3etError` subclass carrying the error chain's message, and a panic the
//! base class, never an aborted interpreter. The Python layer (`python/se3et/__init__.py`)
//! turns Open3D clouds and paths into what these functions take and documents the public API.

use std::path::PathBuf;

use nalgebra::Isometry3;
use numpy::PyArray2;
use pyo3::prelude::*;
use se3et::PointCloud;
use se3et::cloud::voxel::{VoxelMode, voxel_subsample_points};
use se3et::registration::refine::refine_icp;

mod arrays;
mod errors;
mod evaluate;
mod model;
mod options;
mod result;
mod runtime;
mod sequence;

use arrays::{cloud_from, points_from_array, points_to_array, transform_from};
use errors::{
    ConfigError, FormatError, InvalidInputError, IoError, RegistrationFailed, Se3etError,
    WeightsError, to_py_err,
};
use options::MethodOptions;
use result::{RegistrationResult, register_with, result_with_clouds};
use runtime::compute;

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
    let guess = transform_from(init, "init")?;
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
    let guess = transform_from(Some(init), "init")?.unwrap_or_else(Isometry3::identity);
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
    m.add_class::<model::Model>()?;
    m.add_function(wrap_pyfunction!(register, m)?)?;
    m.add_function(wrap_pyfunction!(refine, m)?)?;
    m.add_function(wrap_pyfunction!(sequence::register_sequence, m)?)?;
    m.add_function(wrap_pyfunction!(default_options, m)?)?;
    m.add_function(wrap_pyfunction!(read_cloud, m)?)?;
    m.add_function(wrap_pyfunction!(write_cloud, m)?)?;
    m.add_function(wrap_pyfunction!(voxel_downsample, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate::read_pairs, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate::evaluate_pair, m)?)?;
    m.add_function(wrap_pyfunction!(runtime::set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(runtime::get_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(shipped_models, m)?)?;
    Ok(())
}
