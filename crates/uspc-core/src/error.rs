//! The one error type of the learning core.

use thiserror::Error;

/// Everything that can go wrong inside the learning core.
///
/// Callers at a boundary (the CLI, later the gRPC service) map these to exit codes or statuses;
/// the core itself never panics on bad input.
#[derive(Debug, Error)]
pub enum Error {
    /// A configuration value is out of its valid range or inconsistent with another.
    #[error("invalid config: {0}")]
    Config(String),
    /// A config file could not be parsed (unknown key, wrong type...).
    #[error("config file: {0}")]
    ConfigParse(#[from] toml::de::Error),
    /// Input data has the wrong length, a non-finite value, or lies outside its bounds.
    #[error("invalid input: {0}")]
    Input(String),
    /// No built-in environment or algorithm has this name.
    #[error("unknown {kind} {name:?}; known: {known}")]
    Unknown {
        /// What was looked up ("environment", "algorithm", ...).
        kind: &'static str,
        /// The name that was asked for.
        name: String,
        /// Comma-separated list of valid names.
        known: String,
    },
    /// A checkpoint or saved buffer does not match what is being restored into it.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A tensor operation failed (shape mismatch inside the core is a bug, reported not panicked).
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
    /// Reading or writing safetensors bytes failed.
    #[error("safetensors: {0}")]
    Safetensors(#[from] safetensors::SafeTensorError),
    /// Reading or writing a checkpoint's JSON header failed.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
}

/// Result alias used throughout the core.
pub type Result<T, E = Error> = std::result::Result<T, E>;
