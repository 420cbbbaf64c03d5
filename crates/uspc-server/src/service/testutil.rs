//! A run state for unit tests of the service's rooms (toy-1d's shapes, no server).

use uspc_core::agent::Agent;

use crate::proto;
use crate::service::plan::{plan_run, RunPlan};
use crate::service::registry::{fresh_data, new_buffer};
use crate::service::run::{EpisodeStats, LiveRun};
use uspc_store::RunStatus;

/// Toy-1d's shapes on the wire (one observation, actions in [-1, 1], one constraint with limit
/// 0.1), with episodes of `episode_len` steps.
pub fn toy_env(episode_len: u32) -> proto::EnvSpec {
    proto::EnvSpec {
        name: "toy-1d".into(),
        obs_dim: 1,
        act_low: vec![-1.0],
        act_high: vec![1.0],
        num_costs: 1,
        cost_limits: vec![0.1],
        episode_len,
    }
}

/// A `CreateRun` request for a td3lag run on toy-1d's shapes (episodes of 3 steps, limit
/// 0.1), seed 1, with `config_toml` over the defaults.
pub fn toy_request(name: &str, config_toml: &str) -> proto::CreateRunRequest {
    proto::CreateRunRequest {
        name: name.into(),
        algorithm: "td3lag".into(),
        env: Some(toy_env(3)),
        config_toml: config_toml.into(),
        seed: Some(1),
        get_if_exists: false,
        preset: String::new(),
    }
}

/// A td3lag run on toy-1d's shapes with 8-unit networks, seed 1.
pub fn live_run() -> LiveRun {
    let req = toy_request("r", "[train]\nbuffer_capacity = 64\n[td3]\nhidden = [8]");
    let plan: RunPlan = plan_run(&req, u64::MAX).unwrap();
    let agent = Agent::new(plan.algorithm, plan.config.clone(), plan.spec.clone()).unwrap();
    let data = fresh_data(
        new_buffer(&plan).unwrap(),
        &plan,
        EpisodeStats::default(),
        0,
    );
    let snap = agent.inference_snapshot().unwrap();
    // The log lives as long as the test binary; its directory is the OS's to clean.
    let dir = tempfile::tempdir().unwrap().keep();
    let wal = uspc_wal::Wal::open(&dir, 1, |_| Ok(())).unwrap();
    LiveRun::new(1, plan, data, snap, RunStatus::Running, 0, (wal, true))
}
