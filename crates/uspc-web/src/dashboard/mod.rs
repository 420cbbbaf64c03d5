//! The web dashboard served by `uspc serve` on its own port: which runs stay safe, at a glance.
//!
//! Routes (HTML unless noted; `Accept: application/json` on `/runs` and `/runs/{id}` gives
//! the JSON of `/api/...`):
//!
//! | route | what |
//! |---|---|
//! | `/runs` | every run: status, counters, violation rates, last-10 means, λ, checkpoint, steps/s; `?sort=&dir=`, `?status=` |
//! | `/runs/{id}` | one run by numeric id: stats, SVG charts, replays and videos by evaluation round, checkpoints, env spec and config |
//! | `/runs/{id}/replays/{rid}` | one kept evaluation episode ([`replays`]): its picture, a slider over the steps (`#step=K` picks the first shown) and a table of every step; 404 for another run's replay, 500 naming the fault for a missing or damaged file |
//! | `/runs/{id}/replays/{rid}.json` | the replay file as stored (`application/json`, an attachment) |
//! | `/static/replay.js` | the replay view's script (built in) |
//! | `/runs/{id}/media/{mid}` | one uploaded evaluation episode video ([`media`]): a `<video>` player and its numbers; 404 for another run's video, 500 naming the fault for a missing or damaged file |
//! | `/runs/{id}/media/{mid}.mp4` | the MP4 file (`video/mp4`), with single byte ranges (206, `Content-Range`; 416 when unsatisfiable) |
//! | `/static/media.js` | the video view's script (built in): marks whether the browser decoded the file |
//! | `/runs/by-name/{name}` | 303 to the run with exactly this name (no trimming); `/api/runs/by-name/{name}` likewise |
//! | `/runs/{id}/episodes.csv`, `/runs/{id}/metrics.csv` | CSV export (`?eval=true|false` for episodes), text cells spreadsheet-safe |
//! | `/experiments`, `/experiments/{name}` | experiments; one's Table-1 summary, comparisons with the base algorithms and plots (`crate::report`) |
//! | `/compare?runs=1,2&name=NAME` | reward, cost and rolling violation rate of several runs overlaid: `runs` takes ids (comma lists too), each `name` one exact name |
//! | `/api/runs`, `/api/runs/{id}` | JSON |
//! | `/metrics` | Prometheus / OpenMetrics text, built per scrape from the store |
//! | `/healthz` | `ok` when the store answers |
//! | `/login`, `/logout` | only with `--token`: the token form, the session cookie |
//!
//! Access ([`access`]): every route but `/healthz` answers only loopback `Host` names and
//! those of `--http-allowed-hosts` (others get 421), and with `--token` only requests with the
//! bearer token or the login cookie (pages redirect to `/login`, the rest get 401); an address
//! that sent too many wrong tokens gets 429 for a while.
//!
//! Every response carries `Content-Security-Policy`: no script at all, except on the replay
//! view, whose handler sets [`replays::VIEW_CSP`] (scripts from this origin only), and the
//! video view, whose handler sets [`media::VIEW_CSP`] (media and scripts from this origin
//! only); the middleware keeps a handler's policy.
//!
//! Every page is read from the [`Store`] per request, so the dashboard holds no state of its
//! own beyond a request counter, and shows whatever the service (or any other writer) stored.

pub mod access;
pub mod charts;
pub mod csv;
pub mod data;
mod https;
mod login;
pub mod media;
pub mod prom;
pub mod replays;
pub mod stored_file;
pub mod views;

use std::future::Future;
use std::sync::Arc;

