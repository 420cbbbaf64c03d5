//! One epoch of on-policy experience, cut into paths, and its GAE advantages (OmniSafe's
//! `OnPolicyBuffer.finish_path` and `_calculate_adv_and_value_targets` with `gae`).
//!
//! Transitions arrive interleaved from many environments; [`RolloutBuilder`] keeps one open
//! path per environment key (in the service: worker and episode) and closes it when the
//! episode terminates or is truncated. At the end of the epoch the paths still open are cut
//! and, as OmniSafe's adapter does, bootstrapped with the value of the observation they
//! stopped at; a truncated episode bootstraps from its final observation, a terminated one
//! from 0.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::replay::{ReplayBuffer, ReplayDims, Transition};

/// How a path ended, which decides the value GAE starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PathEnd {
    /// A true terminal state: the last value is 0.
    Terminal,
    /// Truncated by a time limit or cut at the epoch's end: the last value is
    /// `V(last_obs)`.
    Bootstrap,
}

/// One environment's consecutive transitions within an epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Path {
    /// Index of its first transition in the [`Rollout`].
    pub start: usize,
    /// Transitions.
    pub len: usize,
    /// How it ended.
    pub end: PathEnd,
}

/// An epoch's transitions, path after path, row-major.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Rollout {
    /// `[N, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[N, act_dim]`, the executed actions.
    pub act: Vec<f32>,
    /// `[N]`.
    pub reward: Vec<f32>,
    /// `[N, num_costs]`.
    pub costs: Vec<f32>,
    /// The paths, covering `0..N` in order.
    pub paths: Vec<Path>,
    /// `[paths, obs_dim]`: the observation after each path's last step.
    pub last_obs: Vec<f32>,
}

impl Rollout {
    /// Transitions.
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    /// Whether it holds no transition.
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }
}

impl Rollout {
    /// The epoch held in a replay buffer whose streams are episodes (as the service stores an
    /// on-policy run's epoch, so checkpoints keep it exactly): transitions oldest first,
    /// grouped into paths by stream.
    pub fn from_replay(buffer: &ReplayBuffer) -> Result<Rollout> {
        let mut b = RolloutBuilder::new(*buffer.dims());
        for slot in buffer.slots_in_order() {
            let (Some(t), Some(stream)) = (buffer.get(slot), buffer.stream_of(slot)) else {
                return Err(Error::Input("replay slot out of range".into()));
            };
            b.push(stream, &t)?;
        }
        Ok(b.take())
    }
}

/// One path being collected.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
struct OpenPath {
    obs: Vec<f32>,
    act: Vec<f32>,
    reward: Vec<f32>,
    costs: Vec<f32>,
    next_obs: Vec<f32>,
}

/// Collects an epoch from interleaved environments, keyed by `K`. Serialisable, so a
/// checkpoint can hold a half-collected epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutBuilder<K: Ord> {
    obs_dim: usize,
    act_dim: usize,
    num_costs: usize,
    /// Paths closed so far, with how they ended.
    closed: Vec<(OpenPath, PathEnd)>,
    /// Paths still open, by environment key (ordered, so an epoch is assembled the same way
    /// whatever the arrival interleaving of its closing).
    open: BTreeMap<K, OpenPath>,
    len: usize,
}

impl<K: Ord> RolloutBuilder<K> {
    /// An empty epoch of transitions of `dims`.
    pub fn new(dims: ReplayDims) -> Self {
        Self {
            obs_dim: dims.obs_dim,
            act_dim: dims.act_dim,
            num_costs: dims.num_costs,
            closed: Vec::new(),
            open: BTreeMap::new(),
            len: 0,
        }
    }

    /// Transitions collected.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing was collected yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends a transition of environment `key`; a terminated or truncated one closes the
    /// key's path.
    pub fn push(&mut self, key: K, t: &Transition<'_>) -> Result<()> {
        if t.obs.len() != self.obs_dim
            || t.next_obs.len() != self.obs_dim
            || t.act.len() != self.act_dim
            || t.costs.len() != self.num_costs
        {
            return Err(Error::Input(
                "rollout: transition has the wrong widths".into(),
            ));
        }
        let mut path = self.open.remove(&key).unwrap_or_default();
        path.obs.extend_from_slice(t.obs);
        path.act.extend_from_slice(t.act);
        path.reward.push(t.reward);
        path.costs.extend_from_slice(t.costs);
        path.next_obs.clear();
        path.next_obs.extend_from_slice(t.next_obs);
        self.len += 1;
        match (t.terminated, t.truncated) {
            (true, _) => self.closed.push((path, PathEnd::Terminal)),
            (false, true) => self.closed.push((path, PathEnd::Bootstrap)),
            (false, false) => {
                self.open.insert(key, path);
            }
        }
        Ok(())
    }

    /// The epoch: closed paths in closing order, then the open ones (cut, bootstrapped) by
    /// key. The builder is left empty.
    pub fn take(&mut self) -> Rollout {
        let mut out = Rollout::default();
        let closed = std::mem::take(&mut self.closed);
        let open = std::mem::take(&mut self.open);
        let cut = open.into_values().map(|p| (p, PathEnd::Bootstrap));
        for (p, end) in closed.into_iter().chain(cut) {
            out.paths.push(Path {
                start: out.reward.len(),
                len: p.reward.len(),
                end,
            });
            out.obs.extend(p.obs);
            out.act.extend(p.act);
            out.reward.extend(p.reward);
            out.costs.extend(p.costs);
            out.last_obs.extend(p.next_obs);
        }
        self.len = 0;
        out
    }
}

