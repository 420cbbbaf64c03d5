//! `PutReplay`: an evaluation episode's trajectory kept for the dashboard. The upload is
//! checked whole against its run (`check.rs`), written as a JSON file in the data directory
//! (`file.rs`, atomically and flushed), and only then recorded in SQLite, so a row never names
//! a file a crash lost (a crash between the two leaves an unnamed file, rewritten by a resend).
//! A re-sent upload returns the stored row and writes nothing. Retention then keeps the
//! replays of the run's newest `--keep-checkpoints` evaluation rounds and removes the others'
//! files.

mod check;
mod file;
#[cfg(test)]
mod tests;

pub use self::check::{MAX_CIRCLES, MAX_STEPS, MAX_UPLOAD_BYTES};
pub use self::file::relative_path;

use uspc_core::config::Config;
use uspc_store::{NewReplay, ReplayRow, RunRow};

use self::check::Checked;
use self::file::RunFacts;
use super::error::{ServiceError, ServiceResult};
use super::plan::EnvSpecJson;
use super::registry::Registry;
use crate::proto;

/// Checks, writes and records one upload; then applies the run's retention.
pub async fn put(reg: &Registry, up: proto::ReplayUpload) -> ServiceResult<proto::ReplayInfo> {
    let row = reg.store().get_run_by_name(&up.run).await?;
    let env: EnvSpecJson = serde_json::from_value(row.env_spec.clone())
        .map_err(|e| ServiceError::internal("reading the run's environment", e))?;
    let checked = check::upload(&up, &env)?;
    let rel = relative_path(
        row.id,
        up.round_env_step,
        up.episode,
        checked.pick,
        up.shielded,
    );
    // One upload at a time: the duplicate check, the file and the row belong together.
    let _turn = reg.replay_turn().lock().await;
    if let Some(stored) = stored(reg, &row, &up, &checked, &rel).await? {
        return Ok(info(&stored, true));
    }
    let new = NewReplay {
        run_id: row.id,
        worker_id: up.worker_id.clone(),
        round_env_step: up.round_env_step,
        model_version: up.model_version,
        episode: up.episode,
        pick: checked.pick,
        shielded: up.shielded,
        steps: checked.steps as u64,
        reward: checked.reward,
        cost: checked.cost,
        path: rel.clone(),
        bytes: 0,
    };
    let bytes = write_file(reg, &row, &env, up, checked, &rel).await?;
    let recorded = reg.store().insert_replay(&NewReplay { bytes, ..new }).await;
    let (stored, _) = match recorded {
        Ok(r) => r,
        Err(e) => {
            remove_files(reg, vec![rel]).await;
            return Err(e.into());
        }
    };
    let pruned = reg
        .store()
        .prune_replays(row.id, reg.config().retention.keep)
        .await?;
    remove_files(reg, pruned.into_iter().map(|r| r.replay.path).collect()).await;
    Ok(info(&stored, false))
}

fn info(row: &ReplayRow, duplicate: bool) -> proto::ReplayInfo {
    proto::ReplayInfo {
        id: row.id,
        bytes: row.replay.bytes,
        duplicate,
    }
}

/// The stored row of a re-sent upload; ALREADY_EXISTS when another worker's replay has its
/// file name (the same round, episode, pick and shield flag).
async fn stored(
    reg: &Registry,
    row: &RunRow,
    up: &proto::ReplayUpload,
    checked: &Checked,
    rel: &str,
) -> ServiceResult<Option<ReplayRow>> {
    let rows = reg.store().replays(row.id).await?;
    let Some(same) = rows.into_iter().find(|r| r.replay.path == rel) else {
        return Ok(None);
    };
    let r = &same.replay;
    let key = (
        &r.worker_id,
        r.round_env_step,
        r.episode,
        r.pick,
        r.shielded,
    );
    if key
        != (
            &up.worker_id,
            up.round_env_step,
            up.episode,
            checked.pick,
            up.shielded,
        )
    {
        return Err(ServiceError::AlreadyExists(format!(
            "worker {:?} stored the {} replay of episode {} of the round at step {} already",
            r.worker_id, r.pick, r.episode, r.round_env_step
        )));
    }
    Ok(Some(same))
}

/// Encodes and writes the file on the blocking pool; its size.
async fn write_file(
    reg: &Registry,
    row: &RunRow,
    env: &EnvSpecJson,
    up: proto::ReplayUpload,
    checked: Checked,
    rel: &str,
) -> ServiceResult<u64> {
    let dir = reg.config().data_dir.clone();
    let name = row.name.clone();
    let cost_limit = first_cost_limit(row, env);
    let act_dim = env.act_low.len();
    let rel = rel.to_string();
    let written = tokio::task::spawn_blocking(move || {
        let facts = RunFacts {
            name: &name,
            cost_limit,
            act_dim,
        };
        let bytes = file::encode(&up, &facts, checked.pick)
            .map_err(|e| ServiceError::internal("encoding a replay", e))?;
        file::write(&dir, &rel, &bytes)
            .map_err(|e| ServiceError::internal(&format!("writing replay {rel}"), e))?;
        Ok::<_, ServiceError>(bytes.len() as u64)
    })
    .await;
    written.map_err(|e| ServiceError::internal("the replay writer", e))?
}

/// The run's first cost limit as its learner resolved it (the config's, else the env's).
fn first_cost_limit(row: &RunRow, env: &EnvSpecJson) -> f64 {
    serde_json::from_value::<Config>(row.config.clone())
        .ok()
        .and_then(|c| c.cost_limits(&env.cost_limits, env.num_costs).ok())
        .and_then(|limits| limits.first().copied())
        .or_else(|| env.cost_limits.first().copied())
        .unwrap_or(0.0)
}

/// Removes replay files on the blocking pool (failures are logged).
async fn remove_files(reg: &Registry, rels: Vec<String>) {
    if rels.is_empty() {
        return;
    }
    let dir = reg.config().data_dir.clone();
    if let Err(err) = tokio::task::spawn_blocking(move || file::remove(&dir, &rels)).await {
        tracing::warn!(%err, "could not remove replay files");
    }
}
