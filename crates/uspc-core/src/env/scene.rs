//! What it takes to draw an episode of a built-in task: the episode's fixed layout
//! ([`Scene`], from [`Env::scene`](super::Env::scene)) and, per step, the drawable state
//! ([`Env::frame`](super::Env::frame), one value per [`Scene::frame_names`] entry).
//!
//! Plain data: an episode replay keeps one scene and `T + 1` frames (after reset, then after
//! each step); whoever stores or draws them decides how.

use std::collections::BTreeMap;

use serde::Serialize;

/// An episode's layout: the task's constants, its discs, and the names of its frame values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scene {
    /// The task's registry name (one of [`ENV_NAMES`](super::ENV_NAMES)).
    pub kind: String,
    /// The task's drawing constants by name (arena half-width, limits, ...).
    pub values: BTreeMap<String, f64>,
    /// Discs placed at reset (hazards, the first goal); empty for tasks without any.
    pub circles: Vec<SceneCircle>,
    /// What each value of a frame is, in order.
    pub frame_names: Vec<String>,
}

/// A disc of a scene, in world units.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneCircle {
    /// What the disc is: `"hazard"` or `"goal"`.
    pub role: String,
    /// Centre's `x`.
    pub x: f64,
    /// Centre's `y`.
    pub y: f64,
    /// Radius (> 0).
    pub r: f64,
}

impl Scene {
    /// A scene of `kind` with these constants and frame names, and no discs.
    pub(crate) fn new(kind: &str, values: &[(&str, f32)], frame_names: &[&str]) -> Self {
        Scene {
            kind: kind.to_string(),
            values: values
                .iter()
                .map(|&(name, v)| (name.to_string(), decimal(v)))
                .collect(),
            circles: Vec::new(),
            frame_names: frame_names.iter().map(|n| n.to_string()).collect(),
        }
    }

    /// Adds a disc.
    pub(crate) fn circle(&mut self, role: &str, centre: [f32; 2], r: f32) {
        self.circles.push(SceneCircle {
            role: role.to_string(),
            x: decimal(centre[0]),
            y: decimal(centre[1]),
            r: decimal(r),
        });
    }
}

/// An `f32` as the `f64` of its shortest decimal form (`0.05f32` is `0.05`, not
/// `0.05000000074505806`), so constants read as they are written.
fn decimal(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(f64::from(v))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constants_keep_their_decimal_form() {
        let s = Scene::new("t", &[("dt", 0.05), ("arena", 3.0)], &["x"]);
        assert_eq!(s.values["dt"], 0.05);
        assert_eq!(s.values["arena"], 3.0);
        let json = serde_json::to_value(&s).unwrap();
        assert_eq!(json["values"]["dt"], serde_json::json!(0.05));
        assert_eq!(json["frame_names"], serde_json::json!(["x"]));
        assert_eq!(json["circles"], serde_json::json!([]));
    }
}
