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

use crate::error::{Error, Result};
use crate::rng::RngState;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;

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

/// Fixed-capacity ring buffer of transitions with seeded uniform sampling.
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    dims: ReplayDims,
    capacity: usize,
    /// Bytes of one transition, computed (overflow-checked) once at construction.
    transition_bytes: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    reward: Vec<f32>,
    costs: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
    /// Stream id of each slot.
    stream: Vec<u32>,
    /// Insertion serial of each slot (`total_inserted` at the time it was written).
    serial: Vec<u64>,
    /// Slot of the next transition of the same stream, or [`NO_LINK`].
    next_in_stream: Vec<u32>,
    /// Serial the `next_in_stream` slot must carry for the link to be valid ([`NO_SERIAL`] when
    /// there is no link).
    next_serial: Vec<u64>,
    /// Stream id -> (slot, serial) of that stream's newest transition; see the module docs.
    last_in_stream: HashMap<u32, (u32, u64)>,
    /// Slot the next push writes.
    cursor: usize,
    len: usize,
    total_inserted: u64,
    rng: ChaCha8Rng,
}

/// `next_in_stream` value for "no following transition stored".
const NO_LINK: u32 = u32::MAX;
/// `next_serial` value paired with [`NO_LINK`].
const NO_SERIAL: u64 = u64::MAX;
/// Bytes of the per-slot stream bookkeeping: stream id, serial, link slot, link serial.
const LINK_BYTES: usize = 4 + 8 + 4 + 8;

/// Format tag in the safetensors metadata, so foreign files are rejected with a clear message.
const FORMAT: &str = "uspc-replay";
/// Version of the saved layout; bump when it changes. Version 2 added the per-slot stream,
/// serial and link arrays and the stream map.
const VERSION: &str = "2";
/// The previous layout (no stream bookkeeping), still readable: see
/// [`ReplayBuffer::from_safetensors`].
const VERSION_V1: &str = "1";

/// Allocate exactly `n` elements, reporting failure instead of aborting the process
/// (a corrupt checkpoint could ask for an absurd capacity).
fn alloc<T: Clone>(n: usize, fill: T) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(n)
        .map_err(|e| Error::Config(format!("cannot allocate replay storage of {n} items: {e}")))?;
    v.resize(n, fill);
    Ok(v)
}

fn check_slice(what: &str, got: &[f32], want: usize) -> Result<()> {
    if got.len() != want {
        return Err(Error::Input(format!(
            "transition {what} has length {}, expected {want}",
            got.len()
        )));
    }
    if let Some(i) = got.iter().position(|x| !x.is_finite()) {
        return Err(Error::Input(format!(
            "transition {what}[{i}] is not finite ({})",
            got[i]
        )));
    }
    Ok(())
}

impl ReplayBuffer {
    /// Create an empty buffer holding up to `capacity` transitions, sampling with an RNG seeded
    /// from `seed`. All storage is allocated here.
    ///
    /// # Errors
    /// [`Error::Config`] when `capacity` or any dimension is 0, or the storage size overflows or
    /// cannot be allocated.
    pub fn new(dims: ReplayDims, capacity: usize, seed: u64) -> Result<Self> {
        Self::with_rng(dims, capacity, ChaCha8Rng::seed_from_u64(seed))
    }

    fn with_rng(dims: ReplayDims, capacity: usize, rng: ChaCha8Rng) -> Result<Self> {
        if capacity == 0 {
            return Err(Error::Config("replay capacity must be at least 1".into()));
        }
        // Slots are linked by u32 index with u32::MAX reserved for "no link".
        if u32::try_from(capacity).map_or(true, |c| c == u32::MAX) {
            return Err(Error::Config(format!(
                "replay capacity {capacity} exceeds the supported maximum {}",
                u32::MAX - 1
            )));
        }
        if dims.obs_dim == 0 || dims.act_dim == 0 || dims.num_costs == 0 {
            return Err(Error::Config(format!(
                "replay dims must all be at least 1, got {dims:?}"
            )));
        }
        let size = |w: usize| {
            capacity.checked_mul(w).ok_or_else(|| {
                Error::Config(format!("replay capacity {capacity} x width {w} overflows"))
            })
        };
        // Total byte count must also be representable, so raw_bytes never overflows.
        let transition_bytes = Self::transition_bytes(&dims)
            .filter(|b| b.checked_mul(capacity).is_some())
            .ok_or_else(|| Error::Config(format!("replay capacity {capacity} is too large")))?;
        Ok(Self {
            obs: alloc(size(dims.obs_dim)?, 0.0)?,
            act: alloc(size(dims.act_dim)?, 0.0)?,
            reward: alloc(capacity, 0.0)?,
            costs: alloc(size(dims.num_costs)?, 0.0)?,
            next_obs: alloc(size(dims.obs_dim)?, 0.0)?,
            terminated: alloc(capacity, 0)?,
            truncated: alloc(capacity, 0)?,
            stream: alloc(capacity, 0)?,
            serial: alloc(capacity, 0)?,
            next_in_stream: alloc(capacity, NO_LINK)?,
            next_serial: alloc(capacity, NO_SERIAL)?,
            last_in_stream: HashMap::new(),
            dims,
            capacity,
            transition_bytes,
            cursor: 0,
            len: 0,
            total_inserted: 0,
            rng,
        })
    }

    /// Bytes one stored transition occupies (f32 fields, two flag bytes and the
    /// [`LINK_BYTES`] of stream bookkeeping); `None` on overflow.
    fn transition_bytes(d: &ReplayDims) -> Option<usize> {
        let floats = d
            .obs_dim
            .checked_mul(2)?
            .checked_add(d.act_dim)?
            .checked_add(d.num_costs)?
            .checked_add(1)?;
        floats
            .checked_mul(std::mem::size_of::<f32>())?
            .checked_add(2 + LINK_BYTES)
    }

    fn validate(&self, t: &Transition) -> Result<()> {
        let d = &self.dims;
        check_slice("obs", t.obs, d.obs_dim)?;
        check_slice("act", t.act, d.act_dim)?;
        check_slice("costs", t.costs, d.num_costs)?;
        check_slice("next_obs", t.next_obs, d.obs_dim)?;
        if !t.reward.is_finite() {
            return Err(Error::Input(format!(
                "transition reward is not finite ({})",
                t.reward
            )));
        }
        Ok(())
    }

    /// Write an already validated transition of `stream` at the cursor, link it from the
    /// stream's previous transition if that one is still stored, and advance the ring.
    fn write(&mut self, stream: u32, t: &Transition) {
        let i = self.cursor;
        let d = self.dims;
        self.obs[i * d.obs_dim..(i + 1) * d.obs_dim].copy_from_slice(t.obs);
        self.act[i * d.act_dim..(i + 1) * d.act_dim].copy_from_slice(t.act);
        self.reward[i] = t.reward;
        self.costs[i * d.num_costs..(i + 1) * d.num_costs].copy_from_slice(t.costs);
        self.next_obs[i * d.obs_dim..(i + 1) * d.obs_dim].copy_from_slice(t.next_obs);
        self.terminated[i] = u8::from(t.terminated);
        self.truncated[i] = u8::from(t.truncated);
        let serial = self.total_inserted;
        self.stream[i] = stream;
        self.serial[i] = serial;
        self.next_in_stream[i] = NO_LINK;
        self.next_serial[i] = NO_SERIAL;
        // `i < capacity < u32::MAX`, checked at construction.
        let slot = i as u32;
        if let Some((prev, prev_serial)) = self.last_in_stream.insert(stream, (slot, serial)) {
            let p = prev as usize;
            // Written after the overwrite of slot i, so a predecessor that lived in slot i (or was
            // overwritten earlier) shows a different serial and is not linked.
            if self.serial.get(p) == Some(&prev_serial) {
                self.next_in_stream[p] = slot;
                self.next_serial[p] = serial;
            }
        }
        self.cursor = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.total_inserted += 1;
        self.prune_streams();
    }

    /// Drop stream-map entries whose slot has been overwritten once the map exceeds twice the
    /// capacity (after pruning at most `capacity` remain, so this is amortised O(1) per push).
    fn prune_streams(&mut self) {
        if self.last_in_stream.len() <= self.capacity.saturating_mul(2) {
            return;
        }
        let serial = &self.serial;
        self.last_in_stream
            .retain(|_, &mut (slot, s)| serial.get(slot as usize) == Some(&s));
    }

