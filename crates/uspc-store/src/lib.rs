//! # uspc-store: the service's record in SQLite
//!
//! Runs, finished episodes, periodic training metrics, checkpoints, episode replays, episode
//! videos and experiments (named grids of runs). No candle, no network, no tokio runtime types
//! (checked by `tests/it/layers_are_pure.rs` at the workspace root).
//!
//! ## Layout
//! - `lib.rs`: [`Store`] (open, migrate, runs, episodes, metrics) and [`StoreError`].
//! - `rows.rs`: the row types read back ([`RunRow`], [`EpisodeRow`], [`MetricRow`], ...).
//! - `checkpoints.rs`: checkpoints saved with the run's counters in one transaction, and
//!   [`Retention`].
//! - `experiments.rs`: experiments and their cells ([`Cell`], [`ExperimentRow`]).
//! - `replays.rs`: episode replays ([`NewReplay`], [`ReplayRow`], [`ReplayPick`]) and their
//!   retention by evaluation round.
//! - `media.rs`: episode videos ([`NewMedia`], [`MediaRow`]) and their retention by
//!   evaluation round.
//! - `build.rs`: rebuilds when `migrations/` changes.
//!
//!
//! One [`Store`] wraps a WAL-mode connection pool on a database file; the migrations in
//! `migrations/` are embedded at compile time and applied by [`Store::open`]. Every write
//! validates its input first, so bad input is an `Err` and writes nothing. Times are unix-epoch
//! milliseconds, JSON columns hold `serde_json` text, and counters are `u64` in Rust but stored
//! as SQLite's signed 64-bit INTEGER (values above `i64::MAX` are refused as invalid).

mod checkpoints;
mod experiments;
mod media;
mod replays;
mod rounds;
mod rows;

use std::path::Path;
use std::str::FromStr;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use sqlx::sqlite::{
    SqliteAutoVacuum, SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions,
    SqliteSynchronous,
};
use sqlx::{Connection, Row};

pub use checkpoints::{NewCheckpoint, Retention, SavedCheckpoint};
pub use experiments::{Cell, ExperimentRow, ExperimentRun};
pub use media::{MediaRow, NewMedia};
pub use replays::{NewReplay, ReplayPick, ReplayRow};
pub use rows::{
    CheckpointMeta, CheckpointRow, EpisodeRow, EpisodeSummary, MetricRow, NewEpisode, NewRun,
    RunRow, Shielding,
};

/// Everything a store operation can fail with.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database refused or failed a statement.
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    /// Applying the embedded migrations failed.
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The named run (or other record) does not exist.
    #[error("not found: {0}")]
    NotFound(String),
    /// A record with the same unique key exists already.
    #[error("already exists: {0}")]
    AlreadyExists(String),
    /// The input was refused before anything was written.
    #[error("invalid: {0}")]
    Invalid(String),
    /// A JSON column could not be written or read.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
}

impl StoreError {
    /// SQLite's `SQLITE_BUSY` or `SQLITE_LOCKED`: another connection held a lock.
    fn is_busy(&self) -> bool {
        let db = match self {
            StoreError::Db(e) => e,
            StoreError::Migrate(
                sqlx::migrate::MigrateError::Execute(e)
                | sqlx::migrate::MigrateError::ExecuteMigration(e, _),
            ) => e,
            _ => return false,
        };
        // Extended codes (e.g. 517, SQLITE_BUSY_SNAPSHOT) carry the primary one in the low byte.
        let code = db.as_database_error().and_then(|d| d.code());
        let primary = code.and_then(|c| c.parse::<i32>().ok()).map(|c| c & 0xff);
        matches!(primary, Some(5 | 6))
    }
}

/// Result of every store operation.
pub type Result<T> = std::result::Result<T, StoreError>;

/// Lifecycle of a run, stored as text in `runs.status`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RunStatus {
    /// Learning and accepting transitions; resumed on server start-up.
    Running,
    /// Kept in memory but not learning; not resumed automatically.
    Paused,
    /// Finished on request.
    Stopped,
    /// Ended by an error.
    Failed,
}

