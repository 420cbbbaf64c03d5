//! Every mapping between the service's types and the `uspc.v1` wire messages, so handlers and
//! domain code never build protobufs by hand.

use std::sync::atomic::Ordering;

use uspc_core::config::{Config, SurrogateKind};
use uspc_core::shield::{FilterOptions, Prefer};

use super::filter::FilterOutcome;
use super::plan::EnvSpecJson;
use super::query::{Actions, ScoreOutcome};
use super::run::LiveRun;
use crate::proto;
use uspc_store::{CheckpointMeta, RunRow, RunStatus};

/// The stored text of a run status as the wire enum.
pub fn status_to_proto(s: RunStatus) -> proto::RunStatus {
    match s {
        RunStatus::Running => proto::RunStatus::Running,
        RunStatus::Paused => proto::RunStatus::Paused,
        RunStatus::Stopped => proto::RunStatus::Stopped,
        RunStatus::Failed => proto::RunStatus::Failed,
    }
}

/// The wire form of a stored environment spec.
pub fn env_spec_to_proto(e: &EnvSpecJson) -> proto::EnvSpec {
    proto::EnvSpec {
        name: e.name.clone(),
        obs_dim: e.obs_dim as u32,
        act_low: e.act_low.clone(),
        act_high: e.act_high.clone(),
        num_costs: e.num_costs as u32,
        cost_limits: e.cost_limits.clone(),
        episode_len: e.episode_len as u32,
    }
}

/// The stored form of a requested environment spec (validated later, by the plan).
pub fn env_spec_from_proto(e: &proto::EnvSpec) -> EnvSpecJson {
    EnvSpecJson {
        name: e.name.clone(),
        obs_dim: e.obs_dim as usize,
        act_low: e.act_low.clone(),
        act_high: e.act_high.clone(),
        num_costs: e.num_costs as usize,
        cost_limits: e.cost_limits.clone(),
        episode_len: e.episode_len as usize,
    }
}

/// The wire form of a checkpoint's metadata.
pub fn checkpoint_info(m: &CheckpointMeta) -> proto::CheckpointInfo {
    proto::CheckpointInfo {
        id: m.id,
        update_step: m.update_step,
        env_step: m.env_step,
        created_ms: m.created_ms,
        bytes: m.bytes,
        replay_path: m.replay_path.clone().unwrap_or_default(),
    }
}

/// The wire message for a stored run, from its row (numbers as last recorded) and its counts
/// of stored episode replays and videos.
pub fn run_from_row(row: &RunRow, (episode_replays, episode_media): (u64, u64)) -> proto::Run {
    let env = serde_json::from_value::<EnvSpecJson>(row.env_spec.clone())
        .map(|e| env_spec_to_proto(&e))
        .ok();
    let config_toml = serde_json::from_value::<Config>(row.config.clone())
        .ok()
        .and_then(|c| toml::to_string(&c).ok())
        .unwrap_or_default();
    proto::Run {
        id: row.id,
        name: row.name.clone(),
        algorithm: row.algorithm.clone(),
        env,
        config_toml,
        seed: row.seed,
        status: status_to_proto(row.status) as i32,
        loaded: false,
        env_steps: row.env_steps,
        updates: row.updates,
        episodes: row.episodes,
        eval_episodes: row.eval_episodes,
        created_ms: row.created_ms,
        last_checkpoint_ms: row.last_checkpoint_ms,
        error: row.error.clone().unwrap_or_default(),
        episode_replays,
        episode_media,
        ..Default::default()
    }
}

/// Overlays a loaded run's live numbers on its row's message. Counters never go backwards:
/// each is the larger of the live and the stored value.
pub fn overlay_live(m: &mut proto::Run, run: &LiveRun) {
    let d = run.lock_ingest();
    m.loaded = true;
    m.status = status_to_proto(run.status()) as i32;
    m.env_steps = d.env_steps.max(m.env_steps);
    m.updates = run.updates_recorded.load(Ordering::Acquire).max(m.updates);
    m.episodes = d.stats.train.max(m.episodes);
    m.eval_episodes = d.stats.eval.max(m.eval_episodes);
    m.violation_rate = d.stats.violation_rate(false);
    m.eval_violation_rate = d.stats.violation_rate(true);
    if let Some((rw, c)) = d.stats.recent_means(false) {
        m.mean_reward_last10 = rw;
        m.mean_cost_last10 = c;
    }
    m.replay_size = d.buffer.len() as u64;
    m.stale_transitions = d.epoch.map_or(0, |e| e.stale);
    drop(d);
    let live = run.live();
    m.lambdas = live.lambdas.clone();
    m.last_checkpoint_ms = live.last_checkpoint_ms.or(m.last_checkpoint_ms);
    m.error = run.error().unwrap_or_default();
}

