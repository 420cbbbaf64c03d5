//! A video's file in the data directory: found from its row, checked against the row's size
//! and the MP4 signature before any byte is served, and read a range at a time.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Component, Path, PathBuf};

use uspc_store::MediaRow;

/// Why a video's file cannot be served. The `Display` is for the log (it names paths);
/// [`MediaFault::public`] is what the user is told.
#[derive(Debug, thiserror::Error)]
pub enum MediaFault {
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
    /// Not the size its row recorded (rewritten or truncated).
    #[error("{path}: {found} bytes, {recorded} recorded")]
    Size {
        path: PathBuf,
        found: u64,
        recorded: u64,
    },
    /// Does not begin like an MP4.
    #[error("{0}: not an MP4 file")]
    NotMp4(PathBuf),
}

impl MediaFault {
    /// The user's message: which fault, no path or OS error.
    pub fn public(&self, id: i64) -> String {
        match self {
            MediaFault::NoDataDir => {
                "The store records no data directory, so video files cannot be found.".into()
            }
            MediaFault::BadPath(_) => {
                format!("Video {id} names a file outside the data directory.")
            }
            MediaFault::Missing(_) => format!(
                "The file of video {id} is missing (removed, or the data directory was moved)."
            ),
            MediaFault::Unreadable(..) => {
                format!("The file of video {id} could not be read. The error has been logged.")
            }
            MediaFault::Size {
                found, recorded, ..
            } => format!(
                "The file of video {id} is damaged: {found} bytes where {recorded} were written."
            ),
            MediaFault::NotMp4(_) => format!("The file of video {id} is damaged: not an MP4 file."),
        }
    }
}

/// An open video file that matched its row.
pub struct Checked {
    file: File,
    path: PathBuf,
    /// Its size in bytes.
    pub len: u64,
}

/// Opens the row's file under `dir` and checks its size and signature (blocking).
pub fn open(dir: Option<&Path>, row: &MediaRow) -> Result<Checked, MediaFault> {
    let dir = dir.ok_or(MediaFault::NoDataDir)?;
    let rel = Path::new(&row.media.path);
    // The service writes relative paths; a row from elsewhere must not read other files.
    if !rel.components().all(|c| matches!(c, Component::Normal(_))) {
        return Err(MediaFault::BadPath(row.media.path.clone()));
    }
    let path = dir.join(rel);
    let mut file = File::open(&path).map_err(|e| io_fault(&path, e))?;
    let found = file.metadata().map_err(|e| io_fault(&path, e))?.len();
    let recorded = row.media.bytes;
    if found != recorded {
        return Err(MediaFault::Size {
            path,
            found,
            recorded,
        });
    }
    let mut head = [0u8; 8];
    let signed = file.read_exact(&mut head).is_ok() && &head[4..8] == b"ftyp";
    if !signed {
        return Err(MediaFault::NotMp4(path));
    }
    Ok(Checked {
        file,
        path,
        len: found,
    })
}

fn io_fault(path: &Path, e: std::io::Error) -> MediaFault {
    match e.kind() {
        std::io::ErrorKind::NotFound => MediaFault::Missing(path.to_path_buf()),
        _ => MediaFault::Unreadable(path.to_path_buf(), e),
    }
}

impl Checked {
    /// Bytes `start..=end` (blocking); the range must be inside the file.
    pub fn read(mut self, start: u64, end: u64) -> Result<Vec<u8>, MediaFault> {
        let n = end.saturating_sub(start).saturating_add(1);
        let mut buf = vec![0u8; usize::try_from(n).unwrap_or(0)];
        let path = self.path.clone();
        self.file
            .seek(SeekFrom::Start(start))
            .and_then(|_| self.file.read_exact(&mut buf))
            .map_err(|e| io_fault(&path, e))?;
        Ok(buf)
    }
}
