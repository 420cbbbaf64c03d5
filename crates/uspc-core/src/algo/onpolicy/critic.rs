//! State-value critics of the on-policy family: `V_r(s)` and one `V_c(s)` per constraint,
//! tanh MLPs regressed on GAE value targets with OmniSafe's L2 weight penalty
//! (`critic_norm_coef`) and gradient clipping (`_update_reward_critic`, `_update_cost_critic`).

use candle_core::{Device, Tensor};

use crate::error::Result;
use crate::nn::{layer_sizes, Activation, Mlp, NamedVar};
use crate::optim::{Adam, AdamConfig};
use crate::rng::CoreRng;

/// One value network and its Adam.
#[derive(Debug)]
pub struct ValueCritic {
    /// `[obs, hidden.., 1]`, tanh.
    pub net: Mlp,
    /// Its optimizer.
    pub opt: Adam,
    /// L2 penalty coefficient on every weight and bias.
    norm_coef: f64,
}

impl ValueCritic {
    /// A fresh critic for `obs_dim` observations.
    pub fn new(
        obs_dim: usize,
        hidden: &[usize],
        opt: AdamConfig,
        norm_coef: f64,
        rng: &mut CoreRng,
        device: &Device,
    ) -> Result<Self> {
        let net = Mlp::with_activation(
            &layer_sizes(obs_dim, hidden, 1),
            Activation::Tanh,
            rng,
            device,
        )?;
        let opt = Adam::new(net.vars(), opt)?;
        Ok(Self {
            net,
            opt,
            norm_coef,
        })
    }

    /// `V(obs)` for `[N, obs]`: `[N]`.
    pub fn value(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(self.net.forward(obs)?.squeeze(1)?)
    }

    /// `V(obs)` as host values, without a graph.
    pub fn values(&self, obs: &Tensor) -> Result<Vec<f32>> {
        Ok(self.value(&obs.detach())?.detach().to_vec1()?)
    }

    /// One Adam step on `mse(V(obs), target) + coef * sum(param²)`; returns the MSE.
    pub fn step(&mut self, obs: &Tensor, target: &Tensor) -> Result<f32> {
        let mse = (self.value(obs)? - target)?.sqr()?.mean_all()?;
        let mut loss = mse.clone();
        if self.norm_coef > 0.0 {
            for v in self.net.vars() {
                loss = (loss + (v.as_tensor().sqr()?.sum_all()? * self.norm_coef)?)?;
            }
        }
        let grads = loss.backward()?;
        self.opt.step(&grads)?;
        Ok(mse.to_scalar::<f32>()?)
    }

    /// Parameters named `{prefix}.l{i}.w/b`.
    pub fn named_vars(&self, prefix: &str) -> Vec<NamedVar<'_>> {
        self.net.named_vars(prefix)
    }
}
