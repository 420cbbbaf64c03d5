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
    /// CRC-32 of the replay file's bytes.
    pub replay_crc32: Option<u32>,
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
            replay_crc32: None,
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
        let mut conn = self.pool.acquire().await?;
        // The transition log this checkpoint replaces is deleted next, so its commit must
        // survive a power loss: FULL syncs SQLite's WAL at commit (NORMAL, the store's
        // setting, leaves the last commits to the next WAL checkpoint).
        sqlx::query("PRAGMA synchronous = FULL")
            .execute(&mut *conn)
            .await?;
        let saved = self
            .save_checkpoint_in(&mut conn, run_id, c, keep, now)
            .await;
        // Back to the pool's setting, also after a failure (FULL left on is only slower).
        sqlx::query("PRAGMA synchronous = NORMAL")
            .execute(&mut *conn)
            .await?;
        let (meta, doomed, metas) = saved?;
        if !doomed.is_empty() {
            self.reclaim().await?;
        }
        let removed = metas
            .into_iter()
            .filter(|m| doomed.contains(&m.id))
            .collect();
        Ok(SavedCheckpoint { meta, removed })
    }

    /// The checkpoint's transaction, on a connection set to commit durably.
    async fn save_checkpoint_in(
        &self,
        conn: &mut sqlx::SqliteConnection,
        run_id: i64,
        c: NewCheckpoint<'_>,
        keep: Retention,
        now: i64,
    ) -> Result<(CheckpointMeta, Vec<i64>, Vec<CheckpointMeta>)> {
        use sqlx::Connection;
        let mut tx = conn.begin().await?;
        #[cfg(test)]
        tests::note_sync_level(&mut tx).await;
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
               (run_id, update_step, env_step, created_ms, learner, replay_path, bytes, ingest,
                replay_crc32)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(run_id)
        .bind(to_i64(c.update_step, "update_step")?)
        .bind(to_i64(c.env_step, "env_step")?)
        .bind(now)
        .bind(c.learner)
        .bind(c.replay_path)
        .bind(to_i64(c.learner.len() as u64, "learner size")?)
        .bind(c.ingest)
        .bind(c.replay_crc32.map(i64::from))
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
        let meta = metas
            .last()
            .cloned()
            .ok_or_else(|| StoreError::Invalid("checkpoint row missing after insert".into()))?;
        Ok((meta, doomed, metas))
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
    use std::sync::atomic::{AtomicI64, Ordering};

    use super::*;

    /// `PRAGMA synchronous` inside the last checkpoint transaction (2 is FULL).
    static SYNC_LEVEL: AtomicI64 = AtomicI64::new(-1);

    pub(super) async fn note_sync_level(conn: &mut sqlx::SqliteConnection) {
        let level: i64 = sqlx::query_scalar("PRAGMA synchronous")
            .fetch_one(conn)
            .await
            .unwrap_or(-1);
        SYNC_LEVEL.store(level, Ordering::SeqCst);
    }

    #[tokio::test]
    async fn a_checkpoint_commits_with_synchronous_full_and_leaves_the_pool_at_normal() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path().join("s.db")).await.unwrap();
        let row = crate::NewRun {
            name: "r".into(),
            algorithm: "td3".into(),
            env_spec: serde_json::json!({}),
            config: serde_json::json!({}),
            seed: 0,
        };
        let run = store.create_run(row).await.unwrap().id;
        // A reader holding a snapshot: what made the old WAL checkpoint skip its sync.
        let mut reader = store.pool().begin().await.unwrap();
        let _: i64 = sqlx::query_scalar("SELECT count(*) FROM runs")
            .fetch_one(&mut *reader)
            .await
            .unwrap();
        let c = NewCheckpoint {
            update_step: 1,
            env_step: 1,
            learner: b"x",
            replay_path: None,
            ingest: None,
            replay_crc32: None,
        };
        store
            .save_checkpoint_kept(run, c, Retention::ALL)
            .await
            .unwrap();
        assert_eq!(
            SYNC_LEVEL.load(Ordering::SeqCst),
            2,
            "FULL inside the commit"
        );
        reader.rollback().await.unwrap();
        for _ in 0..super::super::MAX_CONNECTIONS {
            let level: i64 = sqlx::query_scalar("PRAGMA synchronous")
                .fetch_one(store.pool())
                .await
                .unwrap();
            assert_eq!(level, 1, "NORMAL elsewhere");
        }
    }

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
                replay_crc32: None,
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
