//! What the pages show, read from the store: per-run summaries (the `/runs` table and its JSON),
//! the list's sorting and filtering, and the curves of a run's charts.

use std::cmp::Ordering;

use serde::Serialize;
use serde_json::Value;

use uspc_store::{
    CheckpointMeta, EpisodeRow, MediaRow, MetricRow, ReplayRow, RunRow, RunStatus, Store,
    StoreError,
};

/// Episodes averaged for the "last 10" reward and cost columns.
pub const LAST_N: u32 = 10;

/// Training episodes in the rolling violation-rate window.
pub const ROLLING_WINDOW: usize = 20;

/// Most recent episodes and metric rows read for a run's charts (charts downsample further).
pub const CHART_ROWS: u32 = 20_000;

/// One row of the runs table, also the JSON of `/api/runs`.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// Store id.
    pub id: i64,
    /// Unique run name.
    pub name: String,
    /// Learner family.
    pub algorithm: String,
    /// Environment name from the env spec, if it has one.
    pub env: Option<String>,
    /// running, paused, stopped or failed.
    pub status: String,
    /// Seed of the run.
    pub seed: u64,
    /// Creation time, unix ms.
    pub created_ms: i64,
    /// Last change to the run, unix ms.
    pub updated_ms: i64,
    /// Learner updates done (the update step).
    pub updates: u64,
    /// Environment steps taken.
    pub env_steps: u64,
    /// Finished training episodes.
    pub episodes: u64,
    /// Finished evaluation episodes.
    pub eval_episodes: u64,
    /// Share of training episodes that exceeded a cost limit; null before the first.
    pub violation_rate_train: Option<f64>,
    /// Share of evaluation episodes that exceeded a cost limit; null before the first.
    pub violation_rate_eval: Option<f64>,
    /// Mean reward return of the last 10 training episodes.
    pub mean_reward_last10: Option<f64>,
    /// Mean total cost return (summed over constraints) of the last 10 training episodes.
    pub mean_cost_last10: Option<f64>,
    /// Cost limit per constraint, from the env spec.
    pub cost_limits: Vec<f64>,
    /// Lagrange multipliers from the latest metrics.
    pub lambdas: Vec<f64>,
    /// Time of the last checkpoint, unix ms.
    pub last_checkpoint_ms: Option<i64>,
    /// Environment steps per second from the latest metrics.
    pub env_steps_per_sec: Option<f64>,
    /// Updates per second from the latest metrics.
    pub updates_per_sec: Option<f64>,
    /// Mean and largest policy lag (updates) of the latest metrics window.
    pub policy_lag: Option<(f64, f64)>,
    /// An on-policy run's training transitions not learned from (acted by another version).
    pub stale_transitions: Option<u64>,
}

impl RunSummary {
    /// Reads the summary of `run` (four small queries).
    pub async fn load(store: &Store, run: &RunRow) -> Result<RunSummary, StoreError> {
        let train = store.violation_rate(run.id, false).await?;
        let eval = store.violation_rate(run.id, true).await?;
        let last = store.last_episodes_summary(run.id, LAST_N, false).await?;
        let latest = store.metrics(run.id, 1).await?;
        let values = latest.first().map(|m| &m.values);
        Ok(RunSummary {
            id: run.id,
            name: run.name.clone(),
            algorithm: run.algorithm.clone(),
            env: run
                .env_spec
                .get("name")
                .and_then(Value::as_str)
                .map(String::from),
            status: run.status.as_str().to_string(),
            seed: run.seed,
            created_ms: run.created_ms,
            updated_ms: run.updated_ms,
            updates: run.updates,
            env_steps: run.env_steps,
            episodes: run.episodes,
            eval_episodes: run.eval_episodes,
            violation_rate_train: train,
            violation_rate_eval: eval,
            mean_reward_last10: last.map(|s| s.mean_reward),
            mean_cost_last10: last.map(|s| s.mean_cost_total),
            cost_limits: cost_limits(&run.env_spec),
            lambdas: values.map(|v| f64_array(v, "lambdas")).unwrap_or_default(),
            last_checkpoint_ms: run.last_checkpoint_ms,
            env_steps_per_sec: values.and_then(|v| f64_key(v, "env_steps_per_sec")),
            updates_per_sec: values.and_then(|v| f64_key(v, "updates_per_sec")),
            policy_lag: values.and_then(|v| {
                Some((
                    f64_key(v, "policy_lag_mean")?,
                    f64_key(v, "policy_lag_max")?,
                ))
            }),
            stale_transitions: values
                .and_then(|v| v.get("stale_transitions"))
                .and_then(Value::as_u64),
        })
    }

