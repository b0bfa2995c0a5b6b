//! The options of each method, parsed from the JSON object the Python layer builds.

use std::path::PathBuf;

use se3et::auto::AutoConfig;
use se3et::network::NetworkOptions;
use se3et::registration::refine::RefineConfig;
use se3et::{FpfhPipelineConfig, InputScale};

use crate::errors::BindingError;

/// Keys of `json` (an options object) that `template` (a serialised config) lacks, nested ones
/// as `outer.inner`: serde ignores unknown fields of a config with defaults, so a misspelt
/// `ransac={"max_iter": 10}` would be dropped silently.
fn unknown_keys(json: &serde_json::Value, template: &serde_json::Value) -> Vec<String> {
    let (serde_json::Value::Object(given), serde_json::Value::Object(known)) = (json, template)
    else {
        return Vec::new();
    };
    let mut unknown = Vec::new();
    for (key, value) in given {
        match known.get(key) {
            None => unknown.push(key.clone()),
            Some(inner) => unknown.extend(
                unknown_keys(value, inner)
                    .into_iter()
                    .map(|k| format!("{key}.{k}")),
            ),
        }
    }
    unknown
}

/// The option keys of the network (methods "se3et" and "auto").
pub(crate) const NETWORK_KEYS: [&str; 7] = [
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
pub(crate) enum MethodOptions {
    Auto(Box<AutoConfig>, NetworkOptions),
    Fpfh(Box<FpfhPipelineConfig>),
    Se3et(NetworkOptions),
}

impl MethodOptions {
    pub(crate) fn parse(method: &str, options_json: &str) -> anyhow::Result<Self> {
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
                let (auto, fpfh) = (
                    serde_json::Value::Object(auto),
                    serde_json::Value::Object(fpfh),
                );
                unknown.extend(unknown_keys(&auto, &auto_template));
                unknown.extend(unknown_keys(&fpfh, &fpfh_template));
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
                let mut config: AutoConfig = serde_json::from_value(auto)?;
                config.fpfh = serde_json::from_value(fpfh)?;
                Ok(Self::Auto(Box::new(config), network))
            }
            other => Err(BindingError::config(format!(
                "unknown method {other:?}: expected 'auto', 'fpfh' or 'se3et'"
            ))),
        }
    }

    /// The same options with the random choices seeded by `seed`.
    pub(crate) fn with_seed(&self, seed: u64) -> Self {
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

    pub(crate) fn seed(&self) -> u64 {
        match self {
            Self::Fpfh(c) => c.seed,
            Self::Se3et(o) => o.seed,
            Self::Auto(c, _) => c.fpfh.seed,
        }
    }
}

/// [`NetworkOptions::validate`] and the shipped model's name as a `ConfigError`, before anything
/// is loaded.
pub(crate) fn check_weights(options: &NetworkOptions) -> anyhow::Result<()> {
    options
        .validate()
        .and_then(|()| se3et::models::shipped_model(options.model.as_deref()).map(|_| ()))
        .map_err(|error| BindingError::config(error.to_string()))
}

/// The settings of `refine`: fields of `RefineConfig`, unknown ones a `ConfigError`.
pub(crate) fn refine_config(options_json: &str) -> anyhow::Result<RefineConfig> {
    let json: serde_json::Value = serde_json::from_str(options_json)?;
    let template = serde_json::to_value(RefineConfig::default())?;
    let unknown = unknown_keys(&json, &template);
    if !unknown.is_empty() {
        return Err(BindingError::config(format!(
            "unknown refine option(s) {unknown:?}; the options are the fields of RefineConfig: {:?}",
            template.as_object().map(|o| o.keys().collect::<Vec<_>>())
        )));
    }
    Ok(serde_json::from_value(json)?)
}

/// The options of `method` ("auto", "fpfh", "se3et" or "refine") with their defaults, as the
/// flat object `register` / `refine` take.
pub(crate) fn default_options(method: &str) -> anyhow::Result<serde_json::Value> {
    let network = || {
        // In the order of NETWORK_KEYS (the array types hold the two to the same length).
        let defaults: [serde_json::Value; NETWORK_KEYS.len()] = [
            se3et::models::DEFAULT_MODEL.into(),
            serde_json::Value::Null,
            serde_json::Value::Null,
            false.into(),
            0.into(),
            false.into(),
            "auto".into(),
        ];
        serde_json::Value::Object(
            NETWORK_KEYS
                .iter()
                .map(|k| k.to_string())
                .zip(defaults)
                .collect(),
        )
    };
    let merged = |parts: &[serde_json::Value]| {
        let mut all = serde_json::Map::new();
        for part in parts {
            if let serde_json::Value::Object(fields) = part {
                all.extend(fields.clone());
            }
        }
        serde_json::Value::Object(all)
    };
    Ok(match method {
        "fpfh" => serde_json::to_value(FpfhPipelineConfig::default())?,
        "se3et" => network(),
        "refine" => serde_json::to_value(RefineConfig::default())?,
        "auto" => {
            let mut auto = serde_json::to_value(AutoConfig::default())?;
            if let serde_json::Value::Object(fields) = &mut auto {
                fields.remove("fpfh");
            }
            let fpfh = serde_json::to_value(FpfhPipelineConfig::default())?;
            merged(&[fpfh, auto, network()])
        }
        other => {
            return Err(BindingError::config(format!(
                "unknown method {other:?}: expected 'auto', 'fpfh', 'se3et' or 'refine'"
            )));
        }
    })
}
