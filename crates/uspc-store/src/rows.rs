//! The store's input and output records, and their conversion from SQLite rows.

use sqlx::sqlite::SqliteRow;
use sqlx::Row;

use super::{to_i64, to_u64, Result, RunStatus, StoreError};

/// What [`Store::create_run`](super::Store::create_run) needs to create a run.
#[derive(Debug, Clone, PartialEq)]
pub struct NewRun {
    /// Unique, non-empty name users refer to the run by.
    pub name: String,
    /// Learner family, e.g. `td3lag` or `cvpo`.
    pub algorithm: String,
    /// Environment spec (observation size, action bounds, constraints, limits, ...).
    pub env_spec: serde_json::Value,
    /// Hyperparameters.
    pub config: serde_json::Value,
    /// Seed of the run's random streams (at most `i64::MAX`).
    pub seed: u64,
}

/// A stored run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunRow {
    /// Primary key.
    pub id: i64,
    /// Unique name.
    pub name: String,
    /// Learner family.
    pub algorithm: String,
    /// Environment spec as given at creation.
    pub env_spec: serde_json::Value,
    /// Hyperparameters as given at creation.
    pub config: serde_json::Value,
    /// Seed of the run's random streams.
    pub seed: u64,
    /// Lifecycle status.
    pub status: RunStatus,
    /// Creation time, unix ms.
    pub created_ms: i64,
    /// Time of the last change to this row, unix ms.
    pub updated_ms: i64,
    /// Environment steps taken (never decreases).
    pub env_steps: u64,
    /// Learner updates done (never decreases).
    pub updates: u64,
    /// Finished training episodes recorded.
    pub episodes: u64,
    /// Finished evaluation episodes recorded.
    pub eval_episodes: u64,
    /// Time of the last checkpoint, unix ms, if any.
    pub last_checkpoint_ms: Option<i64>,
    /// Why the run failed, when it did and the server said why.
    pub error: Option<String>,
}

/// A finished episode as reported by the server's episode accounting.
#[derive(Debug, Clone, PartialEq)]
pub struct NewEpisode {
    /// The worker that ran it.
    pub worker_id: String,
    /// The worker's id for the episode (unique per worker and eval flag).
    pub episode_id: String,
    /// Evaluation (deterministic policy) rather than training episode.
    pub eval: bool,
    /// Reward return; must be finite.
    pub reward: f64,
    /// Cost return per constraint; each must be finite.
    pub costs: Vec<f64>,
    /// Steps in the episode.
    pub length: u64,
    /// Some cost return exceeded its limit.
    pub violated: bool,
    /// The run's environment step count when the episode ended.
    pub env_step: u64,
    /// What a shield (FilterAction) did in it.
    pub shield: Shielding,
}

/// A shield's interventions in one episode; all zero when no shield ran.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Shielding {
    /// Steps whose action went through the shield.
    pub steps: u64,
    /// Of those, steps whose action the shield changed.
    pub modified: u64,
    /// Sum of the L2 distances the shield moved actions.
    pub distance: f64,
}

impl Shielding {
    /// Whether a shield filtered any of the episode's actions.
    pub fn shielded(&self) -> bool {
        self.steps > 0
    }

    /// Share of shielded steps whose action was changed.
    pub fn modified_share(&self) -> Option<f64> {
        (self.steps > 0).then(|| self.modified as f64 / self.steps as f64)
    }

    /// Mean distance of a changed action.
    pub fn mean_distance(&self) -> Option<f64> {
        (self.modified > 0).then(|| self.distance / self.modified as f64)
    }
}

/// A stored episode: what the server reported, with its keys and the time it was recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRow {
    /// Primary key (insertion order).
    pub id: i64,
    /// The run it belongs to.
    pub run_id: i64,
    /// When it was recorded, unix ms.
    pub ended_ms: i64,
    /// The episode as it was reported.
    pub episode: NewEpisode,
}