    /// Whether the run is live (the page should refresh itself).
    pub fn is_running(&self) -> bool {
        self.status == RunStatus::Running.as_str()
    }

    /// The largest multiplier, the one the table sorts by.
    pub fn max_lambda(&self) -> Option<f64> {
        self.lambdas.iter().copied().reduce(f64::max)
    }
}

/// Summaries of every run, oldest first; a run deleted while the list is read is left out.
pub async fn load_all(store: &Store) -> Result<Vec<RunSummary>, StoreError> {
    let runs = store.list_runs().await?;
    let mut out = Vec::with_capacity(runs.len());
    for run in &runs {
        match RunSummary::load(store, run).await {
            Ok(s) => out.push(s),
            Err(StoreError::NotFound(_)) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

/// The cost limits of an env spec (`cost_limits`), empty if absent.
pub fn cost_limits(env_spec: &Value) -> Vec<f64> {
    f64_array(env_spec, "cost_limits")
}

/// A numeric key of a JSON object; missing, null or non-numeric is `None`.
pub fn f64_key(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64).filter(|x| x.is_finite())
}

/// An array-of-numbers key; a scalar counts as a one-element array, non-numbers are skipped.
pub fn f64_array(v: &Value, key: &str) -> Vec<f64> {
    match v.get(key) {
        Some(Value::Array(a)) => a.iter().filter_map(Value::as_f64).collect(),
        Some(x) => x.as_f64().into_iter().collect(),
        None => Vec::new(),
    }
}

/// Columns the runs table sorts by (`?sort=`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SortKey {
    /// Store id (creation order), the default.
    Id,
    /// Run name.
    Name,
    /// Algorithm.
    Algorithm,
    /// Environment.
    Env,
    /// Status.
    Status,
    /// Update step.
    Updates,
    /// Env steps.
    EnvSteps,
    /// Training episodes.
    Episodes,
    /// Training violation rate.
    ViolationTrain,
    /// Evaluation violation rate.
    ViolationEval,
    /// Mean reward of the last 10 episodes.
    Reward,
    /// Mean cost of the last 10 episodes.
    Cost,
    /// Largest multiplier.
    Lambda,
    /// Last checkpoint time.
    Checkpoint,
    /// Env steps per second.
    StepsPerSec,
}

impl SortKey {
    /// Every key with its query name.
    pub const ALL: [(&'static str, SortKey); 15] = [
        ("id", SortKey::Id),
        ("name", SortKey::Name),
        ("algorithm", SortKey::Algorithm),
        ("env", SortKey::Env),
        ("status", SortKey::Status),
        ("updates", SortKey::Updates),
        ("env_steps", SortKey::EnvSteps),
        ("episodes", SortKey::Episodes),
        ("violation_train", SortKey::ViolationTrain),
        ("violation_eval", SortKey::ViolationEval),
        ("reward", SortKey::Reward),
        ("cost", SortKey::Cost),
        ("lambda", SortKey::Lambda),
        ("checkpoint", SortKey::Checkpoint),
        ("steps_per_sec", SortKey::StepsPerSec),
    ];

    /// Parses a `?sort=` value.
    pub fn parse(s: &str) -> Option<SortKey> {
        Self::ALL.iter().find(|(n, _)| *n == s).map(|(_, k)| *k)
    }

    /// The query name.
    pub fn name(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(_, k)| *k == self)
            .map(|(n, _)| *n)
            .unwrap_or("id")
    }
}

/// How the runs list is shown: filter and order, from the query string.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ListQuery {
    /// Only runs with this status.
    pub status: Option<RunStatus>,
    /// Sort column.
    pub sort: SortKey,
    /// Descending order.
    pub desc: bool,
}

