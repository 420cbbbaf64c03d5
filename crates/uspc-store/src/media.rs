//! Episode videos: the rows that name each kept evaluation episode's video file (the file
//! itself is the caller's: written before its row, removed after its row is pruned), and their
//! retention by evaluation round.

use sqlx::sqlite::SqliteRow;
use sqlx::Row;

use super::rounds::RoundTable;
use super::{now_ms, to_i64, to_u64, Result, Store, StoreError};

/// A video to record: which episode it shows and where its file is.
#[derive(Debug, Clone, PartialEq)]
pub struct NewMedia {
    /// The run it belongs to.
    pub run_id: i64,
    /// The worker that ran the episode.
    pub worker_id: String,
    /// The run's environment step count when the evaluation round started.
    pub round_env_step: u64,
    /// The policy version the episode's actions came from.
    pub model_version: u64,
    /// The episode's index in its round.
    pub episode: u64,
    /// The file's media type, e.g. `video/mp4`.
    pub content_type: String,
    /// Steps in the episode.
    pub steps: u64,
    /// Reward return; must be finite.
    pub reward: f64,
    /// Cost return (the first cost component); must be finite.
    pub cost: f64,
    /// The video file, relative to the data directory.
    pub path: String,
    /// Size of the video file.
    pub bytes: u64,
}

/// A stored video.
#[derive(Debug, Clone, PartialEq)]
pub struct MediaRow {
    /// Primary key (insertion order).
    pub id: i64,
    /// When it was recorded, unix ms.
    pub created_ms: i64,
    /// The video as it was recorded.
    pub media: NewMedia,
}

/// Every column of a media row, as [`media_from_row`] reads it.
const MEDIA: &str = "SELECT id, run_id, worker_id, round_env_step, model_version, episode, \
     content_type, steps, reward, cost, path, bytes, created_ms FROM media";

/// The listing order: by round, then episode, then insertion.
const ORDER: &str = "ORDER BY round_env_step, episode, id";

/// How the shared per-round queries (`rounds.rs`) read this table.
const TABLE: RoundTable<MediaRow> = RoundTable {
    table: "media",
    select: MEDIA,
    order: ORDER,
    what: "media",
    parse: media_from_row,
};

