//! The video file: received into a temporary file in the run's `media/run-<id>/` directory of
//! the data directory, then renamed to `<round>-<episode>-<worker hash>.mp4` once whole, all
//! through the data directory's `Fs` and on the blocking pool.
//!
//! A temporary name carries this process's start token, so a later upload to the run removes
//! what a crashed process left without touching uploads in flight.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{SystemTime, UNIX_EPOCH};

use uspc_wal::vfs::{Fs, FsFile};

use crate::service::durable::DataDir;
use crate::service::error::{ServiceError, ServiceResult};

/// Suffix of temporary files.
pub const TEMP_SUFFIX: &str = ".part";

/// The run's directory, relative to the data directory.
pub fn run_dir(run_id: i64) -> String {
    format!("media/run-{run_id}")
}

/// The stored file's path relative to the data directory. The worker id is free text, so it
/// enters the name as a hash; the same key always names the same file.
pub fn relative_path(run_id: i64, round_env_step: u64, episode: u64, worker_id: &str) -> String {
    let w = fnv1a(worker_id.as_bytes());
    format!(
        "{}/{round_env_step}-{episode}-{w:016x}.mp4",
        run_dir(run_id)
    )
}

/// FNV-1a, 64-bit: stable across builds, unlike `DefaultHasher`.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// This process's token in temporary names (its start time).
fn boot_token() -> &'static str {
    static TOKEN: OnceLock<String> = OnceLock::new();
    TOKEN.get_or_init(|| {
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        format!("{nanos:x}-{}", std::process::id())
    })
}

fn io_error(what: &str, err: impl std::fmt::Display) -> ServiceError {
    ServiceError::internal(what, err)
}

/// Runs `f` on the blocking pool.
async fn blocking<T: Send + 'static>(
    what: &'static str,
    f: impl FnOnce() -> std::io::Result<T> + Send + 'static,
) -> ServiceResult<T> {
    match tokio::task::spawn_blocking(f).await {
        Ok(r) => r.map_err(|e| io_error(what, e)),
        Err(e) => Err(io_error(what, e)),
    }
}

/// An upload being received. Dropped without [`TempFile::commit`] or [`TempFile::discard`]
/// (the handler's future dropped when its client goes away), it removes its file.
pub struct TempFile {
    fs: Arc<dyn Fs>,
    path: PathBuf,
    file: Option<Box<dyn FsFile>>,
    written: u64,
}

impl TempFile {
    /// Creates a temporary file in the run's directory, after removing the ones a crashed
    /// process left there.
    pub async fn create(dir: &DataDir, run_id: i64) -> ServiceResult<TempFile> {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        let seq = NEXT.fetch_add(1, Ordering::Relaxed);
        let run_dir = dir.file(&run_dir(run_id));
        let path = run_dir.join(format!(".upload-{}-{seq}{TEMP_SUFFIX}", boot_token()));
        let (fs, p) = (dir.fs.clone(), path.clone());
        let root = dir.path.clone();
        let file = blocking("creating a video file", move || {
            ensure_dir(&*fs, &root, &run_dir)?;
            remove_stale(&*fs, &run_dir);
            fs.create(&p)
        })
        .await?;
        Ok(TempFile {
            fs: dir.fs.clone(),
            path,
            file: Some(file),
            written: 0,
        })
    }

    /// Bytes appended so far.
    pub fn written(&self) -> u64 {
        self.written
    }

    /// Appends `bytes` on the blocking pool.
    pub async fn append(&mut self, bytes: Vec<u8>) -> ServiceResult<()> {
        let Some(mut file) = self.file.take() else {
            return Err(ServiceError::Internal(
                "a video file used after closing".into(),
            ));
        };
        let n = bytes.len() as u64;
        let file = blocking("writing a video file", move || {
            file.append(&bytes)?;
            Ok(file)
        })
        .await?;
        self.file = Some(file);
        self.written += n;
        Ok(())
    }

    /// Flushes the file and renames it to `to` (flushing its directory): whole or absent.
    pub async fn commit(mut self, to: PathBuf) -> ServiceResult<()> {
        let file = self.file.take();
        let (fs, from) = (self.fs.clone(), self.path.clone());
        let done = blocking("storing a video file", move || {
            if let Some(f) = file {
                f.sync()?;
            }
            fs.rename(&from, &to)?;
            match to.parent() {
                Some(d) => fs.sync_dir(d),
                None => Ok(()),
            }
        })
        .await;
        if done.is_ok() {
            // Renamed: nothing left for `Drop` to remove.
            self.path = PathBuf::new();
        }
        done
    }

    /// Removes the file, waiting for it to be gone.
    pub async fn discard(mut self) {
        let (fs, path) = (self.fs.clone(), std::mem::take(&mut self.path));
        self.file = None;
        let _ = blocking("removing a video file", move || {
            remove_quietly(&*fs, &path);
            Ok(())
        })
        .await;
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if self.path.as_os_str().is_empty() {
            return;
        }
        self.file = None;
        let (fs, path) = (self.fs.clone(), std::mem::take(&mut self.path));
        // Off the async worker where a runtime is there (always, in the server).
        match tokio::runtime::Handle::try_current() {
            Ok(rt) => {
                rt.spawn_blocking(move || remove_quietly(&*fs, &path));
            }
            Err(_) => remove_quietly(&*fs, &path),
        }
    }
}

fn remove_quietly(fs: &dyn Fs, path: &Path) {
    match fs.remove(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(err) => tracing::warn!(path = %path.display(), %err, "could not remove a video file"),
    }
}

/// Creates `dir` (under `root`) if missing and flushes the parents whose entries changed.
fn ensure_dir(fs: &dyn Fs, root: &Path, dir: &Path) -> std::io::Result<()> {
    if fs.exists(dir)? {
        return Ok(());
    }
    fs.create_dir_all(dir)?;
    let mut d = dir;
    while let Some(parent) = d.parent() {
        fs.sync_dir(parent)?;
        if parent == root || !parent.starts_with(root) {
            break;
        }
        d = parent;
    }
    Ok(())
}

/// Removes the temporary files of other processes (crashed ones) in `run_dir`.
fn remove_stale(fs: &dyn Fs, run_dir: &Path) {
    let Ok(entries) = fs.list(run_dir) else {
        return;
    };
    let ours = format!(".upload-{}-", boot_token());
    for p in entries {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        if name.ends_with(TEMP_SUFFIX) && !name.starts_with(&ours) {
            remove_quietly(fs, &p);
        }
    }
}

/// Removes the files of pruned (or unrecorded) videos on the blocking pool; failures are
/// logged: without their rows the files are only space.
pub async fn remove(dir: &DataDir, rels: Vec<String>) {
    if rels.is_empty() {
        return;
    }
    let (fs, paths): (_, Vec<PathBuf>) =
        (dir.fs.clone(), rels.iter().map(|r| dir.file(r)).collect());
    let removed = blocking("removing video files", move || {
        for p in &paths {
            remove_quietly(&*fs, p);
        }
        if let Some(d) = paths.first().and_then(|p| p.parent()) {
            fs.sync_dir(d)?;
        }
        Ok(())
    })
    .await;
    if let Err(err) = removed {
        tracing::warn!(%err, "could not flush a video directory");
    }
}
