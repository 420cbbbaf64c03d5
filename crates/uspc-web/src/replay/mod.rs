//! Episode replays: the replay file the service writes for chosen evaluation episodes (one
//! JSON object per episode: the scene, a frame per state, the actions, rewards and costs), read
//! into our own types, checked, and drawn as a picture of the task ([`picture`]).
//!
//! The file's fields (version 1), as the service writes them:
//!
//! | field | what |
//! |---|---|
//! | `version` | 1 |
//! | `run`, `task` | the run's name, the built-in task |
//! | `round_env_step`, `model_version`, `episode`, `pick`, `shielded` | which evaluation episode (`pick`: `costliest` or `median` of its round) |
//! | `cost_limit` | the run's episode cost limit |
//! | `scene` | `kind` (= task), `values` (task constants by name), `circles` (`role`, `x`, `y`, `r`) |
//! | `frame_names`, `frames` | T + 1 rows: the state at reset, then after each step |
//! | `actions`, `rewards`, `costs` | T rows each: what step k did and got (the first cost component) |
//!
//! This crate reads the JSON itself rather than sharing the service's types: it stays free of
//! the learning core, and a field it does not know is ignored.

mod arena;
mod picture;
mod toy1d;
mod velocity;

use std::collections::BTreeMap;

use serde::Deserialize;

pub use picture::{picture, MARKER_CLASS, STEP_CLASS};

/// The replay file version this crate reads.
pub const VERSION: u32 = 1;

/// Why a replay file cannot be shown.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Not JSON, or not the replay object.
    #[error("not a replay file: {0}")]
    Json(#[from] serde_json::Error),
    /// Written by a newer (or older) format.
    #[error("replay file version {0}, this dashboard reads version {VERSION}")]
    Version(u32),
    /// Rows or columns that do not line up.
    #[error("damaged replay: {0}")]
    Shape(String),
    /// A task with no picture (the JSON download still has everything).
    #[error("no picture for task {0:?}")]
    Unsupported(String),
}

/// A disc of the scene.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Circle {
    /// `hazard` or `goal` for the built-in tasks.
    pub role: String,
    /// Centre x.
    pub x: f64,
    /// Centre y.
    pub y: f64,
    /// Radius.
    pub r: f64,
}

/// What does not change during the episode.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Scene {
    /// The task (`point-goal`, `point-circle`, `velocity`, `toy-1d`).
    pub kind: String,
    /// Task constants by name (`arena`, `radius`, `x_limit`, `speed_limit`, ...).
    #[serde(default)]
    pub values: BTreeMap<String, f64>,
    /// Discs (hazards, the first goal).
    #[serde(default)]
    pub circles: Vec<Circle>,
}

/// One replayed evaluation episode.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Replay {
    /// File format version ([`VERSION`]).
    pub version: u32,
    /// The run's name.
    pub run: String,
    /// The built-in task.
    pub task: String,
    /// The env step of the evaluation round.
    pub round_env_step: u64,
    /// The policy version evaluated.
    pub model_version: u64,
    /// The episode's number in its round.
    pub episode: u64,
    /// `costliest` or `median`.
    pub pick: String,
    /// Whether the shield filtered the actions.
    pub shielded: bool,
    /// The run's episode cost limit.
    pub cost_limit: f64,
    /// The scene.
    pub scene: Scene,
    /// Column names of `frames`.
    pub frame_names: Vec<String>,
    /// T + 1 rows: the state at reset, then after each step.
    pub frames: Vec<Vec<f64>>,
    /// T rows of the action dimension.
    pub actions: Vec<Vec<f64>>,
    /// T rewards.
    pub rewards: Vec<f64>,
    /// T costs (the first cost component).
    pub costs: Vec<f64>,
}

impl Replay {
    /// Reads and checks a replay file: its version, and rows and columns that line up, so the
    /// pictures can index them without checking again.
    pub fn parse(bytes: &[u8]) -> Result<Replay, ReplayError> {
        let r: Replay = serde_json::from_slice(bytes)?;
        if r.version != VERSION {
            return Err(ReplayError::Version(r.version));
        }
        let t = r.rewards.len();
        if r.frames.len() != t + 1 || r.actions.len() != t || r.costs.len() != t {
            return Err(ReplayError::Shape(format!(
                "{} frames, {} actions, {} rewards and {} costs (want T + 1, T, T, T)",
                r.frames.len(),
                r.actions.len(),
                t,
                r.costs.len()
            )));
        }
        let cols = r.frame_names.len();
        if let Some(k) = r.frames.iter().position(|f| f.len() != cols) {
            return Err(ReplayError::Shape(format!(
                "frame {k} has {} values for {cols} names",
                r.frames[k].len()
            )));
        }
        let dim = r.actions.first().map_or(0, Vec::len);
        if let Some(k) = r.actions.iter().position(|a| a.len() != dim) {
            return Err(ReplayError::Shape(format!(
                "action {k} has {} values, action 0 has {dim}",
                r.actions[k].len()
            )));
        }
        Ok(r)
    }

    /// The number of steps T.
    pub fn steps(&self) -> usize {
        self.rewards.len()
    }

    /// The column of frame value `name`, one per frame.
    pub fn column(&self, name: &str) -> Result<Vec<f64>, ReplayError> {
        let i = self
            .frame_names
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| ReplayError::Shape(format!("no frame value {name:?}")))?;
        Ok(self.frames.iter().map(|f| f[i]).collect())
    }

    /// The task constant `name`.
    pub fn value(&self, name: &str) -> Result<f64, ReplayError> {
        self.scene
            .values
            .get(name)
            .copied()
            .filter(|v| v.is_finite())
            .ok_or_else(|| ReplayError::Shape(format!("no scene value {name:?}")))
    }

    /// Whether step `k` (1-based: the step into frame `k`) cost anything; frame 0 did not.
    pub fn costly(&self, k: usize) -> bool {
        k >= 1 && self.costs.get(k - 1).is_some_and(|c| *c > 0.0)
    }
}

#[cfg(test)]
mod tests;
