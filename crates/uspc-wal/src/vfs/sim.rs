//! A simulated file system for the transition log's tests, in the spirit of FoundationDB's
//! simulator and LazyFS: it keeps, per file, what an fsync made durable apart from what was
//! only written (the page cache), and, per directory, which creations and removals a directory
//! fsync made durable, so a test can kill the process ([`SimFs::crash`]: the page cache
//! survives) or cut the power ([`SimFs::power_loss`]: only durable state survives, and the
//! unsynced tail of a file may survive in part, torn at a random byte or as zeros), fail the
//! next write or fsync ([`SimFs::fail_next`]) and flip bits on the disk ([`SimFs::flip_bit`]).
//!
//! A running service gets [`SimFs::process`], a view that dies with the process: after a crash
//! or power loss every call on it fails, so nothing a killed process still had in flight (a
//! learner thread's checkpoint, a batch's log record) reaches the disk afterwards.
//!
//! Simplifications: directories are durable once created (nothing removes one); unsynced
//! appends reach the disk in order (a surviving tail is a prefix of what was written, or the
//! same length of zeros, never real bytes after a hole); a failed fsync leaves the data as it
//! was, neither durable nor dropped; handles opened before a crash fail afterwards.

use std::collections::{BTreeMap, BTreeSet};
use std::io;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Fs, FsFile};

/// An operation [`SimFs::fail_next`] makes fail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum SimOp {
    /// The next write to a file: a random proper prefix of its bytes is written, then it errs.
    Write,
    /// The next fsync of a file (`sync_data`).
    Sync,
    /// The next fsync of a directory.
    SyncDir,
}

/// A file's contents: what was written, and what of it an fsync made durable.
#[derive(Debug, Default)]
struct Inode {
    data: Vec<u8>,
    durable: Vec<u8>,
}

#[derive(Debug)]
struct State {
    rng: ChaCha8Rng,
    inodes: Vec<Inode>,
    /// The names as the running process sees them.
    names: BTreeMap<PathBuf, usize>,
    /// The names a power loss leaves: as of each directory's last fsync.
    durable_names: BTreeMap<PathBuf, usize>,
    dirs: BTreeSet<PathBuf>,
    /// Bumped by a crash or power loss: older handles are dead.
    epoch: u64,
    fail: BTreeSet<SimOp>,
}

impl State {
    fn take_fault(&mut self, op: SimOp) -> bool {
        self.fail.remove(&op)
    }
}

fn not_found(path: &Path) -> io::Error {
    io::Error::new(
        io::ErrorKind::NotFound,
        format!("{}: no such file", path.display()),
    )
}

fn injected(what: &str) -> io::Error {
    io::Error::other(format!("injected {what} failure"))
}

/// A seeded, deterministic in-memory file system with crash semantics.
#[derive(Debug, Clone)]
pub struct SimFs {
    state: Arc<Mutex<State>>,
    /// For a process's view: the epoch it lives in (calls fail once it has passed).
    process: Option<u64>,
}

fn lock(state: &Mutex<State>) -> MutexGuard<'_, State> {
    state.lock().unwrap_or_else(|p| p.into_inner())
}

impl SimFs {
    /// An empty file system whose random choices (torn writes) follow `seed`.
    pub fn new(seed: u64) -> SimFs {
        let state = State {
            rng: ChaCha8Rng::seed_from_u64(seed),
            inodes: Vec::new(),
            names: BTreeMap::new(),
            durable_names: BTreeMap::new(),
            dirs: BTreeSet::from([PathBuf::from("/")]),
            epoch: 0,
            fail: BTreeSet::new(),
        };
        SimFs {
            state: Arc::new(Mutex::new(state)),
            process: None,
        }
    }

    /// The file system as a process started now sees it: every call fails after the next
    /// crash or power loss, as the process would be dead.
    pub fn process(&self) -> SimFs {
        SimFs {
            state: Arc::clone(&self.state),
            process: Some(self.state().epoch),
        }
    }

