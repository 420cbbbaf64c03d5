//! Experiments in the store: a named grid whose cells (env, algorithm, variant, seed) each
//! link one run.

use sqlx::Row;

use super::{now_ms, rows, to_i64, to_u64, Result, RunRow, Store, StoreError, RUN_COLUMNS};

/// An `experiments` row.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentRow {
    /// Primary key.
    pub id: i64,
    /// Unique name.
    pub name: String,
    /// The experiment file, as JSON.
    pub spec: serde_json::Value,
    /// Creation time, unix ms.
    pub created_ms: i64,
    /// Last time the experiment was (re)started, unix ms.
    pub updated_ms: i64,
}

/// One cell of an experiment's grid.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Cell {
    /// Environment name.
    pub env: String,
    /// Algorithm name.
    pub algorithm: String,
    /// Override set's name; empty for the base settings.
    pub variant: String,
    /// Seed.
    pub seed: u64,
}

/// A cell and its run.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentRun {
    /// Where in the grid.
    pub cell: Cell,
    /// The run.
    pub run: RunRow,
}

fn experiment_from_row(row: &sqlx::sqlite::SqliteRow) -> Result<ExperimentRow> {
    let spec: String = row.try_get("spec")?;
    Ok(ExperimentRow {
        id: row.try_get("id")?,
        name: row.try_get("name")?,
        spec: serde_json::from_str(&spec)?,
        created_ms: row.try_get("created_ms")?,
        updated_ms: row.try_get("updated_ms")?,
    })
}

impl Store {
    /// Creates the experiment, or records `spec` as its latest file if it exists.
    pub async fn upsert_experiment(
        &self,
        name: &str,
        spec: &serde_json::Value,
    ) -> Result<ExperimentRow> {
        if name.trim().is_empty() || name != name.trim() {
            return Err(StoreError::Invalid(
                "experiment name must be non-empty, without surrounding spaces".into(),
            ));
        }
        let now = now_ms();
        sqlx::query(
            "INSERT INTO experiments (name, spec, created_ms, updated_ms) VALUES (?, ?, ?, ?)
             ON CONFLICT (name) DO UPDATE SET spec = excluded.spec, updated_ms = excluded.updated_ms",
        )
        .bind(name)
        .bind(serde_json::to_string(spec)?)
        .bind(now)
        .bind(now)
        .execute(&self.pool)
        .await?;
        self.experiment(name).await
    }

    /// The experiment called `name`, or [`StoreError::NotFound`].
    pub async fn experiment(&self, name: &str) -> Result<ExperimentRow> {
        let row = sqlx::query(
            "SELECT id, name, spec, created_ms, updated_ms FROM experiments WHERE name = ?",
        )
        .bind(name)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::NotFound(format!("experiment {name:?}")))?;
        experiment_from_row(&row)
    }

    /// Every experiment, oldest first.
    pub async fn list_experiments(&self) -> Result<Vec<ExperimentRow>> {
        let rows = sqlx::query(
            "SELECT id, name, spec, created_ms, updated_ms FROM experiments ORDER BY id",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(experiment_from_row).collect()
    }

    /// Links `run_id` as the run of `cell`; linking the same run to the same cell again is a
    /// no-op, another run to a taken cell is [`StoreError::AlreadyExists`].
    pub async fn link_experiment_run(
        &self,
        experiment_id: i64,
        run_id: i64,
        cell: &Cell,
    ) -> Result<()> {
        let seed = to_i64(cell.seed, "seed")?;
        let done = sqlx::query(
            "INSERT INTO experiment_runs (experiment_id, run_id, env, algorithm, variant, seed)
             VALUES (?, ?, ?, ?, ?, ?)
             ON CONFLICT DO NOTHING",
        )
        .bind(experiment_id)
        .bind(run_id)
        .bind(&cell.env)
        .bind(&cell.algorithm)
        .bind(&cell.variant)
        .bind(seed)
        .execute(&self.pool)
        .await?;
        if done.rows_affected() == 1 {
            return Ok(());
        }
        let linked = self.experiment_runs(experiment_id).await?;
        match linked.iter().find(|r| &r.cell == cell) {
            Some(r) if r.run.id == run_id => Ok(()),
            _ => Err(StoreError::AlreadyExists(format!(
                "cell {cell:?} of experiment {experiment_id} has another run, or run {run_id} \
                 belongs to another cell"
            ))),
        }
    }

    /// The experiment's cells and their runs, in grid order (env, algorithm, variant, seed).
    pub async fn experiment_runs(&self, experiment_id: i64) -> Result<Vec<ExperimentRun>> {
        let cols: String = RUN_COLUMNS
            .split(',')
            .map(|c| format!("r.{}", c.trim()))
            .collect::<Vec<_>>()
            .join(", ");
        let rows = sqlx::query(&format!(
            "SELECT e.env AS cell_env, e.algorithm AS cell_algorithm, e.variant AS cell_variant,
                    e.seed AS cell_seed, {cols}
             FROM experiment_runs e JOIN runs r ON r.id = e.run_id
             WHERE e.experiment_id = ?
             ORDER BY e.env, e.algorithm, e.variant, e.seed"
        ))
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(ExperimentRun {
                    cell: Cell {
                        env: row.try_get("cell_env")?,
                        algorithm: row.try_get("cell_algorithm")?,
                        variant: row.try_get("cell_variant")?,
                        seed: to_u64(row.try_get("cell_seed")?, "seed")?,
                    },
                    run: rows::run_from_row(row)?,
                })
            })
            .collect()
    }
}