impl Default for ListQuery {
    fn default() -> Self {
        ListQuery {
            status: None,
            sort: SortKey::Id,
            desc: false,
        }
    }
}

/// A run-list query value the dashboard does not know (a 400).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum QueryError {
    /// `status=` names no status.
    #[error("unknown status {0:?}: use running, paused, stopped or failed")]
    Status(String),
    /// `sort=` names no column.
    #[error("unknown sort column {value:?}: use one of {known}")]
    Sort {
        /// What was asked for.
        value: String,
        /// The columns, comma-separated.
        known: String,
    },
    /// `dir=` is neither `asc` nor `desc`.
    #[error("unknown sort direction {0:?}: use asc or desc")]
    Direction(String),
}

impl ListQuery {
    /// Parses `status`, `sort` and `dir`; other keys are ignored, bad values are refused.
    pub fn parse(pairs: &[(String, String)]) -> Result<ListQuery, QueryError> {
        let mut q = ListQuery::default();
        for (k, v) in pairs {
            match k.as_str() {
                "status" if v.is_empty() || v == "all" => q.status = None,
                "status" => {
                    q.status = Some(RunStatus::parse(v).map_err(|_| QueryError::Status(v.clone()))?)
                }
                "sort" => {
                    q.sort = SortKey::parse(v).ok_or_else(|| {
                        let names: Vec<&str> = SortKey::ALL.iter().map(|(n, _)| *n).collect();
                        QueryError::Sort {
                            value: v.clone(),
                            known: names.join(", "),
                        }
                    })?
                }
                "dir" => {
                    q.desc = match v.as_str() {
                        "asc" => false,
                        "desc" => true,
                        _ => return Err(QueryError::Direction(v.clone())),
                    }
                }
                _ => {}
            }
        }
        Ok(q)
    }

    /// Filters and sorts `runs` in place.
    pub fn apply(&self, runs: &mut Vec<RunSummary>) {
        if let Some(s) = self.status {
            runs.retain(|r| r.status == s.as_str());
        }
        let (key, desc) = (self.sort, self.desc);
        runs.sort_by(|a, b| {
            let o = compare(key, a, b, desc);
            // Ties keep creation order, whatever the direction.
            o.then(a.id.cmp(&b.id))
        });
    }
}

/// Orders two runs by `key`; missing values sort last in both directions.
fn compare(key: SortKey, a: &RunSummary, b: &RunSummary, desc: bool) -> Ordering {
    fn opt(a: Option<f64>, b: Option<f64>, desc: bool) -> Ordering {
        match (a, b) {
            (Some(x), Some(y)) => dir(x.total_cmp(&y), desc),
            (Some(_), None) => Ordering::Less,
            (None, Some(_)) => Ordering::Greater,
            (None, None) => Ordering::Equal,
        }
    }
    fn dir(o: Ordering, desc: bool) -> Ordering {
        if desc {
            o.reverse()
        } else {
            o
        }
    }
    let as_f = |v: Option<i64>| v.map(|x| x as f64);
    match key {
        SortKey::Id => dir(a.id.cmp(&b.id), desc),
        SortKey::Name => dir(a.name.cmp(&b.name), desc),
        SortKey::Algorithm => dir(a.algorithm.cmp(&b.algorithm), desc),
        SortKey::Env => dir(a.env.cmp(&b.env), desc),
        SortKey::Status => dir(a.status.cmp(&b.status), desc),
        SortKey::Updates => dir(a.updates.cmp(&b.updates), desc),
        SortKey::EnvSteps => dir(a.env_steps.cmp(&b.env_steps), desc),
        SortKey::Episodes => dir(a.episodes.cmp(&b.episodes), desc),
        SortKey::ViolationTrain => opt(a.violation_rate_train, b.violation_rate_train, desc),
        SortKey::ViolationEval => opt(a.violation_rate_eval, b.violation_rate_eval, desc),
        SortKey::Reward => opt(a.mean_reward_last10, b.mean_reward_last10, desc),
        SortKey::Cost => opt(a.mean_cost_last10, b.mean_cost_last10, desc),
        SortKey::Lambda => opt(a.max_lambda(), b.max_lambda(), desc),
        SortKey::Checkpoint => opt(as_f(a.last_checkpoint_ms), as_f(b.last_checkpoint_ms), desc),
        SortKey::StepsPerSec => opt(a.env_steps_per_sec, b.env_steps_per_sec, desc),
    }
}

