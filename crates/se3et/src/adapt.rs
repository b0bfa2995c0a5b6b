//! The teacher of `se3et adapt` ([`se3et_train::adapt`]): the `auto` method with a round's
//! weights registers each candidate pair, and its answer, reliability flag, verification score
//! and overlap become the pair's pseudo-label.

use std::path::{Path, PathBuf};

use se3et_train::adapt::{PseudoLabel, Teacher};
use se3et_train::{Result as TrainResult, TrainError};

use crate::auto::{AutoConfig, register_auto};
use crate::network::{LoadedNetwork, NetworkOptions};

/// `auto` on one network.
pub struct AutoTeacher {
    network: LoadedNetwork,
    options: NetworkOptions,
    config: AutoConfig,
}

impl AutoTeacher {
    /// Loads the model `model_config` + `weights` for `auto` under `config`.
    ///
    /// # Errors
    /// A bad config or weights file.
    pub fn load(model_config: &Path, weights: &Path, config: AutoConfig) -> anyhow::Result<Self> {
        let options = NetworkOptions {
            model: None,
            config_path: Some(model_config.to_path_buf()),
            weights_path: Some(weights.to_path_buf()),
            random_init: false,
            seed: 0,
            profile: false,
            scale: crate::InputScale::Auto,
        };
        Ok(Self {
            network: LoadedNetwork::load(&options)?,
            options,
            config,
        })
    }
}

impl Teacher for AutoTeacher {
    fn label(&mut self, ref_path: &Path, src_path: &Path) -> Result<PseudoLabel, String> {
        let read =
            |path: &Path| crate::read_cloud(path).map_err(|e| format!("{}: {e}", path.display()));
        let (ref_, src) = (read(ref_path)?, read(src_path)?);
        let outcome = register_auto(
            &self.network,
            &ref_,
            &src,
            &self.options,
            &self.config,
            None,
        )
        .map_err(|e| format!("{e:#}"))?;
        let result = outcome.result;
        let chosen = result.hypotheses.iter().find(|h| h.chosen);
        Ok(PseudoLabel::new(
            &result.ref_from_src,
            result.reliable,
            chosen.map(|h| h.score.score),
            chosen.map(|h| h.score.overlap[0]),
            chosen.map_or_else(|| result.method.clone(), |h| h.source.clone()),
        ))
    }
}

/// The factory [`se3et_train::adapt::Adapter::run`] asks for a round's teacher.
pub fn auto_teacher(
    config: AutoConfig,
) -> impl FnMut(&Path, &Path) -> TrainResult<Box<dyn Teacher>> {
    move |model: &Path, weights: &Path| {
        AutoTeacher::load(model, weights, config.clone())
            .map(|t| Box::new(t) as Box<dyn Teacher>)
            .map_err(|e| TrainError::Teacher(format!("{e:#}")))
    }
}

/// The starting model of a run: `weights` (with `model_config`, or the config of the shipped
/// model `shipped` when `None`), or that shipped model ([`crate::models::DEFAULT_MODEL`] when
/// `None`); what is not a file already is written into `dir/init/`
/// ([`se3et_train::adapt::INIT_DIR`]).
///
/// # Errors
/// When the files cannot be written or resolved, an unknown model name, or a name with a config.
pub fn initial_model(
    dir: &Path,
    shipped: Option<&str>,
    model_config: Option<&Path>,
    weights: Option<&Path>,
) -> anyhow::Result<(PathBuf, PathBuf)> {
    let init = dir.join(se3et_train::adapt::INIT_DIR);
    if let (Some(name), Some(config)) = (shipped, model_config) {
        anyhow::bail!(
            "give either a shipped model (--model {name}) or a model config (--init-model {}), \
             not both",
            config.display()
        );
    }
    let model = crate::models::shipped_model(shipped)?;
    match (model_config, weights) {
        (None, None) => model.write(&init),
        (Some(config), Some(weights)) => {
            Ok((std::path::absolute(config)?, std::path::absolute(weights)?))
        }
        (None, Some(weights)) => {
            std::fs::create_dir_all(&init)?;
            let config = init.join("model.toml");
            std::fs::write(&config, model.config()?.to_toml_string()?)?;
            Ok((config, std::path::absolute(weights)?))
        }
        (Some(_), None) => anyhow::bail!("a model config needs its weights (--init-weights)"),
    }
}
