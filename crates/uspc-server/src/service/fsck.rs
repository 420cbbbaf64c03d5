//! The consistency check of each run's stored state, which a restart needs whole: the latest
//! checkpoint's replay file is there and matches the CRC-32 it was written with, and the
//! transition log holds every record from the checkpoint's floor on. Start-up refuses a run
//! that fails it (`registry`, by loading it); `uspc fsck` runs it offline over every run and
//! changes nothing.

use std::fmt;
use std::path::Path;
use uspc_wal::vfs::OsFs;

use super::durable::{self, IngestImage};
use super::error::{ServiceError, ServiceResult};
use uspc_store::{CheckpointRow, RunRow, RunStatus, Store};
use uspc_wal as wal;

/// What the check found for one run.
#[derive(Debug, Clone)]
pub struct RunCheck {
    /// The run's id.
    pub id: i64,
    /// Its name.
    pub name: String,
    /// Its stored status.
    pub status: RunStatus,
    /// What checks out, a line each.
    pub whole: Vec<String>,
    /// What is missing or damaged, a line each.
    pub problems: Vec<String>,
}

impl RunCheck {
    /// Nothing missing or damaged.
    pub fn is_whole(&self) -> bool {
        self.problems.is_empty()
    }
}

impl fmt::Display for RunCheck {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let verdict = if self.is_whole() { "whole" } else { "DAMAGED" };
        let status = self.status.as_str();
        writeln!(f, "run {} {:?} ({status}): {verdict}", self.id, self.name)?;
        for p in &self.problems {
            writeln!(f, "  problem: {p}")?;
        }
        for w in &self.whole {
            writeln!(f, "  ok: {w}")?;
        }
        Ok(())
    }
}

/// Checks every stored run against the files in `data_dir`.
pub async fn check_all(store: &Store, data_dir: &Path) -> ServiceResult<Vec<RunCheck>> {
    let mut out = Vec::new();
    for row in store.list_runs().await? {
        let ckpt = store.latest_checkpoint(row.id).await?;
        let dir = data_dir.to_path_buf();
        let check = tokio::task::spawn_blocking(move || check_run(&row, ckpt.as_ref(), &dir))
            .await
            .map_err(|e| ServiceError::internal("checking a run", e))?;
        out.push(check);
    }
    Ok(out)
}

/// Checks one run's latest checkpoint and its log (blocking: reads every file).
pub fn check_run(row: &RunRow, ckpt: Option<&CheckpointRow>, data_dir: &Path) -> RunCheck {
    let mut c = RunCheck {
        id: row.id,
        name: row.name.clone(),
        status: row.status,
        whole: Vec::new(),
        problems: Vec::new(),
    };
    if let Some(why) = &row.error {
        c.whole.push(format!("recorded failure: {why}"));
    }
    let floor = match ckpt {
        Some(ckpt) => check_checkpoint(ckpt, data_dir, &mut c),
        None => {
            c.whole
                .push("no checkpoint yet: the log holds everything".into());
            Some(1)
        }
    };
    if let Some(floor) = floor {
        check_log(&durable::wal_dir(data_dir, row.id), floor, &mut c);
    }
    c
}

/// Checks the replay file; returns the log floor the checkpoint's ingest state names.
fn check_checkpoint(ckpt: &CheckpointRow, data_dir: &Path, c: &mut RunCheck) -> Option<u64> {
    let id = ckpt.meta.id;
    match ckpt.meta.replay_path.as_deref() {
        Some(stored) => match durable::read_replay_file(&OsFs, data_dir, stored, &ckpt.meta) {
            Ok(buffer) => c.whole.push(format!(
                "checkpoint {id} at {} env steps: replay file {stored} ({} transitions{})",
                ckpt.meta.env_step,
                buffer.len(),
                match ckpt.meta.replay_crc32 {
                    Some(_) => ", checksum matches",
                    None => ", no checksum kept",
                }
            )),
            Err(why) => c.problems.push(why.to_string()),
        },
        None if ckpt.ingest.is_some() => c
            .problems
            .push(format!("checkpoint {id} names no replay file")),
        None => c
            .whole
            .push(format!("checkpoint {id} keeps no replay file")),
    }
    let Some(json) = &ckpt.ingest else {
        c.whole
            .push("the checkpoint predates the transition log: nothing to replay".into());
        return None;
    };
    match IngestImage::parse(json) {
        Ok(image) => Some(image.wal_next),
        Err(e) => {
            c.problems
                .push(format!("checkpoint {id}'s ingest state is unreadable: {e}"));
            None
        }
    }
}

fn check_log(dir: &Path, floor: u64, c: &mut RunCheck) {
    match wal::verify(dir, floor) {
        Ok(log) => {
            let mut line = format!(
                "transition log: {} records to replay from LSN {floor}, {} segments",
                log.replayed, log.segments
            );
            if let Some((path, len)) = &log.torn {
                line += &format!(
                    "; {} ends in a torn last write (unacknowledged), cut at {len} bytes on \
                     the next start",
                    path.display()
                );
            }
            c.whole.push(line);
        }
        Err(e) => c.problems.push(e.to_string()),
    }
}