/// Everything a run's page (and `/api/runs/{id}`) shows.
#[derive(Debug, Clone, Serialize)]
pub struct RunDetail {
    /// The table row of the run.
    #[serde(flatten)]
    pub summary: RunSummary,
    /// Environment spec as stored.
    pub env_spec: Value,
    /// Resolved config as stored.
    pub config: Value,
    /// Checkpoints, oldest first.
    pub checkpoints: Vec<CheckpointInfo>,
    /// Kept evaluation episodes, in the store's listing order (oldest round first).
    pub replays: Vec<ReplayInfo>,
    /// Uploaded evaluation episode videos, in the store's listing order (oldest round first).
    pub media: Vec<MediaInfo>,
    /// Where the exports live.
    pub links: Links,
}

/// A checkpoint without its bytes.
#[derive(Debug, Clone, Serialize)]
pub struct CheckpointInfo {
    /// Checkpoint id.
    pub id: i64,
    /// Update step it was taken at.
    pub update_step: u64,
    /// Env step it was taken at.
    pub env_step: u64,
    /// When, unix ms.
    pub created_ms: i64,
    /// Size of the learner state in bytes.
    pub bytes: u64,
    /// Replay buffer file saved beside the database, if any.
    pub replay_path: Option<String>,
}

impl From<&CheckpointMeta> for CheckpointInfo {
    fn from(c: &CheckpointMeta) -> Self {
        CheckpointInfo {
            id: c.id,
            update_step: c.update_step,
            env_step: c.env_step,
            created_ms: c.created_ms,
            bytes: c.bytes,
            replay_path: c.replay_path.clone(),
        }
    }
}

/// One kept evaluation episode (a row of the page's Replays section), with its URLs.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayInfo {
    /// Replay id (unique in the store, looked up only within its run).
    pub id: i64,
    /// The run's env step count when the evaluation round started.
    pub round_env_step: u64,
    /// The policy version the round evaluated.
    pub model_version: u64,
    /// The episode's index in its round.
    pub episode: u64,
    /// `costliest` or `median`.
    pub pick: &'static str,
    /// Whether a shield filtered the episode's actions.
    pub shielded: bool,
    /// Steps in the episode.
    pub steps: u64,
    /// Reward return.
    pub reward: f64,
    /// Cost return (the first cost component).
    pub cost: f64,
    /// Size of the replay file.
    pub bytes: u64,
    /// When it was recorded, unix ms.
    pub created_ms: i64,
    /// The replay view.
    pub page: String,
    /// The replay file, as a download.
    pub json: String,
}

impl From<&ReplayRow> for ReplayInfo {
    fn from(row: &ReplayRow) -> Self {
        let r = &row.replay;
        let page = format!("/runs/{}/replays/{}", r.run_id, row.id);
        ReplayInfo {
            id: row.id,
            round_env_step: r.round_env_step,
            model_version: r.model_version,
            episode: r.episode,
            pick: r.pick.as_str(),
            shielded: r.shielded,
            steps: r.steps,
            reward: r.reward,
            cost: r.cost,
            bytes: r.bytes,
            created_ms: row.created_ms,
            json: format!("{page}.json"),
            page,
        }
    }
}

