//! The exception classes of the module and the mapping of Rust errors onto them.

use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use se3et::cloud::CloudError;
use se3et::data::DataError;
use se3et::model::ModelError;
use se3et::registration::RegistrationError;
use se3et::render::RenderError;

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

/// The exception class of a classical pipeline's error.
fn registration_error_kind(error: &RegistrationError) -> &'static str {
    match error {
        RegistrationError::Io { .. } => "IoError",
        RegistrationError::Parse { .. } => "FormatError",
        RegistrationError::InvalidConfig { .. } => "ConfigError",
        RegistrationError::TooFewPoints { .. }
        | RegistrationError::NonFinite { .. }
        | RegistrationError::EmptyInput { .. }
        | RegistrationError::LengthMismatch { .. } => "InvalidInputError",
        _ => "RegistrationFailed",
    }
}

pub(crate) fn classify(error: &anyhow::Error) -> &'static str {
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
            return registration_error_kind(e);
        }
        // The facade's error is transparent: its `source()` skips the error it wraps.
        if let Some(e) = cause.downcast_ref::<se3et::Error>() {
            return match e {
                se3et::Error::Registration(inner) => registration_error_kind(inner),
                se3et::Error::MethodUnavailable { .. } => "ConfigError",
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
pub(crate) fn exception(kind: &str, message: String) -> PyErr {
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

pub(crate) fn to_py_err(error: anyhow::Error) -> PyErr {
    exception(classify(&error), format!("{error:#}"))
}

/// An error of the bindings themselves (bad options), with its exception class.
#[derive(Debug)]
pub(crate) struct BindingError {
    kind: &'static str,
    message: String,
}

impl BindingError {
    pub(crate) fn invalid(message: impl Into<String>) -> PyErr {
        InvalidInputError::new_err(message.into())
    }

    pub(crate) fn config(message: impl Into<String>) -> anyhow::Error {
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
