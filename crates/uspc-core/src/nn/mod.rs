//! Networks as plain structs of candle [`Var`]s.
//!
//! Weights are stored `[in, out]` so a forward pass is `x.matmul(w)` with no transpose. Every
//! network can list its parameters by name (the safetensors keys of a checkpoint) and can be
//! copied into a [`host::HostMlp`], the gradient-free fast path used for anchor evaluation and
//! for acting.

pub mod fused;
pub mod host;

use candle_core::{DType, Device, Tensor, Var};

use crate::error::{Error, Result};
use crate::rng::{fill_uniform, CoreRng};

pub use host::{Activation, HostLayer, HostMlp};

/// A parameter with its checkpoint name.
pub type NamedVar<'a> = (String, &'a Var);

/// Layer widths `[input, hidden.., out]` of a network.
pub fn layer_sizes(input: usize, hidden: &[usize], out: usize) -> Vec<usize> {
    let mut s = vec![input];
    s.extend_from_slice(hidden);
    s.push(out);
    s
}

/// Per-layer `(weight, bias)` pairs named `{prefix}.l{i}.w` / `.b`, in layer order.
fn named_layers<'a>(
    prefix: &str,
    layers: impl Iterator<Item = (&'a Var, &'a Var)>,
) -> Vec<NamedVar<'a>> {
    layers
        .enumerate()
        .flat_map(|(i, (w, b))| {
            [
                (format!("{prefix}.l{i}.w"), w),
                (format!("{prefix}.l{i}.b"), b),
            ]
        })
        .collect()
}

/// The vars of `named`, without their names (shared storage), for an optimizer.
fn unnamed(named: Vec<NamedVar<'_>>) -> Vec<Var> {
    named.into_iter().map(|(_, v)| v.clone()).collect()
}

/// PyTorch's `nn.Linear` default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight
/// and bias, drawn from our own generator so that a seed fixes every weight.
fn uniform_var(rng: &mut CoreRng, shape: &[usize], fan_in: usize, device: &Device) -> Result<Var> {
    let bound = 1.0 / (fan_in as f32).sqrt();
    let mut data = vec![0f32; shape.iter().product()];
    fill_uniform(rng, -bound, bound, &mut data);
    Ok(Var::from_tensor(&Tensor::from_vec(data, shape, device)?)?)
}

fn check_sizes(sizes: &[usize]) -> Result<()> {
    if sizes.len() < 2 || sizes.contains(&0) {
        return Err(Error::Config(format!(
            "network sizes must be at least [in, out] and non-zero, got {sizes:?}"
        )));
    }
    Ok(())
}

/// `target <- (1 - tau) * target + tau * source`, for every pair of parameters.
fn polyak_vars(target: &[&Var], source: &[&Var], tau: f64) -> Result<()> {
    if target.len() != source.len() {
        return Err(Error::Input(
            "polyak: target and source have different parameter counts".into(),
        ));
    }
    for (t, s) in target.iter().zip(source) {
        fused::polyak_inplace(t.as_tensor(), s.as_tensor(), tau)?;
    }
    Ok(())
}

/// One fully connected layer, `y = x w + b`.
#[derive(Debug)]
pub struct Linear {
    /// Weight, `[in, out]`.
    pub w: Var,
    /// Bias, `[out]`.
    pub b: Var,
}

impl Linear {
    fn new(din: usize, dout: usize, rng: &mut CoreRng, device: &Device) -> Result<Self> {
        Ok(Self {
            w: uniform_var(rng, &[din, dout], din, device)?,
            b: uniform_var(rng, &[dout], din, device)?,
        })
    }

    /// `act(x w + b)` as one fused op, `act` a ReLU if `relu` else the identity.
    fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        Ok(fused::linear(
            x,
            self.w.as_tensor(),
            self.b.as_tensor(),
            relu,
        )?)
    }
}

/// A multilayer perceptron with an [`Activation`] (ReLU unless built with
/// [`Mlp::with_activation`]) between layers and a linear output.
#[derive(Debug)]
pub struct Mlp {
    /// Layers from input to output.
    pub layers: Vec<Linear>,
    act: Activation,
}

impl Mlp {
    /// `sizes = [in, hidden..., out]`, ReLU between layers.
    pub fn new(sizes: &[usize], rng: &mut CoreRng, device: &Device) -> Result<Self> {
        Self::with_activation(sizes, Activation::Relu, rng, device)
    }

