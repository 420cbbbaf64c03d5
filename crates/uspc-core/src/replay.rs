//! Uniform experience replay for off-policy learners (TD3-Lag, the USPC critics).
//!
//! Layout is struct-of-arrays, allocated once at construction: one flat vector per field, so
//! sampling copies contiguous rows and the memory footprint is exactly predictable
//! ([`ReplayBuffer::memory_bytes`] equals [`ReplayBuffer::raw_bytes`]). When full, the buffer
//! overwrites its oldest item (ring order). Sampling is uniform with replacement, driven by the
//! buffer's own seeded RNG, and writes into a caller-owned [`Batch`] so the training loop does not
//! allocate per update. The whole state, RNG included, round-trips through safetensors bytes so a
//! resumed run samples exactly what the uninterrupted run would have.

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
        }
    }

    /// Whether every field has the length `size` rows of `dims` require.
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
    /// Slot the next push writes.
    cursor: usize,
    len: usize,
    total_inserted: u64,
    rng: ChaCha8Rng,
}

/// Format tag in the safetensors metadata, so foreign files are rejected with a clear message.
const FORMAT: &str = "uspc-replay";
/// Version of the saved layout; bump when it changes.
const VERSION: &str = "1";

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
            dims,
            capacity,
            transition_bytes,
            cursor: 0,
            len: 0,
            total_inserted: 0,
            rng,
        })
    }

    /// Bytes one stored transition occupies (f32 fields plus two flag bytes); `None` on overflow.
    fn transition_bytes(d: &ReplayDims) -> Option<usize> {
        let floats = d
            .obs_dim
            .checked_mul(2)?
            .checked_add(d.act_dim)?
            .checked_add(d.num_costs)?
            .checked_add(1)?;
        floats
            .checked_mul(std::mem::size_of::<f32>())?
            .checked_add(2)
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

    /// Write an already validated transition at the cursor and advance the ring.
    fn write(&mut self, t: &Transition) {
        let i = self.cursor;
        let d = self.dims;
        self.obs[i * d.obs_dim..(i + 1) * d.obs_dim].copy_from_slice(t.obs);
        self.act[i * d.act_dim..(i + 1) * d.act_dim].copy_from_slice(t.act);
        self.reward[i] = t.reward;
        self.costs[i * d.num_costs..(i + 1) * d.num_costs].copy_from_slice(t.costs);
        self.next_obs[i * d.obs_dim..(i + 1) * d.obs_dim].copy_from_slice(t.next_obs);
        self.terminated[i] = u8::from(t.terminated);
        self.truncated[i] = u8::from(t.truncated);
        self.cursor = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.total_inserted += 1;
    }

    /// Store one transition, overwriting the oldest when full.
    ///
    /// # Errors
    /// [`Error::Input`] for a wrong field length or a non-finite value; nothing is written then.
    pub fn push(&mut self, t: &Transition) -> Result<()> {
        self.validate(t)?;
        self.write(t);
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
            self.write(t);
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

    /// Heap bytes actually held by the storage vectors (their allocated capacity).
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
    }

    /// Ideal payload size, independent of how full the buffer is: `capacity` times the bytes of
    /// one transition. Compared against [`Self::memory_bytes`] to catch wasted allocation.
    pub fn raw_bytes(&self) -> usize {
        // Checked at construction not to overflow.
        self.capacity * self.transition_bytes
    }

    /// Serialise the stored transitions (physical slot order, slots `0..len`), the ring cursor,
    /// counters and the sampling RNG state into safetensors bytes.
    ///
    /// # Errors
    /// [`Error::Safetensors`] if the safetensors writer fails.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let d = self.dims;
        let n = self.len;
        let f32_bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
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
    /// # Errors
    /// [`Error::Checkpoint`] for anything malformed: bad safetensors framing, missing or
    /// unparsable metadata, inconsistent counters, wrong tensor shapes or dtypes, non-finite
    /// values or flags other than 0/1.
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
        if get("version")? != VERSION {
            return Err(bad(format!(
                "unsupported version {:?} (expected {VERSION})",
                get("version")?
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
        assert_eq!(raw, 100_000 * ((2 * 28 + 2 + 1 + 1) * 4 + 2));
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
    }
}