impl Store {
    /// Inserts unless (run_id, worker_id, round_env_step, episode) exists; returns the row and
    /// whether it is new. A re-sent video returns the stored row as it was (its other fields
    /// are not compared or changed). An unknown run is [`StoreError::NotFound`]; an empty
    /// worker id, content type or path, a non-finite return or a count above `i64::MAX` is
    /// [`StoreError::Invalid`] and writes nothing.
    pub async fn insert_media(&self, m: &NewMedia) -> Result<(MediaRow, bool)> {
        let p = Prepared::new(m)?;
        // Inserting only where the run exists turns an unknown run into "no row", told apart
        // from a duplicate by the lookup below.
        let inserted = sqlx::query(
            "INSERT INTO media (run_id, worker_id, round_env_step, model_version, episode,
               content_type, steps, reward, cost, path, bytes, created_ms)
             SELECT ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?
             WHERE EXISTS (SELECT 1 FROM runs WHERE id = ?)
             ON CONFLICT (run_id, worker_id, round_env_step, episode) DO NOTHING
             RETURNING id",
        )
        .bind(m.run_id)
        .bind(&m.worker_id)
        .bind(p.round_env_step)
        .bind(p.model_version)
        .bind(p.episode)
        .bind(&m.content_type)
        .bind(p.steps)
        .bind(m.reward)
        .bind(m.cost)
        .bind(&m.path)
        .bind(p.bytes)
        .bind(now_ms())
        .bind(m.run_id)
        .fetch_optional(&self.pool)
        .await?;
        let new = inserted.is_some();
        match self
            .media_by_key(m.run_id, &m.worker_id, m.round_env_step, m.episode)
            .await?
        {
            Some(row) => Ok((row, new)),
            None => Err(StoreError::NotFound(format!("run {}", m.run_id))),
        }
    }

    /// The video stored under (run, worker, round, episode), if any.
    pub async fn media_by_key(
        &self,
        run_id: i64,
        worker_id: &str,
        round_env_step: u64,
        episode: u64,
    ) -> Result<Option<MediaRow>> {
        let row = sqlx::query(&format!(
            "{MEDIA} WHERE run_id = ? AND worker_id = ? AND round_env_step = ? AND episode = ?"
        ))
        .bind(run_id)
        .bind(worker_id)
        .bind(to_i64(round_env_step, "round_env_step")?)
        .bind(to_i64(episode, "episode")?)
        .fetch_optional(&self.pool)
        .await?;
        row.as_ref().map(media_from_row).transpose()
    }

    /// A run's videos, ordered by round_env_step, then episode, then id. An unknown run is
    /// [`StoreError::NotFound`].
    pub async fn media_list(&self, run_id: i64) -> Result<Vec<MediaRow>> {
        self.round_rows(&TABLE, run_id).await
    }

    /// The run's video with this id; `None` if the run has no such video (or there is no such
    /// run).
    pub async fn media(&self, run_id: i64, id: i64) -> Result<Option<MediaRow>> {
        self.round_row(&TABLE, run_id, id).await
    }

    /// Deletes the rows of all but the newest `keep` distinct round_env_steps (0 keeps all);
    /// returns the deleted rows in listing order (their files are the caller's to remove).
    pub async fn prune_media(&self, run_id: i64, keep: usize) -> Result<Vec<MediaRow>> {
        self.prune_rounds(&TABLE, run_id, keep).await
    }

    /// How many videos the run has. An unknown run is [`StoreError::NotFound`].
    pub async fn media_count(&self, run_id: i64) -> Result<u64> {
        self.round_count(&TABLE, run_id).await
    }
}

/// A validated [`NewMedia`]'s counters in the types bound to the insert.
struct Prepared {
    round_env_step: i64,
    model_version: i64,
    episode: i64,
    steps: i64,
    bytes: i64,
}

impl Prepared {
    fn new(m: &NewMedia) -> Result<Self> {
        let empty = [
            ("worker id", &m.worker_id),
            ("content type", &m.content_type),
            ("media path", &m.path),
        ];
        if let Some((what, _)) = empty.iter().find(|(_, v)| v.trim().is_empty()) {
            return Err(StoreError::Invalid(format!("{what} is empty")));
        }
        if !m.reward.is_finite() || !m.cost.is_finite() {
            return Err(StoreError::Invalid(format!(
                "video returns (reward {}, cost {}) are not finite",
                m.reward, m.cost
            )));
        }
        Ok(Prepared {
            round_env_step: to_i64(m.round_env_step, "round_env_step")?,
            model_version: to_i64(m.model_version, "model_version")?,
            episode: to_i64(m.episode, "episode")?,
            steps: to_i64(m.steps, "steps")?,
            bytes: to_i64(m.bytes, "bytes")?,
        })
    }
}

/// A `media` row selected with [`MEDIA`].
fn media_from_row(row: &SqliteRow) -> Result<MediaRow> {
    let unsigned = |column: &str| -> Result<u64> { to_u64(row.try_get(column)?, column) };
    Ok(MediaRow {
        id: row.try_get("id")?,
        created_ms: row.try_get("created_ms")?,
        media: NewMedia {
            run_id: row.try_get("run_id")?,
            worker_id: row.try_get("worker_id")?,
            round_env_step: unsigned("round_env_step")?,
            model_version: unsigned("model_version")?,
            episode: unsigned("episode")?,
            content_type: row.try_get("content_type")?,
            steps: unsigned("steps")?,
            reward: row.try_get("reward")?,
            cost: row.try_get("cost")?,
            path: row.try_get("path")?,
            bytes: unsigned("bytes")?,
        },
    })
}

#[cfg(test)]
mod tests;
