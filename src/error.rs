//! One error type for the whole crate.
//!
//! Every variant names the file (and, where there is one, the tensor) it is
//! about, and expected vs found, because the CLI prints these messages as they
//! are and a user has nothing else to go on.

use std::path::PathBuf;

/// Crate-wide result.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong between a file on disk and a model output.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A JSON file is not valid JSON, or lacks/mistypes a field.
    #[error("{path}: invalid JSON: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What serde said.
        source: serde_json::Error,
    },
    /// A config field has a value this implementation cannot honour.
    #[error("{path}: config field `{field}`: {message}")]
    Config {
        /// The config file.
        path: PathBuf,
        /// The offending field.
        field: String,
        /// Expected vs found.
        message: String,
    },
    /// A safetensors file is not valid (truncated, bad header, ...).
    #[error("{path}: not a valid safetensors file: {message}")]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        message: String,
    },
    /// A tensor the model needs is not in the file.
    #[error("{path}: missing tensor `{key}` (expected shape {expected:?})")]
    MissingTensor {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        key: String,
        /// The shape it should have.
        expected: Vec<usize>,
    },
    /// The file holds tensors the model does not know about.
    #[error("{path}: {} unexpected tensor(s) not used by the model: {}", keys.len(), list(keys))]
    UnexpectedTensors {
        /// The file.
        path: PathBuf,
        /// Their names.
        keys: Vec<String>,
    },
    /// A tensor has the wrong shape.
    #[error("{path}: tensor `{key}` has shape {found:?}, expected {expected}")]
    Shape {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        key: String,
        /// What it should be, in words (e.g. `[B, 3, H, W]` or `[1024, 3, 14, 14]`).
        expected: String,
        /// What it is.
        found: Vec<usize>,
    },
    /// A tensor has a dtype the consumer cannot take.
    #[error("{path}: tensor `{key}` has dtype {found}, expected {expected}")]
    DType {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        key: String,
        /// Accepted dtypes, in words.
        expected: String,
        /// What it is.
        found: String,
    },
    /// A tensor holds values the consumer cannot take (e.g. a token id out of range).
    #[error("{path}: tensor `{key}`: {message}")]
    Value {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        key: String,
        /// Expected vs found.
        message: String,
    },
    /// Bad input that is not a file (an image, a prompt, a CLI value).
    #[error("{0}")]
    Input(String),
    /// The compute backend failed (e.g. no GPU adapter).
    #[error("backend: {0}")]
    Backend(String),
}

fn list(keys: &[String]) -> String {
    const SHOWN: usize = 8;
    let mut s = keys.iter().take(SHOWN).map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", ");
    if keys.len() > SHOWN {
        s.push_str(&format!(", ... ({} more)", keys.len() - SHOWN));
    }
    s
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }

    /// A config field with an unusable value.
    pub fn config(path: impl Into<PathBuf>, field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Config { path: path.into(), field: field.into(), message: message.into() }
    }
}