/// One uploaded evaluation episode video (a row of the page's Videos section), with its URLs.
#[derive(Debug, Clone, Serialize)]
pub struct MediaInfo {
    /// Video id (unique in the store, looked up only within its run).
    pub id: i64,
    /// The worker that ran the episode.
    pub worker_id: String,
    /// The run's env step count when the evaluation round started.
    pub round_env_step: u64,
    /// The policy version of the episode's actions.
    pub model_version: u64,
    /// The episode's index in its round.
    pub episode: u64,
    /// Steps in the episode.
    pub steps: u64,
    /// Reward return.
    pub reward: f64,
    /// Cost return (the first cost component).
    pub cost: f64,
    /// Size of the file.
    pub bytes: u64,
    /// When it was recorded, unix ms.
    pub created_ms: i64,
    /// The video view.
    pub page: String,
    /// The MP4 file.
    pub file: String,
}

impl From<&MediaRow> for MediaInfo {
    fn from(row: &MediaRow) -> Self {
        let m = &row.media;
        let page = format!("/runs/{}/media/{}", m.run_id, row.id);
        MediaInfo {
            id: row.id,
            worker_id: m.worker_id.clone(),
            round_env_step: m.round_env_step,
            model_version: m.model_version,
            episode: m.episode,
            steps: m.steps,
            reward: m.reward,
            cost: m.cost,
            bytes: m.bytes,
            created_ms: row.created_ms,
            file: format!("{page}.mp4"),
            page,
        }
    }
}

/// Export and view URLs of a run.
#[derive(Debug, Clone, Serialize)]
pub struct Links {
    /// HTML page.
    pub page: String,
    /// JSON detail.
    pub json: String,
    /// Episodes CSV.
    pub episodes_csv: String,
    /// Metrics CSV.
    pub metrics_csv: String,
}

impl Links {
    /// The links of run `id`.
    pub fn of(id: i64) -> Links {
        Links {
            page: format!("/runs/{id}"),
            json: format!("/api/runs/{id}"),
            episodes_csv: format!("/runs/{id}/episodes.csv"),
            metrics_csv: format!("/runs/{id}/metrics.csv"),
        }
    }
}

/// Reads a run's detail (summary, spec, config, checkpoints, replays, videos).
pub async fn load_detail(store: &Store, run: &RunRow) -> Result<RunDetail, StoreError> {
    let summary = RunSummary::load(store, run).await?;
    let checkpoints = store
        .list_checkpoints(run.id)
        .await?
        .iter()
        .map(CheckpointInfo::from)
        .collect();
    let replays = store
        .replays(run.id)
        .await?
        .iter()
        .map(ReplayInfo::from)
        .collect();
    let media = store
        .media_list(run.id)
        .await?
        .iter()
        .map(MediaInfo::from)
        .collect();
    Ok(RunDetail {
        summary,
        env_spec: run.env_spec.clone(),
        config: run.config.clone(),
        checkpoints,
        replays,
        media,
        links: Links::of(run.id),
    })
}

/// The curves of one run, against env steps, oldest first.
#[derive(Debug, Clone, Default)]
pub struct Curves {
    /// Training episode reward.
    pub reward: Vec<(f64, f64)>,
    /// Evaluation episode reward.
    pub eval_reward: Vec<(f64, f64)>,
    /// Training episode cost per constraint.
    pub costs: Vec<Vec<(f64, f64)>>,
    /// Training episode cost summed over constraints.
    pub cost_total: Vec<(f64, f64)>,
    /// Violation rate over the last [`ROLLING_WINDOW`] training episodes.
    pub rolling_violation: Vec<(f64, f64)>,
    /// Multipliers per constraint (metrics).
    pub lambdas: Vec<Vec<(f64, f64)>>,
    /// Named loss curves (metrics): reward, actor, cost and SSN losses per constraint.
    pub losses: Vec<(String, Vec<(f64, f64)>)>,
    /// USPC's SSN target per constraint (metrics): the share of anchors S_target deemed safe,
    /// and the share that were corner twins computed once; empty for other algorithms.
    pub anchors: Vec<(String, Vec<(f64, f64)>)>,
    /// Evaluation episode cost (summed over constraints) without and with a shield.
    pub eval_cost: Vec<(f64, f64)>,
    pub eval_cost_shielded: Vec<(f64, f64)>,
    /// Share of actions the shield changed, per shielded episode (training and evaluation).
    pub shield_train: Vec<(f64, f64)>,
    pub shield_eval: Vec<(f64, f64)>,
}