impl RunStatus {
    /// The text stored in the database (and shown to users).
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Running => "running",
            RunStatus::Paused => "paused",
            RunStatus::Stopped => "stopped",
            RunStatus::Failed => "failed",
        }
    }

    /// Parses the stored text; anything else is [`StoreError::Invalid`].
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "running" => Ok(RunStatus::Running),
            "paused" => Ok(RunStatus::Paused),
            "stopped" => Ok(RunStatus::Stopped),
            "failed" => Ok(RunStatus::Failed),
            other => Err(StoreError::Invalid(format!("unknown run status {other:?}"))),
        }
    }
}

impl FromStr for RunStatus {
    type Err = StoreError;

    fn from_str(s: &str) -> Result<Self> {
        RunStatus::parse(s)
    }
}

impl std::fmt::Display for RunStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Migrations embedded from `migrations/` at compile time.
static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../../migrations");

/// Connections in the pool: SQLite has one writer at a time, so more mostly helps readers.
const MAX_CONNECTIONS: u32 = 8;

/// How long [`Store::open`] keeps retrying while the file is busy, whatever each try took.
const OPEN_PATIENCE: Duration = Duration::from_secs(3);

/// How long a statement waits for another connection's write lock before failing.
const BUSY_TIMEOUT: Duration = Duration::from_secs(5);

/// Handle on the SQLite database; cheap to clone (clones share the pool).
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
}

/// Every column of an episode row, as [`rows::episode_from_row`] reads it.
const EPISODES: &str = "SELECT id, run_id, worker_id, episode_id, eval, reward, costs, length, \
     violated, env_step, ended_ms, shield_steps, shield_modified, shield_distance FROM episodes";

/// Every column of a metrics row, as [`rows::metric_from_row`] reads it.
const METRICS: &str = "SELECT id, run_id, update_step, env_step, ts_ms, \"values\" FROM metrics";

impl Store {
    /// Opens (creating if missing) the database file at `path` in WAL mode and applies any
    /// migrations it lacks.
    ///
    /// Another process opening the same fresh file at the same moment can make SQLite refuse
    /// the switch to WAL with `SQLITE_BUSY` without waiting (two readers upgrading their
    /// locks); such an open is retried for up to 3 s before the error is returned.
    pub async fn open(path: impl AsRef<Path>) -> Result<Store> {
        let (started, mut pause) = (Instant::now(), Duration::from_millis(10));
        loop {
            match Self::open_once(path.as_ref()).await {
                Err(e) if e.is_busy() && started.elapsed() < OPEN_PATIENCE => {
                    tracing::debug!("database busy while opening ({e}); retrying");
                    tokio::time::sleep(pause).await;
                    pause = (pause * 2).min(Duration::from_millis(200));
                }
                done => return done,
            }
        }
    }

    async fn open_once(path: &Path) -> Result<Store> {
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // NORMAL is durable across application crashes in WAL mode; only a power loss can
            // drop the last commits, which the next checkpoint and re-sent episodes cover.
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            // Deleted checkpoints give their pages back to the file system (Retention).
            .auto_vacuum(SqliteAutoVacuum::Incremental)
            .busy_timeout(BUSY_TIMEOUT);
        let pool = SqlitePoolOptions::new()
            .max_connections(MAX_CONNECTIONS)
            // Opened up front: each connection's page cache is part of the server's steady
            // memory, not growth that appears under the first heavy load.
            .min_connections(MAX_CONNECTIONS)
            .connect_with(options)
            .await?;
        convert_to_incremental_vacuum(&pool).await?;
        migrate(&pool).await?;
        Ok(Store { pool })
    }