    /// The slot following `j` in its stream, if the link exists and its target still holds the
    /// transition the link was made for.
    fn link(&self, j: usize) -> Option<usize> {
        let next = *self.next_in_stream.get(j)?;
        if next == NO_LINK {
            return None;
        }
        let nx = next as usize;
        (nx < self.len && self.serial.get(nx) == self.next_serial.get(j)).then_some(nx)
    }

    /// Store one transition, overwriting the oldest when full. Equivalent to
    /// [`Self::push_stream`] with stream 0.
    ///
    /// # Errors
    /// [`Error::Input`] for a wrong field length or a non-finite value; nothing is written then.
    pub fn push(&mut self, t: &Transition) -> Result<()> {
        self.push_stream(0, t)
    }

    /// Store one transition from environment stream `stream`, linking it after that stream's
    /// previous transition (if still stored) for [`Self::sample_nstep_into`].
    ///
    /// # Errors
    /// [`Error::Input`] for a wrong field length or a non-finite value; nothing is written then.
    pub fn push_stream(&mut self, stream: u32, t: &Transition) -> Result<()> {
        self.validate(t)?;
        self.write(stream, t);
        Ok(())
    }

    /// Store several `(stream, transition)` pairs atomically, in order: all are validated before
    /// any is written, like [`Self::push_many`].
    ///
    /// # Errors
    /// [`Error::Input`] naming the first bad element; the buffer is then unchanged.
    pub fn push_many_stream(&mut self, items: &[(u32, Transition)]) -> Result<()> {
        for (k, (_, t)) in items.iter().enumerate() {
            self.validate(t).map_err(|e| match e {
                Error::Input(m) => Error::Input(format!("element {k}: {m}")),
                other => other,
            })?;
        }
        for (stream, t) in items {
            self.write(*stream, t);
        }
        Ok(())
    }

    /// Store several transitions atomically: all are validated before any is written, so a
    /// vectorised collector never leaves a partial batch behind.
    ///
    /// # Errors
    /// [`Error::Input`] naming the first bad element; the buffer is then unchanged.
    pub fn push_many(&mut self, ts: &[Transition]) -> Result<()> {
        for (k, t) in ts.iter().enumerate() {
            self.validate(t).map_err(|e| match e {
                Error::Input(m) => Error::Input(format!("element {k}: {m}")),
                other => other,
            })?;
        }
        for t in ts {
            self.write(0, t);
        }
        Ok(())
    }

    /// Number of transitions currently stored (at most `capacity`).
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing has been stored yet (sampling would fail).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Maximum number of stored transitions.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Field widths, for sizing batches.
    pub fn dims(&self) -> &ReplayDims {
        &self.dims
    }

    /// Transitions ever pushed, including overwritten ones (for step accounting on resume).
    pub fn total_inserted(&self) -> u64 {
        self.total_inserted
    }

    /// Fill `batch` with `batch.size` transitions drawn uniformly with replacement from the
    /// stored ones. Allocates nothing.
    ///
    /// # Errors
    /// [`Error::Input`] when the buffer is empty or the batch was sized for other dims.
    pub fn sample_into(&mut self, batch: &mut Batch) -> Result<()> {
        if self.len == 0 {
            return Err(Error::Input(
                "cannot sample from an empty replay buffer".into(),
            ));
        }
        if !batch.fits(&self.dims) {
            return Err(Error::Input(format!(
                "batch of size {} does not match replay dims {:?}",
                batch.size, self.dims
            )));
        }
        let d = self.dims;
        for r in 0..batch.size {
            // While not full, the stored items are exactly slots 0..len; when full, all slots.
            let i = self.rng.random_range(0..self.len);
            batch.obs[r * d.obs_dim..(r + 1) * d.obs_dim]
                .copy_from_slice(&self.obs[i * d.obs_dim..(i + 1) * d.obs_dim]);
            batch.act[r * d.act_dim..(r + 1) * d.act_dim]
                .copy_from_slice(&self.act[i * d.act_dim..(i + 1) * d.act_dim]);
            batch.reward[r] = self.reward[i];
            batch.costs[r * d.num_costs..(r + 1) * d.num_costs]
                .copy_from_slice(&self.costs[i * d.num_costs..(i + 1) * d.num_costs]);
            batch.next_obs[r * d.obs_dim..(r + 1) * d.obs_dim]
                .copy_from_slice(&self.next_obs[i * d.obs_dim..(i + 1) * d.obs_dim]);
            batch.done[r] = f32::from(self.terminated[i]);
            batch.truncated[r] = f32::from(self.truncated[i]);
        }
        Ok(())
    }

    /// Fill `batch` with `batch.size` n-step transitions. Start slots are drawn exactly like
    /// [`Self::sample_into`] (one uniform index per row, same RNG stream), so for `n = 1` every
    /// field equals `sample_into`'s and `discount` is `gamma`.
    ///
    /// From the start transition `t` the walk follows the same-stream links for up to `n - 1`
    /// further steps, stopping early after a terminated or truncated transition, or where the
    /// next transition of the stream is not (or no longer) stored. With `m` transitions walked:
    /// `reward = sum_{k<m} gamma^k r_{t+k}` (each cost likewise), `next_obs`, `done` and
    /// `truncated` come from the last walked transition, and `discount = gamma^m` is the
    /// multiplier of the bootstrap value, i.e. the TD target is
    /// `reward + discount * (1 - done) * Q(next_obs)`. `obs` and `act` are the start's.
    /// Allocates nothing.
    ///
    /// # Errors
    /// [`Error::Input`] when the buffer is empty, the batch was sized for other dims (including
    /// `discount`), `n` is 0 or `gamma` is not a finite number in `[0, 1]`; nothing is sampled
    /// then.
    pub fn sample_nstep_into(&mut self, batch: &mut Batch, n: usize, gamma: f32) -> Result<()> {
        if n == 0 {
            return Err(Error::Input("n-step horizon must be at least 1".into()));
        }
        if !(0.0..=1.0).contains(&gamma) {
            return Err(Error::Input(format!(
                "n-step discount gamma must lie in [0, 1], got {gamma}"
            )));
        }
        if self.len == 0 {
            return Err(Error::Input(
                "cannot sample from an empty replay buffer".into(),
            ));
        }
        if !batch.fits(&self.dims) || batch.discount.len() != batch.size {
            return Err(Error::Input(format!(
                "batch of size {} does not match replay dims {:?}",
                batch.size, self.dims
            )));
        }
        let d = self.dims;
        let nc = d.num_costs;
        for r in 0..batch.size {
            let i = self.rng.random_range(0..self.len);
            batch.obs[r * d.obs_dim..(r + 1) * d.obs_dim]
                .copy_from_slice(&self.obs[i * d.obs_dim..(i + 1) * d.obs_dim]);
            batch.act[r * d.act_dim..(r + 1) * d.act_dim]
                .copy_from_slice(&self.act[i * d.act_dim..(i + 1) * d.act_dim]);
            let mut reward = self.reward[i];
            let costs = &mut batch.costs[r * nc..(r + 1) * nc];
            costs.copy_from_slice(&self.costs[i * nc..(i + 1) * nc]);
            // `g` is gamma^k for the k-th walked transition (k = 0 is the start).
            let mut g = 1.0f32;
            let mut j = i;
            for _ in 1..n {
                if self.terminated[j] != 0 || self.truncated[j] != 0 {
                    break;
                }
                let Some(nx) = self.link(j) else { break };
                g *= gamma;
                reward += g * self.reward[nx];
                for (c, &x) in costs.iter_mut().zip(&self.costs[nx * nc..(nx + 1) * nc]) {
                    *c += g * x;
                }
                j = nx;
            }
            batch.reward[r] = reward;
            batch.next_obs[r * d.obs_dim..(r + 1) * d.obs_dim]
                .copy_from_slice(&self.next_obs[j * d.obs_dim..(j + 1) * d.obs_dim]);
            batch.done[r] = f32::from(self.terminated[j]);
            batch.truncated[r] = f32::from(self.truncated[j]);
            batch.discount[r] = g * gamma;
        }
        Ok(())
    }