    fn state(&self) -> MutexGuard<'_, State> {
        lock(&self.state)
    }

    /// The state for a file-system call: refused for a process that has died.
    fn call(&self) -> io::Result<MutexGuard<'_, State>> {
        let s = lock(&self.state);
        match self.process {
            Some(epoch) if epoch != s.epoch => Err(io::Error::other("the process has died")),
            _ => Ok(s),
        }
    }

    /// A process kill: open handles die, the page cache (everything written) survives.
    pub fn crash(&self) {
        let mut s = self.state();
        s.epoch += 1;
        s.fail.clear();
    }

    /// A power loss: open handles die, every write not made durable by an fsync is lost, but
    /// the unsynced tail appended to a file may survive in part (a random prefix, or that many
    /// zeros: a size kept without its data); creations and removals not made durable by a
    /// directory fsync are undone.
    pub fn power_loss(&self) {
        let mut s = self.state();
        let s = &mut *s;
        s.epoch += 1;
        s.fail.clear();
        s.names = s.durable_names.clone();
        for inode in &mut s.inodes {
            let mut kept = inode.durable.clone();
            let extra = inode.data.len().saturating_sub(kept.len());
            if extra > 0 && inode.data.starts_with(&kept) && s.rng.random_bool(0.5) {
                let n = s.rng.random_range(1..=extra);
                let tail = &inode.data[kept.len()..kept.len() + n];
                match s.rng.random_bool(0.2) {
                    true => kept.resize(kept.len() + n, 0),
                    false => kept.extend_from_slice(tail),
                }
            }
            inode.data = kept.clone();
            inode.durable = kept;
        }
    }

    /// Makes the next `op` fail.
    pub fn fail_next(&self, op: SimOp) {
        self.state().fail.insert(op);
    }

    /// Drops faults not yet triggered.
    pub fn clear_faults(&self) {
        self.state().fail.clear();
    }

    /// Flips bit `bit` of byte `byte` of `path` on the disk, and in the page cache (as if it
    /// were re-read): a media error. Returns whether the byte exists.
    pub fn flip_bit(&self, path: &Path, byte: usize, bit: u8) -> bool {
        let mut s = self.state();
        let Some(&ino) = s.names.get(path) else {
            return false;
        };
        let inode = &mut s.inodes[ino];
        let mut hit = false;
        for bytes in [&mut inode.durable, &mut inode.data] {
            if let Some(b) = bytes.get_mut(byte) {
                *b ^= 1 << bit;
                hit = true;
            }
        }
        hit
    }

    /// A file's durable contents (what a power loss now would keep, tears aside).
    pub fn durable(&self, path: &Path) -> Option<Vec<u8>> {
        let s = self.state();
        let ino = *s.durable_names.get(path)?;
        Some(s.inodes[ino].durable.clone())
    }

    /// The files under `dir` (at any depth) that a power loss now would keep.
    pub fn durable_files(&self, dir: &Path) -> Vec<PathBuf> {
        let s = self.state();
        let files = s.durable_names.keys().filter(|p| p.starts_with(dir));
        files.cloned().collect()
    }

    fn handle(&self, path: &Path, write: bool) -> io::Result<Box<dyn FsFile>> {
        let s = self.call()?;
        let ino = *s.names.get(path).ok_or_else(|| not_found(path))?;
        Ok(Box::new(SimFile {
            state: Arc::clone(&self.state),
            ino,
            epoch: s.epoch,
            write,
        }))
    }
}

fn parent_of(path: &Path) -> Option<&Path> {
    path.parent()
}

impl Fs for SimFs {
    fn create(&self, path: &Path) -> io::Result<Box<dyn FsFile>> {
        {
            let mut s = self.call()?;
            let parent = parent_of(path).ok_or_else(|| not_found(path))?;
            if !s.dirs.contains(parent) || s.dirs.contains(path) {
                return Err(not_found(path));
            }
            match s.names.get(path).copied() {
                // Truncation is a change to the file's data: durable only once flushed.
                Some(ino) => s.inodes[ino].data.clear(),
                None => {
                    let ino = s.inodes.len();
                    s.inodes.push(Inode::default());
                    s.names.insert(path.to_path_buf(), ino);
                }
            }
        }
        self.handle(path, true)
    }

    fn open_write(&self, path: &Path) -> io::Result<Box<dyn FsFile>> {
        self.handle(path, true)
    }

    fn open_read(&self, path: &Path) -> io::Result<Box<dyn FsFile>> {
        self.handle(path, false)
    }

    fn read(&self, path: &Path) -> io::Result<Vec<u8>> {
        let s = self.call()?;
        let ino = *s.names.get(path).ok_or_else(|| not_found(path))?;
        Ok(s.inodes[ino].data.clone())
    }