    /// `sizes = [in, hidden..., out]` with `act` between layers.
    pub fn with_activation(
        sizes: &[usize],
        act: Activation,
        rng: &mut CoreRng,
        device: &Device,
    ) -> Result<Self> {
        check_sizes(sizes)?;
        let layers = sizes
            .windows(2)
            .map(|w| Linear::new(w[0], w[1], rng, device))
            .collect::<Result<_>>()?;
        Ok(Self { layers, act })
    }

    /// The activation between layers.
    pub fn activation(&self) -> Activation {
        self.act
    }

    /// `[N, in] -> [N, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            h = match (i < last, self.act) {
                (true, Activation::Relu) => layer.forward(&h, true)?,
                (true, Activation::Tanh) => layer.forward(&h, false)?.tanh()?,
                (false, _) => layer.forward(&h, false)?,
            };
        }
        Ok(h)
    }

    /// Parameters in a fixed order, named `{prefix}.l{i}.w` / `.b`.
    pub fn named_vars(&self, prefix: &str) -> Vec<NamedVar<'_>> {
        named_layers(prefix, self.layers.iter().map(|l| (&l.w, &l.b)))
    }

    /// All parameters, for an optimizer.
    pub fn vars(&self) -> Vec<Var> {
        unnamed(self.named_vars(""))
    }

    /// A new network with the same weights (a target network at initialisation).
    pub fn duplicate(&self) -> Result<Self> {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(Linear {
                    w: Var::from_tensor(&l.w.as_tensor().copy()?)?,
                    b: Var::from_tensor(&l.b.as_tensor().copy()?)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            layers,
            act: self.act,
        })
    }

    /// Polyak/EMA step of `self` (a target) towards `source`.
    pub fn polyak_from(&self, source: &Mlp, tau: f64) -> Result<()> {
        let t: Vec<&Var> = self.named_vars("").into_iter().map(|(_, v)| v).collect();
        let s: Vec<&Var> = source.named_vars("").into_iter().map(|(_, v)| v).collect();
        polyak_vars(&t, &s, tau)
    }

    /// A gradient-free copy for fast batched inference.
    pub fn to_host(&self) -> Result<HostMlp> {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                let (din, dout) = l.w.as_tensor().dims2()?;
                Ok(HostLayer {
                    din,
                    dout,
                    w: l.w.as_tensor().flatten_all()?.to_vec1()?,
                    b: l.b.as_tensor().to_vec1()?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(HostMlp::new(layers)?.with_activation(self.act))
    }
}

/// M independent MLPs of the same shape evaluated as one batched computation: weights are
/// stacked `[M, in, out]` and every layer is one batched matmul.
#[derive(Debug)]
pub struct EnsembleMlp {
    /// Stacked weights per layer, `[M, in, out]`.
    pub ws: Vec<Var>,
    /// Stacked biases per layer, `[M, 1, out]`.
    pub bs: Vec<Var>,
    members: usize,
}

impl EnsembleMlp {
    /// `members` networks with `sizes = [in, hidden..., out]`, each initialised independently
    /// (member after member from the same generator: independent draws).
    pub fn new(
        members: usize,
        sizes: &[usize],
        rng: &mut CoreRng,
        device: &Device,
    ) -> Result<Self> {
        check_sizes(sizes)?;
        if members == 0 {
            return Err(Error::Config(
                "an ensemble needs at least one member".into(),
            ));
        }
        let mut ws = Vec::new();
        let mut bs = Vec::new();
        for w in sizes.windows(2) {
            let (din, dout) = (w[0], w[1]);
            ws.push(uniform_var(rng, &[members, din, dout], din, device)?);
            bs.push(uniform_var(rng, &[members, 1, dout], din, device)?);
        }
        Ok(Self { ws, bs, members })
    }

    /// Number of members M.
    pub fn members(&self) -> usize {
        self.members
    }

    /// The same input for every member: `[N, in] -> [M, N, out]`. The first layer reads the
    /// shared `[N, in]` input directly (no per-member copy); each layer is one fused op.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.dims2()?;
        let mut h = x.clone();
        for (i, (w, b)) in self.ws.iter().zip(&self.bs).enumerate() {
            h = fused::linear(&h, w.as_tensor(), b.as_tensor(), i + 1 < self.ws.len())?;
        }
        Ok(h)
    }

    /// Parameters named `{prefix}.l{i}.w` / `.b` (stacked over members).
    pub fn named_vars(&self, prefix: &str) -> Vec<NamedVar<'_>> {
        named_layers(prefix, self.ws.iter().zip(&self.bs))
    }

    /// All parameters, for an optimizer.
    pub fn vars(&self) -> Vec<Var> {
        unnamed(self.named_vars(""))
    }

    /// A new ensemble with the same weights (target networks: one per member).
    pub fn duplicate(&self) -> Result<Self> {
        let copy = |v: &Var| -> Result<Var> { Ok(Var::from_tensor(&v.as_tensor().copy()?)?) };
        Ok(Self {
            ws: self.ws.iter().map(copy).collect::<Result<_>>()?,
            bs: self.bs.iter().map(copy).collect::<Result<_>>()?,
            members: self.members,
        })
    }

    /// Polyak step of every member's target towards its own online member.
    pub fn polyak_from(&self, source: &EnsembleMlp, tau: f64) -> Result<()> {
        let t: Vec<&Var> = self.named_vars("").into_iter().map(|(_, v)| v).collect();
        let s: Vec<&Var> = source.named_vars("").into_iter().map(|(_, v)| v).collect();
        polyak_vars(&t, &s, tau)
    }

    /// Gradient-free copies of every member.
    pub fn to_host(&self) -> Result<Vec<HostMlp>> {
        let per_layer: Vec<(Vec<f32>, Vec<f32>, usize, usize)> = self
            .ws
            .iter()
            .zip(&self.bs)
            .map(|(w, b)| {
                let (_, din, dout) = w.as_tensor().dims3()?;
                Ok((
                    w.as_tensor().flatten_all()?.to_vec1()?,
                    b.as_tensor().flatten_all()?.to_vec1()?,
                    din,
                    dout,
                ))
            })
            .collect::<Result<_>>()?;
        (0..self.members)
            .map(|m| {
                let layers = per_layer
                    .iter()
                    .map(|(w, b, din, dout)| HostLayer {
                        din: *din,
                        dout: *dout,
                        w: w[m * din * dout..(m + 1) * din * dout].to_vec(),
                        b: b[m * dout..(m + 1) * dout].to_vec(),
                    })
                    .collect();
                HostMlp::new(layers)
            })
            .collect()
    }
}

