//! Checkpoints: the learner's bytes and the ingest state to SQLite, the replay buffer to a file
//! in the data directory (written atomically and flushed), the transition log truncated to
//! what follows, and pruning of checkpoints and replay files retention no longer keeps.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Instant;

use super::{Clock, LearnerThread};
use crate::service::durable::{self, DataDir, IngestImage};
use crate::service::error::{ServiceError, ServiceResult};
use uspc_store::{CheckpointMeta, NewCheckpoint};
use uspc_wal::vfs::write_atomically;

/// Replay files kept per run (the latest checkpoints').
const REPLAY_FILES_KEPT: usize = 2;

impl LearnerThread {
    /// Saves the learner, the replay buffer and the ingest state, taken at one point of the
    /// transition log, then drops the log before that point and the checkpoints retention no
    /// longer keeps.
    pub(super) fn checkpoint(&mut self, clock: &mut Clock) -> ServiceResult<CheckpointMeta> {
        let learner = self.agent.to_checkpoint()?;
        let (replay, image, (unrecorded, writing), batches) = {
            let mut d = self.run.lock_ingest();
            // Under the ingest lock no batch is between its apply and its log record; one
            // whose episodes are still on their way to the store is in `writing`.
            let wal_next = self.run.wal.roll()?;
            let image = IngestImage::capture(&d, wal_next);
            let replay = d.buffer.to_safetensors()?;
            (replay, image, d.take_for_checkpoint(), d.batches)
        };
        let steps = image.env_steps();
        let updates = self.total_updates();
        // Stored relative to the data directory, so the database and its files can move
        // together (`durable::data_file` resolves it).
        let path_text = self.new_replay_name(updates, steps)?;
        let path = self.data_dir.file(&path_text);
        // Whole or not at all, and flushed, so the checkpoint row never names a file a crash
        // could lose.
        write_atomically(&*self.data_dir.fs, &path, &replay)
            .map_err(|e| ServiceError::internal(&format!("writing {}", path.display()), e))?;
        let json = image.to_json()?;
        let saved = self.rt.block_on(async {
            let failed_before = unrecorded.len();
            let mut episodes = unrecorded;
            episodes.extend(writing);
            if !episodes.is_empty() {
                let r = self
                    .store
                    .record_episodes_at(self.run.id, &episodes, steps)
                    .await;
                if let Err(e) = r {
                    // Only those: the ones still being written are their writers' to keep.
                    episodes.truncate(failed_before);
                    self.run.lock_ingest().unrecorded.extend(episodes);
                    return Err(e);
                }
            }
            let c = NewCheckpoint {
                update_step: updates,
                env_step: steps,
                learner: &learner,
                replay_path: Some(&path_text),
                ingest: Some(&json),
                replay_crc32: Some(crc32fast::hash(&replay)),
            };
            self.store
                .save_checkpoint_kept(self.run.id, c, self.retention)
                .await
        })?;
        self.run.wal.remove_before(image.wal_next)?;
        prune_replay_files(&self.data_dir, &path, &saved.removed);
        self.run
            .updates_recorded
            .fetch_max(updates, Ordering::AcqRel);
        let meta = saved.meta;
        self.run.live().last_checkpoint_ms = Some(meta.created_ms);
        clock.checkpoint_at = Instant::now();
        clock.checkpoint_updates = updates;
        clock.checkpoint_steps = steps;
        clock.checkpoint_batches = batches;
        tracing::debug!(run = %self.run.plan.name, updates, steps, "checkpoint");
        Ok(meta)
    }
}

impl LearnerThread {
    /// A replay file name no file has: two checkpoints at the same counts (one after a restart
    /// with nothing new) get two files, so writing the second never replaces the file the
    /// first's row names before the second's row is committed.
    fn new_replay_name(&self, updates: u64, steps: u64) -> ServiceResult<String> {
        let run_dir = durable::run_dir(self.run.id);
        for k in 0..u32::MAX {
            let suffix = if k == 0 {
                String::new()
            } else {
                format!("-{k}")
            };
            let name = format!("{run_dir}/replay-u{updates}-e{steps}{suffix}.safetensors");
            let taken = (self.data_dir.fs.exists(&self.data_dir.file(&name)))
                .map_err(|e| ServiceError::internal("looking for a replay file name", e))?;
            if !taken {
                return Ok(name);
            }
        }
        Err(ServiceError::Internal("no free replay file name".into()))
    }
}

/// Deletes the replay files of checkpoints retention removed, and those of all but the newest
/// [`REPLAY_FILES_KEPT`] checkpoints: their rows stay (the learner, for milestones) without a
/// usable buffer file; a resume only reads the latest.
fn prune_replay_files(data_dir: &DataDir, newest: &Path, removed: &[CheckpointMeta]) {
    let Some(dir) = newest.parent() else {
        return;
    };
    let Ok(entries) = data_dir.fs.list(dir) else {
        return;
    };
    let mut replays: Vec<((u64, u64, u32), PathBuf)> = entries
        .into_iter()
        .filter_map(|p| Some((replay_file_order(&p)?, p)))
        .collect();
    replays.sort();
    let keep_from = replays.len().saturating_sub(REPLAY_FILES_KEPT);
    let removed: Vec<PathBuf> = removed
        .iter()
        .filter_map(|m| m.replay_path.as_deref())
        .map(|p| data_dir.file(p))
        .collect();
    for (i, (_, p)) in replays.iter().enumerate() {
        let old = i < keep_from || removed.contains(p);
        if old && p != newest {
            if let Err(err) = data_dir.fs.remove(p) {
                tracing::warn!(path = %p.display(), %err, "could not prune replay file");
            }
        }
    }
}

/// A replay file's (updates, env steps, repeat) from its name
/// `replay-u{U}-e{E}[-{K}].safetensors`: the order checkpoints wrote them in.
fn replay_file_order(path: &Path) -> Option<(u64, u64, u32)> {
    let name = path.file_name()?.to_str()?;
    let rest = name
        .strip_prefix("replay-u")?
        .strip_suffix(".safetensors")?;
    let (u, rest) = rest.split_once("-e")?;
    let (e, k) = rest.split_once('-').unwrap_or((rest, "0"));
    Some((u.parse().ok()?, e.parse().ok()?, k.parse().ok()?))
}
