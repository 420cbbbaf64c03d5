//! What makes acknowledged data survive a crash, on the service's side: the ingest state a
//! checkpoint keeps beside the learner and the replay buffer ([`IngestImage`]: open episodes,
//! each worker's last applied `seq`, the transition log position), and rebuilding a run's
//! state at start-up by replaying the log after it ([`replay`]). The log itself is
//! `uspc_wal`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use prost::Message;
use serde::{Deserialize, Serialize};
use uspc_core::{ProblemSpec, ReplayBuffer};

use super::error::{ServiceError, ServiceResult};
use super::ingest::{apply_to, validate};
use super::run::{IngestState, OpenEpisode};
use crate::proto::TransitionBatch;
use uspc_store::{CheckpointMeta, NewEpisode, Shielding};
use uspc_wal::vfs::{Fs, OsFs};
use uspc_wal::{Record, Wal, WalError};

/// Layout version of [`IngestImage`].
const IMAGE_VERSION: u32 = 1;

/// The data directory (replay files, transition logs) and the file system it is on: the real
/// one, or in tests a simulated one that crashes and loses power.
#[derive(Clone)]
pub struct DataDir {
    /// Where the files are (absolute).
    pub path: PathBuf,
    /// What they are read and written through.
    pub fs: Arc<dyn Fs>,
}

impl std::fmt::Debug for DataDir {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DataDir").field("path", &self.path).finish()
    }
}

impl DataDir {
    /// `path` on the real file system.
    pub fn os(path: PathBuf) -> DataDir {
        DataDir {
            path,
            fs: Arc::new(OsFs),
        }
    }

    /// A file a checkpoint row names.
    pub fn file(&self, stored: &str) -> PathBuf {
        data_file(&self.path, stored)
    }

    /// A run's transition log directory.
    pub fn wal_dir(&self, run_id: i64) -> PathBuf {
        wal_dir(&self.path, run_id)
    }

    /// [`read_replay_file`] from this directory.
    pub fn read_replay(
        &self,
        stored: &str,
        meta: &CheckpointMeta,
    ) -> Result<ReplayBuffer, ReplayFileError> {
        read_replay_file(&*self.fs, &self.path, stored, meta)
    }
}

/// A file a checkpoint row names: its stored path is relative to the data directory (older
/// rows hold absolute ones, which stay as they are).
pub fn data_file(data_dir: &Path, stored: &str) -> PathBuf {
    data_dir.join(stored)
}

/// Why a checkpoint's replay file cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("replay file {} of checkpoint {checkpoint}: {fault}", path.display())]
pub struct ReplayFileError {
    /// The file.
    pub path: PathBuf,
    /// The checkpoint that names it.
    pub checkpoint: i64,
    /// What is wrong with it.
    pub fault: ReplayFault,
}

/// What is wrong with a replay file.
#[derive(Debug, thiserror::Error)]
pub enum ReplayFault {
    /// It cannot be read (missing, unreadable).
    #[error("{0}")]
    Read(std::io::Error),
    /// Its bytes are not the ones written.
    #[error("its CRC-32 is {got:08x}, {want:08x} when written: the file is damaged")]
    Checksum {
        /// The CRC-32 of the bytes now.
        got: u32,
        /// The CRC-32 kept with the checkpoint.
        want: u32,
    },
    /// Its bytes do not decode as a replay buffer.
    #[error("unreadable: {0}")]
    Decode(Box<uspc_core::Error>),
}

/// The replay buffer in a checkpoint's file, checked against the CRC-32 it was written with.
pub fn read_replay_file(
    fs: &dyn Fs,
    data_dir: &Path,
    stored: &str,
    meta: &CheckpointMeta,
) -> Result<ReplayBuffer, ReplayFileError> {
    let path = data_file(data_dir, stored);
    let lost = |fault| ReplayFileError {
        path: path.clone(),
        checkpoint: meta.id,
        fault,
    };
    let bytes = fs.read(&path).map_err(|e| lost(ReplayFault::Read(e)))?;
    if let Some(want) = meta.replay_crc32 {
        let got = crc32fast::hash(&bytes);
        if got != want {
            return Err(lost(ReplayFault::Checksum { got, want }));
        }
    }
    ReplayBuffer::from_safetensors(&bytes).map_err(|e| lost(ReplayFault::Decode(Box::new(e))))
}

/// A run's transition log directory.
pub fn wal_dir(data_dir: &Path, run_id: i64) -> PathBuf {
    data_dir.join(run_dir(run_id)).join("wal")
}

/// A run's directory (its replay files and log), relative to the data directory.
pub fn run_dir(run_id: i64) -> String {
    format!("run-{run_id}")
}

/// An open episode as a checkpoint keeps it; floats as their bits, so a restored return is
/// the same number, not one a decimal round trip moved by an ulp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct OpenImage {
    worker: String,
    episode: u64,
    eval: bool,
    stream: u32,
    reward_bits: u64,
    cost_bits: Vec<u64>,
    length: u64,
    touched: u64,
    shield_steps: u64,
    shield_modified: u64,
    shield_distance_bits: u64,
}