/// One curve per constraint of the array metric `key` (labelled `key[i]` when there are
/// several), against env steps; none when no row has it.
fn per_constraint(ms: &[&MetricRow], key: &str) -> Vec<(String, Vec<(f64, f64)>)> {
    let rows: Vec<(f64, Vec<f64>)> = ms
        .iter()
        .map(|m| (m.env_step as f64, f64_array(&m.values, key)))
        .collect();
    let n = rows.iter().map(|(_, v)| v.len()).max().unwrap_or(0);
    (0..n)
        .map(|i| {
            let pts = rows
                .iter()
                .filter_map(|(x, v)| Some((*x, *v.get(i)?)))
                .collect();
            let label = if n == 1 {
                key.to_string()
            } else {
                format!("{key}[{i}]")
            };
            (label, pts)
        })
        .collect()
}

impl Curves {
    /// Builds the curves from episodes and metric rows in any order.
    pub fn build(episodes: &[EpisodeRow], metrics: &[MetricRow]) -> Curves {
        let mut eps: Vec<&EpisodeRow> = episodes.iter().collect();
        eps.sort_by_key(|e| e.id);
        let train: Vec<&EpisodeRow> = eps.iter().copied().filter(|e| !e.episode.eval).collect();
        let k = train
            .iter()
            .map(|e| e.episode.costs.len())
            .max()
            .unwrap_or(0);
        let xs: Vec<f64> = train.iter().map(|e| step_x(e)).collect();
        let viol: Vec<f64> = train
            .iter()
            .map(|e| if e.episode.violated { 1.0 } else { 0.0 })
            .collect();
        let mut ms: Vec<&MetricRow> = metrics.iter().collect();
        ms.sort_by_key(|m| (m.update_step, m.id));
        let nl = ms
            .iter()
            .map(|m| f64_array(&m.values, "lambdas").len())
            .max()
            .unwrap_or(0);
        let mut losses: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
        for key in ["reward_loss", "actor_loss"] {
            let pts: Vec<(f64, f64)> = ms
                .iter()
                .filter_map(|m| f64_key(&m.values, key).map(|y| (m.env_step as f64, y)))
                .collect();
            if !pts.is_empty() {
                losses.push((key.to_string(), pts));
            }
        }
        losses.extend(per_constraint(&ms, "cost_loss"));
        losses.extend(per_constraint(&ms, "ssn_loss"));
        let mut anchors = per_constraint(&ms, "safe_anchor_share");
        anchors.extend(per_constraint(&ms, "duplicate_anchor_share"));
        Curves {
            reward: train
                .iter()
                .map(|e| (step_x(e), e.episode.reward))
                .collect(),
            eval_reward: eps
                .iter()
                .filter(|e| e.episode.eval)
                .map(|e| (step_x(e), e.episode.reward))
                .collect(),
            costs: (0..k)
                .map(|i| {
                    train
                        .iter()
                        .filter_map(|e| e.episode.costs.get(i).map(|c| (step_x(e), *c)))
                        .collect()
                })
                .collect(),
            cost_total: train
                .iter()
                .map(|e| (step_x(e), e.episode.costs.iter().sum::<f64>()))
                .collect(),
            rolling_violation: crate::svg::rolling_mean(&xs, &viol, ROLLING_WINDOW),
            lambdas: (0..nl)
                .map(|i| {
                    ms.iter()
                        .filter_map(|m| {
                            f64_array(&m.values, "lambdas")
                                .get(i)
                                .map(|y| (m.env_step as f64, *y))
                        })
                        .collect()
                })
                .collect(),
            losses,
            anchors,
            eval_cost: eval_costs(&eps, false),
            eval_cost_shielded: eval_costs(&eps, true),
            shield_train: shield_shares(&eps, false),
            shield_eval: shield_shares(&eps, true),
        }
    }