/// Averages over a run's most recent episodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeSummary {
    /// How many episodes the means cover (at most the number asked for).
    pub episodes: u64,
    /// Mean reward return.
    pub mean_reward: f64,
    /// Mean of each episode's cost returns summed over constraints.
    pub mean_cost_total: f64,
}

/// A stored set of training metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricRow {
    /// Primary key.
    pub id: i64,
    /// The run it belongs to.
    pub run_id: i64,
    /// Learner update step it was taken at.
    pub update_step: u64,
    /// Environment step it was taken at.
    pub env_step: u64,
    /// When it was recorded, unix ms.
    pub ts_ms: i64,
    /// Free-form JSON object of values.
    pub values: serde_json::Value,
}

/// A checkpoint's metadata, without the learner bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointMeta {
    /// Primary key (later checkpoints have larger ids).
    pub id: i64,
    /// The run it belongs to.
    pub run_id: i64,
    /// Learner update step it was taken at.
    pub update_step: u64,
    /// Environment step it was taken at.
    pub env_step: u64,
    /// When it was saved, unix ms.
    pub created_ms: i64,
    /// Replay buffer file saved beside the database, if any.
    pub replay_path: Option<String>,
    /// Size of the learner bytes.
    pub bytes: u64,
    /// CRC-32 of the replay file as written, when it was kept.
    pub replay_crc32: Option<u32>,
}

/// A checkpoint with its learner state.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointRow {
    /// Metadata.
    pub meta: CheckpointMeta,
    /// The learner's safetensors bytes, as saved.
    pub learner: Vec<u8>,
    /// The ingest state it was taken at (JSON, the service's), if it recorded one.
    pub ingest: Option<String>,
}

/// A validated [`NewEpisode`] in the types bound to the insert.
pub(super) struct PreparedEpisode<'a> {
    pub worker_id: &'a str,
    pub episode_id: &'a str,
    pub eval: bool,
    pub reward: f64,
    pub costs: String,
    pub length: i64,
    pub violated: bool,
    pub env_step: i64,
    pub shield_steps: i64,
    pub shield_modified: i64,
    pub shield_distance: f64,
}

impl<'a> PreparedEpisode<'a> {
    /// Validates an episode; [`StoreError::Invalid`] says what was wrong.
    pub fn new(ep: &'a NewEpisode) -> Result<Self> {
        if ep.worker_id.is_empty() {
            return Err(StoreError::Invalid("worker id is empty".into()));
        }
        if ep.episode_id.is_empty() {
            return Err(StoreError::Invalid("episode id is empty".into()));
        }
        if !ep.reward.is_finite() {
            return Err(StoreError::Invalid(format!(
                "reward {} is not finite",
                ep.reward
            )));
        }
        if let Some(c) = ep.costs.iter().find(|c| !c.is_finite()) {
            return Err(StoreError::Invalid(format!("cost {c} is not finite")));
        }
        check_shielding(&ep.shield, ep.length)?;
        Ok(PreparedEpisode {
            worker_id: &ep.worker_id,
            episode_id: &ep.episode_id,
            eval: ep.eval,
            reward: ep.reward,
            costs: serde_json::to_string(&ep.costs)?,
            length: to_i64(ep.length, "length")?,
            violated: ep.violated,
            env_step: to_i64(ep.env_step, "env_step")?,
            shield_steps: to_i64(ep.shield.steps, "shield steps")?,
            shield_modified: to_i64(ep.shield.modified, "shield modified")?,
            shield_distance: ep.shield.distance,
        })
    }
}

fn check_shielding(s: &Shielding, length: u64) -> Result<()> {
    if s.modified > s.steps || s.steps > length {
        return Err(StoreError::Invalid(format!(
            "shield counts {} modified of {} steps do not fit an episode of {length}",
            s.modified, s.steps
        )));
    }
    if !s.distance.is_finite() || s.distance < 0.0 {
        return Err(StoreError::Invalid(format!(
            "shield distance {} is not a finite value >= 0",
            s.distance
        )));
    }
    Ok(())
}

