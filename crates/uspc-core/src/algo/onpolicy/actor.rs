//! The on-policy Gaussian actor, OmniSafe's `GaussianLearningActor`: a tanh MLP gives the
//! mean, one learned log-std per action dimension (initialised at 0) gives the std, both in
//! units of the action box's half-width (OmniSafe acts in `[-1, 1]` through its
//! `ActionScale` wrapper). Log-likelihoods are of the executed action, as CVPO's and FSRL's.
//!
//! [`OnPolicyActor::fvp`] is CPO's Fisher-vector product in Gauss-Newton form: candle has no
//! double backward, and at the old parameters the KL's Hessian is exactly `Jᵀ M J` (the KL's
//! gradient in the distribution parameters vanishes there), with `J` the Jacobian of the
//! means, `M = diag(1 / std²)` for the means and 2 for each log-std. `J v` is an exact
//! forward-mode pass through the tanh layers; `Jᵀ u` is one backward pass.

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};

use crate::error::{Error, Result};
use crate::nn::{layer_sizes, Activation, Mlp, NamedVar};
use crate::rng::CoreRng;

/// `0.5 * ln(2 pi)`, the per-dimension constant of a Gaussian log-density.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// `obs -> N(mean(obs), exp(log_std)²)` in half-width units.
#[derive(Debug)]
pub struct OnPolicyActor {
    /// The mean network, tanh between layers.
    pub mean: Mlp,
    /// One log-std per action dimension, `[act]`.
    pub log_std: Var,
}

/// The old policy's distribution on a batch, held fixed while the new one moves.
#[derive(Debug, Clone)]
pub struct Dist {
    /// `[N, act]`.
    pub mean: Tensor,
    /// `[act]`.
    pub log_std: Tensor,
}

impl OnPolicyActor {
    /// PyTorch-initialised tanh layers `[obs, hidden.., act]`, log-std 0.
    pub fn new(
        obs_dim: usize,
        hidden: &[usize],
        act_dim: usize,
        rng: &mut CoreRng,
        device: &Device,
    ) -> Result<Self> {
        let sizes = layer_sizes(obs_dim, hidden, act_dim);
        let mean = Mlp::with_activation(&sizes, Activation::Tanh, rng, device)?;
        let log_std = Var::from_tensor(&Tensor::zeros(act_dim, candle_core::DType::F32, device)?)?;
        Ok(Self { mean, log_std })
    }