    /// Heap bytes actually held by the storage vectors (their allocated capacity), plus an
    /// estimate of the stream map (its entry capacity times the entry size; hash-table control
    /// bytes are not counted). With a few streams the map adds a few hundred bytes.
    pub fn memory_bytes(&self) -> usize {
        let f = std::mem::size_of::<f32>();
        (self.obs.capacity()
            + self.act.capacity()
            + self.reward.capacity()
            + self.costs.capacity()
            + self.next_obs.capacity())
            * f
            + self.terminated.capacity()
            + self.truncated.capacity()
            + self.stream.capacity() * std::mem::size_of::<u32>()
            + self.serial.capacity() * std::mem::size_of::<u64>()
            + self.next_in_stream.capacity() * std::mem::size_of::<u32>()
            + self.next_serial.capacity() * std::mem::size_of::<u64>()
            + self.last_in_stream.capacity() * std::mem::size_of::<(u32, (u32, u64))>()
    }

    /// Ideal payload size, independent of how full the buffer is: `capacity` times the bytes of
    /// one transition (its fields plus 24 bytes of per-slot stream id, serial and link).
    /// Compared against [`Self::memory_bytes`] to catch wasted allocation.
    pub fn raw_bytes(&self) -> usize {
        // Checked at construction not to overflow.
        self.capacity * self.transition_bytes
    }

    /// Serialise the stored transitions (physical slot order, slots `0..len`) with their stream
    /// ids, serials and links, the stream map (rows `[stream, slot, serial]` sorted by stream),
    /// the ring cursor, counters and the sampling RNG state into safetensors bytes.
    ///
    /// # Errors
    /// [`Error::Safetensors`] if the safetensors writer fails.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let d = self.dims;
        let n = self.len;
        let f32_bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let u32_bytes = |v: &[u32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let u64_bytes = |v: &[u64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let mut map: Vec<(u32, (u32, u64))> =
            self.last_in_stream.iter().map(|(&k, &v)| (k, v)).collect();
        map.sort_unstable_by_key(|&(k, _)| k);
        let map_flat: Vec<u64> = map
            .iter()
            .flat_map(|&(k, (slot, s))| [u64::from(k), u64::from(slot), s])
            .collect();
        let fields: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
            (
                "obs",
                Dtype::F32,
                vec![n, d.obs_dim],
                f32_bytes(&self.obs[..n * d.obs_dim]),
            ),
            (
                "act",
                Dtype::F32,
                vec![n, d.act_dim],
                f32_bytes(&self.act[..n * d.act_dim]),
            ),
            ("reward", Dtype::F32, vec![n], f32_bytes(&self.reward[..n])),
            (
                "costs",
                Dtype::F32,
                vec![n, d.num_costs],
                f32_bytes(&self.costs[..n * d.num_costs]),
            ),
            (
                "next_obs",
                Dtype::F32,
                vec![n, d.obs_dim],
                f32_bytes(&self.next_obs[..n * d.obs_dim]),
            ),
            (
                "terminated",
                Dtype::U8,
                vec![n],
                self.terminated[..n].to_vec(),
            ),
            (
                "truncated",
                Dtype::U8,
                vec![n],
                self.truncated[..n].to_vec(),
            ),
            ("stream", Dtype::U32, vec![n], u32_bytes(&self.stream[..n])),
            ("serial", Dtype::U64, vec![n], u64_bytes(&self.serial[..n])),
            (
                "next_in_stream",
                Dtype::U32,
                vec![n],
                u32_bytes(&self.next_in_stream[..n]),
            ),
            (
                "next_serial",
                Dtype::U64,
                vec![n],
                u64_bytes(&self.next_serial[..n]),
            ),
            (
                "stream_last",
                Dtype::U64,
                vec![map.len(), 3],
                u64_bytes(&map_flat),
            ),
        ];
        let mut views = Vec::with_capacity(fields.len());
        for (name, dtype, shape, bytes) in &fields {
            views.push((*name, TensorView::new(*dtype, shape.clone(), bytes)?));
        }
        let rng = RngState::capture(&self.rng);
        let meta: HashMap<String, String> = [
            ("format", FORMAT.to_string()),
            ("version", VERSION.to_string()),
            ("capacity", self.capacity.to_string()),
            ("obs_dim", d.obs_dim.to_string()),
            ("act_dim", d.act_dim.to_string()),
            ("num_costs", d.num_costs.to_string()),
            ("cursor", self.cursor.to_string()),
            ("len", self.len.to_string()),
            ("total_inserted", self.total_inserted.to_string()),
            ("rng_seed", rng.seed_hex),
            ("rng_stream", rng.stream.to_string()),
            ("rng_word_pos", rng.word_pos),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        Ok(safetensors::serialize(views, Some(meta))?)
    }

    /// Restore a buffer written by [`Self::to_safetensors`], contents and RNG state included, so
    /// sampling continues exactly where the saved buffer left off.
    ///
    /// Version-1 files (written before stream bookkeeping existed) are still read: every slot
    /// is then stream 0 with its serial derived from the ring counters and no links, and the
    /// stream map is empty, because v1 could not tell interleaved workers apart and linking
    /// consecutive slots could splice streams together. n-step walks over restored v1 data are
    /// therefore 1-step; transitions pushed after the restore link normally.
    ///
    /// # Errors
    /// [`Error::Checkpoint`] for anything malformed: bad safetensors framing, missing or
    /// unparsable metadata, an unknown version, inconsistent counters, wrong tensor shapes or
    /// dtypes, non-finite values, flags other than 0/1, serials that do not match the ring
    /// counters, or links and stream-map entries a sequence of pushes could not have produced.
    pub fn from_safetensors(bytes: &[u8]) -> Result<Self> {
        let bad = |m: String| Error::Checkpoint(format!("replay buffer: {m}"));
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| bad(format!("bad header: {e}")))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| bad(format!("bad file: {e}")))?;
        let meta = header
            .metadata()
            .as_ref()
            .ok_or_else(|| bad("missing metadata".into()))?;
        let get = |k: &str| {
            meta.get(k)
                .map(String::as_str)
                .ok_or_else(|| bad(format!("missing metadata key {k:?}")))
        };
        if get("format")? != FORMAT {
            return Err(bad(format!(
                "format is {:?}, not {FORMAT:?}",
                get("format")?
            )));
        }
        let version = get("version")?;
        if version != VERSION && version != VERSION_V1 {
            return Err(bad(format!(
                "unsupported version {version:?} (expected {VERSION} or {VERSION_V1})"
            )));
        }
        fn parse<T: std::str::FromStr>(k: &str, v: &str) -> std::result::Result<T, String> {
            v.parse()
                .map_err(|_| format!("metadata {k}={v:?} is not a valid number"))
        }
        let num = |k: &str| get(k).and_then(|v| parse::<usize>(k, v).map_err(bad));
        let dims = ReplayDims {
            obs_dim: num("obs_dim")?,
            act_dim: num("act_dim")?,
            num_costs: num("num_costs")?,
        };
        let capacity = num("capacity")?;
        let cursor = num("cursor")?;
        let len = num("len")?;
        let total_inserted: u64 = parse("total_inserted", get("total_inserted")?).map_err(bad)?;
        let seed_hex = get("rng_seed")?;
        // RngState::restore slices the hex by byte offsets, so reject non-ASCII up front.
        if !seed_hex.is_ascii() {
            return Err(bad("rng_seed must be 64 hex digits".into()));
        }
        let rng_state = RngState {
            seed_hex: seed_hex.to_string(),
            stream: parse("rng_stream", get("rng_stream")?).map_err(bad)?,
            word_pos: get("rng_word_pos")?.to_string(),
        };

        // Counters must describe a state `push` could have produced.
        let full = len == capacity;
        if len > capacity
            || cursor >= capacity.max(1)
            || (!full && cursor != len)
            || total_inserted < len as u64
            || (full && total_inserted % capacity as u64 != cursor as u64)
            || (!full && total_inserted != len as u64)
        {
            return Err(bad(format!(
                "inconsistent counters: capacity {capacity}, len {len}, cursor {cursor}, \
                 total_inserted {total_inserted}"
            )));
        }

        let rng = rng_state.restore().map_err(|e| bad(e.to_string()))?;
        let mut buf = Self::with_rng(dims, capacity, rng).map_err(|e| bad(e.to_string()))?;

