//! The one shape of a failed file operation.

use std::path::PathBuf;

/// A file operation that failed: the path and the OS's cause. Every error
/// enum of the workspace holds this one type (`Io(#[from] IoError)`), so a
/// path is named the same way everywhere and callers match one variant.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct IoError {
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}