/// A run's progress now.
pub fn progress(run: &LiveRun) -> proto::Progress {
    let d = run.lock_ingest();
    let mut p = proto::Progress {
        run: run.plan.name.clone(),
        status: status_to_proto(run.status()) as i32,
        env_steps: d.env_steps,
        updates: run.updates_recorded.load(Ordering::Acquire),
        episodes: d.stats.train,
        eval_episodes: d.stats.eval,
        violation_rate: d.stats.violation_rate(false),
        eval_violation_rate: d.stats.violation_rate(true),
        replay_size: d.buffer.len() as u64,
        stale_transitions: d.epoch.map_or(0, |e| e.stale),
        ..Default::default()
    };
    if let Some((r, c)) = d.stats.recent_means(false) {
        p.mean_reward_last10 = r;
        p.mean_cost_last10 = c;
    }
    if let Some((r, c)) = d.stats.recent_means(true) {
        p.eval_mean_reward = Some(r);
        p.eval_mean_cost = Some(c);
    }
    drop(d);
    let live = run.live();
    p.lambdas = live.lambdas.clone();
    p.env_steps_per_sec = live.env_steps_per_sec;
    p.updates_per_sec = live.updates_per_sec;
    p.policy_lag_mean = live.lag.mean().unwrap_or(0.0);
    p.policy_lag_max = live.lag.max;
    if let Some(s) = &live.last {
        p.reward_loss = s.reward_loss;
        p.actor_loss = s.actor_loss.unwrap_or(0.0);
        p.cost_loss = s.heads.iter().map(|h| h.critic_loss).collect();
        p.ssn_loss = s.heads.iter().map(|h| h.ssn_loss).collect();
        p.mean_s = s.heads.iter().map(|h| h.mean_s).collect();
    }
    p
}

/// The wire enum of a surrogate kind.
pub fn surrogate_to_proto(k: SurrogateKind) -> proto::Surrogate {
    match k {
        SurrogateKind::Critic => proto::Surrogate::Critic,
        SurrogateKind::Ucb => proto::Surrogate::Ucb,
        SurrogateKind::Ssn => proto::Surrogate::Ssn,
    }
}

/// The reply to `Act`.
pub fn act_response(a: Actions) -> proto::ActResponse {
    proto::ActResponse {
        actions: a.actions,
        model_version: a.model_version,
    }
}

/// The reply to `ScoreAction`. A single critic reports a std of 0 (it has no spread).
pub fn score_response(o: ScoreOutcome) -> proto::ScoreResponse {
    proto::ScoreResponse {
        safe: o.safe.clone(),
        model_version: o.model_version,
        constraints: constraint_scores(o),
    }
}

fn constraint_scores(o: ScoreOutcome) -> Vec<proto::ConstraintScores> {
    let rows = o.safe.len();
    o.constraints
        .into_iter()
        .map(|c| proto::ConstraintScores {
            surrogate: surrogate_to_proto(c.kind) as i32,
            ssn: c.scores.ssn.unwrap_or_default(),
            ucb: c.scores.ucb,
            mean: c.scores.mean,
            std: if c.single_critic {
                vec![0.0; rows]
            } else {
                c.scores.std
            },
            threshold: c.scores.threshold_q,
            safe: c.safe,
        })
        .collect()
}

/// `FilterRequest`'s options, with the documented defaults for unset fields.
pub fn filter_options(req: &proto::FilterRequest) -> FilterOptions {
    let d = FilterOptions::default();
    FilterOptions {
        margin: req.margin,
        candidates: match req.candidates {
            0 => d.candidates,
            k => k as usize,
        },
        gradient_steps: req.gradient_steps.map_or(d.gradient_steps, |s| s as usize),
        prefer: match proto::Prefer::try_from(req.prefer) {
            Ok(proto::Prefer::Safest) => Prefer::Safest,
            _ => Prefer::Closest,
        },
        local_std: d.local_std,
    }
}

pub fn filter_response(o: FilterOutcome) -> proto::FilterResponse {
    proto::FilterResponse {
        actions: o.actions,
        certified: o.certified,
        modified: o.modified,
        distance: o.distance,
        model_version: o.scores.model_version,
        constraints: constraint_scores(o.scores),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_specs_survive_the_round_trip() {
        let e = EnvSpecJson {
            name: "toy-1d".into(),
            obs_dim: 1,
            act_low: vec![-1.0],
            act_high: vec![1.0],
            num_costs: 1,
            cost_limits: vec![5.0],
            episode_len: 10,
        };
        assert_eq!(env_spec_from_proto(&env_spec_to_proto(&e)), e);
    }

    #[test]
    fn every_status_has_its_wire_value() {
        let cases = [
            (RunStatus::Running, proto::RunStatus::Running),
            (RunStatus::Paused, proto::RunStatus::Paused),
            (RunStatus::Stopped, proto::RunStatus::Stopped),
            (RunStatus::Failed, proto::RunStatus::Failed),
        ];
        for (s, want) in cases {
            assert_eq!(status_to_proto(s), want, "status {}", s.as_str());
        }
    }
}
