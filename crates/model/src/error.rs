//! The error type of the model crate.

/// Everything that can go wrong building or running the network.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A configuration value is invalid.
    #[error("invalid config: {0}")]
    Config(String),
}