        let floats = |name: &str, width: Option<usize>, out: &mut [f32]| -> Result<()> {
            let t = st
                .tensor(name)
                .map_err(|_| bad(format!("missing tensor {name:?}")))?;
            let shape: Vec<usize> = match width {
                Some(w) => vec![len, w],
                None => vec![len],
            };
            if t.dtype() != Dtype::F32 || t.shape() != shape.as_slice() {
                return Err(bad(format!(
                    "tensor {name:?} is {:?} {:?}, expected F32 {shape:?}",
                    t.dtype(),
                    t.shape()
                )));
            }
            let dst = out
                .get_mut(..shape.iter().product::<usize>())
                .ok_or_else(|| bad(format!("tensor {name:?} larger than the buffer")))?;
            for (o, c) in dst.iter_mut().zip(t.data().chunks_exact(4)) {
                let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                if !v.is_finite() {
                    return Err(bad(format!("tensor {name:?} holds a non-finite value")));
                }
                *o = v;
            }
            Ok(())
        };
        floats("obs", Some(dims.obs_dim), &mut buf.obs)?;
        floats("act", Some(dims.act_dim), &mut buf.act)?;
        floats("reward", None, &mut buf.reward)?;
        floats("costs", Some(dims.num_costs), &mut buf.costs)?;
        floats("next_obs", Some(dims.obs_dim), &mut buf.next_obs)?;
        let flags = |name: &str, out: &mut [u8]| -> Result<()> {
            let t = st
                .tensor(name)
                .map_err(|_| bad(format!("missing tensor {name:?}")))?;
            if t.dtype() != Dtype::U8 || t.shape() != [len] {
                return Err(bad(format!(
                    "tensor {name:?} is {:?} {:?}, expected U8 [{len}]",
                    t.dtype(),
                    t.shape()
                )));
            }
            if t.data().iter().any(|&b| b > 1) {
                return Err(bad(format!("tensor {name:?} holds a flag other than 0/1")));
            }
            out[..len].copy_from_slice(t.data());
            Ok(())
        };
        flags("terminated", &mut buf.terminated)?;
        flags("truncated", &mut buf.truncated)?;

