//! A file a store row names under the data directory (an episode replay, an episode video):
//! found and checked against its row the same way for both, with faults logged with their paths
//! and told to the user without them.

use std::fs::File;
use std::path::{Component, Path, PathBuf};

/// Why a stored file cannot be served. The `Display` is for the log (it names paths);
/// [`FileFault::public`] is what the user is told.
#[derive(Debug, thiserror::Error)]
pub enum FileFault {
    /// No server has bound the database to a data directory.
    #[error("the store records no data directory")]
    NoDataDir,
    /// A stored path that is absolute or climbs out of the data directory.
    #[error("stored path {0:?} is not inside the data directory")]
    BadPath(String),
    /// No file there.
    #[error("{0}: no such file")]
    Missing(PathBuf),
    /// The file system refused.
    #[error("{0}: {1}")]
    Unreadable(PathBuf, std::io::Error),
    /// Not the size its row recorded (rewritten, truncated or too large).
    #[error("{path}: {found} bytes, {recorded} recorded")]
    Size {
        path: PathBuf,
        found: u64,
        recorded: u64,
    },
    /// Whole, but not what the dashboard serves (not a replay file, not an MP4).
    #[error("{0}: {1}")]
    Damaged(PathBuf, String),
}

impl FileFault {
    /// The user's message about `what` (`replay`, `video`) `id`: which fault, no path or OS
    /// error.
    pub fn public(&self, what: &str, id: i64) -> String {
        match self {
            FileFault::NoDataDir => {
                format!("The store records no data directory, so {what} files cannot be found.")
            }
            FileFault::BadPath(_) => {
                format!("The row of {what} {id} names a file outside the data directory.")
            }
            FileFault::Missing(_) => format!(
                "The file of {what} {id} is missing (removed, or the data directory was moved)."
            ),
            FileFault::Unreadable(..) => {
                format!("The file of {what} {id} could not be read. The error has been logged.")
            }
            FileFault::Size {
                found, recorded, ..
            } => format!(
                "The file of {what} {id} is damaged: {found} bytes where {recorded} were written."
            ),
            FileFault::Damaged(_, why) => {
                format!("The file of {what} {id} cannot be shown: {why}.")
            }
        }
    }
}

/// Opens `rel` under `dir` and checks it holds the `recorded` bytes its row says (blocking);
/// the open file and its path.
pub fn open(dir: Option<&Path>, rel: &str, recorded: u64) -> Result<(File, PathBuf), FileFault> {
    let dir = dir.ok_or(FileFault::NoDataDir)?;
    // The service writes relative paths; a row from elsewhere must not read other files.
    if !Path::new(rel)
        .components()
        .all(|c| matches!(c, Component::Normal(_)))
    {
        return Err(FileFault::BadPath(rel.to_string()));
    }
    let path = dir.join(rel);
    let file = File::open(&path).map_err(|e| io_fault(&path, e))?;
    let found = file.metadata().map_err(|e| io_fault(&path, e))?.len();
    if found != recorded {
        return Err(FileFault::Size {
            path,
            found,
            recorded,
        });
    }
    Ok((file, path))
}

/// A read's failure at `path`: missing, or unreadable.
pub fn io_fault(path: &Path, e: std::io::Error) -> FileFault {
    match e.kind() {
        std::io::ErrorKind::NotFound => FileFault::Missing(path.to_path_buf()),
        _ => FileFault::Unreadable(path.to_path_buf(), e),
    }
}
