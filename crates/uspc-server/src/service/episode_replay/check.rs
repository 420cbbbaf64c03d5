//! Checking a `ReplayUpload` against its run before anything is written: the scene names the
//! run's built-in task, every column has the length the episode's step count and the run's
//! action size give it, and every number is finite.

use prost::Message;

use crate::proto;
use crate::service::error::{ServiceError, ServiceResult};
use crate::service::ingest::MAX_WORKER_CHARS;
use crate::service::plan::EnvSpecJson;
use uspc_store::ReplayPick;

/// Largest upload accepted, encoded.
pub const MAX_UPLOAD_BYTES: usize = 8 << 20;
/// Most steps one replay may hold.
pub const MAX_STEPS: usize = 100_000;
/// Most values a frame may have.
pub const MAX_FRAME_NAMES: usize = 8;
/// Longest frame value name, scene value name or circle role.
pub const MAX_NAME_CHARS: usize = 32;
/// Most circles a scene may have.
pub const MAX_CIRCLES: usize = 64;
/// Most named values a scene may have.
pub const MAX_VALUES: usize = 16;

/// What a checked upload is: its pick, its step count and its returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Checked {
    /// Why the episode was kept.
    pub pick: ReplayPick,
    /// Steps `T`.
    pub steps: usize,
    /// Reward return.
    pub reward: f64,
    /// Cost return.
    pub cost: f64,
}

fn invalid(msg: String) -> ServiceError {
    ServiceError::InvalidArgument(msg)
}

fn check_len(what: &str, got: usize, want: usize, why: &str) -> ServiceResult<()> {
    if got == want {
        return Ok(());
    }
    Err(invalid(format!(
        "{what} has {got} values, expected {want} ({why})"
    )))
}

fn check_finite(what: &str, xs: &[f32]) -> ServiceResult<()> {
    match xs.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(invalid(format!("{what}[{i}] is not finite ({})", xs[i]))),
    }
}

fn check_name(what: &str, name: &str) -> ServiceResult<()> {
    let n = name.chars().count();
    if n == 0 || n > MAX_NAME_CHARS {
        return Err(invalid(format!(
            "{what} {name:?} must be 1 to {MAX_NAME_CHARS} characters"
        )));
    }
    Ok(())
}

/// Checks `up` against the run's environment `env`; nothing is written before it passes.
pub fn upload(up: &proto::ReplayUpload, env: &EnvSpecJson) -> ServiceResult<Checked> {
    let size = up.encoded_len();
    if size > MAX_UPLOAD_BYTES {
        return Err(invalid(format!(
            "the upload is {size} bytes encoded, at most {MAX_UPLOAD_BYTES} are accepted"
        )));
    }
    let pick = check_keys(up)?;
    check_scene(up.scene.as_ref(), env)?;
    let steps = check_columns(up, env.act_low.len())?;
    let sum = |xs: &[f32]| xs.iter().map(|&x| f64::from(x)).sum::<f64>();
    Ok(Checked {
        pick,
        steps,
        reward: sum(&up.rewards),
        cost: sum(&up.costs),
    })
}

/// The worker id, the counters SQLite keeps and the pick.
fn check_keys(up: &proto::ReplayUpload) -> ServiceResult<ReplayPick> {
    let w = up.worker_id.chars().count();
    if w == 0 || w > MAX_WORKER_CHARS {
        return Err(invalid(format!(
            "worker_id must be 1 to {MAX_WORKER_CHARS} characters"
        )));
    }
    for (what, v) in [
        ("round_env_step", up.round_env_step),
        ("model_version", up.model_version),
        ("episode", up.episode),
    ] {
        if v > i64::MAX as u64 {
            return Err(invalid(format!("{what} {v} is above 2^63 - 1")));
        }
    }
    match proto::ReplayPick::try_from(up.pick) {
        Ok(proto::ReplayPick::Costliest) => Ok(ReplayPick::Costliest),
        Ok(proto::ReplayPick::Median) => Ok(ReplayPick::Median),
        _ => Err(invalid(format!(
            "pick {} is not REPLAY_PICK_COSTLIEST or REPLAY_PICK_MEDIAN",
            up.pick
        ))),
    }
}

/// The scene: the run's built-in task, a bounded set of finite values and discs.
fn check_scene(scene: Option<&proto::ReplayScene>, env: &EnvSpecJson) -> ServiceResult<()> {
    let scene = scene.ok_or_else(|| invalid("scene is required".into()))?;
    if scene.kind != env.name {
        return Err(invalid(format!(
            "scene.kind {:?} is not the run's environment {:?}",
            scene.kind, env.name
        )));
    }
    if !uspc_core::env::ENV_NAMES.contains(&scene.kind.as_str()) {
        return Err(invalid(format!(
            "replays are kept for built-in tasks only ({}), not {:?}",
            uspc_core::env::ENV_NAMES.join(", "),
            scene.kind
        )));
    }
    if scene.values.len() > MAX_VALUES {
        return Err(invalid(format!(
            "scene.values has {} entries, at most {MAX_VALUES} are accepted",
            scene.values.len()
        )));
    }
    for (name, v) in &scene.values {
        check_name("scene value name", name)?;
        if !v.is_finite() {
            return Err(invalid(format!(
                "scene.values[{name:?}] is not finite ({v})"
            )));
        }
    }
    check_circles(&scene.circles)
}

fn check_circles(circles: &[proto::SceneCircle]) -> ServiceResult<()> {
    if circles.len() > MAX_CIRCLES {
        return Err(invalid(format!(
            "scene.circles has {} circles, at most {MAX_CIRCLES} are accepted",
            circles.len()
        )));
    }
    for (i, c) in circles.iter().enumerate() {
        check_name("scene circle role", &c.role)?;
        if ![c.x, c.y, c.r].iter().all(|v| v.is_finite()) {
            return Err(invalid(format!("scene.circles[{i}] is not finite")));
        }
        if c.r <= 0.0 {
            return Err(invalid(format!(
                "scene.circles[{i}] has radius {}, it must be > 0",
                c.r
            )));
        }
    }
    Ok(())
}

/// The trajectory's columns; returns the step count `T`.
fn check_columns(up: &proto::ReplayUpload, act_dim: usize) -> ServiceResult<usize> {
    let t = up.rewards.len();
    if t == 0 || t > MAX_STEPS {
        return Err(invalid(format!(
            "rewards has {t} steps, 1 to {MAX_STEPS} are accepted"
        )));
    }
    let names = up.frame_names.len();
    if names == 0 || names > MAX_FRAME_NAMES {
        return Err(invalid(format!(
            "frame_names has {names} names, 1 to {MAX_FRAME_NAMES} are accepted"
        )));
    }
    for name in &up.frame_names {
        check_name("frame name", name)?;
    }
    check_len("costs", up.costs.len(), t, "one per step")?;
    check_len("actions", up.actions.len(), t * act_dim, "steps x act_dim")?;
    check_len(
        "frames",
        up.frames.len(),
        (t + 1) * names,
        "(steps + 1) x frame_names",
    )?;
    check_finite("frames", &up.frames)?;
    check_finite("actions", &up.actions)?;
    check_finite("rewards", &up.rewards)?;
    check_finite("costs", &up.costs)?;
    Ok(t)
}