use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{FromRef, MatchedPath, Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde_json::json;

use uspc_store::{RunRow, Store, StoreError};

use crate::report::BaseOf;
use access::Access;
use data::{Curves, ListQuery, RunSummary};

/// Most runs one comparison overlays (more would be an unreadable chart).
pub const MAX_COMPARE: usize = 12;

/// Why a request failed; each maps to an HTTP status and an error page (or JSON body).
#[derive(Debug, thiserror::Error)]
pub enum DashboardError {
    /// No such run (or page): 404.
    #[error("{0}")]
    NotFound(String),
    /// A malformed query or path: 400.
    #[error("{0}")]
    BadRequest(String),
    /// The store failed: 500, with a generic message (details go to the log only).
    #[error("store failure: {0}")]
    Store(StoreError),
    /// Rendering failed (Prometheus encoding): 500.
    #[error("internal error: {0}")]
    Internal(String),
    /// A stored file is missing or damaged: 500 with this message, which names no path (the
    /// details are logged where it is made).
    #[error("{0}")]
    File(String),
}

impl From<StoreError> for DashboardError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound(what) => DashboardError::NotFound(format!("{what} not found")),
            other => DashboardError::Store(other),
        }
    }
}

impl DashboardError {
    /// The HTTP status of this error.
    pub fn status(&self) -> StatusCode {
        match self {
            DashboardError::NotFound(_) => StatusCode::NOT_FOUND,
            DashboardError::BadRequest(_) => StatusCode::BAD_REQUEST,
            DashboardError::Store(_) | DashboardError::Internal(_) | DashboardError::File(_) => {
                StatusCode::INTERNAL_SERVER_ERROR
            }
        }
    }

    /// What the user is told: the message for 4xx and file faults, a generic line for the
    /// store's and internal failures.
    fn public_message(&self) -> String {
        match self {
            DashboardError::NotFound(m)
            | DashboardError::BadRequest(m)
            | DashboardError::File(m) => m.clone(),
            DashboardError::Store(_) | DashboardError::Internal(_) => {
                "The dashboard could not read the run store. The error has been logged.".into()
            }
        }
    }

    fn log(&self) {
        if self.status().is_server_error() {
            tracing::error!(error = %self, "dashboard request failed");
        }
    }

    /// The error as a JSON response (`{"error": ..., "status": ...}`), for the API routes.
    fn into_json(self) -> Response {
        self.log();
        let status = self.status();
        let body = json!({"error": self.public_message(), "status": status.as_u16()});
        (status, Json(body)).into_response()
    }
}

impl IntoResponse for DashboardError {
    fn into_response(self) -> Response {
        self.log();
        let status = self.status();
        let page = views::error_page(
            status.as_u16(),
            status.canonical_reason().unwrap_or("Error"),
            &self.public_message(),
        );
        (status, page).into_response()
    }
}

/// A [`DashboardError`] answered as JSON.
struct ApiError(DashboardError);

impl From<DashboardError> for ApiError {
    fn from(e: DashboardError) -> Self {
        ApiError(e)
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        ApiError(e.into())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        self.0.into_json()
    }
}

type Result<T, E = DashboardError> = std::result::Result<T, E>;

/// Shared by all handlers.
#[derive(Clone)]
struct AppState {
    store: Store,
    requests: prom::RequestCounter,
    access: Arc<Access>,
    base_of: BaseOf,
}

impl FromRef<AppState> for Arc<Access> {
    fn from_ref(s: &AppState) -> Self {
        s.access.clone()
    }
}

/// The dashboard's routes over `store` for loopback hosts, without a login; `base_of` pairs
/// an experiment's algorithms with their bases (`uspc_core::Algorithm::base_of_name`).
pub fn router(store: Store, base_of: BaseOf) -> Router {
    router_with(store, Access::local(), base_of)
}

