//! A run's transition log: what makes an ack durable. Every applied batch is appended here
//! (a record with a checksum, `record.rs`) and the log is flushed to disk (`fsync`) before the
//! batch is acknowledged; concurrent streams share one flush (group commit). A checkpoint
//! rolls the log to a new segment and, once it is stored, deletes the segments before it, so
//! the log holds only what the latest checkpoint lacks. On start-up the service restores the
//! checkpoint, then replays the records after it.
//!
//! Files: `DIR/{first_lsn:020}.wal`, each starting with [`record::SEGMENT_MAGIC`]. Only the
//! newest segment may end in a torn record (the process died mid-append); it is cut off on
//! open. A bad record anywhere else is corruption and refuses to open.

mod record;

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

pub use self::record::Record;
use self::record::{Read, SEGMENT_MAGIC};

/// A segment is closed and a new one begun past this size, so no file grows without bound
/// between checkpoints.
const SEGMENT_BYTES: u64 = 64 << 20;

/// What can go wrong with the log.
#[derive(Debug, thiserror::Error)]
pub enum WalError {
    /// A file operation failed.
    #[error("{what} {}: {source}", path.display())]
    Io {
        /// What was being done.
        what: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A record before the log's end is damaged: acknowledged data cannot be trusted.
    #[error("transition log {} is corrupt at byte {offset}: {why}", path.display())]
    Corrupt {
        /// The segment.
        path: PathBuf,
        /// Where the bad record starts.
        offset: usize,
        /// What is wrong.
        why: &'static str,
    },
    /// A record no longer applies to the state it was logged after.
    #[error("replaying the transition log: {0}")]
    Replay(String),
    /// An earlier write failed; nothing more is appended (the log might end mid-record).
    #[error("the transition log failed earlier and takes no more records")]
    Failed,
}

type Result<T, E = WalError> = std::result::Result<T, E>;

fn io<'a>(what: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> WalError + 'a {
    move |source| WalError::Io {
        what,
        path: path.to_path_buf(),
        source,
    }
}

/// The segment being appended to.
struct Writer {
    file: File,
    path: PathBuf,
    bytes: u64,
    next: u64,
    buf: Vec<u8>,
}

/// An open log, appended to by ingest and flushed before acks.
pub struct Wal {
    dir: PathBuf,
    writer: Mutex<Writer>,
    /// Serialises flushes; whoever holds it flushes for everyone waiting.
    flush: Mutex<()>,
    /// Every record with an LSN up to this is on disk.
    synced: AtomicU64,
    failed: AtomicBool,
}

impl std::fmt::Debug for Wal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Wal").field("dir", &self.dir).finish()
    }
}

fn relock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn segment_path(dir: &Path, start: u64) -> PathBuf {
    dir.join(format!("{start:020}.wal"))
}

/// The segments in `dir`, oldest first, with their first LSNs.
fn segments(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io("listing", dir))? {
        let path = entry.map_err(io("listing", dir))?.path();
        let start = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".wal"))
            .and_then(|n| n.parse::<u64>().ok());
        if let Some(start) = start {
            out.push((start, path));
        }
    }
    out.sort();
    Ok(out)
}

fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io("syncing", dir))
}

/// Reads one segment's records with LSN >= `floor` into `each`; the newest segment's torn
/// tail is cut off. Returns the last LSN seen.
fn replay_segment(
    path: &Path,
    newest: bool,
    floor: u64,
    mut last: u64,
    each: &mut dyn FnMut(Record) -> Result<()>,
) -> Result<u64> {
    let bytes = std::fs::read(path).map_err(io("reading", path))?;
    let corrupt = |offset, why| WalError::Corrupt {
        path: path.to_path_buf(),
        offset,
        why,
    };
    if !bytes.starts_with(SEGMENT_MAGIC) {
        if newest && bytes.len() < SEGMENT_MAGIC.len() {
            // Created but never written: the crash came before its first record.
            return cut(path, 0).map(|_| last);
        }
        return Err(corrupt(0, "not a transition log segment"));
    }
    let mut at = SEGMENT_MAGIC.len();
    loop {
        match record::decode(&bytes, at) {
            Read::Record(r, next) => {
                if r.lsn <= last {
                    return Err(corrupt(at, "log sequence numbers go backwards"));
                }
                last = r.lsn;
                if r.lsn >= floor {
                    each(r)?;
                }
                at = next;
            }
            Read::End => return Ok(last),
            Read::Bad if newest => return cut(path, at).map(|_| last),
            Read::Bad => return Err(corrupt(at, "damaged record before the log's end")),
        }
    }
}

/// Truncates a torn segment to its whole records.
fn cut(path: &Path, len: usize) -> Result<()> {
    tracing::warn!(path = %path.display(), len, "cutting a torn record off the transition log");
    let f = OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(io("opening", path))?;
    f.set_len(len as u64).map_err(io("truncating", path))?;
    f.sync_all().map_err(io("syncing", path))
}