/// The ingest state beside a checkpoint's replay buffer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IngestImage {
    version: u32,
    env_steps: u64,
    next_stream: u32,
    open: Vec<OpenImage>,
    workers: Vec<(String, u64)>,
    pending_cost_bits: Vec<Vec<u64>>,
    /// The first log record this state does not include.
    pub wal_next: u64,
    /// An on-policy run's stale transitions (its epoch's transitions are the replay file's).
    #[serde(default)]
    stale_transitions: u64,
}

fn bits(xs: &[f64]) -> Vec<u64> {
    xs.iter().map(|x| x.to_bits()).collect()
}

fn floats(xs: &[u64]) -> Vec<f64> {
    xs.iter().map(|&x| f64::from_bits(x)).collect()
}

impl IngestImage {
    /// The state of `data`, which includes every log record before `wal_next`.
    pub fn capture(data: &IngestState, wal_next: u64) -> Self {
        let open = data
            .open
            .iter()
            .map(|((w, id, eval), e)| OpenImage {
                worker: w.to_string(),
                episode: *id,
                eval: *eval,
                stream: e.stream,
                reward_bits: e.reward.to_bits(),
                cost_bits: bits(&e.costs),
                length: e.length,
                touched: e.touched,
                shield_steps: e.shield.steps,
                shield_modified: e.shield.modified,
                shield_distance_bits: e.shield.distance.to_bits(),
            })
            .collect();
        Self {
            version: IMAGE_VERSION,
            env_steps: data.env_steps,
            next_stream: data.next_stream,
            open,
            workers: data
                .workers
                .iter()
                .map(|(w, s)| (w.to_string(), *s))
                .collect(),
            pending_cost_bits: data.pending_costs.iter().map(|c| bits(c)).collect(),
            wal_next,
            stale_transitions: data.epoch.map_or(0, |e| e.stale),
        }
    }

    /// Training steps the state holds.
    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }

    /// Parses a stored image.
    pub fn parse(json: &str) -> ServiceResult<Self> {
        let image: Self = serde_json::from_str(json)
            .map_err(|e| ServiceError::internal("stored ingest state", e))?;
        if image.version != IMAGE_VERSION {
            return Err(ServiceError::Internal(format!(
                "stored ingest state has version {}, this build reads {IMAGE_VERSION}",
                image.version
            )));
        }
        Ok(image)
    }

    /// As JSON for the store.
    pub fn to_json(&self) -> ServiceResult<String> {
        serde_json::to_string(self).map_err(|e| ServiceError::internal("ingest state", e))
    }

    /// Puts this state into `data` (whose buffer is the checkpoint's).
    pub fn restore(self, data: &mut IngestState) {
        data.env_steps = self.env_steps;
        data.next_stream = self.next_stream;
        if let Some(e) = data.epoch.as_mut() {
            e.stale = self.stale_transitions;
        }
        data.pending_costs = self.pending_cost_bits.iter().map(|c| floats(c)).collect();
        data.workers = self
            .workers
            .into_iter()
            .map(|(w, s)| (Arc::from(w.as_str()), s))
            .collect();
        data.open = self
            .open
            .into_iter()
            .map(|o| {
                let key = (Arc::from(o.worker.as_str()), o.episode, o.eval);
                let ep = OpenEpisode {
                    stream: o.stream,
                    reward: f64::from_bits(o.reward_bits),
                    costs: floats(&o.cost_bits),
                    length: o.length,
                    touched: o.touched,
                    shield: Shielding {
                        steps: o.shield_steps,
                        modified: o.shield_modified,
                        distance: f64::from_bits(o.shield_distance_bits),
                    },
                };
                (key, ep)
            })
            .collect();
    }
}

/// What replaying a run's log did.
#[derive(Debug)]
pub struct Replayed {
    /// The open log, appended to from here on.
    pub wal: Wal,
    /// Episodes the replayed batches finished (the store may have them already).
    pub finished: Vec<NewEpisode>,
    /// Batches applied again.
    pub batches: u64,
}

/// Opens a run's log and applies every record from `floor` on to `data`, in log order.
pub fn replay(
    fs: Arc<dyn Fs>,
    dir: &Path,
    floor: u64,
    data: &mut IngestState,
    spec: &ProblemSpec,
) -> ServiceResult<Replayed> {
    let (mut finished, mut batches) = (Vec::new(), 0);
    let wal = Wal::open_with(fs, dir, floor, |r: Record| {
        let b = TransitionBatch::decode(r.payload.as_slice()).map_err(|e| replay_error(&r, e))?;
        let n = validate(&b, spec).map_err(|e| replay_error(&r, e))?;
        let applied = apply_to(data, spec, &b, n).map_err(|e| replay_error(&r, e))?;
        finished.extend(applied.finished);
        batches += u64::from(!applied.duplicate);
        Ok(())
    })?;
    Ok(Replayed {
        wal,
        finished,
        batches,
    })
}

/// A logged batch that no longer applies: the log and the checkpoint disagree, which the
/// service must not paper over.
fn replay_error(r: &Record, e: impl std::fmt::Display) -> WalError {
    WalError::Replay(format!("record {}: {e}", r.lsn))
}
