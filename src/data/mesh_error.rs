//! The error of every mesh and models reader: the file and what is wrong with it.

use std::path::{Path, PathBuf};

use thiserror::Error;

#[derive(Debug, Error)]
pub enum MeshError {
    #[error("{path}: {err}")]
    Io {
        path: PathBuf,
        /// In the message, not a `source`, so that a printed error chain says it once.
        err: std::io::Error,
    },
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
}

impl MeshError {
    pub fn invalid(path: &Path, msg: impl Into<String>) -> Self {
        MeshError::Invalid {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
}
