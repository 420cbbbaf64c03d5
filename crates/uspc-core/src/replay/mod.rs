//! Uniform experience replay for off-policy learners (TD3-Lag, the USPC critics).
//!
//! Layout is struct-of-arrays, allocated once at construction: one flat vector per field, so
//! sampling copies contiguous rows and the memory footprint is exactly predictable
//! ([`ReplayBuffer::memory_bytes`] equals [`ReplayBuffer::raw_bytes`] plus the small stream map
//! described below). When full, the buffer overwrites its oldest item (ring order). Sampling is
//! uniform with replacement, driven by the buffer's own seeded RNG, and writes into a caller-owned
//! [`Batch`] so the training loop does not allocate per update. The whole state, RNG included,
//! round-trips through safetensors bytes so a resumed run samples exactly what the uninterrupted
//! run would have.
//!
//! # Streams and n-step returns
//!
//! Transitions may arrive interleaved from several environment workers ("streams"):
//! [`ReplayBuffer::push_stream`] and [`ReplayBuffer::push_many_stream`] tag each with a `u32`
//! stream id, and plain [`ReplayBuffer::push`]/[`ReplayBuffer::push_many`] use stream 0. Every
//! slot records its stream, its insertion serial (the value of `total_inserted` when it was
//! written) and a forward link to the slot holding the *next* transition of the same stream,
//! together with that transition's serial. The link is set when the follower arrives, and only if
//! the predecessor is still stored (its slot still carries the serial the stream map recorded), so
//! a ring overwrite never splices two streams together. [`ReplayBuffer::sample_nstep_into`] walks
//! these links at sample time to build n-step returns; a walk stops at a termination, a
//! truncation, a missing link, or a link whose target no longer carries the expected serial.
//!
//! The stream map (stream id -> newest slot and serial of that stream) is a `HashMap`. Entries are
//! only useful while their slot is still stored, so when the map grows past twice the capacity the
//! entries whose slot has been overwritten are dropped (amortised O(1) per push; with the usual
//! handful of workers the map never comes near that bound).
//!
//! # Files
//!
//! - `ring.rs`: [`ReplayBuffer`]'s struct-of-arrays storage, pushing and uniform sampling.
//! - `nstep.rs`: the per-stream links, the stream map and n-step sampling.
//! - `file.rs`: the buffer <-> safetensors bytes (format `uspc-replay`, versions 1 and 2).

mod file;
mod nstep;
mod ring;

#[cfg(test)]
mod fixtures;

pub use ring::ReplayBuffer;

/// Per-transition field widths; fixed for the buffer's lifetime.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplayDims {
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub act_dim: usize,
    /// Number of cost signals (at least 1: every constrained task has one).
    pub num_costs: usize,
}

/// One transition to store, borrowed so pushing does not require the caller to allocate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition<'a> {
    /// Observation the action was taken in.
    pub obs: &'a [f32],
    /// Action taken.
    pub act: &'a [f32],
    /// Reward received.
    pub reward: f32,
    /// Costs received, one per constraint.
    pub costs: &'a [f32],
    /// Observation after the step.
    pub next_obs: &'a [f32],
    /// True terminal state: TD targets must not bootstrap from `next_obs`.
    pub terminated: bool,
    /// Time-limit cut: TD targets still bootstrap (stored for diagnostics and resets).
    pub truncated: bool,
}

/// A reusable, caller-owned batch of sampled transitions (row-major, `size` rows).
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Number of rows.
    pub size: usize,
    /// Observations, `[size * obs_dim]`.
    pub obs: Vec<f32>,
    /// Actions, `[size * act_dim]`.
    pub act: Vec<f32>,
    /// Rewards, `[size]`.
    pub reward: Vec<f32>,
    /// Costs, `[size * num_costs]` row-major.
    pub costs: Vec<f32>,
    /// Next observations, `[size * obs_dim]`.
    pub next_obs: Vec<f32>,
    /// 1.0 iff the transition terminated: the TD mask. Truncation alone leaves it 0 so the
    /// target bootstraps, since the state after a time limit still has a future.
    pub done: Vec<f32>,
    /// 1.0 iff the transition was truncated by a time limit.
    pub truncated: Vec<f32>,
    /// Bootstrap multiplier `gamma^m` for a row that accumulated `m` steps, `[size]`. Only
    /// written by [`ReplayBuffer::sample_nstep_into`]; [`ReplayBuffer::sample_into`] leaves it
    /// untouched (1-step consumers apply `gamma` themselves), so it is meaningful only after an
    /// n-step sample.
    pub discount: Vec<f32>,
}

impl Batch {
    /// Allocate a zeroed batch of `size` rows for buffers with `dims`, to be refilled by
    /// [`ReplayBuffer::sample_into`] on every update.
    pub fn new(dims: &ReplayDims, size: usize) -> Self {
        Self {
            size,
            obs: vec![0.0; size.saturating_mul(dims.obs_dim)],
            act: vec![0.0; size.saturating_mul(dims.act_dim)],
            reward: vec![0.0; size],
            costs: vec![0.0; size.saturating_mul(dims.num_costs)],
            next_obs: vec![0.0; size.saturating_mul(dims.obs_dim)],
            done: vec![0.0; size],
            truncated: vec![0.0; size],
            discount: vec![0.0; size],
        }
    }

    /// Whether every field [`ReplayBuffer::sample_into`] writes has the length `size` rows of
    /// `dims` require (`discount` is not checked: the 1-step sampler never touches it).
    fn fits(&self, dims: &ReplayDims) -> bool {
        let rows = |w: usize| self.size.checked_mul(w);
        rows(dims.obs_dim) == Some(self.obs.len())
            && rows(dims.act_dim) == Some(self.act.len())
            && rows(dims.num_costs) == Some(self.costs.len())
            && rows(dims.obs_dim) == Some(self.next_obs.len())
            && self.reward.len() == self.size
            && self.done.len() == self.size
            && self.truncated.len() == self.size
    }
}
