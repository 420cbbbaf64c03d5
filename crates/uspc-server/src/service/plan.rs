//! Turning a `CreateRun` request into a validated run plan, and a stored run back into one.
//! Everything a request can get wrong is found here, before any memory is allocated or
//! anything is written.

use serde::{Deserialize, Serialize};
use uspc_core::config::{Algorithm, Config, Preset};
use uspc_core::ProblemSpec;

use super::convert::env_spec_from_proto;
use super::error::{ServiceError, ServiceResult};
use crate::proto;

/// Longest run name accepted.
pub const MAX_NAME_CHARS: usize = 128;
/// Longest TOML override accepted.
const MAX_CONFIG_BYTES: usize = 64 * 1024;

/// The environment spec as stored in `runs.env_spec`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpecJson {
    /// Informational name (a built-in name selects that task's defaults).
    pub name: String,
    /// Observation size.
    pub obs_dim: usize,
    /// Action box.
    pub act_low: Vec<f32>,
    /// Action box.
    pub act_high: Vec<f32>,
    /// Constraints.
    pub num_costs: usize,
    /// Episode cost limit per constraint.
    pub cost_limits: Vec<f64>,
    /// Episode length.
    pub episode_len: usize,
}

/// A validated run: everything needed to build its learner.
#[derive(Debug, Clone)]
pub struct RunPlan {
    /// Unique name.
    pub name: String,
    /// Algorithm.
    pub algorithm: Algorithm,
    /// Environment as given.
    pub env: EnvSpecJson,
    /// What the learner is built for (cost limits resolved against the config).
    pub spec: ProblemSpec,
    /// Resolved hyperparameters (seed included).
    pub config: Config,
}

impl RunPlan {
    /// Transitions the run's buffer holds: `train.buffer_capacity` for a replay learner; one
    /// epoch, with room for the batch that completes it, for an on-policy one.
    pub fn buffer_capacity(&self) -> usize {
        if self.algorithm.is_on_policy() {
            2 * self.config.onpolicy.steps_per_epoch as usize
        } else {
            self.config.train.buffer_capacity
        }
    }

    /// Bytes the run's replay buffer and networks will take, roughly (for refusing runs that
    /// would exhaust memory before allocating them).
    pub fn estimated_bytes(&self) -> u64 {
        let (od, ad, nc) = (
            self.spec.obs_dim as u64,
            self.spec.act_dim() as u64,
            self.spec.num_costs as u64,
        );
        // obs, next_obs, action, reward, costs as f32; flags and stream links.
        let row = 4 * (2 * od + ad + 1 + nc) + 2 + 16;
        let buffer = row * self.buffer_capacity() as u64;
        let mlp = |din: u64, hidden: &[usize], dout: u64| -> u64 {
            let mut prev = din;
            let mut n = 0;
            for &h in hidden.iter().chain(std::iter::once(&(dout as usize))) {
                n += prev * h as u64 + h as u64;
                prev = h as u64;
            }
            n
        };
        let c = &self.config;
        let critic = mlp(od + ad, &c.td3.hidden, 1);
        let members = c.uspc.ensemble_size.max(2) as u64;
        // Online, target and two Adam moments per network.
        let params = 4
            * (mlp(od, &c.td3.hidden, 2 * ad)
                + 2 * critic
                + nc * (members * critic + mlp(od + ad, &c.uspc.ssn_hidden, 1)));
        let widest = c
            .td3
            .hidden
            .iter()
            .chain(&c.uspc.ssn_hidden)
            .copied()
            .max()
            .unwrap_or(1) as u64;
        let anchors = (c.uspc.k_loc + c.uspc.k_glob + 1) as u64;
        // Activations of the anchor path, per member, kept for one batch.
        let scratch = c.train.batch_size as u64 * anchors * widest * members * 4;
        buffer + 4 * params + scratch
    }
}

fn invalid(msg: impl Into<String>) -> ServiceError {
    ServiceError::InvalidArgument(msg.into())
}

