//! Episode replays: the rows that name each kept evaluation episode's trajectory file (the
//! file itself is the caller's: written before its row, removed after its row is pruned), and
//! their retention by evaluation round.

use std::str::FromStr;

use sqlx::sqlite::SqliteRow;
use sqlx::Row;

use super::rounds::RoundTable;
use super::{now_ms, to_i64, to_u64, Result, Store, StoreError};

/// Which episode of an evaluation round a replay keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplayPick {
    /// The episode with the largest cost return (the lowest index among ties).
    Costliest,
    /// The episode at index `(n - 1) / 2` of the round sorted by cost return (stable).
    Median,
}

impl ReplayPick {
    /// The text stored in the database and in replay files.
    pub fn as_str(self) -> &'static str {
        match self {
            ReplayPick::Costliest => "costliest",
            ReplayPick::Median => "median",
        }
    }
}

impl FromStr for ReplayPick {
    type Err = StoreError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "costliest" => Ok(ReplayPick::Costliest),
            "median" => Ok(ReplayPick::Median),
            other => Err(StoreError::Invalid(format!(
                "unknown replay pick {other:?}"
            ))),
        }
    }
}

impl std::fmt::Display for ReplayPick {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A replay to record: which episode it is and where its file is.
#[derive(Debug, Clone, PartialEq)]
pub struct NewReplay {
    /// The run it belongs to.
    pub run_id: i64,
    /// The worker that ran the episode.
    pub worker_id: String,
    /// The run's environment step count when the evaluation round started.
    pub round_env_step: u64,
    /// The policy version the round's actions came from.
    pub model_version: u64,
    /// The episode's index in its round.
    pub episode: u64,
    /// Why this episode was kept.
    pub pick: ReplayPick,
    /// Whether a shield filtered the episode's actions.
    pub shielded: bool,
    /// Steps in the episode.
    pub steps: u64,
    /// Reward return; must be finite.
    pub reward: f64,
    /// Cost return (the first cost component); must be finite.
    pub cost: f64,
    /// The replay file, relative to the data directory.
    pub path: String,
    /// Size of the replay file.
    pub bytes: u64,
}

/// A stored replay.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayRow {
    /// Primary key (insertion order).
    pub id: i64,
    /// When it was recorded, unix ms.
    pub created_ms: i64,
    /// The replay as it was recorded.
    pub replay: NewReplay,
}

/// Every column of a replay row, as [`replay_from_row`] reads it.
const REPLAYS: &str = "SELECT id, run_id, worker_id, round_env_step, model_version, episode, \
     pick, shielded, steps, reward, cost, path, bytes, created_ms FROM replays";

/// The listing order: by round, unshielded first, costliest first, then insertion.
const ORDER: &str = "ORDER BY round_env_step, shielded, \
     CASE pick WHEN 'costliest' THEN 0 ELSE 1 END, id";

/// How the shared per-round queries (`rounds.rs`) read this table.
const TABLE: RoundTable<ReplayRow> = RoundTable {
    table: "replays",
    select: REPLAYS,
    order: ORDER,
    what: "replay",
    parse: replay_from_row,
};

