//! Test fixtures shared by the replay tests: pattern transitions whose every field is a
//! function of their index, and helpers that fill buffers with them.

use super::{Batch, ReplayBuffer, ReplayDims, Transition};

pub(super) const D: ReplayDims = ReplayDims {
    obs_dim: 3,
    act_dim: 2,
    num_costs: 2,
};

/// Owned fields of the k-th pattern transition; every field is a function of `k`, so a
/// sampled row can be checked for being one real stored transition.
pub(super) struct Owned {
    pub(super) obs: Vec<f32>,
    pub(super) act: Vec<f32>,
    pub(super) reward: f32,
    pub(super) costs: Vec<f32>,
    pub(super) next_obs: Vec<f32>,
    pub(super) terminated: bool,
    pub(super) truncated: bool,
}

pub(super) fn pattern(k: usize, d: &ReplayDims) -> Owned {
    let kf = k as f32;
    Owned {
        obs: (0..d.obs_dim).map(|j| kf + 0.01 * j as f32).collect(),
        act: (0..d.act_dim).map(|j| -kf - 0.1 * j as f32).collect(),
        reward: kf,
        costs: (0..d.num_costs).map(|j| ((k + j) % 2) as f32).collect(),
        next_obs: (0..d.obs_dim).map(|j| kf + 1.0 + 0.01 * j as f32).collect(),
        terminated: k % 3 == 0,
        truncated: k % 5 == 0 && k % 3 != 0,
    }
}

pub(super) fn tr(o: &Owned) -> Transition<'_> {
    Transition {
        obs: &o.obs,
        act: &o.act,
        reward: o.reward,
        costs: &o.costs,
        next_obs: &o.next_obs,
        terminated: o.terminated,
        truncated: o.truncated,
    }
}

pub(super) fn filled(cap: usize, n: usize, seed: u64) -> ReplayBuffer {
    let mut b = ReplayBuffer::new(D, cap, seed).expect("valid");
    for k in 0..n {
        b.push(&tr(&pattern(k, &D))).expect("valid");
    }
    b
}

/// Check every row of `batch` is exactly pattern(k) for some stored k in `range`;
/// return the ks.
pub(super) fn check_rows(
    batch: &Batch,
    d: &ReplayDims,
    range: std::ops::Range<usize>,
) -> Vec<usize> {
    (0..batch.size)
        .map(|r| {
            let k = batch.reward[r] as usize;
            assert_eq!(batch.reward[r], k as f32);
            assert!(range.contains(&k), "row {r} holds k={k}, not in {range:?}");
            let p = pattern(k, d);
            assert_eq!(&batch.obs[r * d.obs_dim..(r + 1) * d.obs_dim], &p.obs[..]);
            assert_eq!(&batch.act[r * d.act_dim..(r + 1) * d.act_dim], &p.act[..]);
            assert_eq!(
                &batch.costs[r * d.num_costs..(r + 1) * d.num_costs],
                &p.costs[..]
            );
            assert_eq!(
                &batch.next_obs[r * d.obs_dim..(r + 1) * d.obs_dim],
                &p.next_obs[..]
            );
            assert_eq!(batch.done[r], if p.terminated { 1.0 } else { 0.0 });
            assert_eq!(batch.truncated[r], if p.truncated { 1.0 } else { 0.0 });
            k
        })
        .collect()
}

/// A transition identified by `id` (stored in `obs[0]`, and `next_obs[0] = id + 0.5`), with
/// `obs[1]` = its stream, the given reward and costs `[2 r, -r]`.
pub(super) fn step(
    id: usize,
    stream: u32,
    reward: f32,
    terminated: bool,
    truncated: bool,
) -> Owned {
    let idf = id as f32;
    Owned {
        obs: vec![idf, stream as f32, 0.0],
        act: vec![-idf, 1.0],
        reward,
        costs: vec![2.0 * reward, -reward],
        next_obs: vec![idf + 0.5, stream as f32, 1.0],
        terminated,
        truncated,
    }
}

/// Pushes `(stream, id, reward, terminated, truncated)` rows from a compact seed list.
pub(super) fn streamed(cap: usize, n: usize, seed: u64) -> ReplayBuffer {
    let mut b = ReplayBuffer::new(D, cap, seed).expect("valid");
    for k in 0..n {
        let s = (k * 7 % 3) as u32;
        let o = step(k, s, k as f32, k % 11 == 10, k % 13 == 12);
        b.push_stream(s, &tr(&o)).expect("valid");
    }
    b
}