        // Serial slot i must hold: the newest insertion that landed on it.
        let oldest = total_inserted - len as u64;
        let expected_serial = |i: usize| -> u64 {
            if full {
                oldest + ((i + capacity - cursor) % capacity) as u64
            } else {
                i as u64
            }
        };
        if version == VERSION_V1 {
            for i in 0..len {
                buf.serial[i] = expected_serial(i);
            }
        } else {
            let ints = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<Vec<u64>> {
                let t = st
                    .tensor(name)
                    .map_err(|_| bad(format!("missing tensor {name:?}")))?;
                if t.dtype() != dtype || t.shape() != shape {
                    return Err(bad(format!(
                        "tensor {name:?} is {:?} {:?}, expected {dtype:?} {shape:?}",
                        t.dtype(),
                        t.shape()
                    )));
                }
                Ok(match dtype {
                    Dtype::U32 => t
                        .data()
                        .chunks_exact(4)
                        .map(|c| u64::from(u32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                        .collect(),
                    _ => t
                        .data()
                        .chunks_exact(8)
                        .map(|c| {
                            u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])
                        })
                        .collect(),
                })
            };
            let narrow = |v: u64| u32::try_from(v).map_err(|_| bad("u32 value overflows".into()));
            let stream = ints("stream", Dtype::U32, &[len])?;
            let serial = ints("serial", Dtype::U64, &[len])?;
            let next = ints("next_in_stream", Dtype::U32, &[len])?;
            let next_serial = ints("next_serial", Dtype::U64, &[len])?;
            for (i, &s) in serial.iter().enumerate() {
                if s != expected_serial(i) {
                    return Err(bad(format!(
                        "slot {i} has serial {s}, expected {} from the ring counters",
                        expected_serial(i)
                    )));
                }
            }
            for i in 0..len {
                let (nx, ns) = (next[i], next_serial[i]);
                let ok = if nx == u64::from(NO_LINK) {
                    ns == NO_SERIAL
                } else {
                    let nxi = usize::try_from(nx).unwrap_or(usize::MAX);
                    nxi < len && serial[nxi] == ns && ns > serial[i] && stream[nxi] == stream[i]
                };
                if !ok {
                    return Err(bad(format!(
                        "slot {i} links to slot {nx} with serial {ns}, which is not a later \
                         transition of its stream"
                    )));
                }
                buf.stream[i] = narrow(stream[i])?;
                buf.serial[i] = serial[i];
                buf.next_in_stream[i] = narrow(nx)?;
                buf.next_serial[i] = ns;
            }
            let rows = st
                .tensor("stream_last")
                .map_err(|_| bad("missing tensor \"stream_last\"".into()))?
                .shape()
                .first()
                .copied()
                .unwrap_or(0);
            let map = ints("stream_last", Dtype::U64, &[rows, 3])?;
            for row in map.chunks_exact(3) {
                let (id, slot, s) = (narrow(row[0])?, row[1], row[2]);
                let slot_ok = usize::try_from(slot).is_ok_and(|p| p < capacity)
                    && s < total_inserted
                    && s % capacity as u64 == slot;
                // A still-stored newest transition must belong to the stream and have no
                // successor yet.
                let live_ok = s < oldest || {
                    let p = (s % capacity as u64) as usize;
                    buf.stream[p] == id && buf.next_in_stream[p] == NO_LINK
                };
                if !slot_ok || !live_ok {
                    return Err(bad(format!(
                        "stream map entry {id} -> slot {slot} serial {s} is inconsistent"
                    )));
                }
                if buf.last_in_stream.insert(id, (narrow(slot)?, s)).is_some() {
                    return Err(bad(format!("stream map lists stream {id} twice")));
                }
            }
        }
        buf.cursor = cursor;
        buf.len = len;
        buf.total_inserted = total_inserted;
        Ok(buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const D: ReplayDims = ReplayDims {
        obs_dim: 3,
        act_dim: 2,
        num_costs: 2,
    };

    /// Owned fields of the k-th pattern transition; every field is a function of `k`, so a
    /// sampled row can be checked for being one real stored transition.
    struct Owned {
        obs: Vec<f32>,
        act: Vec<f32>,
        reward: f32,
        costs: Vec<f32>,
        next_obs: Vec<f32>,
        terminated: bool,
        truncated: bool,
    }

    fn pattern(k: usize, d: &ReplayDims) -> Owned {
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

    fn tr(o: &Owned) -> Transition<'_> {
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

    fn filled(cap: usize, n: usize, seed: u64) -> ReplayBuffer {
        let mut b = ReplayBuffer::new(D, cap, seed).expect("valid");
        for k in 0..n {
            b.push(&tr(&pattern(k, &D))).expect("valid");
        }
        b
    }

    /// Check every row of `batch` is exactly pattern(k) for some stored k in `range`;
    /// return the ks.
    fn check_rows(batch: &Batch, d: &ReplayDims, range: std::ops::Range<usize>) -> Vec<usize> {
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

    #[test]
    fn config_errors() {
        assert!(matches!(ReplayBuffer::new(D, 0, 0), Err(Error::Config(_))));
        for d in [
            ReplayDims { obs_dim: 0, ..D },
            ReplayDims { act_dim: 0, ..D },
            ReplayDims { num_costs: 0, ..D },
        ] {
            assert!(matches!(ReplayBuffer::new(d, 10, 0), Err(Error::Config(_))));
        }
        let huge = ReplayDims {
            obs_dim: usize::MAX / 2,
            ..D
        };
        assert!(matches!(
            ReplayBuffer::new(huge, 10, 0),
            Err(Error::Config(_))
        ));
    }

    #[test]
    fn empty_sample_and_mismatched_batch_are_input_errors() {
        let mut b = ReplayBuffer::new(D, 4, 0).expect("valid");
        assert!(b.is_empty());
        let mut batch = Batch::new(&D, 8);
        assert!(matches!(b.sample_into(&mut batch), Err(Error::Input(_))));
        b.push(&tr(&pattern(1, &D))).expect("valid");
        let other = ReplayDims { obs_dim: 4, ..D };
        let mut wrong = Batch::new(&other, 8);
        assert!(matches!(b.sample_into(&mut wrong), Err(Error::Input(_))));
        let mut short = Batch::new(&D, 8);
        short.done.pop();
        assert!(matches!(b.sample_into(&mut short), Err(Error::Input(_))));
        b.sample_into(&mut batch).expect("valid");
        assert_eq!(check_rows(&batch, &D, 1..2), vec![1; 8]);
    }

    #[test]
    fn ring_overwrite_keeps_newest_capacity_items() {
        let b = filled(5, 13, 0);
        assert_eq!(b.len(), 5);
        assert_eq!(b.capacity(), 5);
        assert_eq!(b.total_inserted(), 13);
        let mut stored: Vec<f32> = b.reward.clone();
        stored.sort_by(f32::total_cmp);
        assert_eq!(stored, vec![8.0, 9.0, 10.0, 11.0, 12.0]);
        // Oldest slot is next to be overwritten.
        assert_eq!(b.cursor, 13 % 5);
        assert_eq!(b.reward[b.cursor], 8.0);
    }

    #[test]
    fn sampled_rows_are_real_transitions_and_cover_the_stored_range() {
        let mut b = filled(50, 120, 3);
        let mut batch = Batch::new(&D, 256);
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..20 {
            b.sample_into(&mut batch).expect("valid");
            seen.extend(check_rows(&batch, &D, 70..120));
        }
        // Uniform over 50 items with 5120 draws: all of them show up.
        assert_eq!(seen.len(), 50);
    }

    #[test]
    fn done_marks_terminated_only() {
        let mut b = ReplayBuffer::new(D, 8, 1).expect("valid");
        let mut term = pattern(1, &D);
        term.terminated = true;
        term.truncated = false;
        let mut trunc = pattern(2, &D);
        trunc.terminated = false;
        trunc.truncated = true;
        let mut both = pattern(3, &D);
        both.terminated = true;
        both.truncated = true;
        let mut neither = pattern(4, &D);
        neither.terminated = false;
        neither.truncated = false;
        b.push_many(&[tr(&term), tr(&trunc), tr(&both), tr(&neither)])
            .expect("valid");
        let mut batch = Batch::new(&D, 400);
        b.sample_into(&mut batch).expect("valid");
        let mut kinds = [0usize; 5];
        for r in 0..batch.size {
            let k = batch.reward[r] as usize;
            kinds[k] += 1;
            let (d, t) = (batch.done[r], batch.truncated[r]);
            match k {
                1 => assert_eq!((d, t), (1.0, 0.0)),
                2 => assert_eq!((d, t), (0.0, 1.0)),
                3 => assert_eq!((d, t), (1.0, 1.0)),
                4 => assert_eq!((d, t), (0.0, 0.0)),
                _ => panic!("unexpected row {k}"),
            }
        }
        assert!(kinds[1..].iter().all(|&c| c > 50), "{kinds:?}");
    }

    #[test]
    fn sampling_is_deterministic_per_seed() {
        let sample = |seed| {
            let mut b = filled(30, 30, seed);
            let mut batch = Batch::new(&D, 64);
            let mut out = Vec::new();
            for _ in 0..3 {
                b.sample_into(&mut batch).expect("valid");
                out.push(batch.clone());
            }
            out
        };
        assert_eq!(sample(7), sample(7));
        assert_ne!(sample(7), sample(8));
    }

    #[test]
    fn push_validates_and_push_many_is_atomic() {
        let mut b = filled(10, 4, 0);
        let good = pattern(100, &D);
        let mut nan = pattern(101, &D);
        nan.next_obs[1] = f32::NAN;
        let mut short = pattern(102, &D);
        short.act.pop();
        let mut inf_r = pattern(103, &D);
        inf_r.reward = f32::INFINITY;
        for bad in [&nan, &short, &inf_r] {
            assert!(matches!(b.push(&tr(bad)), Err(Error::Input(_))));
        }
        let before = (b.len(), b.cursor, b.total_inserted(), b.reward.clone());
        let err = b.push_many(&[tr(&good), tr(&good), tr(&nan)]);
        match err {
            Err(Error::Input(m)) => assert!(m.contains("element 2"), "{m}"),
            other => panic!("expected input error, got {other:?}"),
        }
        assert_eq!(
            (b.len(), b.cursor, b.total_inserted(), b.reward.clone()),
            before
        );
        b.push_many(&[tr(&good), tr(&good)]).expect("valid");
        assert_eq!(b.len(), 6);
        assert_eq!(b.total_inserted(), 6);
    }

    #[test]
    fn memory_matches_raw_bytes() {
        let dims = ReplayDims {
            obs_dim: 28,
            act_dim: 2,
            num_costs: 1,
        };
        let b = ReplayBuffer::new(dims, 100_000, 0).expect("valid");
        let raw = b.raw_bytes();
        // Fields, two flag bytes, and stream id + serial + link slot + link serial.
        assert_eq!(raw, 100_000 * ((2 * 28 + 2 + 1 + 1) * 4 + 2 + 24));
        let mem = b.memory_bytes();
        let ratio = mem as f64 / raw as f64;
        assert!((0.9..=1.1).contains(&ratio), "mem {mem} raw {raw}");
    }

    #[test]
    fn safetensors_round_trip_restores_contents_and_rng() {
        for (cap, n) in [(16, 0), (16, 9), (16, 16), (16, 37)] {
            let mut a = filled(cap, n, 42);
            let mut batch_a = Batch::new(&D, 32);
            if n > 0 {
                // Advance the RNG mid-block so the saved word position is not a block boundary.
                a.sample_into(&mut batch_a).expect("valid");
            }
            let bytes = a.to_safetensors().expect("serialise");
            let mut b = ReplayBuffer::from_safetensors(&bytes).expect("restore");
            assert_eq!(b.dims(), a.dims());
            assert_eq!(
                (b.capacity(), b.len(), b.cursor, b.total_inserted()),
                (a.capacity(), a.len(), a.cursor, a.total_inserted())
            );
            let l = a.len();
            assert_eq!(b.obs[..l * D.obs_dim], a.obs[..l * D.obs_dim]);
            assert_eq!(b.act[..l * D.act_dim], a.act[..l * D.act_dim]);
            assert_eq!(b.reward[..l], a.reward[..l]);
            assert_eq!(b.costs[..l * D.num_costs], a.costs[..l * D.num_costs]);
            assert_eq!(b.next_obs[..l * D.obs_dim], a.next_obs[..l * D.obs_dim]);
            assert_eq!(b.terminated[..l], a.terminated[..l]);
            assert_eq!(b.truncated[..l], a.truncated[..l]);
            if n == 0 {
                assert!(b.is_empty());
                continue;
            }
            let mut batch_b = Batch::new(&D, 32);
            for _ in 0..5 {
                a.sample_into(&mut batch_a).expect("valid");
                b.sample_into(&mut batch_b).expect("valid");
                assert_eq!(batch_a, batch_b);
            }
            // Continuing to push behaves identically too (same overwrite slot).
            let extra = pattern(1000, &D);
            a.push(&tr(&extra)).expect("valid");
            b.push(&tr(&extra)).expect("valid");
            assert_eq!(a.reward, b.reward);
            a.sample_into(&mut batch_a).expect("valid");
            b.sample_into(&mut batch_b).expect("valid");
            assert_eq!(batch_a, batch_b);
        }
    }

    #[test]
    fn malformed_safetensors_are_checkpoint_errors() {
        let a = filled(8, 5, 1);
        let bytes = a.to_safetensors().expect("serialise");
        let is_ckpt =
            |b: &[u8]| matches!(ReplayBuffer::from_safetensors(b), Err(Error::Checkpoint(_)));
        assert!(is_ckpt(&[]));
        assert!(is_ckpt(&bytes[..bytes.len() - 3]));
        assert!(is_ckpt(b"not a safetensors file at all"));
        // Re-write with one metadata field broken at a time.
        let st = SafeTensors::deserialize(&bytes).expect("valid");
        let (_, header) = SafeTensors::read_metadata(&bytes).expect("valid");
        let meta = header.metadata().clone().expect("has metadata");
        let tensors = st.tensors();
        let rewrite = |key: &str, val: Option<&str>| {
            let mut m = meta.clone();
            match val {
                Some(v) => m.insert(key.to_string(), v.to_string()),
                None => m.remove(key),
            };
            safetensors::serialize(tensors.iter().map(|(n, t)| (n.clone(), t.clone())), Some(m))
                .expect("serialise")
        };
        for (k, v) in [
            ("format", Some("other")),
            ("len", Some("6")),
            ("len", Some("x")),
            ("cursor", Some("3")),
            ("capacity", Some("0")),
            ("total_inserted", Some("4")),
            ("rng_seed", Some("zz")),
            ("rng_word_pos", None),
            ("obs_dim", Some("4")),
        ] {
            assert!(is_ckpt(&rewrite(k, v)), "{k}={v:?}");
        }
        // Non-finite stored value.
        let mut obs = st.tensor("obs").expect("has obs").data().to_vec();
        obs[..4].copy_from_slice(&f32::NAN.to_le_bytes());
        let shape = st.tensor("obs").expect("has obs").shape().to_vec();
        let nan_obs = TensorView::new(Dtype::F32, shape, &obs).expect("view");
        let with_nan = safetensors::serialize(
            tensors.iter().map(|(n, t)| {
                (
                    n.clone(),
                    if n == "obs" {
                        nan_obs.clone()
                    } else {
                        t.clone()
                    },
                )
            }),
            Some(meta.clone()),
        )
        .expect("serialise");
        assert!(is_ckpt(&with_nan));
        // The untouched bytes still restore.
        assert!(ReplayBuffer::from_safetensors(&rewrite("format", Some(FORMAT))).is_ok());
    }

    /// A transition identified by `id` (stored in `obs[0]`, and `next_obs[0] = id + 0.5`), with
    /// `obs[1]` = its stream, the given reward and costs `[2 r, -r]`.
    fn step(id: usize, stream: u32, reward: f32, terminated: bool, truncated: bool) -> Owned {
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

    /// Sample `rows` n-step rows and return, per distinct start id, the row's
    /// `(reward, costs, next_obs[0], done, truncated, discount)`.
    #[allow(clippy::type_complexity)]
    fn nstep_rows(
        b: &mut ReplayBuffer,
        n: usize,
        gamma: f32,
        rows: usize,
    ) -> std::collections::BTreeMap<usize, (f32, [f32; 2], f32, f32, f32, f32)> {
        let mut batch = Batch::new(&D, rows);
        b.sample_nstep_into(&mut batch, n, gamma).expect("valid");
        let mut out = std::collections::BTreeMap::new();
        for r in 0..rows {
            let id = batch.obs[r * D.obs_dim] as usize;
            let row = (
                batch.reward[r],
                [batch.costs[r * 2], batch.costs[r * 2 + 1]],
                batch.next_obs[r * D.obs_dim],
                batch.done[r],
                batch.truncated[r],
                batch.discount[r],
            );
            // The same start always yields the same row, and obs/act are the start's.
            assert_eq!(&batch.act[r * 2..r * 2 + 2], &[-(id as f32), 1.0]);
            if let Some(prev) = out.insert(id, row) {
                assert_eq!(prev, row, "start {id}");
            }
        }
        out
    }

    #[test]
    fn nstep_accumulates_discounted_rewards_and_costs() {
        let mut b = ReplayBuffer::new(D, 16, 5).expect("valid");
        for (t, r) in [1.0, 2.0, 3.0, 4.0].into_iter().enumerate() {
            b.push(&tr(&step(t, 0, r, false, false))).expect("valid");
        }
        let rows = nstep_rows(&mut b, 3, 0.5, 200);
        let r0 = 1.0 + 0.5 * 2.0 + 0.25 * 3.0;
        assert_eq!(r0, 2.75);
        assert_eq!(rows[&0], (r0, [2.0 * r0, -r0], 2.5, 0.0, 0.0, 0.125));
        let r1 = 2.0 + 0.5 * 3.0 + 0.25 * 4.0;
        assert_eq!(rows[&1], (r1, [2.0 * r1, -r1], 3.5, 0.0, 0.0, 0.125));
        // Near the end of the stored stream the walk is cut short by the missing successor.
        let r2 = 3.0 + 0.5 * 4.0;
        assert_eq!(rows[&2], (r2, [2.0 * r2, -r2], 3.5, 0.0, 0.0, 0.25));
        assert_eq!(rows[&3], (4.0, [8.0, -4.0], 3.5, 0.0, 0.0, 0.5));
        assert_eq!(rows.len(), 4);
    }

    #[test]
    fn termination_and_truncation_stop_the_walk() {
        for (terminated, truncated) in [(true, false), (false, true)] {
            let mut b = ReplayBuffer::new(D, 16, 9).expect("valid");
            // Episode ending after 2 steps, then the next episode of the same stream.
            b.push(&tr(&step(0, 0, 1.0, false, false))).expect("valid");
            b.push(&tr(&step(1, 0, 2.0, terminated, truncated)))
                .expect("valid");
            for t in 2..5 {
                b.push(&tr(&step(t, 0, 8.0, false, false))).expect("valid");
            }
            let rows = nstep_rows(&mut b, 3, 0.5, 300);
            let done = f32::from(u8::from(terminated));
            let trunc = f32::from(u8::from(truncated));
            assert_eq!(rows[&0], (2.0, [4.0, -2.0], 1.5, done, trunc, 0.25));
            assert_eq!(rows[&1], (2.0, [4.0, -2.0], 1.5, done, trunc, 0.5));
            // The next episode walks normally.
            assert_eq!(
                rows[&2],
                (8.0 + 4.0 + 2.0, [28.0, -14.0], 4.5, 0.0, 0.0, 0.125)
            );
        }
    }

    #[test]
    fn interleaved_streams_never_mix() {
        let mut b = ReplayBuffer::new(D, 64, 2).expect("valid");
        // Stream 0 has rewards 1..=6, stream 1 has rewards 100..=600; alternately pushed, half
        // through push_many_stream and half through push_stream (and stream 0 through push).
        let owned: Vec<(u32, Owned)> = (0..12)
            .map(|k| {
                let s = (k % 2) as u32;
                let r = (k / 2 + 1) as f32 * if s == 0 { 1.0 } else { 100.0 };
                (s, step(k, s, r, false, false))
            })
            .collect();
        let (first, second) = owned.split_at(6);
        let items: Vec<(u32, Transition)> = first.iter().map(|(s, o)| (*s, tr(o))).collect();
        b.push_many_stream(&items).expect("valid");
        for (s, o) in second {
            if *s == 0 {
                b.push(&tr(o)).expect("valid");
            } else {
                b.push_stream(*s, &tr(o)).expect("valid");
            }
        }
        let rows = nstep_rows(&mut b, 3, 0.5, 600);
        assert_eq!(rows.len(), 12);
        for (&id, &(r, c, next, done, trunc, disc)) in &rows {
            let s = id % 2;
            let scale = if s == 0 { 1.0 } else { 100.0 };
            let t = (id / 2) as f32 + 1.0;
            // Steps available in this stream from t (6 per stream), at most 3.
            let m = (7 - (id / 2 + 1)).min(3);
            let want: f32 = (0..m)
                .map(|k| 0.5f32.powi(k as i32) * (t + k as f32) * scale)
                .sum();
            assert_eq!(r, want, "start {id}");
            assert_eq!(c, [2.0 * want, -want]);
            // next_obs is the same stream's transition m - 1 steps later.
            assert_eq!(next, (id + 2 * (m - 1)) as f32 + 0.5, "start {id}");
            assert_eq!((done, trunc), (0.0, 0.0));
            assert_eq!(disc, 0.5f32.powi(m as i32));
        }
    }

    #[test]
    fn ring_overwrite_never_links_into_a_replaced_slot() {
        let mut b = ReplayBuffer::new(D, 4, 3).expect("valid");
        b.push_stream(1, &tr(&step(0, 1, 100.0, false, false)))
            .expect("valid");
        for k in 1..5 {
            // k = 4 overwrites slot 0, which held stream 1's newest transition.
            b.push_stream(0, &tr(&step(k, 0, k as f32, false, false)))
                .expect("valid");
        }
        // Stream 1 continues: its predecessor is gone, so nothing links to it, and in particular
        // the stream-0 transition now in slot 0 must not.
        b.push_stream(1, &tr(&step(5, 1, 200.0, false, false)))
            .expect("valid");
        assert_eq!(b.next_in_stream[0], NO_LINK);
        let rows = nstep_rows(&mut b, 3, 0.5, 300);
        assert_eq!(rows.keys().copied().collect::<Vec<_>>(), vec![2, 3, 4, 5]);
        assert_eq!(rows[&4], (4.0, [8.0, -4.0], 4.5, 0.0, 0.0, 0.5));
        assert_eq!(rows[&5], (200.0, [400.0, -200.0], 5.5, 0.0, 0.0, 0.5));
        assert_eq!(rows[&2].0, 2.0 + 1.5 + 1.0);

        // A link whose target slot no longer carries the recorded serial stops the walk (the
        // check that guards against stale links, exercised directly).
        let from = 2; // slot of id 2, linked to id 3 in slot 3
        assert_eq!(b.next_in_stream[from], 3);
        b.next_serial[from] += 4;
        let rows = nstep_rows(&mut b, 3, 0.5, 300);
        assert_eq!(rows[&2], (2.0, [4.0, -2.0], 2.5, 0.0, 0.0, 0.5));
    }

    #[test]
    fn nstep_with_n_one_equals_sample_into() {
        let mut a = filled(40, 97, 11);
        let mut b = filled(40, 97, 11);
        let mut ba = Batch::new(&D, 128);
        let mut bb = Batch::new(&D, 128);
        for _ in 0..4 {
            a.sample_into(&mut ba).expect("valid");
            b.sample_nstep_into(&mut bb, 1, 0.99).expect("valid");
            assert!(bb.discount.iter().all(|&g| g == 0.99));
            // sample_into leaves discount alone.
            assert!(ba.discount.iter().all(|&g| g == 0.0));
            let mut bb_cmp = bb.clone();
            bb_cmp.discount = ba.discount.clone();
            assert_eq!(ba, bb_cmp);
            check_rows(&ba, &D, 57..97);
        }
        // Deeper walks consume the RNG identically: the start rows stay in step.
        a.sample_into(&mut ba).expect("valid");
        b.sample_nstep_into(&mut bb, 4, 0.9).expect("valid");
        assert_eq!(ba.obs, bb.obs);
        assert_eq!(ba.act, bb.act);
    }

    #[test]
    fn capacity_must_fit_a_u32_link() {
        // Rejected before any allocation.
        assert!(matches!(
            ReplayBuffer::new(D, u32::MAX as usize, 0),
            Err(Error::Config(_))
        ));
    }

    #[test]
    fn nstep_argument_errors() {
        let mut b = ReplayBuffer::new(D, 4, 0).expect("valid");
        let mut batch = Batch::new(&D, 8);
        assert!(matches!(
            b.sample_nstep_into(&mut batch, 2, 0.9),
            Err(Error::Input(_))
        ));
        b.push(&tr(&step(0, 0, 1.0, false, false))).expect("valid");
        for (n, g) in [(0, 0.9), (2, f32::NAN), (2, 1.5), (2, -0.1)] {
            assert!(matches!(
                b.sample_nstep_into(&mut batch, n, g),
                Err(Error::Input(_))
            ));
        }
        let mut short = Batch::new(&D, 8);
        short.discount.pop();
        assert!(matches!(
            b.sample_nstep_into(&mut short, 2, 0.9),
            Err(Error::Input(_))
        ));
        // The 1-step sampler does not need `discount`.
        b.sample_into(&mut short).expect("valid");
        b.sample_nstep_into(&mut batch, 2, 1.0).expect("valid");
        assert_eq!(batch.discount, vec![1.0; 8]);
        // A huge horizon just walks what is there.
        b.sample_nstep_into(&mut batch, usize::MAX, 0.5)
            .expect("valid");
        assert_eq!(batch.discount, vec![0.5; 8]);
    }

    #[test]
    fn push_many_stream_is_atomic() {
        let mut b = ReplayBuffer::new(D, 8, 0).expect("valid");
        let good = step(0, 3, 1.0, false, false);
        let mut bad = step(1, 3, 1.0, false, false);
        bad.costs[0] = f32::INFINITY;
        match b.push_many_stream(&[(3, tr(&good)), (4, tr(&bad))]) {
            Err(Error::Input(m)) => assert!(m.contains("element 1"), "{m}"),
            other => panic!("expected input error, got {other:?}"),
        }
        assert!(b.is_empty());
        assert!(b.last_in_stream.is_empty());
        assert!(matches!(b.push_stream(3, &tr(&bad)), Err(Error::Input(_))));
        assert!(b.last_in_stream.is_empty());
        b.push_many_stream(&[(3, tr(&good)), (3, tr(&good))])
            .expect("valid");
        assert_eq!((b.stream[0], b.stream[1]), (3, 3));
        assert_eq!((b.serial[0], b.serial[1]), (0, 1));
        assert_eq!((b.next_in_stream[0], b.next_serial[0]), (1, 1));
        assert_eq!(b.last_in_stream.get(&3), Some(&(1, 1)));
    }

    #[test]
    fn stream_map_drops_overwritten_entries_when_large() {
        let mut b = ReplayBuffer::new(D, 4, 0).expect("valid");
        let o = step(0, 0, 1.0, false, false);
        for s in 0..100 {
            b.push_stream(s, &tr(&o)).expect("valid");
            assert!(b.last_in_stream.len() <= 8);
        }
        // The newest streams are still linkable.
        b.push_stream(99, &tr(&o)).expect("valid");
        assert_eq!(b.next_in_stream[99 % 4], 100 % 4);
    }

    /// Pushes `(stream, id, reward, terminated, truncated)` rows from a compact seed list.
    fn streamed(cap: usize, n: usize, seed: u64) -> ReplayBuffer {
        let mut b = ReplayBuffer::new(D, cap, seed).expect("valid");
        for k in 0..n {
            let s = (k * 7 % 3) as u32;
            let o = step(k, s, k as f32, k % 11 == 10, k % 13 == 12);
            b.push_stream(s, &tr(&o)).expect("valid");
        }
        b
    }

    #[test]
    fn safetensors_round_trip_preserves_nstep_sampling() {
        for (cap, n) in [(16, 0), (16, 9), (16, 16), (16, 45)] {
            let mut a = streamed(cap, n, 21);
            let mut ba = Batch::new(&D, 32);
            if n > 0 {
                a.sample_nstep_into(&mut ba, 3, 0.9).expect("valid");
            }
            let bytes = a.to_safetensors().expect("serialise");
            let mut b = ReplayBuffer::from_safetensors(&bytes).expect("restore");
            assert_eq!(b.stream, a.stream);
            assert_eq!(b.serial[..a.len()], a.serial[..a.len()]);
            assert_eq!(b.next_in_stream, a.next_in_stream);
            assert_eq!(b.next_serial, a.next_serial);
            assert_eq!(b.last_in_stream, a.last_in_stream);
            if n == 0 {
                assert!(b.is_empty());
                continue;
            }
            let mut bb = Batch::new(&D, 32);
            for k in 0..6 {
                a.sample_nstep_into(&mut ba, 1 + k % 4, 0.9).expect("valid");
                b.sample_nstep_into(&mut bb, 1 + k % 4, 0.9).expect("valid");
                assert_eq!(ba, bb);
            }
            // Pushing more links identically (the stream map came back too).
            for k in n..n + 5 {
                let s = (k * 7 % 3) as u32;
                let o = step(k, s, k as f32, false, false);
                a.push_stream(s, &tr(&o)).expect("valid");
                b.push_stream(s, &tr(&o)).expect("valid");
            }
            assert_eq!(a.next_in_stream, b.next_in_stream);
            a.sample_nstep_into(&mut ba, 3, 0.5).expect("valid");
            b.sample_nstep_into(&mut bb, 3, 0.5).expect("valid");
            assert_eq!(ba, bb);
        }
    }

    /// Rewrite `bytes` with `drop` tensors removed, `replace` tensors substituted and metadata
    /// `key` set to `val`.
    fn rewrite(
        bytes: &[u8],
        drop: &[&str],
        replace: Option<(&str, Dtype, Vec<usize>, Vec<u8>)>,
        meta_kv: Option<(&str, &str)>,
    ) -> Vec<u8> {
        let st = SafeTensors::deserialize(bytes).expect("valid");
        let (_, header) = SafeTensors::read_metadata(bytes).expect("valid");
        let mut meta = header.metadata().clone().expect("has metadata");
        if let Some((k, v)) = meta_kv {
            meta.insert(k.to_string(), v.to_string());
        }
        let repl = replace
            .as_ref()
            .map(|(n, dt, sh, data)| (*n, TensorView::new(*dt, sh.clone(), data).expect("view")));
        let tensors: Vec<(String, TensorView)> = st
            .tensors()
            .into_iter()
            .filter(|(n, _)| !drop.contains(&n.as_str()))
            .map(|(n, t)| match &repl {
                Some((rn, rt)) if *rn == n => (n, rt.clone()),
                _ => (n, t),
            })
            .collect();
        safetensors::serialize(tensors, Some(meta)).expect("serialise")
    }

    #[test]
    fn version_one_files_restore_without_links() {
        let mut a = streamed(16, 40, 4);
        let bytes = a.to_safetensors().expect("serialise");
        let new = [
            "stream",
            "serial",
            "next_in_stream",
            "next_serial",
            "stream_last",
        ];
        let v1 = rewrite(&bytes, &new, None, Some(("version", "1")));
        let mut b = ReplayBuffer::from_safetensors(&v1).expect("v1 restores");
        // Serials are derived from the counters and match what the writer had.
        assert_eq!(b.serial, a.serial);
        assert!(b.next_in_stream.iter().all(|&l| l == NO_LINK));
        let (mut ba, mut bb) = (Batch::new(&D, 64), Batch::new(&D, 64));
        a.sample_into(&mut ba).expect("valid");
        b.sample_into(&mut bb).expect("valid");
        assert_eq!(ba, bb);
        // Without links every n-step row is the 1-step row.
        let mut b1 = b.clone();
        b.sample_nstep_into(&mut bb, 3, 0.5).expect("valid");
        b1.sample_into(&mut ba).expect("valid");
        assert!(bb.discount.iter().all(|&g| g == 0.5));
        bb.discount = ba.discount.clone();
        assert_eq!(ba, bb);
        // Unknown versions, and v2 files missing the new tensors, are rejected.
        let is_ckpt =
            |b: &[u8]| matches!(ReplayBuffer::from_safetensors(b), Err(Error::Checkpoint(_)));
        assert!(is_ckpt(&rewrite(&bytes, &[], None, Some(("version", "3")))));
        for name in new {
            assert!(is_ckpt(&rewrite(&bytes, &[name], None, None)), "{name}");
        }
    }

    #[test]
    fn inconsistent_stream_bookkeeping_is_a_checkpoint_error() {
        let a = streamed(8, 20, 4);
        let bytes = a.to_safetensors().expect("serialise");
        let is_ckpt =
            |b: &[u8]| matches!(ReplayBuffer::from_safetensors(b), Err(Error::Checkpoint(_)));
        let u64s = |v: &[u64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let u32s = |v: &[u32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let len = a.len();
        let mut serial = a.serial[..len].to_vec();
        serial[3] += 1;
        let mut links = a.next_in_stream[..len].to_vec();
        let linked = links.iter().position(|&l| l != NO_LINK).expect("some link");
        links[linked] = (links[linked] + 1) % len as u32;
        let mut streams = a.stream[..len].to_vec();
        streams[linked] += 1;
        let map_rows = a.last_in_stream.len();
        let bad_map = vec![0u64; map_rows * 3];
        for (name, dt, data) in [
            ("serial", Dtype::U64, u64s(&serial)),
            ("next_in_stream", Dtype::U32, u32s(&links)),
            ("stream", Dtype::U32, u32s(&streams)),
        ] {
            let shape = vec![len];
            assert!(
                is_ckpt(&rewrite(&bytes, &[], Some((name, dt, shape, data)), None)),
                "{name}"
            );
        }
        let map = rewrite(
            &bytes,
            &[],
            Some(("stream_last", Dtype::U64, vec![map_rows, 3], u64s(&bad_map))),
            None,
        );
        assert!(is_ckpt(&map));
        let wrong_dtype = rewrite(
            &bytes,
            &[],
            Some(("serial", Dtype::U32, vec![len], u32s(&vec![0; len]))),
            None,
        );
        assert!(is_ckpt(&wrong_dtype));
        assert!(ReplayBuffer::from_safetensors(&rewrite(&bytes, &[], None, None)).is_ok());
    }

    proptest! {
        #[test]
        fn len_is_min_of_pushed_and_capacity(
            cap in 1usize..40,
            chunks in proptest::collection::vec(0usize..12, 0..20),
        ) {
            let mut b = ReplayBuffer::new(D, cap, 0).expect("valid");
            let mut pushed = 0usize;
            for (i, c) in chunks.iter().enumerate() {
                let owned: Vec<Owned> = (pushed..pushed + c).map(|k| pattern(k, &D)).collect();
                if i % 2 == 0 {
                    let ts: Vec<Transition> = owned.iter().map(tr).collect();
                    b.push_many(&ts).expect("valid");
                } else {
                    for o in &owned {
                        b.push(&tr(o)).expect("valid");
                    }
                }
                pushed += c;
                prop_assert_eq!(b.len(), pushed.min(cap));
                prop_assert_eq!(b.total_inserted(), pushed as u64);
            }
            // The stored items are exactly the newest min(pushed, cap) ones.
            let mut stored: Vec<usize> = b.reward[..b.len()].iter().map(|&r| r as usize).collect();
            stored.sort_unstable();
            let want: Vec<usize> = (pushed - pushed.min(cap)..pushed).collect();
            prop_assert_eq!(stored, want);
        }

        #[test]
        fn nstep_rows_match_a_reference_walk(
            cap in 1usize..24,
            pushes in proptest::collection::vec((0u32..3, 0u8..8), 1..70),
            n in 1usize..6,
            seed in 0u64..1000,
        ) {
            let gamma = 0.75f32;
            let owned: Vec<(u32, Owned)> = pushes
                .iter()
                .enumerate()
                .map(|(k, &(s, f))| (s, step(k, s, (k % 7) as f32 - 2.0, f == 0, f == 1)))
                .collect();
            let mut b = ReplayBuffer::new(D, cap, seed).expect("valid");
            for (s, o) in &owned {
                b.push_stream(*s, &tr(o)).expect("valid");
            }
            let total = owned.len();
            let oldest = total - total.min(cap);
            let mut batch = Batch::new(&D, 64);
            b.sample_nstep_into(&mut batch, n, gamma).expect("valid");
            for r in 0..batch.size {
                let k = batch.obs[r * D.obs_dim] as usize;
                prop_assert!((oldest..total).contains(&k));
                // Reference: follow the next push of the same stream.
                let (s, first) = &owned[k];
                let (mut rew, mut c) = (first.reward, first.costs.clone());
                let (mut g, mut j) = (1.0f32, k);
                for _ in 1..n {
                    let cur = &owned[j].1;
                    if cur.terminated || cur.truncated {
                        break;
                    }
                    let Some(nx) = (j + 1..total).find(|&q| owned[q].0 == *s) else { break };
                    g *= gamma;
                    rew += g * owned[nx].1.reward;
                    for (ci, x) in c.iter_mut().zip(&owned[nx].1.costs) {
                        *ci += g * x;
                    }
                    j = nx;
                }
                let last = &owned[j].1;
                prop_assert_eq!(batch.reward[r], rew);
                prop_assert_eq!(&batch.costs[r * 2..r * 2 + 2], &c[..]);
                prop_assert_eq!(&batch.next_obs[r * 3..r * 3 + 3], &last.next_obs[..]);
                prop_assert_eq!(batch.done[r], f32::from(u8::from(last.terminated)));
                prop_assert_eq!(batch.truncated[r], f32::from(u8::from(last.truncated)));
                prop_assert_eq!(batch.discount[r], g * gamma);
            }
            // And a save/restore keeps the walk identical.
            let mut c = ReplayBuffer::from_safetensors(&b.to_safetensors().expect("ser"))
                .expect("restore");
            let mut bb = batch.clone();
            b.sample_nstep_into(&mut batch, n, gamma).expect("valid");
            c.sample_nstep_into(&mut bb, n, gamma).expect("valid");
            prop_assert_eq!(batch, bb);
        }
    }
}