impl Store {
    /// Inserts unless (run_id, worker_id, round_env_step, episode, pick, shielded) exists;
    /// returns the row and whether it is new. A re-sent replay returns the stored row as it
    /// was (its other fields are not compared or changed). An unknown run is
    /// [`StoreError::NotFound`]; an empty worker id or path, a non-finite return or a count
    /// above `i64::MAX` is [`StoreError::Invalid`] and writes nothing.
    pub async fn insert_replay(&self, r: &NewReplay) -> Result<(ReplayRow, bool)> {
        let p = Prepared::new(r)?;
        // Inserting only where the run exists turns an unknown run into "no row", told apart
        // from a duplicate by the lookup below.
        let inserted = sqlx::query(
            "INSERT INTO replays (run_id, worker_id, round_env_step, model_version, episode,
               pick, shielded, steps, reward, cost, path, bytes, created_ms)
             SELECT ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?
             WHERE EXISTS (SELECT 1 FROM runs WHERE id = ?)
             ON CONFLICT (run_id, worker_id, round_env_step, episode, pick, shielded) DO NOTHING
             RETURNING id",
        )
        .bind(r.run_id)
        .bind(&r.worker_id)
        .bind(p.round_env_step)
        .bind(p.model_version)
        .bind(p.episode)
        .bind(r.pick.as_str())
        .bind(r.shielded)
        .bind(p.steps)
        .bind(r.reward)
        .bind(r.cost)
        .bind(&r.path)
        .bind(p.bytes)
        .bind(now_ms())
        .bind(r.run_id)
        .fetch_optional(&self.pool)
        .await?;
        let new = inserted.is_some();
        let row = sqlx::query(&format!(
            "{REPLAYS} WHERE run_id = ? AND worker_id = ? AND round_env_step = ? AND episode = ?
               AND pick = ? AND shielded = ?"
        ))
        .bind(r.run_id)
        .bind(&r.worker_id)
        .bind(p.round_env_step)
        .bind(p.episode)
        .bind(r.pick.as_str())
        .bind(r.shielded)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => Ok((replay_from_row(&row)?, new)),
            None => Err(StoreError::NotFound(format!("run {}", r.run_id))),
        }
    }

    /// A run's replays, ordered by round_env_step, then shielded (false first), then pick
    /// (costliest first), then id. An unknown run is [`StoreError::NotFound`].
    pub async fn replays(&self, run_id: i64) -> Result<Vec<ReplayRow>> {
        self.round_rows(&TABLE, run_id).await
    }

    /// The run's replay with this id; `None` if the run has no such replay (or there is no
    /// such run).
    pub async fn replay(&self, run_id: i64, id: i64) -> Result<Option<ReplayRow>> {
        self.round_row(&TABLE, run_id, id).await
    }

    /// Deletes the rows of all but the newest `keep` distinct round_env_steps (0 keeps all);
    /// returns the deleted rows in listing order (their files are the caller's to remove).
    pub async fn prune_replays(&self, run_id: i64, keep: usize) -> Result<Vec<ReplayRow>> {
        self.prune_rounds(&TABLE, run_id, keep).await
    }

    /// How many replays the run has. An unknown run is [`StoreError::NotFound`].
    pub async fn replay_count(&self, run_id: i64) -> Result<u64> {
        self.round_count(&TABLE, run_id).await
    }
}

/// A validated [`NewReplay`]'s counters in the types bound to the insert.
struct Prepared {
    round_env_step: i64,
    model_version: i64,
    episode: i64,
    steps: i64,
    bytes: i64,
}

impl Prepared {
    fn new(r: &NewReplay) -> Result<Self> {
        if r.worker_id.is_empty() {
            return Err(StoreError::Invalid("worker id is empty".into()));
        }
        if r.path.trim().is_empty() {
            return Err(StoreError::Invalid("replay path is empty".into()));
        }
        if !r.reward.is_finite() || !r.cost.is_finite() {
            return Err(StoreError::Invalid(format!(
                "replay returns (reward {}, cost {}) are not finite",
                r.reward, r.cost
            )));
        }
        Ok(Prepared {
            round_env_step: to_i64(r.round_env_step, "round_env_step")?,
            model_version: to_i64(r.model_version, "model_version")?,
            episode: to_i64(r.episode, "episode")?,
            steps: to_i64(r.steps, "steps")?,
            bytes: to_i64(r.bytes, "bytes")?,
        })
    }
}

/// A `replays` row selected with [`REPLAYS`].
fn replay_from_row(row: &SqliteRow) -> Result<ReplayRow> {
    let unsigned = |column: &str| -> Result<u64> { to_u64(row.try_get(column)?, column) };
    let pick: String = row.try_get("pick")?;
    Ok(ReplayRow {
        id: row.try_get("id")?,
        created_ms: row.try_get("created_ms")?,
        replay: NewReplay {
            run_id: row.try_get("run_id")?,
            worker_id: row.try_get("worker_id")?,
            round_env_step: unsigned("round_env_step")?,
            model_version: unsigned("model_version")?,
            episode: unsigned("episode")?,
            pick: pick.parse()?,
            shielded: row.try_get("shielded")?,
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
