//! Adam, written out so that its moments and step count are ours to save and restore.
//!
//! candle-nn's `AdamW` keeps its state private and defaults `weight_decay` to 0.01; OmniSafe and
//! FSRL use `torch.optim.Adam` (no decay), which this matches update for update.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::error::{Error, Result};

/// Adam hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator floor.
    pub eps: f64,
    /// Gradient clipping by global L2 norm (`clip_grad_norm_`), if set.
    pub max_grad_norm: Option<f64>,
}

impl AdamConfig {
    /// PyTorch's defaults with the given learning rate and no clipping.
    pub fn with_lr(lr: f64) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            max_grad_norm: None,
        }
    }
}

/// Adam over a fixed list of parameters.
#[derive(Debug)]
pub struct Adam {
    cfg: AdamConfig,
    vars: Vec<Var>,
    /// First moments, one per var.
    m: Vec<Tensor>,
    /// Second moments, one per var.
    v: Vec<Tensor>,
    /// Steps taken (bias correction uses it).
    step: u64,
}

impl Adam {
    /// Zero moments for `vars`.
    pub fn new(vars: Vec<Var>, cfg: AdamConfig) -> Result<Self> {
        let m = vars
            .iter()
            .map(|v| Ok(v.as_tensor().zeros_like()?))
            .collect::<Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self {
            cfg,
            vars,
            m,
            v,
            step: 0,
        })
    }

    /// Sets the learning rate (a schedule's step, e.g. OmniSafe's linear decay).
    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// Steps taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// One update from the gradients in `grads`; vars without a gradient are left alone.
    /// Returns the gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore) -> Result<f64> {
        let gs: Vec<Option<&Tensor>> = self.vars.iter().map(|v| grads.get(v.as_tensor())).collect();
        let mut sq = 0f64;
        for g in gs.iter().flatten() {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        let norm = sq.sqrt();
        let scale = match self.cfg.max_grad_norm {
            Some(max) if norm > max => max / (norm + 1e-6),
            _ => 1.0,
        };
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.cfg.beta1.powi(t);
        let bc2 = 1.0 - self.cfg.beta2.powi(t);
        let step_size = self.cfg.lr / bc1;
        for (i, g) in gs.into_iter().enumerate() {
            let Some(g) = g else { continue };
            // A leaf's gradient can still carry the graph it was computed through (candle
            // detaches only inner nodes' gradients): the moments must not chain step to step.
            let g = g.detach();
            let g = if scale != 1.0 { (g * scale)? } else { g };
            let m = ((&self.m[i] * self.cfg.beta1)? + (&g * (1.0 - self.cfg.beta1))?)?;
            let v = ((&self.v[i] * self.cfg.beta2)? + (g.sqr()? * (1.0 - self.cfg.beta2))?)?;
            let denom = ((v.sqrt()? / bc2.sqrt())? + self.cfg.eps)?;
            let update = ((&m / &denom)? * step_size)?;
            self.vars[i].set(&(self.vars[i].as_tensor() - update)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(norm)
    }

    /// The optimizer's tensors named for a checkpoint: `{prefix}.m{i}`, `{prefix}.v{i}`.
    pub fn named_state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.m.len());
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.push((format!("{prefix}.m{i}"), m.clone()));
            out.push((format!("{prefix}.v{i}"), v.clone()));
        }
        out
    }

    /// Restores moments and step count saved by [`Self::named_state`].
    pub fn restore(
        &mut self,
        prefix: &str,
        step: u64,
        get: &dyn Fn(&str) -> Result<Tensor>,
    ) -> Result<()> {
        for i in 0..self.m.len() {
            let m = get(&format!("{prefix}.m{i}"))?;
            let v = get(&format!("{prefix}.v{i}"))?;
            if m.dims() != self.m[i].dims() || v.dims() != self.v[i].dims() {
                return Err(Error::Checkpoint(format!(
                    "{prefix}: moment {i} has the wrong shape"
                )));
            }
            self.m[i] = m;
            self.v[i] = v;
        }
        self.step = step;
        Ok(())
    }
}
