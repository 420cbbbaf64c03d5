//! # uspc-wal: a run's transition log and the file-system seam under the data directory
//!
//! ## Layout
//! - `lib.rs`: [`Wal`], the segments (below); `record.rs`: one record and torn-tail rules.
//! - [`vfs`]: the [`Fs`] seam every log and replay-file operation goes through, [`OsFs`],
//!   `write_atomically`, and (tests, or the `sim` feature) `vfs::sim`, the simulated file
//!   system.
//! - `sim_tests.rs`, `tests.rs`: the log's storage simulation and unit tests.
//!
//! No async runtime, database, network or learning (checked by `tests/it/layers_are_pure.rs`).
//!
//! ## The log
//! What makes an ack durable. Every applied batch is appended here
//! (a record with a checksum, `record.rs`) and the log is flushed to disk (`fsync`) before the
//! batch is acknowledged; concurrent streams share one flush (group commit). A checkpoint
//! rolls the log to a new segment and, once it is stored, deletes the segments before it, so
//! the log holds only what the latest checkpoint lacks. On start-up the service restores the
//! checkpoint, then replays the records after it.
//!
//! Files: `DIR/{first_lsn:020}.wal`, each starting with [`record::SEGMENT_MAGIC`]. LSNs run
//! 1, 2, 3, ... without gaps: each segment's first record has the LSN in its name and each
//! segment starts where the one before it ends. Opening with a checkpoint's floor (its first
//! LSN not held) requires the log to hold every record from the floor on: a missing directory,
//! a missing segment, or a log that ends before the floor refuses to open
//! ([`WalError::Missing`]). A checkpoint rolls before it is stored, so a log at the floor
//! always has a segment starting at or before it.
//!
//! Torn tails. An append is one `write_all` of one record at the end of the newest segment,
//! so a crash can leave only its last record short (a prefix of what was written) or, on a
//! file system that kept a file's new size but not its unflushed data, zero bytes. Only that
//! is cut off on open: the bytes after the newest segment's last good record are a torn tail
//! when they are all zeros, shorter than a record header, or a header for the next LSN whose
//! declared length runs past the end of the file, with no valid later record anywhere after
//! it (that would mean the length itself is damaged). Anything else is corruption and refuses
//! to open ([`WalError::Corrupt`]): a whole record with a bad checksum is a flipped bit in a
//! record that may have been acknowledged, even when it is the last one, and dropping it and
//! what follows would lose acked data silently. The one case left ambiguous is damage to the
//! length of the very last record that makes it run past the end: it is cut as torn.
//!
//! Durability. `open` flushes every segment it read (and, creating the new segment, the
//! directory) before counting their records as synced: after a kill -9 they may have been
//! only in the page cache. Once a write or flush fails the log is failed for good: it takes
//! no more records and [`Wal::sync_through`] reports nothing as durable, not even records
//! flushed before the failure, so no caller acks on a log in an unknown state.
//!
//! File system. Every file operation goes through the [`Fs`] seam ([`vfs`]): the service
//! hands the log the one it was configured with ([`Wal::open_with`], [`verify_with`]; [`OsFs`],
//! the real one, in production and behind [`Wal::open`] and [`verify`]); the tests also run it
//! on a simulated file system that crashes, loses power, tears and fails writes
//! (`vfs/sim.rs`; `sim_tests.rs` here, `service/sim_tests.rs` for a whole run).

mod record;
pub mod vfs;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

pub use self::record::Record;
use self::record::{Read, SEGMENT_MAGIC};
pub use crate::vfs::{Fs, FsFile, OsFs};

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
    /// Records the log must hold are gone: a segment, or the whole directory, is missing.
    #[error("transition log {} lacks records {first} to {}: {why}", path.display(), upto(*last))]
    Missing {
        /// The directory or segment where they should be.
        path: PathBuf,
        /// The first missing LSN.
        first: u64,
        /// The last missing LSN; `None` when everything from `first` on is gone.
        last: Option<u64>,
        /// What is missing.
        why: &'static str,
    },
    /// An earlier write failed; nothing more is appended (the log might end mid-record).
    #[error("the transition log failed earlier and takes no more records")]
    Failed,
}

fn upto(last: Option<u64>) -> String {
    last.map_or_else(|| "the end".to_string(), |l| l.to_string())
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
    file: Box<dyn FsFile>,
    path: PathBuf,
    bytes: u64,
    next: u64,
    buf: Vec<u8>,
}