    fn len(&self, path: &Path) -> io::Result<u64> {
        let s = self.call()?;
        let ino = *s.names.get(path).ok_or_else(|| not_found(path))?;
        Ok(s.inodes[ino].data.len() as u64)
    }

    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        let mut s = self.call()?;
        let s = &mut *s;
        if !s.dirs.contains(dir) {
            return Err(not_found(dir));
        }
        if s.take_fault(SimOp::SyncDir) {
            return Err(injected("directory fsync"));
        }
        s.durable_names.retain(|p, _| parent_of(p) != Some(dir));
        for (p, ino) in &s.names {
            if parent_of(p) == Some(dir) {
                s.durable_names.insert(p.clone(), *ino);
            }
        }
        Ok(())
    }

    fn list(&self, dir: &Path) -> io::Result<Vec<PathBuf>> {
        let s = self.call()?;
        if !s.dirs.contains(dir) {
            return Err(not_found(dir));
        }
        let files = s.names.keys().filter(|p| parent_of(p) == Some(dir));
        let dirs = s.dirs.iter().filter(|p| parent_of(p) == Some(dir));
        Ok(files.chain(dirs).cloned().collect())
    }

    fn remove(&self, path: &Path) -> io::Result<()> {
        let mut s = self.call()?;
        s.names
            .remove(path)
            .map(|_| ())
            .ok_or_else(|| not_found(path))
    }

    fn rename(&self, from: &Path, to: &Path) -> io::Result<()> {
        let mut s = self.call()?;
        let ino = s.names.remove(from).ok_or_else(|| not_found(from))?;
        s.names.insert(to.to_path_buf(), ino);
        Ok(())
    }

    fn create_dir_all(&self, dir: &Path) -> io::Result<()> {
        let mut s = self.call()?;
        if s.names.contains_key(dir) {
            return Err(io::Error::new(io::ErrorKind::AlreadyExists, "a file"));
        }
        for d in dir.ancestors() {
            s.dirs.insert(d.to_path_buf());
        }
        Ok(())
    }

    fn exists(&self, path: &Path) -> io::Result<bool> {
        let s = self.call()?;
        Ok(s.names.contains_key(path) || s.dirs.contains(path))
    }
}

/// An open file of a [`SimFs`].
struct SimFile {
    state: Arc<Mutex<State>>,
    ino: usize,
    epoch: u64,
    write: bool,
}

impl SimFile {
    fn live(&self) -> io::Result<MutexGuard<'_, State>> {
        let s = lock(&self.state);
        if s.epoch != self.epoch {
            return Err(io::Error::other("a handle from before the crash"));
        }
        Ok(s)
    }

    fn writable(&self) -> io::Result<MutexGuard<'_, State>> {
        if !self.write {
            return Err(io::Error::other("bad file descriptor: opened read-only"));
        }
        self.live()
    }
}

impl FsFile for SimFile {
    fn append(&mut self, bytes: &[u8]) -> io::Result<()> {
        let mut s = self.writable()?;
        let s = &mut *s;
        if s.take_fault(SimOp::Write) {
            // A short write, as a full disk gives: never all of it (that would have succeeded).
            let n = match bytes.len() {
                0 => 0,
                len => s.rng.random_range(0..len),
            };
            s.inodes[self.ino].data.extend_from_slice(&bytes[..n]);
            return Err(injected("write"));
        }
        s.inodes[self.ino].data.extend_from_slice(bytes);
        Ok(())
    }

    fn sync(&self) -> io::Result<()> {
        let mut s = self.live()?;
        if s.take_fault(SimOp::Sync) {
            return Err(injected("fsync"));
        }
        let inode = &mut s.inodes[self.ino];
        inode.durable = inode.data.clone();
        Ok(())
    }

    fn set_len(&self, len: u64) -> io::Result<()> {
        let mut s = self.writable()?;
        let len = usize::try_from(len).map_err(io::Error::other)?;
        s.inodes[self.ino].data.resize(len, 0);
        Ok(())
    }

    fn try_clone(&self) -> io::Result<Box<dyn FsFile>> {
        let _live = self.live()?;
        Ok(Box::new(SimFile {
            state: Arc::clone(&self.state),
            ino: self.ino,
            epoch: self.epoch,
            write: self.write,
        }))
    }
}
