//! Checkpoints: the learner's bytes, the replay file's path and the ingest state, saved with
//! the run's counters in one transaction; retention (the newest N plus milestones) and the
//! space it frees.

use super::rows::{self, CheckpointMeta, CheckpointRow};
use super::{now_ms, to_i64, Result, Store, StoreError, CHECKPOINT_META_COLUMNS};

/// A checkpoint to save.
#[derive(Debug, Clone, Copy)]
pub struct NewCheckpoint<'a> {
    /// Learner update step.
    pub update_step: u64,
    /// Training environment step.
    pub env_step: u64,
    /// The learner's bytes.
    pub learner: &'a [u8],
    /// The replay buffer's file, if one was written.
    pub replay_path: Option<&'a str>,
    /// The ingest state (JSON), if the service keeps one.
    pub ingest: Option<&'a str>,
}

/// Which checkpoints a run keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Retention {
    /// The newest this many (0 keeps every checkpoint).
    pub keep: usize,
    /// Also the first checkpoint at or past every multiple of this many updates (0: none).
    pub milestone_every: u64,
}

impl Retention {
    /// Keeps everything.
    pub const ALL: Retention = Retention {
        keep: 0,
        milestone_every: 0,
    };

    /// The ids of `metas` (oldest first) this policy deletes.
    pub fn pruned(&self, metas: &[CheckpointMeta]) -> Vec<i64> {
        if self.keep == 0 {
            return Vec::new();
        }
        let newest = metas.len().saturating_sub(self.keep);
        let mut out = Vec::new();
        for (i, m) in metas.iter().enumerate().take(newest) {
            let milestone = self.milestone_every > 0
                && (i == 0
                    || m.update_step / self.milestone_every
                        > metas[i - 1].update_step / self.milestone_every);
            if !milestone {
                out.push(m.id);
            }
        }
        out
    }
}

/// What saving a checkpoint did.
#[derive(Debug, Clone)]
pub struct SavedCheckpoint {
    /// The new checkpoint.
    pub meta: CheckpointMeta,
    /// The checkpoints retention deleted (their replay files are the caller's to remove).
    pub removed: Vec<CheckpointMeta>,
}

impl Store {
    /// Saves a checkpoint (the learner's safetensors bytes, and the path of the replay buffer
    /// file saved beside the database, if any), sets the run's `last_checkpoint_ms`, and
    /// returns the checkpoint's id. Keeps every checkpoint; see [`Store::save_checkpoint_kept`].
    pub async fn save_checkpoint(
        &self,
        run_id: i64,
        update_step: u64,
        env_step: u64,
        learner: &[u8],
        replay_path: Option<&str>,
    ) -> Result<i64> {
        let c = NewCheckpoint {
            update_step,
            env_step,
            learner,
            replay_path,
            ingest: None,
        };
        Ok(self
            .save_checkpoint_kept(run_id, c, Retention::ALL)
            .await?
            .meta
            .id)
    }

