//! The struct-of-arrays ring buffer: preallocated storage, validated pushes that overwrite the
//! oldest slot when full, and seeded uniform sampling into a caller-owned [`Batch`].

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::nstep::{LINK_BYTES, NO_LINK, NO_SERIAL};
use super::{Batch, ReplayDims, Transition};
use crate::error::{Error, Result};

/// Fixed-capacity ring buffer of transitions with seeded uniform sampling.
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    pub(super) dims: ReplayDims,
    pub(super) capacity: usize,
    /// Bytes of one transition, computed (overflow-checked) once at construction.
    pub(super) transition_bytes: usize,
    pub(super) obs: Vec<f32>,
    pub(super) act: Vec<f32>,
    pub(super) reward: Vec<f32>,
    pub(super) costs: Vec<f32>,
    pub(super) next_obs: Vec<f32>,
    pub(super) terminated: Vec<u8>,
    pub(super) truncated: Vec<u8>,
    /// Stream id of each slot.
    pub(super) stream: Vec<u32>,
    /// Insertion serial of each slot (`total_inserted` at the time it was written).
    pub(super) serial: Vec<u64>,
    /// Slot of the next transition of the same stream, or [`NO_LINK`].
    pub(super) next_in_stream: Vec<u32>,
    /// Serial the `next_in_stream` slot must carry for the link to be valid ([`NO_SERIAL`] when
    /// there is no link).
    pub(super) next_serial: Vec<u64>,
    /// Stream id -> (slot, serial) of that stream's newest transition; see the module docs.
    pub(super) last_in_stream: HashMap<u32, (u32, u64)>,
    /// Slot the next push writes.
    pub(super) cursor: usize,
    pub(super) len: usize,
    pub(super) total_inserted: u64,
    pub(super) rng: ChaCha8Rng,
}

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

    pub(super) fn with_rng(dims: ReplayDims, capacity: usize, rng: ChaCha8Rng) -> Result<Self> {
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

    /// Checks field lengths and finiteness of `t` against the buffer's dims.
    pub(super) fn validate(&self, t: &Transition) -> Result<()> {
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
    pub(super) fn write(&mut self, stream: u32, t: &Transition) {
        let i = self.cursor;
        let d = self.dims;
        self.obs[i * d.obs_dim..(i + 1) * d.obs_dim].copy_from_slice(t.obs);
        self.act[i * d.act_dim..(i + 1) * d.act_dim].copy_from_slice(t.act);
        self.reward[i] = t.reward;
        self.costs[i * d.num_costs..(i + 1) * d.num_costs].copy_from_slice(t.costs);
        self.next_obs[i * d.obs_dim..(i + 1) * d.obs_dim].copy_from_slice(t.next_obs);
        self.terminated[i] = u8::from(t.terminated);
        self.truncated[i] = u8::from(t.truncated);
        self.link_into_stream(i, stream);
        self.cursor = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.total_inserted += 1;
        self.prune_streams();
    }

    /// Store one transition, overwriting the oldest when full. Equivalent to
    /// [`Self::push_stream`] with stream 0.
    ///
    /// # Errors
    /// [`Error::Input`] for a wrong field length or a non-finite value; nothing is written then.
    pub fn push(&mut self, t: &Transition) -> Result<()> {
        self.push_stream(0, t)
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

    /// The transition stored in `slot` (`0..len`, physical order), for checks of what a
    /// buffer holds (e.g. that a crash neither lost nor doubled an acknowledged transition).
    pub fn get(&self, slot: usize) -> Option<Transition<'_>> {
        if slot >= self.len {
            return None;
        }
        let d = &self.dims;
        let (od, ad, nc) = (d.obs_dim, d.act_dim, d.num_costs);
        Some(Transition {
            obs: &self.obs[slot * od..(slot + 1) * od],
            act: &self.act[slot * ad..(slot + 1) * ad],
            reward: self.reward[slot],
            costs: &self.costs[slot * nc..(slot + 1) * nc],
            next_obs: &self.next_obs[slot * od..(slot + 1) * od],
            terminated: self.terminated[slot] != 0,
            truncated: self.truncated[slot] != 0,
        })
    }

    /// The stream of the transition in `slot` (`0..len`).
    pub fn stream_of(&self, slot: usize) -> Option<u32> {
        (slot < self.len).then(|| self.stream[slot])
    }

    /// The stored slots, oldest first.
    pub fn slots_in_order(&self) -> Vec<usize> {
        let mut slots: Vec<usize> = (0..self.len).collect();
        slots.sort_by_key(|&i| self.serial[i]);
        slots
    }

    /// Forgets every stored transition (an on-policy learner's epoch is used once): the ring
    /// counters start again, as in a new buffer, so its file's counters check out. No old link
    /// survives: a write clears its slot's link and the stream map is emptied.
    pub fn clear(&mut self) {
        self.len = 0;
        self.cursor = 0;
        self.total_inserted = 0;
        self.last_in_stream.clear();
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
        self.check_sample(batch, batch.fits(&self.dims))?;
        let d = self.dims;
        for r in 0..batch.size {
            // While not full, the stored items are exactly slots 0..len; when full, all slots.
            let i = self.rng.random_range(0..self.len);
            copy_row(&mut batch.obs, r, &self.obs, i, d.obs_dim);
            copy_row(&mut batch.act, r, &self.act, i, d.act_dim);
            batch.reward[r] = self.reward[i];
            copy_row(&mut batch.costs, r, &self.costs, i, d.num_costs);
            copy_row(&mut batch.next_obs, r, &self.next_obs, i, d.obs_dim);
            batch.done[r] = f32::from(self.terminated[i]);
            batch.truncated[r] = f32::from(self.truncated[i]);
        }
        Ok(())
    }

    /// The checks before drawing a batch: something stored, and a batch that `fits` (the
    /// caller's test of its shape).
    pub(super) fn check_sample(&self, batch: &Batch, fits: bool) -> Result<()> {
        if self.len == 0 {
            return Err(Error::Input(
                "cannot sample from an empty replay buffer".into(),
            ));
        }
        if !fits {
            return Err(Error::Input(format!(
                "batch of size {} does not match replay dims {:?}",
                batch.size, self.dims
            )));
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
}

/// Row `i` of the `width`-wide rows of `src` into row `r` of `dst`.
pub(super) fn copy_row(dst: &mut [f32], r: usize, src: &[f32], i: usize, width: usize) {
    dst[r * width..(r + 1) * width].copy_from_slice(&src[i * width..(i + 1) * width]);
}

#[cfg(test)]
mod tests;