/// Per-transition advantages and value targets of one signal (reward or one cost).
#[derive(Debug, Clone, PartialEq)]
pub struct Advantages {
    /// GAE advantages, `[N]`.
    pub adv: Vec<f32>,
    /// Value targets `adv + V(s)`, `[N]`.
    pub target: Vec<f32>,
}

/// GAE over every path of `rollout` for one signal: `signal[i]` per transition, `values[i] =
/// V(obs_i)`, and `last_values[p] = V(last_obs_p)` (used only where the path bootstraps).
/// `deltas = r + gamma V' - V`, `adv = discount_cumsum(deltas, gamma * lam)`, `target = adv +
/// V`, exactly as OmniSafe's `gae` estimator (in f64, stored as f32).
pub fn gae(
    rollout: &Rollout,
    signal: &[f32],
    values: &[f32],
    last_values: &[f32],
    gamma: f64,
    lam: f64,
) -> Result<Advantages> {
    let n = rollout.len();
    if signal.len() != n || values.len() != n || last_values.len() != rollout.paths.len() {
        return Err(Error::Input("gae: sizes do not match the rollout".into()));
    }
    let mut adv = vec![0f32; n];
    let mut target = vec![0f32; n];
    for (p, path) in rollout.paths.iter().enumerate() {
        let mut next_value = match path.end {
            PathEnd::Terminal => 0.0,
            PathEnd::Bootstrap => last_values[p] as f64,
        };
        let mut running = 0f64;
        for i in (path.start..path.start + path.len).rev() {
            let v = values[i] as f64;
            let delta = signal[i] as f64 + gamma * next_value - v;
            running = delta + gamma * lam * running;
            adv[i] = running as f32;
            target[i] = (running + v) as f32;
            next_value = v;
        }
    }
    Ok(Advantages { adv, target })
}

/// OmniSafe's buffer `get`: reward advantages standardised (`(a - mean) / (std + 1e-8)`,
/// population std as `dist_statistics_scalar`), cost advantages only mean-centred.
pub fn standardise(adv: &mut [f32], scale: bool) {
    if adv.is_empty() {
        return;
    }
    let n = adv.len() as f64;
    let mean = adv.iter().map(|&x| x as f64).sum::<f64>() / n;
    let std = (adv.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
    for a in adv {
        let centred = *a as f64 - mean;
        *a = if scale {
            centred / (std + 1e-8)
        } else {
            centred
        } as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dims() -> ReplayDims {
        ReplayDims {
            obs_dim: 1,
            act_dim: 1,
            num_costs: 1,
        }
    }

    fn step(builder: &mut RolloutBuilder<u32>, key: u32, x: f32, end: (bool, bool)) {
        let t = Transition {
            obs: &[x],
            act: &[0.0],
            reward: x,
            costs: &[1.0],
            next_obs: &[x + 1.0],
            terminated: end.0,
            truncated: end.1,
        };
        builder.push(key, &t).unwrap();
    }

    #[test]
    fn interleaved_environments_become_paths_that_end_as_they_ended() {
        let mut b = RolloutBuilder::new(dims());
        step(&mut b, 1, 10.0, (false, false));
        step(&mut b, 2, 20.0, (false, false));
        step(&mut b, 1, 11.0, (true, false));
        step(&mut b, 2, 21.0, (false, true));
        step(&mut b, 1, 12.0, (false, false));
        assert_eq!(b.len(), 5);
        let r = b.take();
        assert!(b.is_empty());
        assert_eq!(r.reward, vec![10.0, 11.0, 20.0, 21.0, 12.0]);
        let ends: Vec<_> = r.paths.iter().map(|p| (p.start, p.len, p.end)).collect();
        assert_eq!(
            ends,
            vec![
                (0, 2, PathEnd::Terminal),
                (2, 2, PathEnd::Bootstrap),
                (4, 1, PathEnd::Bootstrap)
            ]
        );
        assert_eq!(r.last_obs, vec![12.0, 22.0, 13.0]);
    }

    #[test]
    fn gae_matches_a_hand_computation() {
        // One terminal path of 2 steps and one cut path of 1 step, gamma 0.5, lam 0.5:
        // path 0: deltas d1 = 2 + 0.5*0 - 1 = 1, d0 = 1 + 0.5*1 - 2 = -0.5;
        //         adv1 = 1, adv0 = -0.5 + 0.25*1 = -0.25; targets 2, 1.75.
        // path 1: last value 4: d = 3 + 0.5*4 - 1 = 4; adv 4, target 5.
        let r = Rollout {
            obs: vec![0.0; 3],
            act: vec![0.0; 3],
            reward: vec![1.0, 2.0, 3.0],
            costs: vec![0.0; 3],
            paths: vec![
                Path {
                    start: 0,
                    len: 2,
                    end: PathEnd::Terminal,
                },
                Path {
                    start: 2,
                    len: 1,
                    end: PathEnd::Bootstrap,
                },
            ],
            last_obs: vec![0.0; 2],
        };
        let a = gae(&r, &r.reward, &[2.0, 1.0, 1.0], &[99.0, 4.0], 0.5, 0.5).unwrap();
        assert_eq!(a.adv, vec![-0.25, 1.0, 4.0]);
        assert_eq!(a.target, vec![1.75, 2.0, 5.0]);
        assert!(gae(&r, &r.reward, &[0.0; 2], &[0.0; 2], 0.5, 0.5).is_err());
    }

    #[test]
    fn reward_advantages_are_standardised_and_cost_advantages_centred() {
        let mut r = vec![1.0, 3.0];
        standardise(&mut r, true);
        assert!(
            (r[0] + 1.0).abs() < 1e-6 && (r[1] - 1.0).abs() < 1e-6,
            "{r:?}"
        );
        let mut c = vec![1.0, 3.0];
        standardise(&mut c, false);
        assert_eq!(c, vec![-1.0, 1.0]);
    }
}
