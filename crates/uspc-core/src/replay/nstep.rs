//! Streams and n-step returns: each slot's stream id, insertion serial and forward link to the
//! next transition of its stream, the stream map, and [`ReplayBuffer::sample_nstep_into`],
//! which walks the links (see the module docs of [`crate::replay`]).

use rand::Rng;

use super::ring::copy_row;
use super::{Batch, ReplayBuffer, Transition};
use crate::error::{Error, Result};

/// `next_in_stream` value for "no following transition stored".
pub(super) const NO_LINK: u32 = u32::MAX;
/// `next_serial` value paired with [`NO_LINK`].
pub(super) const NO_SERIAL: u64 = u64::MAX;
/// Bytes of the per-slot stream bookkeeping: stream id, serial, link slot, link serial.
pub(super) const LINK_BYTES: usize = 4 + 8 + 4 + 8;

impl ReplayBuffer {
    /// Record slot `i`, just written, as the newest transition of `stream`: stamp its serial,
    /// clear its own link, and link it from the stream's previous transition if that one is
    /// still stored.
    pub(super) fn link_into_stream(&mut self, i: usize, stream: u32) {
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
    }

    /// Drop stream-map entries whose slot has been overwritten once the map exceeds twice the
    /// capacity (after pruning at most `capacity` remain, so this is amortised O(1) per push).
    pub(super) fn prune_streams(&mut self) {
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
        let fits = batch.fits(&self.dims) && batch.discount.len() == batch.size;
        self.check_sample(batch, fits)?;
        let d = self.dims;
        let nc = d.num_costs;
        for r in 0..batch.size {
            let i = self.rng.random_range(0..self.len);
            copy_row(&mut batch.obs, r, &self.obs, i, d.obs_dim);
            copy_row(&mut batch.act, r, &self.act, i, d.act_dim);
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
            copy_row(&mut batch.next_obs, r, &self.next_obs, j, d.obs_dim);
            batch.done[r] = f32::from(self.terminated[j]);
            batch.truncated[r] = f32::from(self.truncated[j]);
            batch.discount[r] = g * gamma;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
