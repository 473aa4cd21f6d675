use std::path::PathBuf;

/// A config that cannot be used, with the file and dotted key at fault.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read: {source}")]
    Read {
        /// File that failed.
        path: PathBuf,
        /// Underlying I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML.
    #[error("{path}: invalid TOML: {message}")]
    Syntax {
        /// File that failed.
        path: PathBuf,
        /// Parser message.
        message: String,
    },
    /// A key is unknown, missing or has the wrong type.
    #[error("{path}: {key}: {message}")]
    Field {
        /// File holding the key.
        path: PathBuf,
        /// Dotted key path, e.g. `train.lr`.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// A `--set key=value` override is malformed.
    #[error("--set {arg}: {message}")]
    Override {
        /// The override as given.
        arg: String,
        /// What is wrong.
        message: String,
    },
}

impl ConfigError {
    pub(crate) fn field(path: impl Into<PathBuf>, key: impl Into<String>, message: impl Into<String>) -> Self {
        ConfigError::Field { path: path.into(), key: key.into(), message: message.into() }
    }
}
