//! Episode videos on the dashboard: the video view (`/runs/{id}/media/{mid}`), the file
//! (`/runs/{id}/media/{mid}.mp4`, with byte ranges so the player can seek) and the view's
//! script (`/static/media.js`).
//!
//! The view's Content-Security-Policy adds to the dashboard's own `media-src 'self'` (the
//! player loads the file from this origin) and `script-src 'self'` (its script, which only
//! marks on the element whether the browser could decode the file); the router's middleware
//! keeps a policy a handler set.
//!
//! A video is looked up within its run only, so another run's id is a 404. A missing or
//! damaged file is a 500 whose message says which and names no path (the details go to the
//! log).

mod file;
pub mod range;

use std::path::PathBuf;

use axum::extract::rejection::PathRejection;
use axum::extract::{Path as UrlPath, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use super::data::MediaInfo;
use super::views::media::{media_page, MediaPage};
use super::{parse_id, run_by_id, AppState, DashboardError, Result};
use range::Answer;
use uspc_store::MediaRow;

pub use super::stored_file::FileFault;

/// Where the view's script is served.
pub const SCRIPT_PATH: &str = "/static/media.js";

/// The view's script, built into the binary.
pub const SCRIPT: &str = include_str!("../../../static/media.js");

/// The video view's policy: the dashboard's own plus media and scripts from this origin.
pub const VIEW_CSP: &str = "default-src 'none'; media-src 'self'; script-src 'self'; \
     style-src 'unsafe-inline'; img-src 'self' data:; form-action 'self'; base-uri 'none'; \
     frame-ancestors 'none'";

/// What a video URL asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wanted {
    /// `{mid}`: the view.
    View(i64),
    /// `{mid}.mp4`: the file.
    File(i64),
}

/// `{mid}` or `{mid}.mp4` (one route: the router cannot match a suffix after a parameter).
fn parse_wanted(s: &str) -> Result<Wanted> {
    let (id, file) = match s.strip_suffix(".mp4") {
        Some(id) => (id, true),
        None => (s, false),
    };
    let id = parse_id(id).map_err(|_| {
        DashboardError::BadRequest(format!(
            "Video ids are numbers: /runs/ID/media/N or /runs/ID/media/N.mp4, not {s:?}."
        ))
    })?;
    Ok(if file {
        Wanted::File(id)
    } else {
        Wanted::View(id)
    })
}

/// `/runs/{id}/media/{mid}` and `/runs/{id}/media/{mid}.mp4`.
pub(super) async fn media(
    State(st): State<AppState>,
    ids: std::result::Result<UrlPath<(String, String)>, PathRejection>,
    headers: HeaderMap,
) -> Result<Response> {
    let UrlPath((run_key, mid)) =
        ids.map_err(|e| DashboardError::BadRequest(format!("bad video path: {}", e.body_text())))?;
    let run = run_by_id(&st.store, &run_key).await?;
    let wanted = parse_wanted(&mid)?;
    let id = match wanted {
        Wanted::View(id) | Wanted::File(id) => id,
    };
    let row =
        st.store.media(run.id, id).await?.ok_or_else(|| {
            DashboardError::NotFound(format!("Run {} has no video {id}.", run.id))
        })?;
    let dir = st.store.data_dir().await?;
    let range = headers
        .get(header::RANGE)
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    // Opening and reading the file is blocking work.
    let answer = tokio::task::spawn_blocking(move || match wanted {
        Wanted::View(_) => Ok(view(&run.name, &row, dir)),
        Wanted::File(_) => bytes(&row, dir, range.as_deref()),
    });
    answer
        .await
        .map_err(|e| DashboardError::Internal(format!("serving a video: {e}")))?
}

/// The view: 200 with the player, or 500 with the fault's message in its place.
fn view(run_name: &str, row: &MediaRow, dir: Option<PathBuf>) -> Response {
    let (file, status) = match file::open(dir.as_deref(), row) {
        Ok(_) => (Ok(()), StatusCode::OK),
        Err(e) => {
            tracing::error!(video = row.id, error = %e, "video file unavailable");
            (
                Err(e.public("video", row.id)),
                StatusCode::INTERNAL_SERVER_ERROR,
            )
        }
    };
    let info = MediaInfo::from(row);
    let page = MediaPage {
        run_id: row.media.run_id,
        run_name,
        info: &info,
        file,
    };
    let mut resp = (status, media_page(&page, SCRIPT_PATH)).into_response();
    resp.headers_mut().insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(VIEW_CSP),
    );
    resp
}

/// The file's bytes, whole or the one range asked for (blocking).
fn bytes(row: &MediaRow, dir: Option<PathBuf>, range: Option<&str>) -> Result<Response> {
    let report = |f: FileFault| {
        tracing::error!(video = row.id, error = %f, "video file unavailable");
        DashboardError::File(f.public("video", row.id))
    };
    let opened = file::open(dir.as_deref(), row).map_err(report)?;
    let len = opened.len;
    let (status, start, end) = match range::resolve(range, len) {
        Answer::Whole => (StatusCode::OK, 0, len.saturating_sub(1)),
        Answer::Part { start, end } => (StatusCode::PARTIAL_CONTENT, start, end),
        Answer::Unsatisfiable => return Ok(unsatisfiable(len)),
    };
    let body = opened.read(start, end).map_err(report)?;
    let mut resp = (status, body).into_response();
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static("video/mp4"));
    h.insert(header::ACCEPT_RANGES, HeaderValue::from_static("bytes"));
    if status == StatusCode::PARTIAL_CONTENT {
        h.insert(
            header::CONTENT_RANGE,
            content_range(&format!("bytes {start}-{end}/{len}")),
        );
    }
    Ok(resp)
}

/// 416, with the file's length as RFC 9110 asks.
fn unsatisfiable(len: u64) -> Response {
    let mut resp = (
        StatusCode::RANGE_NOT_SATISFIABLE,
        format!("No byte of the range is in this {len}-byte file.\n"),
    )
        .into_response();
    let h = resp.headers_mut();
    h.insert(header::ACCEPT_RANGES, HeaderValue::from_static("bytes"));
    h.insert(
        header::CONTENT_RANGE,
        content_range(&format!("bytes */{len}")),
    );
    resp
}

/// Digits, spaces, `-`, `/` and `*` only: always a valid header value.
fn content_range(s: &str) -> HeaderValue {
    HeaderValue::from_str(s).unwrap_or_else(|_| HeaderValue::from_static("bytes */0"))
}

/// `/static/media.js`.
pub(super) async fn script() -> Response {
    super::script_response(SCRIPT)
}

#[cfg(test)]
mod tests;