/// An open log, appended to by ingest and flushed before acks.
pub struct Wal {
    fs: Arc<dyn Fs>,
    dir: PathBuf,
    writer: Mutex<Writer>,
    /// Serialises flushes; whoever holds it flushes for everyone waiting.
    flush: Mutex<()>,
    /// Every record with an LSN up to this is on disk.
    synced: AtomicU64,
    failed: AtomicBool,
    /// The next append fails (fault injection, [`Wal::fail_next_append`]).
    fault: AtomicBool,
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

/// The segments in `dir` on the real file system (tests).
#[cfg(test)]
fn segments(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    segments_in(&OsFs, dir)
}

/// The segments in `dir`, oldest first, with their first LSNs.
fn segments_in(fs: &dyn Fs, dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    for path in fs.list(dir).map_err(io("listing", dir))? {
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

/// Flushes a segment's data to disk. Every fsync goes through here or [`sync_dir`], so tests
/// can see which files were flushed.
fn sync_file(file: &dyn FsFile, path: &Path) -> Result<()> {
    #[cfg(test)]
    tests::note_sync(path);
    file.sync().map_err(io("syncing", path))
}

fn sync_path(fs: &dyn Fs, path: &Path) -> Result<()> {
    // A read-only handle is enough for fsync on Linux.
    let file = fs.open_read(path).map_err(io("opening", path))?;
    sync_file(&*file, path)
}

fn sync_dir(fs: &dyn Fs, dir: &Path) -> Result<()> {
    #[cfg(test)]
    tests::note_sync(dir);
    fs.sync_dir(dir).map_err(io("syncing", dir))
}

/// What reading a log found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogCheck {
    /// Segment files.
    pub segments: usize,
    /// The LSN after the last whole record (the next append's).
    pub next: u64,
    /// Records at or above the floor (the ones a restart replays).
    pub replayed: u64,
    /// A torn last write: the newest segment and the length of its whole records.
    pub torn: Option<(PathBuf, usize)>,
}

/// Reads the segments `segs` of the log in `dir`, checking that they hold every record from
/// `floor` on. With `repair` (opening), a torn tail is cut off and every segment flushed:
/// replayed records count as synced from then on, and after a kill -9 they may have been only
/// in the page cache. Without it (checking), nothing is changed.
fn replay_log(
    fs: &dyn Fs,
    dir: &Path,
    segs: &[(u64, PathBuf)],
    floor: u64,
    repair: bool,
    each: &mut dyn FnMut(Record) -> Result<()>,
) -> Result<LogCheck> {
    let mut check = LogCheck {
        segments: segs.len(),
        next: 1,
        replayed: 0,
        torn: None,
    };
    let Some((first, _)) = segs.first() else {
        return match floor {
            1 => Ok(check),
            _ => Err(missing(dir, floor, None, "the log has no segments")),
        };
    };
    if *first > floor {
        let why = "the segments holding them are gone";
        return Err(missing(dir, floor, Some(first - 1), why));
    }
    let mut next = *first;
    let mut counted = |r: Record| {
        check.replayed += 1;
        each(r)
    };
    let mut torn = None;
    for (i, (start, path)) in segs.iter().enumerate() {
        check_starts_at(dir, path, *start, next)?;
        let read = replay_segment(fs, path, i + 1 == segs.len(), floor, next, &mut counted)?;
        next = read.0;
        if let Some(len) = read.1 {
            torn = Some((path.clone(), len));
            if repair {
                cut(fs, path, len)?;
            }
        }
        if repair {
            sync_path(fs, path)?;
        }
    }
    if next < floor {
        let why = "the log ends before the checkpoint's floor";
        return Err(missing(dir, next, Some(floor - 1), why));
    }
    check.next = next;
    check.torn = torn;
    Ok(check)
}

/// Checks the log in `dir` as opening it with `floor` would, changing nothing: no torn tail
/// cut, no flush, no new segment (`uspc fsck`).
pub fn verify(dir: &Path, floor: u64) -> Result<LogCheck> {
    verify_with(&OsFs, dir, floor)
}

/// [`verify`] on the file system `fs`.
pub fn verify_with(fs: &dyn Fs, dir: &Path, floor: u64) -> Result<LogCheck> {
    let floor = floor.max(1);
    if !fs.exists(dir).map_err(io("opening", dir))? {
        if floor == 1 {
            return Ok(LogCheck {
                segments: 0,
                next: 1,
                replayed: 0,
                torn: None,
            });
        }
        return Err(missing(dir, floor, None, "the log directory is gone"));
    }
    let segs = segments_in(fs, dir)?;
    replay_log(fs, dir, &segs, floor, false, &mut |_| Ok(()))
}

fn missing(path: &Path, first: u64, last: Option<u64>, why: &'static str) -> WalError {
    WalError::Missing {
        path: path.to_path_buf(),
        first,
        last,
        why,
    }
}

/// Checks that the segment named `start` begins where the log so far ends, at `next`.
fn check_starts_at(dir: &Path, path: &Path, start: u64, next: u64) -> Result<()> {
    if start > next {
        return Err(missing(dir, next, Some(start - 1), "a segment is missing"));
    }
    if start < next || start == 0 {
        return Err(WalError::Corrupt {
            path: path.to_path_buf(),
            offset: 0,
            why: "the segment's name overlaps the records before it",
        });
    }
    Ok(())
}

/// Reads one segment, whose first record must be `start`, handing records with LSN >= `floor`
/// to `each`. Returns the LSN after its last record and, for the newest segment's torn tail,
/// the length of its whole records (the caller cuts it).
fn replay_segment(
    fs: &dyn Fs,
    path: &Path,
    newest: bool,
    floor: u64,
    start: u64,
    each: &mut dyn FnMut(Record) -> Result<()>,
) -> Result<(u64, Option<usize>)> {
    let bytes = fs.read(path).map_err(io("reading", path))?;
    let corrupt = |offset, why| WalError::Corrupt {
        path: path.to_path_buf(),
        offset,
        why,
    };
    if !bytes.starts_with(SEGMENT_MAGIC) {
        if newest && record::is_unwritten_magic(&bytes) {
            // Created but never written: the crash came before its first record.
            return Ok((start, Some(0)));
        }
        return Err(corrupt(0, "not a transition log segment"));
    }
    let (mut at, mut next) = (SEGMENT_MAGIC.len(), start);
    loop {
        match record::decode(&bytes, at) {
            Read::Record(r, after) => {
                if r.lsn != next {
                    return Err(corrupt(at, out_of_sequence(next == start)));
                }
                next += 1;
                if r.lsn >= floor {
                    each(r)?;
                }
                at = after;
            }
            Read::End => return Ok((next, None)),
            Read::Bad if !newest => return Err(corrupt(at, "damaged record before the log's end")),
            Read::Bad if record::is_torn(&bytes[at..], next) => return Ok((next, Some(at))),
            Read::Bad => return Err(corrupt(at, "damaged record, not a torn last write")),
        }
    }
}

fn out_of_sequence(first: bool) -> &'static str {
    match first {
        true => "the first record's sequence number is not the segment's name",
        false => "sequence numbers are not consecutive",
    }
}

/// Truncates a torn segment to its whole records.
fn cut(fs: &dyn Fs, path: &Path, len: usize) -> Result<()> {
    tracing::warn!(path = %path.display(), len, "cutting a torn record off the transition log");
    let f = fs.open_write(path).map_err(io("opening", path))?;
    f.set_len(len as u64).map_err(io("truncating", path))?;
    sync_file(&*f, path)
}

fn new_segment(fs: &dyn Fs, dir: &Path, start: u64) -> Result<Writer> {
    let path = segment_path(dir, start);
    let mut file = fs.create(&path).map_err(io("creating", &path))?;
    file.append(SEGMENT_MAGIC).map_err(io("writing", &path))?;
    sync_file(&*file, &path)?;
    sync_dir(fs, dir)?;
    Ok(Writer {
        file,
        path,
        bytes: SEGMENT_MAGIC.len() as u64,
        next: start,
        buf: Vec::new(),
    })
}

impl Wal {
    /// Opens the log in `dir`, hands every record with LSN >= `floor` to `each` in order, and
    /// starts a new segment after them. `floor` is the first LSN the caller's checkpoint does
    /// not hold (1 without one); the directory is created only at floor 1, since past a
    /// checkpoint the log must hold the records from the floor on.
    pub fn open(dir: &Path, floor: u64, each: impl FnMut(Record) -> Result<()>) -> Result<Wal> {
        Wal::open_with(Arc::new(OsFs), dir, floor, each)
    }