/// The dashboard's routes over `store` under `access`; the server serves it on its own port.
pub fn router_with(store: Store, access: Access, base_of: BaseOf) -> Router {
    let state = AppState {
        store,
        base_of,
        requests: prom::RequestCounter::default(),
        access: Arc::new(access),
    };
    Router::new()
        .route("/", get(|| async { Redirect::to("/runs") }))
        .route("/runs", get(runs_html))
        .route("/runs/{id}", get(run_html))
        .route("/runs/by-name/{name}", get(run_by_name_html))
        .route("/api/runs/by-name/{name}", get(run_by_name_json))
        .route("/runs/{id}/episodes.csv", get(episodes_csv))
        .route("/runs/{id}/metrics.csv", get(metrics_csv))
        .route("/runs/{id}/replays/{rid}", get(replays::replay))
        .route(replays::SCRIPT_PATH, get(replays::script))
        .route("/runs/{id}/media/{mid}", get(media::media))
        .route(media::SCRIPT_PATH, get(media::script))
        .route("/api/runs", get(runs_json))
        .route("/api/runs/{id}", get(run_json))
        .route("/compare", get(compare))
        .route("/experiments", get(experiments_html))
        .route("/experiments/{name}", get(experiment_html))
        .route("/metrics", get(metrics))
        .route("/healthz", get(healthz))
        .merge(login::routes(&state.access))
        .fallback(not_found)
        // Outermost last: count and add headers, then refuse other hosts, then check login.
        .layer(middleware::from_fn_with_state(
            state.access.clone(),
            access::require_login,
        ))
        .layer(middleware::from_fn_with_state(
            state.access.clone(),
            access::check_host,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            count_requests,
        ))
        .with_state(state)
}

/// Serves the dashboard on `listener` (over TLS when `tls` is given) until `shutdown`
/// completes, then finishes the requests in flight (graceful shutdown).
pub async fn serve(
    listener: tokio::net::TcpListener,
    store: Store,
    access: Access,
    base_of: BaseOf,
    tls: Option<axum_server::tls_rustls::RustlsConfig>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    if let Ok(addr) = listener.local_addr() {
        tracing::info!(%addr, tls = tls.is_some(), "dashboard listening");
    }
    let app = router_with(store, access, base_of);
    match tls {
        Some(tls) => https::serve_https(listener, app, tls, shutdown).await,
        // The peer address reaches the handlers for the wrong-token budget.
        None => {
            axum::serve(
                listener,
                app.into_make_service_with_connect_info::<std::net::SocketAddr>(),
            )
            .with_graceful_shutdown(shutdown)
            .await
        }
    }
}

/// Pages need no script (but the replay and video views, which set their own), no remote
/// asset and no framing; forbidding them means even a markup injection that slipped past the
/// templates' escaping could not run code.
const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; style-src 'unsafe-inline'; \
     img-src 'self' data:; form-action 'self'; base-uri 'none'; frame-ancestors 'none'";

/// Counts every request by route template and status for `/metrics`, and adds the security
/// headers to every response; a handler's own policy is kept (the replay view's, which allows
/// its script), every other response gets [`CONTENT_SECURITY_POLICY`].
async fn count_requests(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let mut resp = next.run(req).await;
    state.requests.inc(&route, resp.status().as_u16());
    let h = resp.headers_mut();
    h.entry(header::CONTENT_SECURITY_POLICY)
        .or_insert(HeaderValue::from_static(CONTENT_SECURITY_POLICY));
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    resp
}

/// The page scripts' cache lifetime: an upgraded dashboard's script reaches browsers within it.
const SCRIPT_CACHE: &str = "public, max-age=3600";

/// A page script built into the binary, as `/static/...` serves it.
fn script_response(body: &'static str) -> Response {
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/javascript; charset=utf-8"),
            ),
            (
                header::CACHE_CONTROL,
                HeaderValue::from_static(SCRIPT_CACHE),
            ),
        ],
        body,
    )
        .into_response()
}

async fn not_found() -> DashboardError {
    DashboardError::NotFound("No such page.".into())
}

/// Whether the client asked for JSON rather than HTML (browsers list text/html first).
pub(crate) fn wants_json(headers: &HeaderMap) -> bool {
    headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.contains("application/json") && !v.contains("text/html"))
}

