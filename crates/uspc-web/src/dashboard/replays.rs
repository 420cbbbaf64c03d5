//! Episode replays on the dashboard: the replay view (`/runs/{id}/replays/{rid}`), the file as
//! a download (`/runs/{id}/replays/{rid}.json`), and the view's script (`/static/replay.js`).
//!
//! The view is the one page that runs a script, so it is the one page whose
//! Content-Security-Policy allows one: [`VIEW_CSP`] allows scripts from this origin only (no
//! inline script, no `eval`), and the router's middleware keeps a policy a handler set. The
//! page works without the script: the picture numbers the steps and a table lists them all.
//!
//! A replay is looked up within its run only, so another run's replay id is a 404. The file is
//! read from the data directory the store records; a missing or damaged one is a 500 whose
//! message says which and names no path (the details go to the log).

use std::io::Read;
use std::path::{Path, PathBuf};

use axum::extract::rejection::PathRejection;
use axum::extract::{Path as UrlPath, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::de::IgnoredAny;

use super::data::ReplayInfo;
use super::stored_file::{self, io_fault, FileFault};
use super::views::replays::{replay_page, ReplayPage};
use super::{parse_id, run_by_id, AppState, DashboardError, Result};
use crate::replay::{Replay, ReplayError};
use uspc_store::{ReplayRow, RunRow};

/// Where the view's script is served.
pub const SCRIPT_PATH: &str = "/static/replay.js";

/// The view's script, built into the binary so the dashboard needs no files of its own.
pub const SCRIPT: &str = include_str!("../../static/replay.js");

/// The replay view's policy: the dashboard's own (no remote assets, no framing) plus scripts
/// from this origin, which is only [`SCRIPT_PATH`].
pub const VIEW_CSP: &str = "default-src 'none'; script-src 'self'; style-src 'unsafe-inline'; \
     img-src 'self' data:; form-action 'self'; base-uri 'none'; frame-ancestors 'none'";

/// Largest file read: the service writes at most 8 MiB; anything far larger is not its file.
const MAX_FILE_BYTES: u64 = 64 << 20;

/// What a replay URL asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wanted {
    /// `{rid}`: the view.
    View(i64),
    /// `{rid}.json`: the file.
    Json(i64),
}

/// `{rid}` or `{rid}.json` (one route: the router cannot match a suffix after a parameter).
fn parse_wanted(s: &str) -> Result<Wanted> {
    let (id, json) = match s.strip_suffix(".json") {
        Some(id) => (id, true),
        None => (s, false),
    };
    let bad = || {
        DashboardError::BadRequest(format!(
            "Replay ids are numbers: /runs/ID/replays/N or /runs/ID/replays/N.json, not {s:?}."
        ))
    };
    // The run id's rule (digits fitting an i64), with this route's message.
    let id = parse_id(id).map_err(|_| bad())?;
    Ok(if json {
        Wanted::Json(id)
    } else {
        Wanted::View(id)
    })
}

impl FileFault {
    /// Logs the details and gives the user's error.
    fn report(self, id: i64) -> DashboardError {
        tracing::error!(replay = id, error = %self, "replay file unavailable");
        DashboardError::File(self.public("replay", id))
    }
}

/// The row's file under `dir`, checked against the row's size.
pub fn read_file(dir: Option<&Path>, row: &ReplayRow) -> std::result::Result<Vec<u8>, FileFault> {
    let (mut file, path) = stored_file::open(dir, &row.replay.path, row.replay.bytes)?;
    if row.replay.bytes > MAX_FILE_BYTES {
        return Err(FileFault::Size {
            path,
            found: row.replay.bytes,
            recorded: row.replay.bytes,
        });
    }
    let mut bytes = Vec::new();
    file.read_to_end(&mut bytes)
        .map_err(|e| io_fault(&path, e))?;
    Ok(bytes)
}