/// Checks a run name: 1 to [`MAX_NAME_CHARS`] characters, no control characters, no leading
/// or trailing whitespace (it would look like another name), not all digits (it would look like
/// a run id on the dashboard).
pub fn check_name(name: &str) -> ServiceResult<()> {
    let n = name.chars().count();
    if n == 0 || n > MAX_NAME_CHARS {
        return Err(invalid(format!(
            "run name must be 1 to {MAX_NAME_CHARS} characters, got {n}"
        )));
    }
    if name.chars().any(char::is_control) {
        return Err(invalid("run name must not contain control characters"));
    }
    if name.starts_with(char::is_whitespace) || name.ends_with(char::is_whitespace) {
        return Err(invalid(format!(
            "run name {name:?} must not start or end with whitespace"
        )));
    }
    if name.chars().all(|c| c.is_ascii_digit()) {
        return Err(invalid(format!(
            "run name {name:?} must not be all digits (it would read as a run id)"
        )));
    }
    Ok(())
}

/// Validates a `CreateRun` request into a plan; `max_run_bytes` bounds
/// [`RunPlan::estimated_bytes`] (RESOURCE_EXHAUSTED beyond it).
pub fn plan_run(req: &proto::CreateRunRequest, max_run_bytes: u64) -> ServiceResult<RunPlan> {
    check_name(&req.name)?;
    let algorithm = Algorithm::from_name(&req.algorithm).map_err(|e| invalid(e.to_string()))?;
    let env = req
        .env
        .as_ref()
        .ok_or_else(|| invalid("env: the environment spec is required"))?;
    if env.name.chars().count() > MAX_NAME_CHARS {
        return Err(invalid(format!(
            "env.name must be at most {MAX_NAME_CHARS} characters"
        )));
    }
    if req.config_toml.len() > MAX_CONFIG_BYTES {
        return Err(invalid(format!(
            "config_toml must be at most {MAX_CONFIG_BYTES} bytes"
        )));
    }
    let env = env_spec_from_proto(env);
    if env.cost_limits.iter().any(|h| !h.is_finite() || *h < 0.0) {
        return Err(invalid("env.cost_limits must be finite and >= 0"));
    }
    let preset = Preset::from_name(&req.preset).map_err(|e| invalid(format!("preset: {e}")))?;
    let mut config = Config::preset(preset, &env.name, algorithm)
        .with_toml(&req.config_toml)
        .map_err(|e| invalid(format!("config_toml: {e}")))?;
    if let Some(seed) = req.seed {
        config.seed = seed;
    }
    if config.seed > i64::MAX as u64 {
        return Err(invalid("seed must be at most 2^63 - 1"));
    }
    config
        .validate()
        .map_err(|e| invalid(format!("config: {e}")))?;
    plan_from_parts(req.name.clone(), algorithm, env, config, max_run_bytes)
}

