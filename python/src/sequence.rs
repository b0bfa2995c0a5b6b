//! `register_sequence`: many scans into one map (`se3et::registration::mapping`), each pair
//! registered as `register` does, the network loaded once.

use nalgebra::Isometry3;
use numpy::PyArray2;
use pyo3::prelude::*;
use se3et::PointCloud;
use se3et::network::LoadedNetwork;
use se3et::registration::mapping::{MapConfig, MapEdge, MapObserver, build_map, merged_map};
use se3et::registration::pose_rows::matrix_rows;

use crate::arrays::{cloud_from, points_to_array};
use crate::errors::{BindingError, to_py_err};
use crate::model::Model;
use crate::options::MethodOptions;
use crate::result::register_with;
use crate::runtime::compute;

/// Calls the Python `progress(stage, done, total)` after each pair; the first exception it
/// raises is kept and re-raised when the map is done.
struct Progress {
    callback: Option<Py<PyAny>>,
    stage: String,
    done: usize,
    total: usize,
    error: Option<PyErr>,
}

impl MapObserver for Progress {
    fn stage(&mut self, name: &str, total: usize) {
        self.stage = name.to_string();
        self.done = 0;
        self.total = total;
        self.call();
    }

    fn pair_done(&mut self, _edge: &MapEdge) {
        self.done += 1;
        self.call();
    }
}

impl Progress {
    fn call(&mut self) {
        let Some(callback) = &self.callback else {
            return;
        };
        if self.error.is_some() {
            return;
        }
        let args = (self.stage.clone(), self.done, self.total);
        if let Err(e) = Python::attach(|py| callback.call1(py, args).map(drop)) {
            self.error = Some(e);
        }
    }
}

fn pose_json(pose: &Option<Isometry3<f64>>) -> serde_json::Value {
    pose.as_ref().map_or(serde_json::Value::Null, |p| {
        serde_json::json!(matrix_rows(p))
    })
}

/// Registers `clouds` (arrays or paths, in sequence order) into one map: `method` and
/// `options_json` as `register`'s, `map_json` the fields of `MapConfig`, `progress` a callable
/// given `(stage, done, total)`, `model` a loaded `Model` for "se3et" and "auto". Returns the
/// map as JSON (poses, edges, anchor, voxel) and the merged cloud.
#[pyfunction]
#[pyo3(signature = (clouds, method, options_json, map_json, progress = None, model = None))]
pub(crate) fn register_sequence<'py>(
    py: Python<'py>,
    clouds: Vec<Bound<'py, PyAny>>,
    method: &str,
    options_json: &str,
    map_json: &str,
    progress: Option<Py<PyAny>>,
    model: Option<PyRef<'py, Model>>,
) -> PyResult<(String, Bound<'py, PyArray2<f32>>)> {
    let options = match &model {
        Some(model) => model.method_options(method, options_json)?,
        None => MethodOptions::parse(method, options_json).map_err(to_py_err)?,
    };
    let config: MapConfig = serde_json::from_str(map_json).map_err(|e| {
        to_py_err(BindingError::config(format!(
            "map options: {e}; they are the fields of MapConfig (window, loop_closures, \
             loop_min_overlap, loop_pairs_per_scan, overlap_voxels, unreliable_weight, \
             rotation_sigma_deg, translation_sigma_voxels, outlier_sigmas, map_voxels)"
        )))
    })?;
    let scans = clouds
        .iter()
        .enumerate()
        .map(|(i, c)| cloud_from(py, c, &format!("clouds[{i}]")))
        .collect::<PyResult<Vec<PointCloud>>>()?;
    let model = model.as_deref();
    let mut observer = Progress {
        callback: progress,
        stage: String::new(),
        done: 0,
        total: 0,
        error: None,
    };
    let outcome = compute(py, || {
        let loaded;
        let network = match (&options, model) {
            (MethodOptions::Fpfh(_), _) | (_, Some(_)) => None,
            (MethodOptions::Auto(_, o) | MethodOptions::Se3et(o), None) => {
                loaded = LoadedNetwork::load(o)?;
                Some(&loaded)
            }
        };
        let mut registrar = |r: usize, s: usize, a: &PointCloud, b: &PointCloud| {
            let seed = se3et::trial_seed(options.seed(), "map", r, s, 0, "method");
            let seeded = options.with_seed(seed);
            let answer = match model {
                Some(model) => model
                    .with_model(|m| register_with(a, b, &seeded, Some(m), None))
                    .map_err(|e| anyhow::anyhow!("{e}"))
                    .and_then(|r| r),
                None => register_with(a, b, &seeded, network, None),
            };
            answer.map_err(|e| format!("{e:#}"))
        };
        let map = build_map(&scans, &mut registrar, &config, &mut observer)?;
        let cloud = merged_map(
            &scans,
            &map.map_from_scan,
            config.map_voxels * map.voxel_size,
        )?;
        Ok((map, cloud))
    });
    if let Some(error) = observer.error.take() {
        return Err(error);
    }
    let (map, cloud) = outcome?;
    let edges: Vec<serde_json::Value> = map
        .edges
        .iter()
        .map(|e| {
            let (reliable, fitness, error) = match &e.result {
                Ok(r) => (Some(r.reliable), Some(r.fitness), None),
                Err(message) => (None, None, Some(message.clone())),
            };
            serde_json::json!({
                "ref": e.ref_scan,
                "src": e.src_scan,
                "kind": e.kind,
                "ref_from_src": e.result.as_ref().ok().map(|r| matrix_rows(&r.ref_from_src)),
                "reliable": reliable,
                "fitness": fitness,
                "weight": e.weight,
                "inlier": e.inlier,
                "residual_sigmas": e.residual_sigmas,
                "error": error,
            })
        })
        .collect();
    let json = serde_json::json!({
        "anchor": map.anchor,
        "voxel_size": map.voxel_size,
        "map_from_scan": map.map_from_scan.iter().map(pose_json).collect::<Vec<_>>(),
        "chained": map.chained.iter().map(pose_json).collect::<Vec<_>>(),
        "edges": edges,
    });
    Ok((json.to_string(), points_to_array(py, &cloud.points)))
}
