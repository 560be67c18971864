//! Why the library (or a predictions file) could not be read or written.
//! Its own module so that the column codecs (`columns`) and the store
//! (`store`) both use it without importing each other.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error(transparent)]
    Io(#[from] crate::IoError),
    #[error("{path}: {message}")]
    Parquet { path: PathBuf, message: String },
    #[error("{path}: the library is locked by another running ingest")]
    Locked { path: PathBuf },
    #[error("{path}: column '{column}' is missing or has the wrong type")]
    Schema { path: PathBuf, column: String },
    #[error("task name '{0}' cannot be a directory name")]
    BadTask(String),
}