    /// [`Wal::open`] on the file system `fs`.
    pub fn open_with(
        fs: Arc<dyn Fs>,
        dir: &Path,
        floor: u64,
        mut each: impl FnMut(Record) -> Result<()>,
    ) -> Result<Wal> {
        let floor = floor.max(1);
        if floor == 1 {
            fs.create_dir_all(dir).map_err(io("creating", dir))?;
            // The directories it may have made (the log's and its run's) are names in their
            // parents, durable only once those are flushed.
            for parent in dir.ancestors().skip(1).take(2) {
                if !parent.as_os_str().is_empty() {
                    sync_dir(&*fs, parent)?;
                }
            }
        } else if !fs.exists(dir).map_err(io("opening", dir))? {
            return Err(missing(dir, floor, None, "the log directory is gone"));
        }
        let segs = segments_in(&*fs, dir)?;
        let next = replay_log(&*fs, dir, &segs, floor, true, &mut each)?.next;
        // Creating it also flushes the directory, so the replayed segments' names are durable.
        let writer = new_segment(&*fs, dir, next)?;
        Ok(Wal {
            fs,
            dir: dir.to_path_buf(),
            writer: Mutex::new(writer),
            flush: Mutex::new(()),
            synced: AtomicU64::new(next - 1),
            failed: AtomicBool::new(false),
            fault: AtomicBool::new(false),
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

    /// Fault injection: the next append fails as a full disk would, through the same path
    /// (tests of what a failed log does to acks and to its run; the service never calls it).
    #[doc(hidden)]
    pub fn fail_next_append(&self) {
        self.fault.store(true, Ordering::Release);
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
        let written = match self.fault.swap(false, Ordering::AcqRel) {
            true => Err(std::io::Error::other("injected write failure")),
            false => file.append(buf),
        };
        if let Err(e) = written {
            self.failed.store(true, Ordering::Release);
            return Err(io("appending to", &w.path)(e));
        }
        w.bytes += w.buf.len() as u64;
        w.next += 1;
        Ok(lsn)
    }

    /// Returns once every record up to `lsn` is on disk; one flush serves every caller
    /// waiting at the time (group commit). Errs on a failed log whatever `lsn` is, even for
    /// records flushed before the failure: a caller whose append failed holds no LSN, and one
    /// asking for everything so far must not take a failed log's word for it.
    pub fn sync_through(&self, lsn: u64) -> Result<()> {
        self.healthy()?;
        if self.synced.load(Ordering::Acquire) >= lsn {
            return Ok(());
        }
        let _flush = relock(&self.flush);
        // The flush before ours may have failed.
        self.healthy()?;
        if self.synced.load(Ordering::Acquire) >= lsn {
            return Ok(());
        }
        let (file, path, upto) = {
            let w = relock(&self.writer);
            let file = w.file.try_clone().map_err(io("duplicating", &w.path))?;
            (file, w.path.clone(), w.next - 1)
        };
        if let Err(e) = sync_file(&*file, &path) {
            self.failed.store(true, Ordering::Release);
            return Err(e);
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

    /// Any error fails the log: the caller takes the old segment as closed, so nothing more
    /// may go into it.
    fn roll_locked(&self, w: &mut Writer) -> Result<()> {
        let rolled =
            sync_file(&*w.file, &w.path).and_then(|_| new_segment(&*self.fs, &self.dir, w.next));
        match rolled {
            Ok(new) => {
                self.synced.fetch_max(w.next - 1, Ordering::AcqRel);
                *w = new;
                Ok(())
            }
            Err(e) => {
                self.failed.store(true, Ordering::Release);
                Err(e)
            }
        }
    }

    /// Deletes the segments that hold only records before `lsn` (a stored checkpoint has
    /// them). Returns the bytes freed.
    pub fn remove_before(&self, lsn: u64) -> Result<u64> {
        let current = relock(&self.writer).path.clone();
        let segs = segments_in(&*self.fs, &self.dir)?;
        let mut freed = 0;
        for pair in segs.windows(2) {
            let ((_, path), (next_start, _)) = (&pair[0], &pair[1]);
            if *next_start > lsn || *path == current {
                break;
            }
            freed += self.fs.len(path).unwrap_or(0);
            self.fs.remove(path).map_err(io("removing", path))?;
        }
        if freed > 0 {
            sync_dir(&*self.fs, &self.dir)?;
        }
        Ok(freed)
    }
}

#[cfg(test)]
mod sim_tests;
#[cfg(test)]
mod tests;