fn new_segment(dir: &Path, start: u64) -> Result<Writer> {
    let path = segment_path(dir, start);
    let mut file = OpenOptions::new()
        .create(true)
        .truncate(true)
        .write(true)
        .open(&path)
        .map_err(io("creating", &path))?;
    file.write_all(SEGMENT_MAGIC)
        .and_then(|_| file.sync_data())
        .map_err(io("writing", &path))?;
    sync_dir(dir)?;
    Ok(Writer {
        file,
        path,
        bytes: SEGMENT_MAGIC.len() as u64,
        next: start,
        buf: Vec::new(),
    })
}

impl Wal {
    /// Opens (creating) the log in `dir`, hands every record with LSN >= `floor` to `each` in
    /// order, and starts a new segment after them. `floor` is the first LSN the caller's
    /// checkpoint does not hold (1 without one).
    pub fn open(dir: &Path, floor: u64, mut each: impl FnMut(Record) -> Result<()>) -> Result<Wal> {
        std::fs::create_dir_all(dir).map_err(io("creating", dir))?;
        let segs = segments(dir)?;
        let mut last = 0;
        for (i, (_, path)) in segs.iter().enumerate() {
            last = replay_segment(path, i + 1 == segs.len(), floor, last, &mut each)?;
        }
        let newest_start = segs.last().map_or(0, |s| s.0);
        let next = (last + 1).max(floor).max(newest_start).max(1);
        let writer = new_segment(dir, next)?;
        Ok(Wal {
            dir: dir.to_path_buf(),
            writer: Mutex::new(writer),
            flush: Mutex::new(()),
            synced: AtomicU64::new(next - 1),
            failed: AtomicBool::new(false),
        })
    }

    /// The directory of its segments.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The LSN the next append gets.
    pub fn next_lsn(&self) -> u64 {
        relock(&self.writer).next
    }

    /// An error once a write or flush has failed: the log takes nothing more.
    pub fn healthy(&self) -> Result<()> {
        if self.failed.load(Ordering::Acquire) {
            return Err(WalError::Failed);
        }
        Ok(())
    }

    /// Writes a record (to the OS, not yet to disk) and returns its LSN. Callers append in
    /// the order they apply, under their own lock; [`Wal::sync_through`] makes it durable.
    pub fn append(&self, payload: &[u8]) -> Result<u64> {
        self.healthy()?;
        let mut w = relock(&self.writer);
        if w.bytes >= SEGMENT_BYTES {
            self.roll_locked(&mut w)?;
        }
        let lsn = w.next;
        let Writer { buf, file, .. } = &mut *w;
        buf.clear();
        record::encode(lsn, payload, buf);
        if let Err(e) = file.write_all(buf) {
            self.failed.store(true, Ordering::Release);
            return Err(io("appending to", &w.path)(e));
        }
        w.bytes += w.buf.len() as u64;
        w.next += 1;
        Ok(lsn)
    }

    /// Returns once every record up to `lsn` is on disk; one flush serves every caller
    /// waiting at the time (group commit).
    pub fn sync_through(&self, lsn: u64) -> Result<()> {
        if self.synced.load(Ordering::Acquire) >= lsn {
            return Ok(());
        }
        let _flush = relock(&self.flush);
        if self.synced.load(Ordering::Acquire) >= lsn {
            return Ok(());
        }
        self.healthy()?;
        let (file, path, upto) = {
            let w = relock(&self.writer);
            let file = w.file.try_clone().map_err(io("duplicating", &w.path))?;
            (file, w.path.clone(), w.next - 1)
        };
        if let Err(e) = file.sync_data() {
            self.failed.store(true, Ordering::Release);
            return Err(io("syncing", &path)(e));
        }
        self.synced.fetch_max(upto, Ordering::AcqRel);
        Ok(())
    }

    /// Flushes the current segment and starts a new one at the next LSN, which it returns:
    /// the first LSN a checkpoint taken now does not hold.
    pub fn roll(&self) -> Result<u64> {
        self.healthy()?;
        let mut w = relock(&self.writer);
        self.roll_locked(&mut w)?;
        Ok(w.next)
    }

    fn roll_locked(&self, w: &mut Writer) -> Result<()> {
        if let Err(e) = w.file.sync_data() {
            self.failed.store(true, Ordering::Release);
            return Err(io("syncing", &w.path)(e));
        }
        self.synced.fetch_max(w.next - 1, Ordering::AcqRel);
        *w = new_segment(&self.dir, w.next)?;
        Ok(())
    }

    /// Deletes the segments that hold only records before `lsn` (a stored checkpoint has
    /// them). Returns the bytes freed.
    pub fn remove_before(&self, lsn: u64) -> Result<u64> {
        let current = relock(&self.writer).path.clone();
        let segs = segments(&self.dir)?;
        let mut freed = 0;
        for pair in segs.windows(2) {
            let ((_, path), (next_start, _)) = (&pair[0], &pair[1]);
            if *next_start > lsn || *path == current {
                break;
            }
            freed += std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
            std::fs::remove_file(path).map_err(io("removing", path))?;
        }
        if freed > 0 {
            sync_dir(&self.dir)?;
        }
        Ok(freed)
    }
}

#[cfg(test)]
mod tests;
