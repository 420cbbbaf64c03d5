//! Checkpoints: the learner's bytes to SQLite, the replay buffer to a file in the data
//! directory (written atomically), and pruning of replay files older checkpoints no longer need.

use std::path::Path;
use std::time::Instant;

use super::{Clock, LearnerThread};
use crate::service::error::{ServiceError, ServiceResult};
use crate::store::CheckpointMeta;

/// Replay files kept per run (the latest checkpoints').
const REPLAY_FILES_KEPT: usize = 2;

impl LearnerThread {
    pub(super) fn checkpoint(&mut self, clock: &mut Clock) -> ServiceResult<CheckpointMeta> {
        let learner = self.agent.to_checkpoint()?;
        let (replay, steps) = {
            let d = self.run.lock_ingest();
            (d.buffer.to_safetensors()?, d.env_steps)
        };
        let updates = self.agent.updates();
        let dir = self.data_dir.join(format!("run-{}", self.run.id));
        let path = dir.join(format!("replay-u{updates}-e{steps}.safetensors"));
        write_atomically(&dir, &path, &replay)
            .map_err(|e| ServiceError::internal(&format!("writing {}", path.display()), e))?;
        let path_text = path.to_string_lossy().to_string();
        let store = &self.store;
        let id = self.run.id;
        let metas = self.rt.block_on(async {
            store
                .save_checkpoint(id, updates, steps, &learner, Some(&path_text))
                .await?;
            store.update_counters(id, steps, updates).await?;
            store.list_checkpoints(id).await
        })?;
        let meta = metas
            .last()
            .cloned()
            .ok_or_else(|| ServiceError::Internal("checkpoint row missing after insert".into()))?;
        prune_replay_files(&dir, &metas);
        self.run.live().last_checkpoint_ms = Some(meta.created_ms);
        clock.checkpoint_at = Instant::now();
        clock.checkpoint_updates = updates;
        clock.checkpoint_steps = steps;
        tracing::debug!(run = %self.run.plan.name, updates, steps, "checkpoint");
        Ok(meta)
    }
}

fn write_atomically(dir: &Path, path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

/// Deletes replay files of all but the newest checkpoints (the rows stay, without a usable
/// buffer file; a resume only reads the latest).
fn prune_replay_files(dir: &Path, metas: &[CheckpointMeta]) {
    let keep: Vec<&str> = metas
        .iter()
        .rev()
        .take(REPLAY_FILES_KEPT)
        .filter_map(|m| m.replay_path.as_deref())
        .collect();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        let is_replay = p
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("replay-") && n.ends_with(".safetensors"));
        if is_replay && !keep.contains(&p.to_string_lossy().as_ref()) {
            if let Err(err) = std::fs::remove_file(&p) {
                tracing::warn!(path = %p.display(), %err, "could not prune replay file");
            }
        }
    }
}