    /// Whether any episode went through a shield.
    pub fn shielded(&self) -> bool {
        !(self.shield_train.is_empty() && self.shield_eval.is_empty())
    }

    /// Reads the latest [`CHART_ROWS`] episodes and metrics of run `id` and builds its curves.
    pub async fn load(store: &Store, id: i64) -> Result<Curves, StoreError> {
        let episodes = store.episodes(id, CHART_ROWS, None).await?;
        let metrics = store.metrics(id, CHART_ROWS).await?;
        Ok(Curves::build(&episodes, &metrics))
    }
}

fn eval_costs(eps: &[&EpisodeRow], shielded: bool) -> Vec<(f64, f64)> {
    eps.iter()
        .filter(|e| e.episode.eval && e.episode.shield.shielded() == shielded)
        .map(|e| (step_x(e), e.episode.costs.iter().sum::<f64>()))
        .collect()
}

fn shield_shares(eps: &[&EpisodeRow], eval: bool) -> Vec<(f64, f64)> {
    eps.iter()
        .filter(|e| e.episode.eval == eval)
        .filter_map(|e| e.episode.shield.modified_share().map(|s| (step_x(e), s)))
        .collect()
}

/// The x coordinate of an episode: the env step it ended at.
fn step_x(e: &EpisodeRow) -> f64 {
    e.episode.env_step as f64
}

/// Formats a rate as a percentage with one decimal ("12.5%"), "—" when unknown.
pub fn format_rate(r: Option<f64>) -> String {
    match r {
        Some(r) if r.is_finite() => format!("{:.1}%", r * 100.0),
        _ => "—".to_string(),
    }
}

/// Formats a number with a sensible precision, "—" when unknown.
pub fn format_num(v: Option<f64>) -> String {
    match v {
        Some(v) if v.is_finite() => {
            let a = v.abs();
            if a >= 1000.0 {
                format!("{v:.0}")
            } else if a >= 10.0 {
                format!("{v:.1}")
            } else {
                format!("{v:.3}")
            }
        }
        _ => "—".to_string(),
    }
}

/// An integer with thousands separators ("1,234,567").
pub fn format_count(n: u64) -> String {
    let s = n.to_string();
    let mut out = String::with_capacity(s.len() + s.len() / 3);
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(c);
    }
    out
}

/// A unix-ms time as `YYYY-MM-DD HH:MM:SS UTC` (no time-zone database needed).
pub fn format_time(ms: i64) -> String {
    let secs = ms.div_euclid(1000);
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = if m <= 2 { y + 1 } else { y };
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02} UTC",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats() {
        assert_eq!(format_time(0), "1970-01-01 00:00:00 UTC");
        assert_eq!(format_time(1_700_000_000_000), "2023-11-14 22:13:20 UTC");
        assert_eq!(format_count(1_234_567), "1,234,567");
        assert_eq!(format_count(12), "12");
        assert_eq!(format_rate(Some(0.125)), "12.5%");
        assert_eq!(format_rate(None), "—");
    }

    #[test]
    fn list_query_rejects_bad_values() {
        let p = |k: &str, v: &str| vec![(k.to_string(), v.to_string())];
        assert!(ListQuery::parse(&p("status", "zombie")).is_err());
        assert!(ListQuery::parse(&p("sort", "nope")).is_err());
        assert!(ListQuery::parse(&p("dir", "up")).is_err());
        let q = ListQuery::parse(&p("sort", "violation_train")).unwrap();
        assert_eq!(q.sort, SortKey::ViolationTrain);
    }
}