/// Query pairs, or a 400 for a query string that is not `application/x-www-form-urlencoded`.
fn query_pairs(
    q: std::result::Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Vec<(String, String)>> {
    q.map(|Query(p)| p)
        .map_err(|e| DashboardError::BadRequest(format!("bad query string: {}", e.body_text())))
}

/// The run with this numeric id: paths name runs by id only, so a run named `1` can never be
/// mistaken for run 1 (names go through `/runs/by-name/{name}` or `/compare?name=`).
async fn run_by_id(store: &Store, key: &str) -> Result<RunRow> {
    run_numbered(store, parse_id(key)?).await
}

async fn run_numbered(store: &Store, id: i64) -> Result<RunRow> {
    match store.get_run(id).await {
        Err(StoreError::NotFound(_)) => {
            Err(DashboardError::NotFound(format!("No run with id {id}.")))
        }
        other => Ok(other?),
    }
}

/// A run id: ASCII digits that fit an i64; anything else is a 400 that points to the name form.
fn parse_id(key: &str) -> Result<i64> {
    if key.is_empty() || !key.bytes().all(|b| b.is_ascii_digit()) {
        return Err(DashboardError::BadRequest(format!(
            "Run ids are numbers, not {key:?}; look a run up by name with \
             /runs/by-name/NAME or /compare?name=NAME."
        )));
    }
    key.parse()
        .map_err(|_| DashboardError::BadRequest(format!("run id {key:?} is out of range")))
}

/// The run with exactly this name (no trimming, no case folding).
async fn run_by_name(store: &Store, name: &str) -> Result<RunRow> {
    match store.get_run_by_name(name).await {
        Err(StoreError::NotFound(_)) => {
            Err(DashboardError::NotFound(format!("No run named {name:?}.")))
        }
        other => Ok(other?),
    }
}

fn path_id(p: std::result::Result<Path<String>, PathRejection>) -> Result<String> {
    p.map(|Path(id)| id)
        .map_err(|e| DashboardError::BadRequest(format!("bad run id: {}", e.body_text())))
}

/// `/runs/by-name/{name}`: 303 to the run's page by id (one canonical page per run).
async fn run_by_name_html(
    State(st): State<AppState>,
    name: std::result::Result<Path<String>, PathRejection>,
) -> Result<Response> {
    let run = run_by_name(&st.store, &path_id(name)?).await?;
    Ok(Redirect::to(&format!("/runs/{}", run.id)).into_response())
}

/// `/api/runs/by-name/{name}`: 303 to `/api/runs/{id}`.
async fn run_by_name_json(
    State(st): State<AppState>,
    name: std::result::Result<Path<String>, PathRejection>,
) -> Result<Response, ApiError> {
    let run = run_by_name(&st.store, &path_id(name)?).await?;
    Ok(Redirect::to(&format!("/api/runs/{}", run.id)).into_response())
}

/// The filtered, sorted runs and all of them (for the filter counts).
async fn list(
    store: &Store,
    q: std::result::Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<(Vec<RunSummary>, Vec<RunSummary>, ListQuery)> {
    let pairs = query_pairs(q)?;
    let lq = ListQuery::parse(&pairs).map_err(|e| DashboardError::BadRequest(e.to_string()))?;
    let all = data::load_all(store).await?;
    let mut shown = all.clone();
    lq.apply(&mut shown);
    Ok((shown, all, lq))
}

async fn runs_html(
    State(st): State<AppState>,
    headers: HeaderMap,
    q: std::result::Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Response {
    if wants_json(&headers) {
        return runs_json(State(st), q).await.into_response();
    }
    match list(&st.store, q).await {
        Ok((shown, all, lq)) => views::runs_page(&shown, &all, &lq).into_response(),
        Err(e) => e.into_response(),
    }
}

async fn runs_json(
    State(st): State<AppState>,
    q: std::result::Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Response, ApiError> {
    let (shown, _, _) = list(&st.store, q).await?;
    Ok(Json(json!({ "runs": shown })).into_response())
}

async fn run_html(
    State(st): State<AppState>,
    headers: HeaderMap,
    id: std::result::Result<Path<String>, PathRejection>,
) -> Response {
    if wants_json(&headers) {
        return run_json(State(st), id).await.into_response();
    }
    let page = async {
        let run = run_by_id(&st.store, &path_id(id)?).await?;
        let detail = data::load_detail(&st.store, &run).await?;
        let curves = Curves::load(&st.store, run.id).await?;
        Ok::<_, DashboardError>(views::run_page(&detail, &curves))
    };
    match page.await {
        Ok(p) => p.into_response(),
        Err(e) => e.into_response(),
    }
}

async fn run_json(
    State(st): State<AppState>,
    id: std::result::Result<Path<String>, PathRejection>,
) -> Result<Response, ApiError> {
    let run = run_by_id(&st.store, &path_id(id)?).await?;
    let detail = data::load_detail(&st.store, &run).await?;
    Ok(Json(detail).into_response())
}

/// A CSV download named after the run id (ids need no escaping in a header).
fn csv_response(body: String, filename: String) -> Response {
    let disposition = HeaderValue::from_str(&format!("attachment; filename=\"{filename}\""))
        .unwrap_or_else(|_| HeaderValue::from_static("attachment"));
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/csv; charset=utf-8"),
            ),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        body,
    )
        .into_response()
}

/// The `limit` query value: the most recent rows to export (default: all).
fn limit_param(pairs: &[(String, String)]) -> Result<u32> {
    match pairs.iter().rev().find(|(k, _)| k == "limit") {
        None => Ok(u32::MAX),
        Some((_, v)) => v.parse::<u32>().map_err(|_| {
            DashboardError::BadRequest(format!("limit {v:?} is not a non-negative integer"))
        }),
    }
}

async fn episodes_csv(
    State(st): State<AppState>,
    id: std::result::Result<Path<String>, PathRejection>,
    q: std::result::Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Response> {
    let pairs = query_pairs(q)?;
    let eval = match pairs.iter().rev().find(|(k, _)| k == "eval") {
        None => None,
        Some((_, v)) => Some(match v.as_str() {
            "true" | "1" => true,
            "false" | "0" => false,
            _ => {
                return Err(DashboardError::BadRequest(format!(
                    "eval {v:?} must be true or false"
                )))
            }
        }),
    };
    let limit = limit_param(&pairs)?;
    let run = run_by_id(&st.store, &path_id(id)?).await?;
    let rows = st.store.episodes(run.id, limit, eval).await?;
    let num_costs = run
        .env_spec
        .get("num_costs")
        .and_then(serde_json::Value::as_u64)
        .and_then(|n| usize::try_from(n).ok())
        .unwrap_or(0)
        // A corrupt spec must not make every row thousands of columns wide.
        .min(64);
    Ok(csv_response(
        csv::episodes(&rows, num_costs),
        format!("run-{}-episodes.csv", run.id),
    ))
}

async fn metrics_csv(
    State(st): State<AppState>,
    id: std::result::Result<Path<String>, PathRejection>,
    q: std::result::Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Response> {
    let pairs = query_pairs(q)?;
    let limit = limit_param(&pairs)?;
    let run = run_by_id(&st.store, &path_id(id)?).await?;
    let rows = st.store.metrics(run.id, limit).await?;
    Ok(csv_response(
        csv::metrics(&rows),
        format!("run-{}-metrics.csv", run.id),
    ))
}

/// What `/compare` was asked for: run ids and exact names.
#[derive(Debug, PartialEq)]
enum RunKey {
    Id(i64),
    Name(String),
}

/// `runs=1,2` and repeated `runs=ID` (the list's checkbox form) give ids; each `name=NAME`
/// gives one exact name, so a name may hold commas or spaces. Duplicates are dropped.
fn compare_keys(pairs: &[(String, String)]) -> Result<Vec<RunKey>> {
    let mut keys: Vec<RunKey> = Vec::new();
    for (k, v) in pairs {
        let found = match k.as_str() {
            "runs" => v
                .split(',')
                .map(str::trim)
                .filter(|p| !p.is_empty())
                .map(|p| parse_id(p).map(RunKey::Id))
                .collect::<Result<Vec<_>>>()?,
            "name" if v.is_empty() => {
                return Err(DashboardError::BadRequest("empty run name in name=".into()))
            }
            "name" => vec![RunKey::Name(v.clone())],
            _ => continue,
        };
        for key in found {
            if !keys.contains(&key) {
                keys.push(key);
            }
        }
    }
    if keys.is_empty() {
        return Err(DashboardError::BadRequest(
            "Name the runs to compare: /compare?runs=ID,ID or /compare?name=NAME&name=NAME".into(),
        ));
    }
    if keys.len() > MAX_COMPARE {
        return Err(DashboardError::BadRequest(format!(
            "At most {MAX_COMPARE} runs can be compared at once (got {}).",
            keys.len()
        )));
    }
    Ok(keys)
}

/// `/compare`: see [`compare_keys`].
async fn compare(
    State(st): State<AppState>,
    q: std::result::Result<Query<Vec<(String, String)>>, QueryRejection>,
) -> Result<Response> {
    let keys = compare_keys(&query_pairs(q)?)?;
    let mut runs = Vec::with_capacity(keys.len());
    for k in &keys {
        let run = match k {
            RunKey::Id(id) => run_numbered(&st.store, *id).await?,
            RunKey::Name(name) => run_by_name(&st.store, name).await?,
        };
        // The same run named by id and by name is shown once.
        if runs
            .iter()
            .any(|(s, _): &(RunSummary, Curves)| s.id == run.id)
        {
            continue;
        }
        let summary = RunSummary::load(&st.store, &run).await?;
        let curves = Curves::load(&st.store, run.id).await?;
        runs.push((summary, curves));
    }
    Ok(views::compare_page(&runs).into_response())
}

async fn metrics(State(st): State<AppState>) -> Result<Response> {
    let runs = data::load_all(&st.store).await?;
    let text = prom::render(&runs, &st.requests)
        .map_err(|e| DashboardError::Internal(format!("encoding metrics: {e}")))?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(prom::CONTENT_TYPE),
        )],
        text,
    )
        .into_response())
}