/// Reads a JSON text column.
fn json(row: &SqliteRow, column: &str) -> Result<serde_json::Value> {
    let text: String = row.try_get(column)?;
    Ok(serde_json::from_str(&text)?)
}

/// Reads a non-negative INTEGER column as `u64`.
fn unsigned(row: &SqliteRow, column: &str) -> Result<u64> {
    to_u64(row.try_get(column)?, column)
}

/// A `runs` row selected with `RUN_COLUMNS`.
pub(super) fn run_from_row(row: &SqliteRow) -> Result<RunRow> {
    let status: String = row.try_get("status")?;
    Ok(RunRow {
        id: row.try_get("id")?,
        name: row.try_get("name")?,
        algorithm: row.try_get("algorithm")?,
        env_spec: json(row, "env_spec")?,
        config: json(row, "config")?,
        seed: unsigned(row, "seed")?,
        status: RunStatus::parse(&status)?,
        created_ms: row.try_get("created_ms")?,
        updated_ms: row.try_get("updated_ms")?,
        env_steps: unsigned(row, "env_steps")?,
        updates: unsigned(row, "updates")?,
        episodes: unsigned(row, "episodes")?,
        eval_episodes: unsigned(row, "eval_episodes")?,
        last_checkpoint_ms: row.try_get("last_checkpoint_ms")?,
        error: row.try_get("error")?,
    })
}

/// An `episodes` row.
pub(super) fn episode_from_row(row: &SqliteRow) -> Result<EpisodeRow> {
    let costs: String = row.try_get("costs")?;
    Ok(EpisodeRow {
        id: row.try_get("id")?,
        run_id: row.try_get("run_id")?,
        ended_ms: row.try_get("ended_ms")?,
        episode: NewEpisode {
            worker_id: row.try_get("worker_id")?,
            episode_id: row.try_get("episode_id")?,
            eval: row.try_get("eval")?,
            reward: row.try_get("reward")?,
            costs: serde_json::from_str(&costs)?,
            length: unsigned(row, "length")?,
            violated: row.try_get("violated")?,
            env_step: unsigned(row, "env_step")?,
            shield: Shielding {
                steps: unsigned(row, "shield_steps")?,
                modified: unsigned(row, "shield_modified")?,
                distance: row.try_get("shield_distance")?,
            },
        },
    })
}

/// A `metrics` row.
pub(super) fn metric_from_row(row: &SqliteRow) -> Result<MetricRow> {
    Ok(MetricRow {
        id: row.try_get("id")?,
        run_id: row.try_get("run_id")?,
        update_step: unsigned(row, "update_step")?,
        env_step: unsigned(row, "env_step")?,
        ts_ms: row.try_get("ts_ms")?,
        values: json(row, "values")?,
    })
}

/// A `checkpoints` row selected with `CHECKPOINT_META_COLUMNS`.
pub(super) fn checkpoint_meta_from_row(row: &SqliteRow) -> Result<CheckpointMeta> {
    Ok(CheckpointMeta {
        id: row.try_get("id")?,
        run_id: row.try_get("run_id")?,
        update_step: unsigned(row, "update_step")?,
        env_step: unsigned(row, "env_step")?,
        created_ms: row.try_get("created_ms")?,
        replay_path: row.try_get("replay_path")?,
        bytes: unsigned(row, "bytes")?,
        replay_crc32: row
            .try_get::<Option<i64>, _>("replay_crc32")?
            .map(|c| c as u32),
    })
}

/// A `checkpoints` row selected with `CHECKPOINT_META_COLUMNS` and `learner`.
pub(super) fn checkpoint_from_row(row: &SqliteRow) -> Result<CheckpointRow> {
    Ok(CheckpointRow {
        meta: checkpoint_meta_from_row(row)?,
        learner: row.try_get("learner")?,
        ingest: row.try_get("ingest")?,
    })
}