    /// The underlying pool, for diagnostics (e.g. `PRAGMA` queries) and tests.
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// Asks the database a trivial query: whether the store answers (the dashboard's health).
    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    /// Closes every connection, waiting for those in use to be returned.
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// Creates a run with status `running` and zero counters.
    ///
    /// A duplicate name is [`StoreError::AlreadyExists`]; an empty name or algorithm, or a seed
    /// above `i64::MAX`, is [`StoreError::Invalid`].
    pub async fn create_run(&self, run: NewRun) -> Result<RunRow> {
        if run.name.trim().is_empty() {
            return Err(StoreError::Invalid("run name is empty".into()));
        }
        if run.algorithm.trim().is_empty() {
            return Err(StoreError::Invalid("algorithm is empty".into()));
        }
        let seed = to_i64(run.seed, "seed")?;
        let env_spec = serde_json::to_string(&run.env_spec)?;
        let config = serde_json::to_string(&run.config)?;
        let now = now_ms();
        let inserted = sqlx::query(
            "INSERT INTO runs (name, algorithm, env_spec, config, seed, status, created_ms, updated_ms)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?)
             RETURNING id",
        )
        .bind(&run.name)
        .bind(&run.algorithm)
        .bind(env_spec)
        .bind(config)
        .bind(seed)
        .bind(RunStatus::Running.as_str())
        .bind(now)
        .bind(now)
        .fetch_one(&self.pool)
        .await;
        let id: i64 = match inserted {
            Ok(row) => row.try_get("id")?,
            Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
                return Err(StoreError::AlreadyExists(format!("run {:?}", run.name)));
            }
            Err(e) => return Err(e.into()),
        };
        self.get_run(id).await
    }

    /// The run with this id, or [`StoreError::NotFound`].
    pub async fn get_run(&self, id: i64) -> Result<RunRow> {
        let row = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = ?"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("run {id}")))?;
        rows::run_from_row(&row)
    }

    /// The run with this name, or [`StoreError::NotFound`].
    pub async fn get_run_by_name(&self, name: &str) -> Result<RunRow> {
        let row = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE name = ?"))
            .bind(name)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("run {name:?}")))?;
        rows::run_from_row(&row)
    }

    /// Every run, oldest first.
    pub async fn list_runs(&self) -> Result<Vec<RunRow>> {
        let rows = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs ORDER BY id"))
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(rows::run_from_row).collect()
    }

    /// The runs that were `running` when the server last stopped: the ones to resume.
    pub async fn runs_to_resume(&self) -> Result<Vec<RunRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {RUN_COLUMNS} FROM runs WHERE status = ? ORDER BY id"
        ))
        .bind(RunStatus::Running.as_str())
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(rows::run_from_row).collect()
    }

    /// Sets a run's status.
    pub async fn set_status(&self, id: i64, status: RunStatus) -> Result<()> {
        let done = sqlx::query("UPDATE runs SET status = ?, updated_ms = ? WHERE id = ?")
            .bind(status.as_str())
            .bind(now_ms())
            .bind(id)
            .execute(&self.pool)
            .await?;
        run_updated(&done, id)
    }

    /// Marks a run failed and keeps why, for whoever looks at it later.
    pub async fn set_failed(&self, id: i64, why: &str) -> Result<()> {
        let done = sqlx::query(
            "UPDATE runs SET status = 'failed', error = ?, updated_ms = ? WHERE id = ?",
        )
        .bind(why)
        .bind(now_ms())
        .bind(id)
        .execute(&self.pool)
        .await?;
        run_updated(&done, id)
    }

    /// Ties the database to the (absolute) data directory its files live in: the first call
    /// records it, later ones must name the same one. Checkpoint paths are relative to it, so
    /// another directory would find none of them.
    pub async fn bind_data_dir(&self, dir: &std::path::Path) -> Result<()> {
        let text = dir.to_string_lossy();
        sqlx::query(
            "INSERT INTO settings (key, value) VALUES ('data_dir', ?) ON CONFLICT DO NOTHING",
        )
        .bind(text.as_ref())
        .execute(&self.pool)
        .await?;
        let recorded = self.data_dir().await?.unwrap_or_default();
        let recorded = recorded.to_string_lossy();
        if recorded != text {
            return Err(StoreError::Invalid(format!(
                "this database keeps its files in {recorded}, not {text}: start with \
                 --data-dir {recorded}, or after moving that directory, with --move-data-dir"
            )));
        }
        Ok(())
    }

    /// Records a new data directory for the database (its files were moved there).
    pub async fn move_data_dir(&self, dir: &std::path::Path) -> Result<()> {
        sqlx::query(
            "INSERT INTO settings (key, value) VALUES ('data_dir', ?)
             ON CONFLICT (key) DO UPDATE SET value = excluded.value",
        )
        .bind(dir.to_string_lossy().as_ref())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// The data directory the database was bound to, if any server has opened it.
    pub async fn data_dir(&self) -> Result<Option<std::path::PathBuf>> {
        let v: Option<String> =
            sqlx::query_scalar("SELECT value FROM settings WHERE key = 'data_dir'")
                .fetch_optional(&self.pool)
                .await?;
        Ok(v.map(std::path::PathBuf::from))
    }

    /// Raises a run's step counters to these values; a smaller value leaves the stored one,
    /// so a late or replayed report can never move a counter backwards.
    pub async fn update_counters(&self, id: i64, env_steps: u64, updates: u64) -> Result<()> {
        let env_steps = to_i64(env_steps, "env_steps")?;
        let updates = to_i64(updates, "updates")?;
        let done = sqlx::query(
            "UPDATE runs SET env_steps = MAX(env_steps, ?), updates = MAX(updates, ?), updated_ms = ?
             WHERE id = ?",
        )
        .bind(env_steps)
        .bind(updates)
        .bind(now_ms())
        .bind(id)
        .execute(&self.pool)
        .await?;
        run_updated(&done, id)
    }

    /// Deletes a run and, by cascade, its episodes, metrics, checkpoints and episode replays.
    /// Replay files named by its checkpoints and replays are the caller's to remove.
    pub async fn delete_run(&self, id: i64) -> Result<()> {
        let done = sqlx::query("DELETE FROM runs WHERE id = ?")
            .bind(id)
            .execute(&self.pool)
            .await?;
        run_updated(&done, id)
    }

    /// Records finished episodes in one transaction and returns how many were new.
    ///
    /// An episode already recorded (same worker, episode id and eval flag) is skipped, so a
    /// worker re-sending after a crash does not double-count; the run's `episodes` and
    /// `eval_episodes` counters grow by the number actually inserted. The whole batch is
    /// validated first: one invalid episode refuses the batch and writes nothing.
    pub async fn record_episodes(&self, run_id: i64, episodes: &[NewEpisode]) -> Result<u64> {
        self.record_episodes_at(run_id, episodes, 0).await
    }

    /// [`Store::record_episodes`], raising the run's `env_steps` to `env_steps` in the same
    /// transaction, so the counter and the episodes it counted are stored together.
    pub async fn record_episodes_at(
        &self,
        run_id: i64,
        episodes: &[NewEpisode],
        env_steps: u64,
    ) -> Result<u64> {
        let mut prepared = Vec::with_capacity(episodes.len());
        for (i, ep) in episodes.iter().enumerate() {
            prepared.push(rows::PreparedEpisode::new(ep).map_err(|e| match e {
                StoreError::Invalid(msg) => StoreError::Invalid(format!("episode {i}: {msg}")),
                other => other,
            })?);
        }
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        // Writing first takes the write lock before anything is read, so a concurrent writer
        // makes this wait (busy timeout) instead of failing on a stale snapshot; it also tells
        // an unknown run apart from a foreign-key failure.
        let touched = sqlx::query("UPDATE runs SET updated_ms = ? WHERE id = ?")
            .bind(now)
            .bind(run_id)
            .execute(&mut *tx)
            .await?;
        if touched.rows_affected() == 0 {
            return Err(StoreError::NotFound(format!("run {run_id}")));
        }
        let (mut new_train, mut new_eval) = (0u64, 0u64);
        for ep in &prepared {
            let done = sqlx::query(
                "INSERT INTO episodes
                   (run_id, worker_id, episode_id, eval, reward, costs, length, violated, env_step,
                    ended_ms, shield_steps, shield_modified, shield_distance)
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
                 ON CONFLICT (run_id, worker_id, episode_id, eval) DO NOTHING",
            )
            .bind(run_id)
            .bind(ep.worker_id)
            .bind(ep.episode_id)
            .bind(ep.eval)
            .bind(ep.reward)
            .bind(&ep.costs)
            .bind(ep.length)
            .bind(ep.violated)
            .bind(ep.env_step)
            .bind(now)
            .bind(ep.shield_steps)
            .bind(ep.shield_modified)
            .bind(ep.shield_distance)
            .execute(&mut *tx)
            .await?;
            // 1 if new, 0 if the episode was recorded before.
            if ep.eval {
                new_eval += done.rows_affected();
            } else {
                new_train += done.rows_affected();
            }
        }
        sqlx::query(
            "UPDATE runs SET episodes = episodes + ?, eval_episodes = eval_episodes + ?,
               env_steps = MAX(env_steps, ?)
             WHERE id = ?",
        )
        .bind(to_i64(new_train, "episode count")?)
        .bind(to_i64(new_eval, "episode count")?)
        .bind(to_i64(env_steps, "env_steps")?)
        .bind(run_id)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(new_train + new_eval)
    }

    /// The latest `limit` episodes of a run, newest first; `eval` filters training
    /// (`Some(false)`) or evaluation (`Some(true)`) episodes, `None` returns both.
    pub async fn episodes(
        &self,
        run_id: i64,
        limit: u32,
        eval: Option<bool>,
    ) -> Result<Vec<EpisodeRow>> {
        self.ensure_run(run_id).await?;
        let sql = format!(
            "{EPISODES} WHERE run_id = ? AND (? IS NULL OR eval = ?) ORDER BY id DESC LIMIT ?"
        );
        let rows = sqlx::query(&sql)
            .bind(run_id)
            .bind(eval)
            .bind(eval)
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(rows::episode_from_row).collect()
    }

    /// Share of the run's finished training (or evaluation) episodes that violated a limit;
    /// `None` before the first such episode.
    pub async fn violation_rate(&self, run_id: i64, eval: bool) -> Result<Option<f64>> {
        self.ensure_run(run_id).await?;
        let row = sqlx::query(
            "SELECT COUNT(*) AS n, COALESCE(SUM(violated), 0) AS v
             FROM episodes WHERE run_id = ? AND eval = ?",
        )
        .bind(run_id)
        .bind(eval)
        .fetch_one(&self.pool)
        .await?;
        let n: i64 = row.try_get("n")?;
        let v: i64 = row.try_get("v")?;
        if n == 0 {
            return Ok(None);
        }
        // Counts fit f64 exactly far beyond any realistic episode count.
        Ok(Some(v as f64 / n as f64))
    }

    /// Mean reward and mean total cost (summed over constraints) of the run's last `n`
    /// training (or evaluation) episodes; `None` if it has none.
    pub async fn last_episodes_summary(
        &self,
        run_id: i64,
        n: u32,
        eval: bool,
    ) -> Result<Option<EpisodeSummary>> {
        let recent = self.episodes(run_id, n, Some(eval)).await?;
        if recent.is_empty() {
            return Ok(None);
        }
        let count = recent.len() as f64;
        let mean_reward = recent.iter().map(|e| e.episode.reward).sum::<f64>() / count;
        let mean_cost_total = recent
            .iter()
            .map(|e| e.episode.costs.iter().sum::<f64>())
            .sum::<f64>()
            / count;
        Ok(Some(EpisodeSummary {
            episodes: recent.len() as u64,
            mean_reward,
            mean_cost_total,
        }))
    }

    /// Records one set of training metrics (a free-form JSON object: losses, lambdas, mean S,
    /// mean UCB, mean std, replay size, steps/s, ...) and returns its id.
    pub async fn record_metrics(
        &self,
        run_id: i64,
        update_step: u64,
        env_step: u64,
        values: &serde_json::Value,
    ) -> Result<i64> {
        if !values.is_object() {
            return Err(StoreError::Invalid(
                "metric values must be a JSON object".into(),
            ));
        }
        let update_step = to_i64(update_step, "update_step")?;
        let env_step = to_i64(env_step, "env_step")?;
        let values = serde_json::to_string(values)?;
        // Inserting only where the run exists turns an unknown run into NotFound, not a
        // foreign-key error.
        let row = sqlx::query(
            "INSERT INTO metrics (run_id, update_step, env_step, ts_ms, \"values\")
             SELECT ?, ?, ?, ?, ? WHERE EXISTS (SELECT 1 FROM runs WHERE id = ?)
             RETURNING id",
        )
        .bind(run_id)
        .bind(update_step)
        .bind(env_step)
        .bind(now_ms())
        .bind(values)
        .bind(run_id)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("run {run_id}")))?;
        Ok(row.try_get("id")?)
    }

    /// The latest `limit` metric records of a run, newest first.
    pub async fn metrics(&self, run_id: i64, limit: u32) -> Result<Vec<MetricRow>> {
        self.ensure_run(run_id).await?;
        let sql = format!("{METRICS} WHERE run_id = ? ORDER BY update_step DESC, id DESC LIMIT ?");
        let rows = sqlx::query(&sql)
            .bind(run_id)
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(rows::metric_from_row).collect()
    }

    /// Up to `limit` of a run's episodes with an id above `after_id`, oldest first: the page
    /// an exporter that has read up to `after_id` reads next.
    pub async fn episodes_after(
        &self,
        run_id: i64,
        after_id: i64,
        limit: u32,
    ) -> Result<Vec<EpisodeRow>> {
        self.page_after(EPISODES, run_id, after_id, limit, rows::episode_from_row)
            .await
    }

    /// Up to `limit` of a run's metric records with an id above `after_id`, oldest first.
    pub async fn metrics_after(
        &self,
        run_id: i64,
        after_id: i64,
        limit: u32,
    ) -> Result<Vec<MetricRow>> {
        self.page_after(METRICS, run_id, after_id, limit, rows::metric_from_row)
            .await
    }

    /// Rows of `select` (one of the `SELECT ... FROM table` constants) of a run with an id
    /// above `after_id`, in id order.
    async fn page_after<T>(
        &self,
        select: &str,
        run_id: i64,
        after_id: i64,
        limit: u32,
        row: fn(&sqlx::sqlite::SqliteRow) -> Result<T>,
    ) -> Result<Vec<T>> {
        self.ensure_run(run_id).await?;
        let sql = format!("{select} WHERE run_id = ? AND id > ? ORDER BY id LIMIT ?");
        let rows = sqlx::query(&sql)
            .bind(run_id)
            .bind(after_id)
            .bind(i64::from(limit))
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(row).collect()
    }

    /// [`StoreError::NotFound`] unless the run exists, so per-run reads of an unknown run are
    /// not mistaken for an empty history.
    pub(crate) async fn ensure_run(&self, run_id: i64) -> Result<()> {
        sqlx::query("SELECT 1 FROM runs WHERE id = ?")
            .bind(run_id)
            .fetch_optional(&self.pool)
            .await?
            .map(|_| ())
            .ok_or_else(|| StoreError::NotFound(format!("run {run_id}")))
    }
}

