//! Seeded randomness. Every random number in the core comes from a [`ChaCha8Rng`] we own, never
//! from candle's or the thread's generator, so runs are reproducible and checkpoints can carry the
//! exact generator position.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The core's random generator.
pub type CoreRng = ChaCha8Rng;

/// A generator for stream `stream` of `seed`: independent streams for independent consumers
/// (weights, exploration, replay sampling) so that adding a draw in one does not shift the others.
pub fn rng_for(seed: u64, stream: u64) -> CoreRng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// Exact position of a [`ChaCha8Rng`], serialisable to JSON without loss.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// The 32-byte key, hex encoded.
    pub seed_hex: String,
    /// The stream id.
    pub stream: u64,
    /// The word position; a string because JSON numbers cannot hold a u128.
    pub word_pos: String,
}

impl RngState {
    /// Captures the generator's position.
    pub fn capture(rng: &CoreRng) -> Self {
        let seed = rng.get_seed();
        Self {
            seed_hex: seed.iter().map(|b| format!("{b:02x}")).collect(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// Rebuilds a generator at exactly the captured position.
    pub fn restore(&self) -> Result<CoreRng> {
        let bad = |what: &str| Error::Checkpoint(format!("bad rng state: {what}"));
        if self.seed_hex.len() != 64 || !self.seed_hex.is_ascii() {
            return Err(bad("seed length"));
        }
        let mut seed = [0u8; 32];
        for (i, byte) in seed.iter_mut().enumerate() {
            *byte = u8::from_str_radix(&self.seed_hex[2 * i..2 * i + 2], 16)
                .map_err(|_| bad("seed hex"))?;
        }
        let word_pos: u128 = self.word_pos.parse().map_err(|_| bad("word position"))?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(word_pos);
        Ok(rng)
    }
}

/// Fills `out` with N(0, 1) draws.
pub fn fill_normal(rng: &mut CoreRng, out: &mut [f32]) {
    for x in out {
        *x = StandardNormal.sample(rng);
    }
}

/// Fills `out` with U(lo, hi) draws.
pub fn fill_uniform(rng: &mut CoreRng, lo: f32, hi: f32, out: &mut [f32]) {
    for x in out {
        *x = rng.random_range(lo..hi);
    }
}

/// Fills a row-major `[rows, dims]` buffer with per-dimension U(low[d], high[d]) draws.
pub fn fill_uniform_box(rng: &mut CoreRng, low: &[f32], high: &[f32], out: &mut [f32]) {
    let d = low.len();
    for (i, x) in out.iter_mut().enumerate() {
        let (lo, hi) = (low[i % d], high[i % d]);
        *x = lo + (hi - lo) * rng.random::<f32>();
    }
}