/// A plan from already parsed parts (also used when a stored run is reloaded).
pub fn plan_from_parts(
    name: String,
    algorithm: Algorithm,
    env: EnvSpecJson,
    config: Config,
    max_run_bytes: u64,
) -> ServiceResult<RunPlan> {
    if env.episode_len == 0 || env.episode_len > 100_000_000 {
        return Err(invalid("env.episode_len must be in 1..=100000000"));
    }
    let cost_limits = config
        .cost_limits(&env.cost_limits, env.num_costs)
        .map_err(|e| invalid(format!("env: {e}")))?;
    let spec = ProblemSpec {
        obs_dim: env.obs_dim,
        act_low: env.act_low.clone(),
        act_high: env.act_high.clone(),
        num_costs: env.num_costs,
        episode_len: env.episode_len,
        cost_limits,
    };
    spec.validate().map_err(|e| invalid(format!("env: {e}")))?;
    let plan = RunPlan {
        name,
        algorithm,
        env,
        spec,
        config,
    };
    let bytes = plan.estimated_bytes();
    if bytes > max_run_bytes {
        return Err(ServiceError::ResourceExhausted(format!(
            "the run would need about {:.1} GiB (replay buffer of {} transitions and networks), \
             over this server's limit of {:.1} GiB per run; lower {} or the network sizes",
            bytes as f64 / (1u64 << 30) as f64,
            plan.buffer_capacity(),
            max_run_bytes as f64 / (1u64 << 30) as f64,
            match plan.algorithm.is_on_policy() {
                true => "onpolicy.steps_per_epoch",
                false => "train.buffer_capacity",
            }
        )));
    }
    Ok(plan)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::testutil::{toy_env, toy_request};

    /// A uspc-td3lag run on toy-1d's shapes (episodes of 1 step), seed 4, no overrides.
    fn req() -> proto::CreateRunRequest {
        proto::CreateRunRequest {
            algorithm: "uspc-td3lag".into(),
            env: Some(toy_env(1)),
            seed: Some(4),
            ..toy_request("r", "")
        }
    }

    #[test]
    fn a_good_request_plans_with_the_builtin_defaults() {
        let p = plan_run(&req(), 1 << 30).unwrap();
        assert_eq!(p.config, {
            let mut c = Config::for_env("toy-1d");
            c.seed = 4;
            c
        });
        assert!(p.estimated_bytes() > 0);
    }

    #[test]
    fn bad_requests_say_what_is_wrong() {
        type Edit = Box<dyn Fn(&mut proto::CreateRunRequest)>;
        let cases: Vec<(Edit, &str)> = vec![
            (Box::new(|r| r.name.clear()), "run name"),
            (Box::new(|r| r.algorithm = "sac".into()), "sac"),
            (Box::new(|r| r.env = None), "env"),
            (
                Box::new(|r| r.config_toml = "[uspc]\nbeta = -1.0".into()),
                "beta",
            ),
            (Box::new(|r| r.config_toml = "[nope]".into()), "nope"),
            (
                Box::new(|r| r.env.as_mut().unwrap().act_low = vec![2.0]),
                "low < high",
            ),
            (Box::new(|r| r.env.as_mut().unwrap().obs_dim = 0), "obs_dim"),
            (
                Box::new(|r| r.env.as_mut().unwrap().cost_limits = vec![f64::NAN]),
                "cost_limits",
            ),
        ];
        for (edit, needle) in cases {
            let mut r = req();
            edit(&mut r);
            let e = tonic::Status::from(plan_run(&r, 1 << 30).unwrap_err());
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{}", e.message());
            assert!(
                e.message().contains(needle),
                "{} lacks {needle}",
                e.message()
            );
        }
    }

    #[test]
    fn a_run_too_large_for_memory_is_resource_exhausted() {
        let mut r = req();
        r.config_toml = "[train]\nbuffer_capacity = 50000000".into();
        r.env.as_mut().unwrap().obs_dim = 60_000;
        let e = tonic::Status::from(plan_run(&r, 8 << 30).unwrap_err());
        assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{}", e.message());
    }

    #[test]
    fn an_on_policy_run_is_sized_by_its_epoch_not_the_replay_capacity() {
        let mut r = req();
        r.algorithm = "cpo".into();
        r.config_toml =
            "[train]\nbuffer_capacity = 50000000\n[onpolicy]\nsteps_per_epoch = 1000".into();
        r.env.as_mut().unwrap().obs_dim = 60_000;
        let plan = plan_run(&r, 8 << 30).expect("one epoch of 2000 rows fits");
        assert_eq!(plan.buffer_capacity(), 2000);
        r.config_toml = "[onpolicy]\nsteps_per_epoch = 25000000".into();
        let e = tonic::Status::from(plan_run(&r, 8 << 30).unwrap_err());
        assert!(
            e.message().contains("onpolicy.steps_per_epoch"),
            "{}",
            e.message()
        );
    }
}
