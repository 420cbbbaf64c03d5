//! Checkpoints: the learner's bytes and the ingest state to SQLite, the replay buffer to a file
//! in the data directory (written atomically and flushed), the transition log truncated to
//! what follows, and pruning of checkpoints and replay files retention no longer keeps.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Instant;

use super::{Clock, LearnerThread};
use crate::service::durable::{self, IngestImage};
use crate::service::error::{ServiceError, ServiceResult};
use crate::store::{CheckpointMeta, NewCheckpoint};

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
        let run_dir = durable::run_dir(self.run.id);
        let path_text = format!("{run_dir}/replay-u{updates}-e{steps}.safetensors");
        let path = durable::data_file(&self.data_dir, &path_text);
        let dir = self.data_dir.join(run_dir);
        write_durably(&dir, &path, &replay)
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
        prune_replay_files(&self.data_dir, &dir, &path, &saved.removed);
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

/// Writes `bytes` to `path` through a temporary file, flushed to disk before the rename and
/// the rename flushed after, so the checkpoint row never names a file a crash could lose.
fn write_durably(dir: &Path, path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(bytes)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)?;
    std::fs::File::open(dir)?.sync_all()
}

/// Deletes the replay files of checkpoints retention removed, and those of all but the newest
/// [`REPLAY_FILES_KEPT`] checkpoints: their rows stay (the learner, for milestones) without a
/// usable buffer file; a resume only reads the latest.
fn prune_replay_files(data_dir: &Path, dir: &Path, newest: &Path, removed: &[CheckpointMeta]) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut replays: Vec<(std::time::SystemTime, std::path::PathBuf)> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("replay-") && n.ends_with(".safetensors"))
        })
        .filter_map(|p| Some((std::fs::metadata(&p).ok()?.modified().ok()?, p)))
        .collect();
    replays.sort();
    let keep_from = replays.len().saturating_sub(REPLAY_FILES_KEPT);
    let removed: Vec<std::path::PathBuf> = removed
        .iter()
        .filter_map(|m| m.replay_path.as_deref())
        .map(|p| durable::data_file(data_dir, p))
        .collect();
    for (i, (_, p)) in replays.iter().enumerate() {
        let old = i < keep_from || removed.contains(p);
        if old && p != newest {
            if let Err(err) = std::fs::remove_file(p) {
                tracing::warn!(path = %p.display(), %err, "could not prune replay file");
            }
        }
    }
}
