//! What episode replays and episode videos share: a run's rows kept by evaluation round
//! (`round_env_step`), listed in one order, read one by id, counted, and pruned to the newest
//! rounds. Each table says how through a [`RoundTable`]; the SQL is written once here.

use sqlx::sqlite::SqliteRow;

use super::{to_i64, to_u64, Result, Store};

/// One table of per-round rows and how to read them.
pub(crate) struct RoundTable<T> {
    /// The table's name (a constant of this crate, never user input).
    pub table: &'static str,
    /// `SELECT <columns> FROM <table>`.
    pub select: &'static str,
    /// The listing order, `ORDER BY ...`.
    pub order: &'static str,
    /// What the rows are, for error messages ("replay", "media").
    pub what: &'static str,
    /// Reads one row.
    pub parse: fn(&SqliteRow) -> Result<T>,
}

impl Store {
    /// A run's rows in listing order. An unknown run is `NotFound`.
    pub(crate) async fn round_rows<T>(&self, t: &RoundTable<T>, run_id: i64) -> Result<Vec<T>> {
        self.ensure_run(run_id).await?;
        let rows = sqlx::query(&format!("{} WHERE run_id = ? {}", t.select, t.order))
            .bind(run_id)
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(t.parse).collect()
    }

    /// The run's row with this id; `None` if the run has no such row (or there is no run).
    pub(crate) async fn round_row<T>(
        &self,
        t: &RoundTable<T>,
        run_id: i64,
        id: i64,
    ) -> Result<Option<T>> {
        let row = sqlx::query(&format!("{} WHERE run_id = ? AND id = ?", t.select))
            .bind(run_id)
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(t.parse).transpose()
    }

    /// How many rows the run has. An unknown run is `NotFound`.
    pub(crate) async fn round_count<T>(&self, t: &RoundTable<T>, run_id: i64) -> Result<u64> {
        self.ensure_run(run_id).await?;
        let sql = format!("SELECT COUNT(*) FROM {} WHERE run_id = ?", t.table);
        let n: i64 = sqlx::query_scalar(&sql)
            .bind(run_id)
            .fetch_one(&self.pool)
            .await?;
        to_u64(n, &format!("{} count", t.what))
    }

    /// Deletes the rows of all but the newest `keep` distinct rounds (0 keeps all); returns
    /// the deleted rows in listing order (their files are the caller's to remove).
    pub(crate) async fn prune_rounds<T>(
        &self,
        t: &RoundTable<T>,
        run_id: i64,
        keep: usize,
    ) -> Result<Vec<T>> {
        self.ensure_run(run_id).await?;
        if keep == 0 {
            return Ok(Vec::new());
        }
        let offset = to_i64(keep as u64 - 1, &format!("{} rounds kept", t.what))?;
        let mut tx = self.pool.begin().await?;
        // The oldest round kept: the keep-th newest; none means fewer rounds than that.
        let oldest_kept: Option<i64> = sqlx::query_scalar(&format!(
            "SELECT DISTINCT round_env_step FROM {} WHERE run_id = ?
             ORDER BY round_env_step DESC LIMIT 1 OFFSET ?",
            t.table
        ))
        .bind(run_id)
        .bind(offset)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(oldest_kept) = oldest_kept else {
            return Ok(Vec::new());
        };
        let doomed = sqlx::query(&format!(
            "{} WHERE run_id = ? AND round_env_step < ? {}",
            t.select, t.order
        ))
        .bind(run_id)
        .bind(oldest_kept)
        .fetch_all(&mut *tx)
        .await?;
        let delete = format!(
            "DELETE FROM {} WHERE run_id = ? AND round_env_step < ?",
            t.table
        );
        sqlx::query(&delete)
            .bind(run_id)
            .bind(oldest_kept)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        doomed.iter().map(t.parse).collect()
    }
}

/// What the replay and media tables' tests share.
#[cfg(test)]
pub(crate) mod test_support {
    use crate::{NewRun, Store};

    /// A fresh store file holding one run: the directory (kept alive), the store, the run's id.
    pub(crate) async fn store_with_run() -> (tempfile::TempDir, Store, i64) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path().join("s.db")).await.unwrap();
        let run = NewRun {
            name: "r".into(),
            algorithm: "td3lag".into(),
            env_spec: serde_json::json!({}),
            config: serde_json::json!({}),
            seed: 0,
        };
        let id = store.create_run(run).await.unwrap().id;
        (dir, store, id)
    }
}
