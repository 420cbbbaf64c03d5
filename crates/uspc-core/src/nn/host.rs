//! Gradient-free MLP inference on plain `Vec<f32>` weights.
//!
//! This is the hot path of a USPC update (the target SSN and all M ensemble members evaluated on
//! B x (1 + K_loc + K_glob) anchor rows, ~92% of the step's FLOPs) and of acting. candle would
//! run it layer by layer over the whole batch, writing each 16k x 256 activation to memory and
//! re-reading it for the bias add and the ReLU on one thread. Here rows are processed in
//! cache-sized chunks on all cores: each chunk goes through every layer while its activations
//! stay in L2, the bias is folded into the GEMM's accumulator and the ReLU runs in place.
//!
//! It also exploits that anchors share their state: the first layer is split as
//! `x W1 + b1 = (s W1_s + b1) + a W1_a`, so the state half is computed once per state
//! ([`HostMlp::state_part`]) and each anchor row only adds its `act_dim`-wide action half.
//! Results match the candle forward up to float summation order (tested).

use gemm::{gemm, Parallelism};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Rows per chunk: a 256 x 256 f32 activation is 256 KiB, two of them fit in L2 with the
/// weights streaming through.
const CHUNK_ROWS: usize = 256;

/// One layer of a [`HostMlp`].
#[derive(Debug, Clone, PartialEq)]
pub struct HostLayer {
    /// Input width.
    pub din: usize,
    /// Output width.
    pub dout: usize,
    /// Row-major `[din, dout]`.
    pub w: Vec<f32>,
    /// `[dout]`.
    pub b: Vec<f32>,
}

/// The nonlinearity between hidden layers of an MLP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Activation {
    /// `max(0, x)`: TD3's, CVPO's and USPC's networks.
    #[default]
    Relu,
    /// `tanh(x)`: OmniSafe's on-policy actors and critics.
    Tanh,
}

impl Activation {
    /// Applies the activation in place.
    pub fn apply(self, xs: &mut [f32]) {
        match self {
            Activation::Relu => xs.iter_mut().for_each(|v| *v = v.max(0.0)),
            Activation::Tanh => xs.iter_mut().for_each(|v| *v = v.tanh()),
        }
    }
}

/// An MLP (an [`Activation`] between layers, linear output) as plain host arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct HostMlp {
    layers: Vec<HostLayer>,
    act: Activation,
}

