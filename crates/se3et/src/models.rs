//! The models shipped with se3et, embedded in the binary (`models/<name>/`: `model.toml` with
//! the calibrated neighbour limits, `model.safetensors` with the official keys, and the model
//! card `MODEL_CARD.md`), so that they need no file at run time, also after `cargo install`.
//! `--model NAME` (Python: `model=`) picks one; [`DEFAULT_MODEL`] runs when none is named.

use std::path::{Path, PathBuf};

use anyhow::Context;
use se3et_model::config::Se3etConfig;

/// One shipped model.
#[derive(Debug)]
pub struct ShippedModel {
    /// Its name: the folder under `models/` and the value of `--model`.
    pub name: &'static str,
    /// One line on what it learned from and what it is for (`se3et models`).
    pub summary: &'static str,
    config_toml: &'static str,
    weights: &'static [u8],
}

/// The model that runs when none is named: the synthetic-rooms model adapted without labels to
/// real scans; on the EVAL half of the 3DMatch test set it registers more pairs than
/// `se3et-i2-synth` in every measured setting (its model card).
pub const DEFAULT_MODEL: &str = "se3et-i2-adapt3dm";

/// Every shipped model, the default first.
pub const SHIPPED_MODELS: [ShippedModel; 2] = [
    ShippedModel {
        name: "se3et-i2-adapt3dm",
        summary: "SE3ET-I2: se3et-i2-synth adapted by `se3et adapt` to the unlabeled scans of \
                  4 scenes of the 3DMatch test set (no pose used)",
        config_toml: include_str!("../../../models/se3et-i2-adapt3dm/model.toml"),
        weights: include_bytes!("../../../models/se3et-i2-adapt3dm/model.safetensors"),
    },
    ShippedModel {
        name: "se3et-i2-synth",
        summary: "SE3ET-I2 trained on synthetic rooms only (no real scan seen); good-overlap \
                  pairs, and the clean starting point of a fine-tune",
        config_toml: include_str!("../../../models/se3et-i2-synth/model.toml"),
        weights: include_bytes!("../../../models/se3et-i2-synth/model.safetensors"),
    },
];

/// The shipped model called `name` ([`DEFAULT_MODEL`] when `None`).
///
/// # Errors
/// An unknown name; the message lists the shipped ones.
pub fn shipped_model(name: Option<&str>) -> anyhow::Result<&'static ShippedModel> {
    let name = name.unwrap_or(DEFAULT_MODEL);
    SHIPPED_MODELS
        .iter()
        .find(|m| m.name == name)
        .with_context(|| {
            let names: Vec<&str> = SHIPPED_MODELS.iter().map(|m| m.name).collect();
            format!(
                "no shipped model is called {name:?}; the shipped models are: {} \
                 (`se3et models` lists them)",
                names.join(", ")
            )
        })
}

impl ShippedModel {
    /// Its config.
    ///
    /// # Errors
    /// A malformed embedded config (a test parses every one, so a tested build has none).
    pub fn config(&self) -> anyhow::Result<Se3etConfig> {
        Ok(Se3etConfig::from_toml_str(
            self.config_toml,
            &self.source("model.toml"),
        )?)
    }

    /// Its weights (safetensors bytes).
    pub fn weights(&self) -> &'static [u8] {
        self.weights
    }

    /// How its files are named in errors: `<shipped>/<name>/<file>`.
    pub fn source(&self, file: &str) -> PathBuf {
        Path::new("<shipped>").join(self.name).join(file)
    }

    /// Writes its config and weights into `dir` as `model.toml` and `model.safetensors` (the
    /// starting point of a fine-tuning or adaptation run) and returns their paths.
    ///
    /// # Errors
    /// When `dir` cannot be created or written.
    pub fn write(&self, dir: &Path) -> anyhow::Result<(PathBuf, PathBuf)> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let (config, weights) = (dir.join("model.toml"), dir.join("model.safetensors"));
        std::fs::write(&config, self.config_toml)
            .with_context(|| format!("writing {}", config.display()))?;
        std::fs::write(&weights, self.weights)
            .with_context(|| format!("writing {}", weights.display()))?;
        Ok((config, weights))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_model_is_its_folder_parses_and_has_a_card() {
        let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
        let mut on_disk: Vec<String> = std::fs::read_dir(&models)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        on_disk.sort();
        let mut shipped: Vec<String> = SHIPPED_MODELS.iter().map(|m| m.name.into()).collect();
        shipped.sort();
        assert_eq!(shipped, on_disk, "models/ and SHIPPED_MODELS disagree");
        assert_eq!(SHIPPED_MODELS[0].name, DEFAULT_MODEL);
        for model in &SHIPPED_MODELS {
            let dir = models.join(model.name);
            let config = model.config().unwrap();
            assert_eq!(
                config,
                Se3etConfig::from_file(&dir.join("model.toml")).unwrap()
            );
            assert_eq!(
                model.weights(),
                std::fs::read(dir.join("model.safetensors")).unwrap()
            );
            let card = std::fs::read_to_string(dir.join("MODEL_CARD.md")).unwrap();
            assert!(
                card.contains(model.name),
                "{}: card names another",
                model.name
            );
        }
    }

    #[test]
    fn an_unknown_name_lists_the_shipped_ones() {
        assert_eq!(shipped_model(None).unwrap().name, DEFAULT_MODEL);
        assert_eq!(
            shipped_model(Some("se3et-i2-synth")).unwrap().name,
            "se3et-i2-synth"
        );
        let message = shipped_model(Some("nope")).unwrap_err().to_string();
        for model in &SHIPPED_MODELS {
            assert!(message.contains(model.name), "{message}");
        }
    }
}