    /// Saves a checkpoint and raises the run's counters to its steps in one transaction,
    /// deletes the checkpoints `keep` no longer holds, and returns the space to the file.
    pub async fn save_checkpoint_kept(
        &self,
        run_id: i64,
        c: NewCheckpoint<'_>,
        keep: Retention,
    ) -> Result<SavedCheckpoint> {
        check(&c)?;
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        // Write first (see record_episodes): takes the write lock and detects an unknown run.
        let touched = sqlx::query(
            "UPDATE runs SET last_checkpoint_ms = ?, updated_ms = ?,
               env_steps = MAX(env_steps, ?), updates = MAX(updates, ?)
             WHERE id = ?",
        )
        .bind(now)
        .bind(now)
        .bind(to_i64(c.env_step, "env_step")?)
        .bind(to_i64(c.update_step, "update_step")?)
        .bind(run_id)
        .execute(&mut *tx)
        .await?;
        if touched.rows_affected() == 0 {
            return Err(StoreError::NotFound(format!("run {run_id}")));
        }
        sqlx::query(
            "INSERT INTO checkpoints
               (run_id, update_step, env_step, created_ms, learner, replay_path, bytes, ingest)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(run_id)
        .bind(to_i64(c.update_step, "update_step")?)
        .bind(to_i64(c.env_step, "env_step")?)
        .bind(now)
        .bind(c.learner)
        .bind(c.replay_path)
        .bind(to_i64(c.learner.len() as u64, "learner size")?)
        .bind(c.ingest)
        .execute(&mut *tx)
        .await?;
        let metas = list_in(&mut tx, run_id).await?;
        let doomed = keep.pruned(&metas);
        for id in &doomed {
            sqlx::query("DELETE FROM checkpoints WHERE id = ?")
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        self.flush_to_disk().await?;
        if !doomed.is_empty() {
            self.reclaim().await?;
        }
        let meta = metas
            .last()
            .cloned()
            .ok_or_else(|| StoreError::Invalid("checkpoint row missing after insert".into()))?;
        let removed = metas
            .into_iter()
            .filter(|m| doomed.contains(&m.id))
            .collect();
        Ok(SavedCheckpoint { meta, removed })
    }

    /// Makes every commit so far durable. The store runs with `synchronous = NORMAL`, where a
    /// power loss can drop the last commits; a checkpoint's row must survive one, since the
    /// transition log it replaces is deleted next. A checkpoint of SQLite's WAL syncs it first.
    async fn flush_to_disk(&self) -> Result<()> {
        sqlx::query("PRAGMA wal_checkpoint(PASSIVE)")
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Returns freed pages to the file system (the database is opened with incremental
    /// auto-vacuum, so deleted learner blobs shrink the file instead of only being reused).
    async fn reclaim(&self) -> Result<()> {
        sqlx::query("PRAGMA incremental_vacuum")
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The run's newest checkpoint with its learner bytes; `None` if it has none.
    pub async fn latest_checkpoint(&self, run_id: i64) -> Result<Option<CheckpointRow>> {
        self.ensure_run(run_id).await?;
        let row = sqlx::query(&format!(
            "SELECT {CHECKPOINT_META_COLUMNS}, learner, ingest FROM checkpoints
             WHERE run_id = ? ORDER BY id DESC LIMIT 1"
        ))
        .bind(run_id)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(rows::checkpoint_from_row).transpose()
    }

    /// The run's checkpoints, oldest first, without their learner bytes.
    pub async fn list_checkpoints(&self, run_id: i64) -> Result<Vec<CheckpointMeta>> {
        self.ensure_run(run_id).await?;
        let mut conn = self.pool.acquire().await?;
        list_in(&mut conn, run_id).await
    }
}

fn check(c: &NewCheckpoint) -> Result<()> {
    if c.learner.is_empty() {
        return Err(StoreError::Invalid("learner checkpoint is empty".into()));
    }
    if c.replay_path.is_some_and(|p| p.trim().is_empty()) {
        return Err(StoreError::Invalid("replay path is empty".into()));
    }
    Ok(())
}

async fn list_in(conn: &mut sqlx::SqliteConnection, run_id: i64) -> Result<Vec<CheckpointMeta>> {
    let rows = sqlx::query(&format!(
        "SELECT {CHECKPOINT_META_COLUMNS} FROM checkpoints WHERE run_id = ? ORDER BY id"
    ))
    .bind(run_id)
    .fetch_all(conn)
    .await?;
    rows.iter().map(rows::checkpoint_meta_from_row).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metas(steps: &[u64]) -> Vec<CheckpointMeta> {
        steps
            .iter()
            .enumerate()
            .map(|(i, &u)| CheckpointMeta {
                id: i as i64 + 1,
                run_id: 1,
                update_step: u,
                env_step: u,
                created_ms: 0,
                replay_path: None,
                bytes: 1,
            })
            .collect()
    }

    #[test]
    fn retention_keeps_the_newest_and_the_milestones() {
        let cases: [(&str, Retention, &[u64], &[i64]); 5] = [
            ("keep all", Retention::ALL, &[1, 2, 3], &[]),
            (
                "newest two",
                Retention {
                    keep: 2,
                    milestone_every: 0,
                },
                &[10, 20, 30, 40],
                &[1, 2],
            ),
            (
                "fewer than kept",
                Retention {
                    keep: 5,
                    milestone_every: 0,
                },
                &[10, 20],
                &[],
            ),
            (
                "milestones every 100 updates",
                Retention {
                    keep: 1,
                    milestone_every: 100,
                },
                &[50, 90, 120, 150, 210, 260],
                &[2, 4],
            ),
            (
                "milestones cross several multiples at once",
                Retention {
                    keep: 1,
                    milestone_every: 10,
                },
                &[5, 35, 36, 37],
                &[3],
            ),
        ];
        for (name, keep, steps, want) in cases {
            assert_eq!(keep.pruned(&metas(steps)), want, "{name}");
        }
    }
}
