//! `se3et.Model`: the network loaded once for many registrations.

use std::path::PathBuf;
use std::sync::Mutex;

use pyo3::prelude::*;
use se3et::InputScale;
use se3et::network::{LoadedNetwork, NetworkOptions};

use crate::arrays::{cloud_from, points_to_array, rows_to_array, transform_from};
use crate::errors::{ConfigError, InvalidInputError, Se3etError, to_py_err};
use crate::evaluate::{PairSpec, evaluate_one};
use crate::options::{MethodOptions, check_weights};
use crate::result::{RegistrationResult, register_with, result_with_clouds};
use crate::runtime::compute;

/// The SE3ET network, loaded once for many registrations.
#[pyclass(frozen, module = "se3et")]
pub(crate) struct Model {
    loaded: Mutex<LoadedNetwork>,
    options: NetworkOptions,
}

impl Model {
    /// The options of a registration with this model: its own network options, and for
    /// "auto" the rest parsed from `options_json` (network keys there are ignored: the model
    /// is this one).
    pub(crate) fn method_options(
        &self,
        method: &str,
        options_json: &str,
    ) -> PyResult<MethodOptions> {
        match MethodOptions::parse(method, options_json).map_err(to_py_err)? {
            MethodOptions::Auto(config, _) => Ok(MethodOptions::Auto(config, self.options.clone())),
            MethodOptions::Se3et(_) => Ok(MethodOptions::Se3et(self.options.clone())),
            MethodOptions::Fpfh(_) => Err(ConfigError::new_err(
                "a Model registers with method 'se3et' or 'auto'; use se3et.register(..., method='fpfh') for FPFH alone",
            )),
        }
    }

    pub(crate) fn with_model<T>(&self, f: impl FnOnce(&LoadedNetwork) -> T) -> PyResult<T> {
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
        let guess = transform_from(init, "init")?;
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
        let dict = pyo3::types::PyDict::new(py);
        dict.set_item("points_f", points_to_array(py, &features.points_f))?;
        dict.set_item(
            "feats_f",
            rows_to_array(py, features.feats_f, features.dim_f),
        )?;
        dict.set_item("points_c", points_to_array(py, &features.points_c))?;
        dict.set_item(
            "feats_c",
            rows_to_array(py, features.feats_c, features.dim_c),
        )?;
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