/// Ensemble statistics over dimension 0 of `[M, N, 1]` member outputs: mean, std floored as
/// `sqrt(var + eps^2)` (paper footnote 1) with the unbiased sample variance, and
/// `UCB = mean + beta * std`. With M = 1 the variance is taken as 0, so std = eps.
pub fn ensemble_stats(q: &Tensor, beta: f64, eps: f64) -> Result<(Tensor, Tensor, Tensor)> {
    let m = q.dim(0)?;
    let mean = q.mean(0)?;
    let var = if m > 1 {
        (q.broadcast_sub(&mean.unsqueeze(0)?)?.sqr()?.sum(0)? / (m as f64 - 1.0))?
    } else {
        mean.zeros_like()?
    };
    let std = (var + eps * eps)?.sqrt()?;
    let ucb = (&mean + (&std * beta)?)?;
    Ok((mean, std, ucb))
}

/// Scalar ensemble statistics of M member values, matching [`ensemble_stats`]; returns
/// `(mean, std, ucb)`.
pub fn ensemble_stats_host(
    values: impl Iterator<Item = f32> + Clone,
    beta: f32,
    eps: f32,
) -> (f32, f32, f32) {
    let (mut n, mut sum) = (0usize, 0f32);
    for v in values.clone() {
        n += 1;
        sum += v;
    }
    let mean = sum / n.max(1) as f32;
    let var = if n > 1 {
        values.map(|v| (v - mean) * (v - mean)).sum::<f32>() / (n as f32 - 1.0)
    } else {
        0.0
    };
    let std = (var + eps * eps).sqrt();
    (mean, std, mean + beta * std)
}

/// Builds a `[rows, cols]` f32 tensor from a host slice.
pub fn tensor2(data: &[f32], rows: usize, cols: usize, device: &Device) -> Result<Tensor> {
    Ok(Tensor::from_slice(data, (rows, cols), device)?)
}

/// Concatenates observations and actions along the feature axis: the critics' input.
pub fn obs_act(obs: &Tensor, act: &Tensor) -> Result<Tensor> {
    Ok(Tensor::cat(&[obs, act], 1)?)
}

/// The dtype used everywhere in the core.
pub const DTYPE: DType = DType::F32;