    /// Parameters: the mean network's `{prefix}.l{i}.w/b`, then `{prefix}.log_std`.
    pub fn named_vars(&self, prefix: &str) -> Vec<NamedVar<'_>> {
        let mut v = self.mean.named_vars(prefix);
        v.push((format!("{prefix}.log_std"), &self.log_std));
        v
    }

    /// The parameters in [`Self::named_vars`] order.
    pub fn vars(&self) -> Vec<Var> {
        self.named_vars("")
            .into_iter()
            .map(|(_, v)| v.clone())
            .collect()
    }

    /// The distribution at `[N, obs]` normalised observations.
    pub fn dist(&self, obs: &Tensor) -> Result<Dist> {
        Ok(Dist {
            mean: self.mean.forward(obs)?,
            log_std: self.log_std.as_tensor().clone(),
        })
    }

    /// The distribution with its graph cut, for the old policy: a copy, since a detached
    /// tensor shares its variable's storage and would follow later `set`s.
    pub fn dist_detached(&self, obs: &Tensor) -> Result<Dist> {
        let d = self.dist(obs)?;
        Ok(Dist {
            mean: d.mean.detach(),
            log_std: d.log_std.copy()?.detach(),
        })
    }

    /// Parameter count.
    pub fn num_params(&self) -> usize {
        self.vars().iter().map(|v| v.elem_count()).sum()
    }

    /// All parameters, flattened in [`Self::named_vars`] order.
    pub fn flat_params(&self) -> Result<Vec<f64>> {
        let mut out = Vec::with_capacity(self.num_params());
        for v in self.vars() {
            let xs: Vec<f32> = v.as_tensor().flatten_all()?.to_vec1()?;
            out.extend(xs.into_iter().map(f64::from));
        }
        Ok(out)
    }

    /// Overwrites every parameter from a flat vector.
    pub fn set_flat_params(&self, theta: &[f64]) -> Result<()> {
        if theta.len() != self.num_params() {
            return Err(Error::Input(
                "actor: flat parameters have the wrong length".into(),
            ));
        }
        let mut at = 0;
        for v in self.vars() {
            let n = v.elem_count();
            let xs: Vec<f32> = theta[at..at + n].iter().map(|&x| x as f32).collect();
            v.set(&Tensor::from_vec(xs, v.dims(), v.device())?)?;
            at += n;
        }
        Ok(())
    }

    /// The gradient of every parameter in `grads`, flattened (0 where a parameter has none).
    pub fn flat_grad(&self, grads: &GradStore) -> Result<Vec<f64>> {
        let mut out = Vec::with_capacity(self.num_params());
        for v in self.vars() {
            match grads.get(v.as_tensor()) {
                Some(g) => {
                    let xs: Vec<f32> = g.flatten_all()?.to_vec1()?;
                    out.extend(xs.into_iter().map(f64::from));
                }
                None => out.extend(std::iter::repeat_n(0.0, v.elem_count())),
            }
        }
        Ok(out)
    }

    /// `J v` for the means: the directional derivative of `mean(obs)` along the mean
    /// network's part of `v` (forward mode through `z = h W + b`, `h' = tanh z`).
    fn mean_jvp(&self, obs: &Tensor, v: &[f64]) -> Result<Tensor> {
        let layers = &self.mean.layers;
        let (mut h, mut dh): (Tensor, Option<Tensor>) = (obs.clone(), None);
        let mut at = 0;
        let mut take = |t: &Var| -> Result<Tensor> {
            let n = t.elem_count();
            let xs: Vec<f32> = v[at..at + n].iter().map(|&x| x as f32).collect();
            at += n;
            Ok(Tensor::from_vec(xs, t.dims(), t.device())?)
        };
        for (i, l) in layers.iter().enumerate() {
            let (w, b) = (l.w.as_tensor(), l.b.as_tensor());
            let (dw, db) = (take(&l.w)?, take(&l.b)?);
            let z = h.matmul(w)?.broadcast_add(b)?;
            let mut dz = h.matmul(&dw)?.broadcast_add(&db)?;
            if let Some(dh) = &dh {
                dz = (dz + dh.matmul(w)?)?;
            }
            if i + 1 == layers.len() {
                return Ok(dz);
            }
            let t = z.tanh()?;
            dh = Some(((t.sqr()?.affine(-1.0, 1.0))? * dz)?);
            h = t;
        }
        Err(Error::Input("actor: no layers".into()))
    }

    /// `(F + damping I) v`, with `F` the Hessian at the current parameters of the mean over
    /// states and action dimensions of `KL(current || new)` (OmniSafe's `_fvp`, whose
    /// `kl.mean()` averages over both).
    pub fn fvp(&self, obs: &Tensor, v: &[f64], damping: f64) -> Result<Vec<f64>> {
        let total = self.num_params();
        let act = self.log_std.elem_count();
        if v.len() != total {
            return Err(Error::Input("fvp: vector has the wrong length".into()));
        }
        let (n, _) = obs.dims2()?;
        let elems = (n * act) as f64;
        let jv = self.mean_jvp(obs, v)?;
        let inv_var = (self.log_std.as_tensor().detach() * -2.0)?.exp()?;
        let u = (jv.broadcast_mul(&inv_var)? / elems)?.detach();
        let grads = (self.mean.forward(obs)? * u)?.sum_all()?.backward()?;
        let mut out = self.flat_grad(&grads)?;
        for (o, vi) in out[total - act..].iter_mut().zip(&v[total - act..]) {
            *o = 2.0 / act as f64 * vi;
        }
        for (o, vi) in out.iter_mut().zip(v) {
            *o += damping * vi;
        }
        Ok(out)
    }
}

/// `log N(act; mean, exp(log_std)²)` summed over action dimensions: `[N]`.
pub fn log_prob(d: &Dist, act: &Tensor) -> Result<Tensor> {
    let std = d.log_std.exp()?;
    let z = act.broadcast_sub(&d.mean)?.broadcast_div(&std)?;
    let lp = ((z.sqr()? * -0.5)?.broadcast_sub(&d.log_std)? - HALF_LN_2PI)?;
    Ok(lp.sum(1)?)
}

/// Entropy per state (the same for every state): `sum_d (0.5 + 0.5 ln 2 pi + log_std_d)`.
pub fn entropy(d: &Dist) -> Result<Tensor> {
    Ok(((d.log_std.clone() + 0.5)? + HALF_LN_2PI)?.sum_all()?)
}

/// `KL(old || new)` per state and action dimension, `[N, act]`:
/// `ln(s_new / s_old) + (s_old² + (m_old - m_new)²) / (2 s_new²) - 1/2`.
pub fn kl_elements(old: &Dist, new: &Dist) -> Result<Tensor> {
    let log_ratio = (&new.log_std - &old.log_std)?;
    let var_old = (&old.log_std * 2.0)?.exp()?;
    let var_new = (&new.log_std * 2.0)?.exp()?;
    let diff2 = (&old.mean - &new.mean)?.sqr()?;
    let quad = diff2
        .broadcast_add(&var_old)?
        .broadcast_div(&(var_new * 2.0)?)?;
    Ok((quad.broadcast_add(&log_ratio)? - 0.5)?)
}

/// The KL averaged over states and action dimensions (OmniSafe's CPO and FVP `kl.mean()`).
pub fn kl_mean_all(old: &Dist, new: &Dist) -> Result<Tensor> {
    Ok(kl_elements(old, new)?.mean_all()?)
}

/// The KL summed over action dimensions and averaged over states (OmniSafe's PPO early stop).
pub fn kl_per_state(old: &Dist, new: &Dist) -> Result<Tensor> {
    Ok(kl_elements(old, new)?.sum(1)?.mean_all()?)
}
