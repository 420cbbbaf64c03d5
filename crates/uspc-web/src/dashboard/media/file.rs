//! A video's file in the data directory: found from its row, checked against the row's size
//! and the MP4 signature before any byte is served, and read a range at a time.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use uspc_store::MediaRow;

use crate::dashboard::stored_file::{self, io_fault, FileFault};

/// An open video file that matched its row.
pub struct Checked {
    file: File,
    path: PathBuf,
    /// Its size in bytes.
    pub len: u64,
}

/// Opens the row's file under `dir` and checks its size and signature (blocking).
pub fn open(dir: Option<&Path>, row: &MediaRow) -> Result<Checked, FileFault> {
    let (mut file, path) = stored_file::open(dir, &row.media.path, row.media.bytes)?;
    let mut head = [0u8; 8];
    let signed = file.read_exact(&mut head).is_ok() && &head[4..8] == b"ftyp";
    if !signed {
        return Err(FileFault::Damaged(path, "not an MP4 file".into()));
    }
    Ok(Checked {
        file,
        path,
        len: row.media.bytes,
    })
}

impl Checked {
    /// Bytes `start..=end` (blocking); the range must be inside the file.
    pub fn read(mut self, start: u64, end: u64) -> Result<Vec<u8>, FileFault> {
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