/// A file that is whole but not a replay this dashboard can show.
fn damaged(row: &ReplayRow, e: ReplayError) -> FileFault {
    FileFault::Damaged(PathBuf::from(&row.replay.path), e.to_string())
}

/// `/runs/{id}/replays/{rid}` and `/runs/{id}/replays/{rid}.json`.
pub(super) async fn replay(
    State(st): State<AppState>,
    ids: std::result::Result<UrlPath<(String, String)>, PathRejection>,
) -> Result<Response> {
    let UrlPath((run_key, rid)) =
        ids.map_err(|e| DashboardError::BadRequest(format!("bad replay path: {}", e.body_text())))?;
    let run = run_by_id(&st.store, &run_key).await?;
    let wanted = parse_wanted(&rid)?;
    let id = match wanted {
        Wanted::View(id) | Wanted::Json(id) => id,
    };
    let row =
        st.store.replay(run.id, id).await?.ok_or_else(|| {
            DashboardError::NotFound(format!("Run {} has no replay {id}.", run.id))
        })?;
    let dir = st.store.data_dir().await?;
    // Reading, parsing and drawing a file of thousands of steps is blocking work.
    let answer = tokio::task::spawn_blocking(move || match wanted {
        Wanted::View(_) => view(&run, &row, dir.as_deref()),
        Wanted::Json(_) => download(&row, dir.as_deref()),
    });
    answer
        .await
        .map_err(|e| DashboardError::Internal(format!("serving a replay: {e}")))?
}

/// The view: 200 with the picture, or 500 with the fault's message in its place.
fn view(run: &RunRow, row: &ReplayRow, dir: Option<&Path>) -> Result<Response> {
    let loaded = read_file(dir, row).and_then(|b| Replay::parse(&b).map_err(|e| damaged(row, e)));
    let (file, status) = match &loaded {
        Ok(r) => (Ok(r), StatusCode::OK),
        Err(e) => {
            tracing::error!(replay = row.id, error = %e, "replay file unavailable");
            (
                Err(e.public("replay", row.id)),
                StatusCode::INTERNAL_SERVER_ERROR,
            )
        }
    };
    let info = ReplayInfo::from(row);
    let page = ReplayPage {
        run_id: run.id,
        run_name: &run.name,
        info: &info,
        file,
    };
    let mut resp = (status, replay_page(&page, SCRIPT_PATH)).into_response();
    resp.headers_mut().insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(VIEW_CSP),
    );
    Ok(resp)
}

/// The file's bytes as they are stored, once they are known to be JSON (a file of a newer
/// layout is still served: the download is how to get what the view cannot draw).
fn download(row: &ReplayRow, dir: Option<&Path>) -> Result<Response> {
    let bytes = read_file(dir, row)
        .and_then(|b| match serde_json::from_slice::<IgnoredAny>(&b) {
            Ok(_) => Ok(b),
            Err(e) => Err(damaged(row, ReplayError::Json(e))),
        })
        .map_err(|f| f.report(row.id))?;
    let disposition = format!("attachment; filename=\"{}\"", file_name(row));
    let disposition = HeaderValue::from_str(&disposition)
        .unwrap_or_else(|_| HeaderValue::from_static("attachment"));
    Ok((
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            ),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        bytes,
    )
        .into_response())
}

/// The download's name: the run id and the episode, numbers and fixed words only (no
/// escaping needed in the header).
pub fn file_name(row: &ReplayRow) -> String {
    let r = &row.replay;
    let shield = if r.shielded { "-shielded" } else { "" };
    format!(
        "run-{}-replay-{}-step-{}-episode-{}-{}{shield}.json",
        r.run_id,
        row.id,
        r.round_env_step,
        r.episode,
        r.pick.as_str()
    )
}

/// `/static/replay.js`.
pub(super) async fn script() -> Response {
    super::script_response(SCRIPT)
}

#[cfg(test)]
mod tests;