/// `dst[r, :] = bias + src[r, :] @ w` for `rows` rows, then the activation in place if any.
fn dense(src: &[f32], rows: usize, layer: &HostLayer, dst: &mut [f32], act: Option<Activation>) {
    let (k, n) = (layer.din, layer.dout);
    debug_assert!(src.len() >= rows * k && dst.len() >= rows * n);
    for row in dst[..rows * n].chunks_exact_mut(n) {
        row.copy_from_slice(&layer.b);
    }
    // SAFETY: dst holds rows*n, src rows*k and w k*n contiguous row-major f32 values (checked
    // above and by HostMlp::new); the three buffers do not overlap (dst is &mut).
    unsafe {
        gemm(
            rows,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            true,
            src.as_ptr(),
            1,
            k as isize,
            layer.w.as_ptr(),
            1,
            n as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
    if let Some(act) = act {
        act.apply(&mut dst[..rows * n]);
    }
}

impl HostMlp {
    /// Checks that consecutive layers fit together and that each buffer has its size.
    pub fn new(layers: Vec<HostLayer>) -> Result<Self> {
        if layers.is_empty() {
            return Err(Error::Config("an MLP needs at least one layer".into()));
        }
        for (i, l) in layers.iter().enumerate() {
            if l.w.len() != l.din * l.dout || l.b.len() != l.dout || l.din == 0 || l.dout == 0 {
                return Err(Error::Config(format!("layer {i} has inconsistent sizes")));
            }
            if i > 0 && layers[i - 1].dout != l.din {
                return Err(Error::Config(format!(
                    "layer {i} input does not match layer {}",
                    i - 1
                )));
            }
        }
        Ok(Self {
            layers,
            act: Activation::Relu,
        })
    }

    /// The same network with `act` between its layers.
    pub fn with_activation(mut self, act: Activation) -> Self {
        self.act = act;
        self
    }

    /// The activation between layers.
    pub fn activation(&self) -> Activation {
        self.act
    }

    /// Input width.
    pub fn din(&self) -> usize {
        self.layers[0].din
    }

    /// Output width.
    pub fn dout(&self) -> usize {
        self.layers[self.layers.len() - 1].dout
    }

    /// The layers, input first.
    pub fn layers(&self) -> &[HostLayer] {
        &self.layers
    }

    /// Multiply-adds per input row (for FLOP accounting: 2 FLOPs each).
    pub fn macs_per_row(&self) -> usize {
        self.layers.iter().map(|l| l.din * l.dout).sum()
    }

    fn widest(&self) -> usize {
        self.layers.iter().map(|l| l.dout).max().unwrap_or(1)
    }

    /// Runs layers `1..` on a chunk whose first-layer pre-activation is already in `a`.
    fn finish_chunk(&self, rows: usize, a: &mut Vec<f32>, b: &mut Vec<f32>, out: &mut [f32]) {
        let last = self.layers.len() - 1;
        if last == 0 {
            out[..rows * self.dout()].copy_from_slice(&a[..rows * self.dout()]);
            return;
        }
        self.act.apply(&mut a[..rows * self.layers[0].dout]);
        for (i, layer) in self.layers.iter().enumerate().skip(1) {
            if i == last {
                dense(a, rows, layer, out, None);
            } else {
                dense(a, rows, layer, b, Some(self.act));
                std::mem::swap(a, b);
            }
        }
    }

    /// Splits `rows` output rows into per-thread spans, each running `f(first_row, out_span)`
    /// with its own scratch.
    fn par_rows<F>(&self, rows: usize, out: &mut [f32], f: F)
    where
        F: Fn(usize, usize, &mut [f32], &mut Vec<f32>, &mut Vec<f32>) + Sync,
    {
        let dout = self.dout();
        let threads = rayon::current_num_threads().max(1);
        // A few spans per thread balance load; each span is whole chunks.
        let chunks = rows.div_ceil(CHUNK_ROWS).max(1);
        let span_chunks = chunks.div_ceil(threads * 2).max(1);
        let span_rows = span_chunks * CHUNK_ROWS;
        let width = self.widest();
        out[..rows * dout]
            .par_chunks_mut(span_rows * dout)
            .enumerate()
            .for_each(|(s, span)| {
                let mut a = vec![0f32; CHUNK_ROWS * width];
                let mut b = vec![0f32; CHUNK_ROWS * width];
                let first = s * span_rows;
                let n = span.len() / dout;
                for c in (0..n).step_by(CHUNK_ROWS) {
                    let r = CHUNK_ROWS.min(n - c);
                    f(
                        first + c,
                        r,
                        &mut span[c * dout..(c + r) * dout],
                        &mut a,
                        &mut b,
                    );
                }
            });
    }

    /// Forward of `rows` inputs `x` (`[rows, din]`) into `out` (`[rows, dout]`).
    pub fn forward(&self, x: &[f32], rows: usize, out: &mut [f32]) -> Result<()> {
        let (din, dout) = (self.din(), self.dout());
        if x.len() != rows * din || out.len() != rows * dout {
            return Err(Error::Input(format!(
                "forward: expected {rows}x{din} inputs and {rows}x{dout} outputs, got {} and {}",
                x.len(),
                out.len()
            )));
        }
        let first = &self.layers[0];
        self.par_rows(rows, out, |r0, r, out, a, b| {
            dense(&x[r0 * din..(r0 + r) * din], r, first, a, None);
            self.finish_chunk(r, a, b, out);
        });
        Ok(())
    }

    /// The state half of the first layer, `s W1[..obs_dim] + b1`, for `states` observations:
    /// `[states, hidden]`.
    pub fn state_part(&self, obs: &[f32], states: usize) -> Result<Vec<f32>> {
        let first = &self.layers[0];
        if states == 0 || obs.len() % states != 0 || obs.len() / states >= first.din {
            return Err(Error::Input(
                "state_part: observation width must be below the input width".into(),
            ));
        }
        let obs_dim = obs.len() / states;
        let half = HostLayer {
            din: obs_dim,
            dout: first.dout,
            w: first.w[..obs_dim * first.dout].to_vec(),
            b: first.b.clone(),
        };
        let mut out = vec![0f32; states * first.dout];
        dense(obs, states, &half, &mut out, None);
        Ok(out)
    }

    /// Forward of rows `(s[state_idx[r]], act[r])` given the precomputed [`Self::state_part`]:
    /// the anchor path. `act` is `[rows, act_dim]`, `out` is `[rows, dout]`.
    pub fn forward_split(
        &self,
        state_part: &[f32],
        state_idx: &[u32],
        act: &[f32],
        out: &mut [f32],
    ) -> Result<()> {
        let first = &self.layers[0];
        let (h, rows, dout) = (first.dout, state_idx.len(), self.dout());
        if rows == 0 {
            return Ok(());
        }
        if act.len() % rows != 0 || out.len() != rows * dout || state_part.len() % h != 0 {
            return Err(Error::Input(
                "forward_split: inconsistent buffer sizes".into(),
            ));
        }
        let act_dim = act.len() / rows;
        let obs_dim = first.din.checked_sub(act_dim).ok_or_else(|| {
            Error::Input("forward_split: action wider than the network input".into())
        })?;
        let states = state_part.len() / h;
        if state_idx.iter().any(|&i| i as usize >= states) {
            return Err(Error::Input(
                "forward_split: state index out of range".into(),
            ));
        }
        let w_act = &first.w[obs_dim * h..];
        self.par_rows(rows, out, |r0, r, out, a, b| {
            for i in 0..r {
                let row = r0 + i;
                let s = state_idx[row] as usize;
                let dst = &mut a[i * h..(i + 1) * h];
                dst.copy_from_slice(&state_part[s * h..(s + 1) * h]);
                for d in 0..act_dim {
                    let ad = act[row * act_dim + d];
                    for (o, w) in dst.iter_mut().zip(&w_act[d * h..(d + 1) * h]) {
                        *o += ad * w;
                    }
                }
            }
            self.finish_chunk(r, a, b, out);
        });
        Ok(())
    }
}

/// One linear layer `[x] -> w . x + b`: the hand-made network of the tests of what evaluates
/// host networks (shield, certification).
#[cfg(test)]
pub(crate) fn linear(w: Vec<f32>, b: f32) -> HostMlp {
    HostMlp::new(vec![HostLayer {
        din: w.len(),
        dout: 1,
        w,
        b: vec![b],
    }])
    .unwrap()
}
