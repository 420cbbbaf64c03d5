//! The file-system seam under the data directory (the transition log and the replay files):
//! the handful of operations they perform, behind a trait, so a simulated file system
//! (`sim.rs`, tests) can stand in for the real one and lose, tear or fail writes the way a
//! crash, a power loss or a full disk would. [`OsFs`] makes the plain `std::fs` calls.

#[cfg(any(test, feature = "sim"))]
pub mod sim;

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// An open file the log writes to or flushes.
pub trait FsFile: Send + Sync {
    /// Writes all of `bytes` at the file's end (the log only appends).
    fn append(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Flushes the file's data to disk (`fdatasync`).
    fn sync(&self) -> io::Result<()>;
    /// Cuts (or extends) the file to `len` bytes.
    fn set_len(&self, len: u64) -> io::Result<()>;
    /// Another handle on the same file, so a flush can run without the writer's lock.
    fn try_clone(&self) -> io::Result<Box<dyn FsFile>>;
}

/// The file-system operations the log uses.
pub trait Fs: Send + Sync {
    /// Creates `path`, or truncates it to nothing, open for writing.
    fn create(&self, path: &Path) -> io::Result<Box<dyn FsFile>>;
    /// Opens an existing file for writing (to cut it).
    fn open_write(&self, path: &Path) -> io::Result<Box<dyn FsFile>>;
    /// Opens an existing file read-only (enough to flush it).
    fn open_read(&self, path: &Path) -> io::Result<Box<dyn FsFile>>;
    /// A whole file's contents.
    fn read(&self, path: &Path) -> io::Result<Vec<u8>>;
    /// A file's length.
    fn len(&self, path: &Path) -> io::Result<u64>;
    /// Flushes a directory, making the creations and removals of its entries durable.
    fn sync_dir(&self, dir: &Path) -> io::Result<()>;
    /// The paths of a directory's entries, in no particular order.
    fn list(&self, dir: &Path) -> io::Result<Vec<PathBuf>>;
    /// Removes a file.
    fn remove(&self, path: &Path) -> io::Result<()>;
    /// Renames a file, replacing any file at `to` (durable once the directory is flushed).
    fn rename(&self, from: &Path, to: &Path) -> io::Result<()>;
    /// Creates a directory and its parents.
    fn create_dir_all(&self, dir: &Path) -> io::Result<()>;
    /// Whether a path exists.
    fn exists(&self, path: &Path) -> io::Result<bool>;
}

/// The real file system.
#[derive(Debug, Clone, Copy, Default)]
pub struct OsFs;

impl FsFile for File {
    fn append(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.write_all(bytes)
    }

    fn sync(&self) -> io::Result<()> {
        self.sync_data()
    }

    fn set_len(&self, len: u64) -> io::Result<()> {
        File::set_len(self, len)
    }

    fn try_clone(&self) -> io::Result<Box<dyn FsFile>> {
        Ok(Box::new(File::try_clone(self)?))
    }
}

impl Fs for OsFs {
    fn create(&self, path: &Path) -> io::Result<Box<dyn FsFile>> {
        let file = OpenOptions::new()
            .create(true)
            .truncate(true)
            .write(true)
            .open(path)?;
        Ok(Box::new(file))
    }

    fn open_write(&self, path: &Path) -> io::Result<Box<dyn FsFile>> {
        Ok(Box::new(OpenOptions::new().write(true).open(path)?))
    }

    fn open_read(&self, path: &Path) -> io::Result<Box<dyn FsFile>> {
        Ok(Box::new(File::open(path)?))
    }

    fn read(&self, path: &Path) -> io::Result<Vec<u8>> {
        std::fs::read(path)
    }

    fn len(&self, path: &Path) -> io::Result<u64> {
        std::fs::metadata(path).map(|m| m.len())
    }

    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        File::open(dir).and_then(|d| d.sync_all())
    }

    fn list(&self, dir: &Path) -> io::Result<Vec<PathBuf>> {
        std::fs::read_dir(dir)?
            .map(|entry| entry.map(|e| e.path()))
            .collect()
    }

    fn remove(&self, path: &Path) -> io::Result<()> {
        std::fs::remove_file(path)
    }

    fn rename(&self, from: &Path, to: &Path) -> io::Result<()> {
        std::fs::rename(from, to)
    }

    fn create_dir_all(&self, dir: &Path) -> io::Result<()> {
        std::fs::create_dir_all(dir)
    }

    fn exists(&self, path: &Path) -> io::Result<bool> {
        path.try_exists()
    }
}

/// Writes `bytes` to `path` whole or not at all: through a temporary file beside it, flushed
/// before the rename, and the rename flushed after, so a name a crash leaves always holds the
/// whole file.
pub fn write_atomically(fs: &dyn Fs, path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = path
        .parent()
        .ok_or_else(|| io::Error::other(format!("{}: no directory", path.display())))?;
    fs.create_dir_all(dir)?;
    let tmp = path.with_extension("tmp");
    let mut f = fs.create(&tmp)?;
    f.append(bytes)?;
    f.sync()?;
    fs.rename(&tmp, path)?;
    fs.sync_dir(dir)
}