async fn healthz(State(st): State<AppState>) -> Response {
    match st.store.ping().await {
        Ok(_) => (StatusCode::OK, "ok\n").into_response(),
        Err(e) => {
            tracing::error!(error = %e, "dashboard health check: store unavailable");
            (StatusCode::SERVICE_UNAVAILABLE, "store unavailable\n").into_response()
        }
    }
}

async fn experiments_html(State(st): State<AppState>) -> Result<Response> {
    let mut rows = Vec::new();
    for e in st.store.list_experiments().await? {
        let n = st.store.experiment_runs(e.id).await?.len();
        rows.push((e, n));
    }
    Ok(views::experiments_page(&rows).into_response())
}

async fn experiment_html(
    State(st): State<AppState>,
    name: std::result::Result<Path<String>, PathRejection>,
) -> Result<Response> {
    let name = name.map(|Path(n)| n).map_err(|e| {
        DashboardError::BadRequest(format!("bad experiment name: {}", e.body_text()))
    })?;
    let data = match crate::report::load(&st.store, &name, st.base_of).await {
        Ok(d) => d,
        Err(StoreError::NotFound(_)) => {
            return Err(DashboardError::NotFound(format!(
                "No experiment named {name:?}."
            )))
        }
        Err(e) => return Err(e.into()),
    };
    // The bootstrap and the plots are CPU work: off the async worker threads.
    let page = tokio::task::spawn_blocking(move || {
        let analysis = crate::report::analyse(&data);
        let plots = crate::report::plots(&data);
        views::experiment_page(&analysis, &plots, data.runs.len())
    })
    .await
    .map_err(|e| DashboardError::Internal(format!("building the report: {e}")))?;
    Ok(page.into_response())
}
