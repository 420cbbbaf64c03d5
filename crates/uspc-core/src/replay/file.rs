//! A replay buffer <-> safetensors bytes: the stored slots in physical order, their stream
//! bookkeeping, the stream map, the ring counters and the sampling RNG's position, so a resumed
//! run samples exactly what the uninterrupted one would have.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, TensorView};

use super::nstep::{NO_LINK, NO_SERIAL};
use super::{ReplayBuffer, ReplayDims};
use crate::error::{Error, Result};
use crate::rng::RngState;
use crate::tensorfile::{self, TensorFile};

/// Format tag in the safetensors metadata, so foreign files are rejected with a clear message.
const FORMAT: &str = "uspc-replay";
/// Version of the saved layout; bump when it changes. Version 2 added the per-slot stream,
/// serial and link arrays and the stream map.
const VERSION: &str = "2";
/// The previous layout (no stream bookkeeping), still readable: see
/// [`ReplayBuffer::from_safetensors`].
const VERSION_V1: &str = "1";
/// Prefix of every error about a malformed file.
const LABEL: &str = "replay buffer";

impl ReplayBuffer {
    /// Serialise the stored transitions (physical slot order, slots `0..len`) with their stream
    /// ids, serials and links, the stream map (rows `[stream, slot, serial]` sorted by stream),
    /// the ring cursor, counters and the sampling RNG state into safetensors bytes.
    ///
    /// # Errors
    /// [`Error::Safetensors`] if the safetensors writer fails.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let fields = self.saved_tensors();
        let mut views = Vec::with_capacity(fields.len());
        for (name, dtype, shape, bytes) in &fields {
            views.push((*name, TensorView::new(*dtype, shape.clone(), bytes)?));
        }
        Ok(safetensors::serialize(views, Some(self.saved_metadata()))?)
    }

    /// Every saved tensor as `(name, dtype, shape, little-endian bytes)`.
    fn saved_tensors(&self) -> Vec<(&'static str, Dtype, Vec<usize>, Vec<u8>)> {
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
        vec![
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
        ]
    }

    /// The metadata map: format tag, version, dims, ring counters and the RNG position.
    fn saved_metadata(&self) -> HashMap<String, String> {
        let d = self.dims;
        let rng = RngState::capture(&self.rng);
        [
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
        .collect()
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
        let meta = tensorfile::read_metadata(bytes).map_err(|e| bad(format!("bad header: {e}")))?;
        let file =
            TensorFile::parse(bytes, Some(LABEL)).map_err(|e| bad(format!("bad file: {e}")))?;
        let meta = meta.ok_or_else(|| bad("missing metadata"))?;
        let saved = Saved::parse(&meta)?;
        saved.check_counters()?;
        let rng = saved.rng.restore().map_err(|e| bad(e.to_string()))?;
        let mut buf =
            Self::with_rng(saved.dims, saved.capacity, rng).map_err(|e| bad(e.to_string()))?;
        buf.read_transitions(&file, saved.len)?;
        if saved.v1 {
            for i in 0..saved.len {
                buf.serial[i] = saved.expected_serial(i);
            }
        } else {
            buf.read_links(&file, &saved)?;
            buf.read_stream_map(&file, &saved)?;
        }
        buf.cursor = saved.cursor;
        buf.len = saved.len;
        buf.total_inserted = saved.total_inserted;
        Ok(buf)
    }

    /// The f32 fields and the flags of slots `0..len`.
    fn read_transitions(&mut self, file: &TensorFile, len: usize) -> Result<()> {
        let d = self.dims;
        read_floats(file, "obs", &[len, d.obs_dim], &mut self.obs)?;
        read_floats(file, "act", &[len, d.act_dim], &mut self.act)?;
        read_floats(file, "reward", &[len], &mut self.reward)?;
        read_floats(file, "costs", &[len, d.num_costs], &mut self.costs)?;
        read_floats(file, "next_obs", &[len, d.obs_dim], &mut self.next_obs)?;
        read_flags(file, "terminated", len, &mut self.terminated)?;
        read_flags(file, "truncated", len, &mut self.truncated)
    }

    /// Version 2's per-slot stream ids, serials and links, checked against the ring counters
    /// and against each other.
    fn read_links(&mut self, file: &TensorFile, saved: &Saved) -> Result<()> {
        let len = saved.len;
        let stream = read_ints(file, "stream", Dtype::U32, &[len])?;
        let serial = read_ints(file, "serial", Dtype::U64, &[len])?;
        let next = read_ints(file, "next_in_stream", Dtype::U32, &[len])?;
        let next_serial = read_ints(file, "next_serial", Dtype::U64, &[len])?;
        for (i, &s) in serial.iter().enumerate() {
            if s != saved.expected_serial(i) {
                return Err(bad(format!(
                    "slot {i} has serial {s}, expected {} from the ring counters",
                    saved.expected_serial(i)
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
            self.stream[i] = narrow(stream[i])?;
            self.serial[i] = serial[i];
            self.next_in_stream[i] = narrow(nx)?;
            self.next_serial[i] = ns;
        }
        Ok(())
    }

    /// Version 2's stream map, rows `[stream, slot, serial]`; needs the links already read.
    fn read_stream_map(&mut self, file: &TensorFile, saved: &Saved) -> Result<()> {
        let (capacity, total_inserted) = (saved.capacity, saved.total_inserted);
        let oldest = saved.oldest();
        let rows = file.rows("stream_last");
        let map = read_ints(file, "stream_last", Dtype::U64, &[rows, 3])?;
        for row in map.chunks_exact(3) {
            let (id, slot, s) = (narrow(row[0])?, row[1], row[2]);
            let slot_ok = usize::try_from(slot).is_ok_and(|p| p < capacity)
                && s < total_inserted
                && s % capacity as u64 == slot;
            // A still-stored newest transition must belong to the stream and have no
            // successor yet.
            let live_ok = s < oldest || {
                let p = (s % capacity as u64) as usize;
                self.stream[p] == id && self.next_in_stream[p] == NO_LINK
            };
            if !slot_ok || !live_ok {
                return Err(bad(format!(
                    "stream map entry {id} -> slot {slot} serial {s} is inconsistent"
                )));
            }
            if self.last_in_stream.insert(id, (narrow(slot)?, s)).is_some() {
                return Err(bad(format!("stream map lists stream {id} twice")));
            }
        }
        Ok(())
    }
}

/// A `"replay buffer: ..."` checkpoint error.
fn bad(m: impl std::fmt::Display) -> Error {
    Error::Checkpoint(format!("{LABEL}: {m}"))
}

/// The metadata of a saved buffer, parsed (not yet checked for consistency).
struct Saved {
    /// A version-1 file, without stream bookkeeping.
    v1: bool,
    dims: ReplayDims,
    capacity: usize,
    cursor: usize,
    len: usize,
    total_inserted: u64,
    rng: RngState,
}

impl Saved {
    /// Reads every metadata key, in a fixed order, reporting the first missing or unparsable.
    fn parse(meta: &HashMap<String, String>) -> Result<Self> {
        let get = |k: &str| {
            meta.get(k)
                .map(String::as_str)
                .ok_or_else(|| bad(format!("missing metadata key {k:?}")))
        };
        let format = get("format")?;
        if format != FORMAT {
            return Err(bad(format!("format is {format:?}, not {FORMAT:?}")));
        }
        let version = get("version")?;
        if version != VERSION && version != VERSION_V1 {
            return Err(bad(format!(
                "unsupported version {version:?} (expected {VERSION} or {VERSION_V1})"
            )));
        }
        let num = |k: &str| get(k).and_then(|v| parse::<usize>(k, v));
        let dims = ReplayDims {
            obs_dim: num("obs_dim")?,
            act_dim: num("act_dim")?,
            num_costs: num("num_costs")?,
        };
        let capacity = num("capacity")?;
        let cursor = num("cursor")?;
        let len = num("len")?;
        let total_inserted: u64 = parse("total_inserted", get("total_inserted")?)?;
        let seed_hex = get("rng_seed")?;
        // RngState::restore slices the hex by byte offsets, so reject non-ASCII up front.
        if !seed_hex.is_ascii() {
            return Err(bad("rng_seed must be 64 hex digits"));
        }
        let rng = RngState {
            seed_hex: seed_hex.to_string(),
            stream: parse("rng_stream", get("rng_stream")?)?,
            word_pos: get("rng_word_pos")?.to_string(),
        };
        Ok(Self {
            v1: version == VERSION_V1,
            dims,
            capacity,
            cursor,
            len,
            total_inserted,
            rng,
        })
    }

    /// Counters must describe a state `push` could have produced.
    fn check_counters(&self) -> Result<()> {
        let (capacity, cursor, len, total_inserted) =
            (self.capacity, self.cursor, self.len, self.total_inserted);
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
        Ok(())
    }

    /// Serial of the oldest stored transition.
    fn oldest(&self) -> u64 {
        self.total_inserted - self.len as u64
    }

    /// The serial slot `i` must hold: the newest insertion that landed on it. Needs
    /// [`Self::check_counters`] to have passed.
    fn expected_serial(&self, i: usize) -> u64 {
        if self.len == self.capacity {
            self.oldest() + ((i + self.capacity - self.cursor) % self.capacity) as u64
        } else {
            i as u64
        }
    }
}

/// Metadata value `v` of key `k` as a number.
fn parse<T: std::str::FromStr>(k: &str, v: &str) -> Result<T> {
    v.parse()
        .map_err(|_| bad(format!("metadata {k}={v:?} is not a valid number")))
}

/// A stored u32 read back from its widened form.
fn narrow(v: u64) -> Result<u32> {
    u32::try_from(v).map_err(|_| bad("u32 value overflows"))
}

/// F32 tensor `name` of `shape` into the front of `out`, refusing non-finite values.
fn read_floats(file: &TensorFile, name: &str, shape: &[usize], out: &mut [f32]) -> Result<()> {
    let t = file.tensor(name, Dtype::F32, Some(shape))?;
    let dst = out
        .get_mut(..shape.iter().product::<usize>())
        .ok_or_else(|| bad(format!("tensor {name:?} larger than the buffer")))?;
    for (o, v) in dst.iter_mut().zip(tensorfile::f32s(t.data())) {
        if !v.is_finite() {
            return Err(bad(format!("tensor {name:?} holds a non-finite value")));
        }
        *o = v;
    }
    Ok(())
}

/// U8 flag tensor `name` of `len` entries into the front of `out`, refusing values other
/// than 0 and 1.
fn read_flags(file: &TensorFile, name: &str, len: usize, out: &mut [u8]) -> Result<()> {
    let t = file.tensor(name, Dtype::U8, Some(&[len]))?;
    if t.data().iter().any(|&b| b > 1) {
        return Err(bad(format!("tensor {name:?} holds a flag other than 0/1")));
    }
    out[..len].copy_from_slice(t.data());
    Ok(())
}

/// U32 or U64 tensor `name` of `shape`, widened to u64.
fn read_ints(file: &TensorFile, name: &str, dtype: Dtype, shape: &[usize]) -> Result<Vec<u64>> {
    let t = file.tensor(name, dtype, Some(shape))?;
    Ok(match dtype {
        Dtype::U32 => tensorfile::u32s(t.data()).map(u64::from).collect(),
        _ => tensorfile::u64s(t.data()).collect(),
    })
}

#[cfg(test)]
mod tests;
