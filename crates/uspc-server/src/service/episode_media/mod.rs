//! `PutEpisodeMedia`: an evaluation episode's video, streamed. The header is checked before
//! any byte is taken (`header.rs`); the bytes go to a temporary file in the data directory as
//! they arrive, checked against the declared size at once (`receive.rs`); only a whole file
//! that begins like an MP4 is renamed into place (`file.rs`) and then recorded in SQLite, so a
//! row never names a file a crash lost. A refused, cancelled or cut stream removes its
//! temporary file; one a crash leaves is removed by the run's next upload. A re-sent upload
//! returns the stored row and writes nothing. Retention then keeps the videos of the run's
//! newest `--keep-checkpoints` evaluation rounds and removes the others' files.

mod file;
mod header;
mod receive;

pub use self::file::{relative_path, run_dir, TEMP_SUFFIX};
pub use self::header::{CONTENT_TYPE, MAX_CHUNK_BYTES, MAX_MEDIA_BYTES};

use tokio_stream::Stream;
use tonic::Status;

use uspc_store::{MediaRow, NewMedia, RunRow};

use self::file::TempFile;
use super::error::ServiceResult;
use super::registry::Registry;
use crate::proto;

/// Receives, checks, stores and records one upload; then applies the run's retention.
pub async fn put<S>(reg: &Registry, mut inbound: S) -> ServiceResult<proto::MediaInfo>
where
    S: Stream<Item = Result<proto::MediaChunk, Status>> + Unpin,
{
    let h = receive::header(&mut inbound).await?;
    header::check(&h)?;
    let run = reg.store().get_run_by_name(&h.run).await?;
    // A re-sent upload is answered before its bytes are taken.
    if let Some(row) = stored(reg, &run, &h).await? {
        return Ok(info(&row, true));
    }
    let mut temp = TempFile::create(&reg.config().data_dir, run.id).await?;
    if let Err(e) = receive::data(&mut inbound, h.size, &mut temp).await {
        temp.discard().await;
        return Err(e);
    }
    // One upload at a time from here: the duplicate check, the rename and the row belong
    // together.
    let _turn = reg.media_turn().lock().await;
    if let Some(row) = stored(reg, &run, &h).await? {
        temp.discard().await;
        return Ok(info(&row, true));
    }
    let row = record(reg, &run, &h, temp).await?;
    let pruned = reg
        .store()
        .prune_media(run.id, reg.config().retention.keep)
        .await?;
    let dir = &reg.config().data_dir;
    file::remove(dir, pruned.into_iter().map(|r| r.media.path).collect()).await;
    Ok(info(&row, false))
}

/// Renames the file into place and records its row (removing the file if the row fails).
async fn record(
    reg: &Registry,
    run: &RunRow,
    h: &proto::MediaHeader,
    temp: TempFile,
) -> ServiceResult<MediaRow> {
    let dir = &reg.config().data_dir;
    let rel = relative_path(run.id, h.round_env_step, h.episode, &h.worker_id);
    temp.commit(dir.file(&rel)).await?;
    let new = NewMedia {
        run_id: run.id,
        worker_id: h.worker_id.clone(),
        round_env_step: h.round_env_step,
        model_version: h.model_version,
        episode: h.episode,
        content_type: h.content_type.clone(),
        steps: h.steps,
        reward: h.reward,
        cost: h.cost,
        path: rel.clone(),
        bytes: h.size,
    };
    match reg.store().insert_media(&new).await {
        Ok((row, _)) => Ok(row),
        Err(e) => {
            file::remove(dir, vec![rel]).await;
            Err(e.into())
        }
    }
}

async fn stored(
    reg: &Registry,
    run: &RunRow,
    h: &proto::MediaHeader,
) -> ServiceResult<Option<MediaRow>> {
    let key = (run.id, h.worker_id.as_str(), h.round_env_step, h.episode);
    Ok(reg.store().media_by_key(key.0, key.1, key.2, key.3).await?)
}

fn info(row: &MediaRow, duplicate: bool) -> proto::MediaInfo {
    proto::MediaInfo {
        id: row.id,
        bytes: row.media.bytes,
        duplicate,
    }
}
