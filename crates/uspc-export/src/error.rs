//! The export's errors.

use std::path::PathBuf;

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// Neither an experiment nor a run has this name (or id).
    #[error("no experiment or run named {0:?}")]
    NotFound(String),
    /// Reading the store failed.
    #[error("reading the store: {0}")]
    Store(#[from] uspc_store::StoreError),
    /// Writing an event file failed.
    #[error("writing {path}: {source}")]
    Write {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
}