/// Applies the migrations the database lacks while holding its write lock, so a second
/// process opening the same fresh file waits and then finds them applied (sqlx's SQLite
/// migrator takes no lock of its own, and both would otherwise apply the same migration).
async fn migrate(pool: &SqlitePool) -> Result<()> {
    let mut conn = pool.acquire().await?;
    let mut tx = conn.begin_with("BEGIN IMMEDIATE").await?;
    MIGRATOR.run(&mut *tx).await?;
    tx.commit().await?;
    Ok(())
}

/// A database created before auto-vacuum was configured keeps its mode until rebuilt: one
/// `VACUUM` converts it (once; it rewrites the file).
async fn convert_to_incremental_vacuum(pool: &SqlitePool) -> Result<()> {
    let mode: i64 = sqlx::query_scalar("PRAGMA auto_vacuum")
        .fetch_one(pool)
        .await?;
    if mode == 0 {
        tracing::info!("converting the database to incremental auto-vacuum (one VACUUM)");
        sqlx::query("PRAGMA auto_vacuum = INCREMENTAL")
            .execute(pool)
            .await?;
        sqlx::query("VACUUM").execute(pool).await?;
    }
    Ok(())
}

/// Columns read into a [`RunRow`].
const RUN_COLUMNS: &str = "id, name, algorithm, env_spec, config, seed, status, created_ms, \
     updated_ms, env_steps, updates, episodes, eval_episodes, last_checkpoint_ms, error";

/// Columns read into a [`CheckpointMeta`].
pub(crate) const CHECKPOINT_META_COLUMNS: &str =
    "id, run_id, update_step, env_step, created_ms, replay_path, bytes, replay_crc32";

/// NOT_FOUND when an update of run `id` changed no row (there is no such run).
fn run_updated(done: &sqlx::sqlite::SqliteQueryResult, id: i64) -> Result<()> {
    if done.rows_affected() == 0 {
        return Err(StoreError::NotFound(format!("run {id}")));
    }
    Ok(())
}

/// Milliseconds since the unix epoch; a clock before 1970 reads as 0 rather than failing.
pub(crate) fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

/// A `u64` as SQLite's signed INTEGER, or [`StoreError::Invalid`] above `i64::MAX`.
pub(crate) fn to_i64(value: u64, what: &str) -> Result<i64> {
    i64::try_from(value)
        .map_err(|_| StoreError::Invalid(format!("{what} {value} exceeds i64::MAX")))
}

/// A stored INTEGER as `u64`; the schema's CHECKs keep these non-negative.
fn to_u64(value: i64, what: &str) -> Result<u64> {
    u64::try_from(value)
        .map_err(|_| StoreError::Invalid(format!("stored {what} {value} is negative")))
}
