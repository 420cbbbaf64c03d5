//! The stochastic actor of CVPO, shaped like FSRL's (tianshou's `ActorProb` with clipping).
//!
//! One MLP maps an observation to `2 * act` numbers `(mean_raw, log_std_raw)`. With
//! `mid = (low + high) / 2` and `half = (high - low) / 2` per action dimension:
//!
//! ```text
//! mean = mid + half * tanh(mean_raw)                                  (inside the box)
//! std  = half * exp(clamp(log_std_raw, LOG_STD_MIN, LOG_STD_MAX))     (state dependent)
//! ```
//!
//! That is: a tanh-squashed mean, a state-dependent std, and samples clipped to the box. The
//! log-likelihood is that of the *unclipped* diagonal Gaussian, as FSRL does (its `Normal`
//! log-prob is evaluated on the stored action; clipping happens only in `map_action`). Scaling
//! the std by `half` keeps the clamp range meaningful whatever the box size.
//!
//! The KL helpers are the decoupled diagonal-Gaussian KLs of MPO (Abdolmaleki et al. 2018,
//! Sec. 4.2.1) that CVPO's M-step bounds separately: one for the mean at the old std, one for
//! the std at the old mean.

use candle_core::{Device, Tensor, Var};

use crate::error::{Error, Result};
use crate::nn::{layer_sizes, tensor2, Mlp, NamedVar};
use crate::rng::{fill_normal, CoreRng};
use crate::snapshot::{PolicyHead, LOG_STD_MAX, LOG_STD_MIN};

/// `0.5 * ln(2 pi)`, the per-dimension constant of a Gaussian log-density.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// A diagonal Gaussian policy with a tanh-squashed mean and a state-dependent std.
#[derive(Debug)]
pub struct GaussianActor {
    /// `obs -> [mean_raw, log_std_raw]`, `2 * act` outputs.
    pub net: Mlp,
    low: Vec<f32>,
    high: Vec<f32>,
    obs_dim: usize,
}

impl GaussianActor {
    /// How a [`crate::snapshot::PolicySnapshot`] of this actor reads its `2 * act` outputs.
    pub const HEAD: PolicyHead = PolicyHead::Gaussian {
        log_std_min: LOG_STD_MIN,
        log_std_max: LOG_STD_MAX,
    };

    /// An actor for `obs_dim` observations with hidden layers `hidden`, acting in the box
    /// `[low, high]` (one bound per action dimension, `low < high`, all finite).
    pub fn new(
        obs_dim: usize,
        hidden: &[usize],
        low: Vec<f32>,
        high: Vec<f32>,
        rng: &mut CoreRng,
    ) -> Result<Self> {
        if low.is_empty() || low.len() != high.len() {
            return Err(Error::Config(format!(
                "action bounds must be non-empty and equally long, got {} and {}",
                low.len(),
                high.len()
            )));
        }
        if low
            .iter()
            .zip(&high)
            .any(|(l, h)| !l.is_finite() || !h.is_finite() || l >= h)
        {
            return Err(Error::Config(
                "action bounds must be finite with low < high".into(),
            ));
        }
        let sizes = layer_sizes(obs_dim, hidden, 2 * low.len());
        let net = Mlp::new(&sizes, rng, &Device::Cpu)?;
        Ok(Self {
            net,
            low,
            high,
            obs_dim,
        })
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.low.len()
    }

    /// Lower action bounds.
    pub fn low(&self) -> &[f32] {
        &self.low
    }

    /// Upper action bounds.
    pub fn high(&self) -> &[f32] {
        &self.high
    }

    /// `(mid, half)` of the box as `[1, act]` tensors, for broadcasting over states.
    fn box_tensors(&self, device: &Device) -> Result<(Tensor, Tensor)> {
        let a = self.act_dim();
        let mid: Vec<f32> = self
            .low
            .iter()
            .zip(&self.high)
            .map(|(l, h)| 0.5 * (l + h))
            .collect();
        let half: Vec<f32> = self
            .low
            .iter()
            .zip(&self.high)
            .map(|(l, h)| 0.5 * (h - l))
            .collect();
        Ok((tensor2(&mid, 1, a, device)?, tensor2(&half, 1, a, device)?))
    }

    /// `(mean, std)`, each `[B, act]`, for observations `[B, obs]`; differentiable in the
    /// network's parameters.
    pub fn dist(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        let (_, od) = obs.dims2()?;
        if od != self.obs_dim {
            return Err(Error::Input(format!(
                "observations have {od} features, the actor expects {}",
                self.obs_dim
            )));
        }
        let a = self.act_dim();
        let out = self.net.forward(obs)?;
        let (mid, half) = self.box_tensors(obs.device())?;
        let mean = out
            .narrow(1, 0, a)?
            .tanh()?
            .broadcast_mul(&half)?
            .broadcast_add(&mid)?;
        let std = out
            .narrow(1, a, a)?
            .clamp(LOG_STD_MIN, LOG_STD_MAX)?
            .exp()?
            .broadcast_mul(&half)?;
        Ok((mean, std))
    }

    /// Draws `k` actions per state from the (detached) policy into `out`, laid out
    /// `[B, k, act]` and clipped to the box. `obs_host` is `[B, obs]` row-major, `B >= 1`.
    pub fn sample(
        &self,
        obs_host: &[f32],
        k: usize,
        rng: &mut CoreRng,
        out: &mut Vec<f32>,
    ) -> Result<()> {
        if k == 0 || obs_host.is_empty() || obs_host.len() % self.obs_dim != 0 {
            return Err(Error::Input(format!(
                "sample needs k >= 1 and a non-empty [B, {}] observation batch, got k = {k} \
                 and {} values",
                self.obs_dim,
                obs_host.len()
            )));
        }
        if obs_host.iter().any(|v| !v.is_finite()) {
            return Err(Error::Input(
                "observations contain a non-finite value".into(),
            ));
        }
        let b = obs_host.len() / self.obs_dim;
        let a = self.act_dim();
        let obs = tensor2(obs_host, b, self.obs_dim, &Device::Cpu)?;
        let (mean, std) = self.dist(&obs)?;
        let mean = mean.detach().flatten_all()?.to_vec1::<f32>()?;
        let std = std.detach().flatten_all()?.to_vec1::<f32>()?;
        out.clear();
        out.resize(b * k * a, 0.0);
        fill_normal(rng, out);
        for (i, x) in out.iter_mut().enumerate() {
            let (s, d) = (i / (k * a), i % a);
            let j = s * a + d;
            *x = (mean[j] + std[j] * *x).clamp(self.low[d], self.high[d]);
        }
        Ok(())
    }

    /// A new actor with the same weights and bounds (the old policy of an M-step).
    pub fn duplicate(&self) -> Result<Self> {
        Ok(Self {
            net: self.net.duplicate()?,
            low: self.low.clone(),
            high: self.high.clone(),
            obs_dim: self.obs_dim,
        })
    }

    /// Copies `src`'s weights into `self` in place (the old policy catching up after an
    /// update), keeping `self`'s variables so optimizers holding them stay valid.
    pub fn sync_from(&self, src: &GaussianActor) -> Result<()> {
        if src.low != self.low || src.high != self.high || src.obs_dim != self.obs_dim {
            return Err(Error::Input(
                "sync_from: actors differ in observation size or action box".into(),
            ));
        }
        self.net.polyak_from(&src.net, 1.0)
    }

    /// Parameters named `{prefix}.l{i}.w` / `.b`, for checkpoints.
    pub fn named_vars(&self, prefix: &str) -> Vec<NamedVar<'_>> {
        self.net.named_vars(prefix)
    }

    /// All parameters, for an optimizer.
    pub fn vars(&self) -> Vec<Var> {
        self.net.vars()
    }
}

/// Diagonal-Gaussian log-density `[B, K]` of actions `[B, K, act]` under per-state `mean` and
/// `std` (`[B, act]`), summed over action dimensions. No clipping correction (see module docs).
pub fn log_prob(mean: &Tensor, std: &Tensor, actions: &Tensor) -> Result<Tensor> {
    let (b, a) = mean.dims2()?;
    let (ab, _, aa) = actions.dims3()?;
    if std.dims() != [b, a] || ab != b || aa != a {
        return Err(Error::Input(format!(
            "log_prob: mean {:?}, std {:?} and actions {:?} do not match",
            mean.dims(),
            std.dims(),
            actions.dims()
        )));
    }
    let m = mean.unsqueeze(1)?;
    let s = std.unsqueeze(1)?;
    let z = actions.broadcast_sub(&m)?.broadcast_div(&s)?;
    let lp = ((z.sqr()? * -0.5)?.broadcast_sub(&s.log()?)? - HALF_LN_2PI)?;
    Ok(lp.sum(2)?)
}

fn check_pair(what: &str, x: &Tensor, y: &Tensor) -> Result<()> {
    let (_, _) = x.dims2()?;
    if x.dims() != y.dims() {
        return Err(Error::Input(format!(
            "{what}: shapes {:?} and {:?} differ",
            x.dims(),
            y.dims()
        )));
    }
    Ok(())
}

/// Mean KL over states from `N(old_mean, old_std)` to `N(mean, old_std)` (the mean part of the
/// decoupled KL; symmetric since the stds agree):
/// `mean_b 0.5 * sum_d (mean - old_mean)^2 / old_std^2`. A scalar tensor.
pub fn kl_mean(old_mean: &Tensor, mean: &Tensor, old_std: &Tensor) -> Result<Tensor> {
    check_pair("kl_mean", old_mean, mean)?;
    check_pair("kl_mean", old_mean, old_std)?;
    let per = (mean - old_mean)?.sqr()?.div(&old_std.sqr()?)?.sum(1)?;
    Ok((per.mean_all()? * 0.5)?)
}

/// Mean KL over states from the old to the new policy with equal means, `KL(N(m, old_std) ||
/// N(m, std))`: `mean_b 0.5 * sum_d (old_std^2 / std^2 - 1 + 2 ln(std / old_std))` (the std
/// part of the decoupled KL, the direction FSRL and MPO use). A scalar tensor.
pub fn kl_std(old_std: &Tensor, std: &Tensor) -> Result<Tensor> {
    check_pair("kl_std", old_std, std)?;
    let ratio = old_std.div(std)?.sqr()?;
    // 2 ln(std / old_std) = -ln(ratio).
    let per = ((ratio.clone() - 1.0)? - ratio.log()?)?.sum(1)?;
    Ok((per.mean_all()? * 0.5)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::rng_for;

    fn t2(v: &[f32], r: usize, c: usize) -> Tensor {
        tensor2(v, r, c, &Device::Cpu).unwrap()
    }

    fn scalar(t: &Tensor) -> f64 {
        t.to_scalar::<f32>().unwrap() as f64
    }

    #[test]
    fn samples_in_bounds_and_deterministic() {
        let mut wrng = rng_for(1, 0);
        let actor =
            GaussianActor::new(3, &[16], vec![-0.3, 0.0], vec![0.3, 1.0], &mut wrng).unwrap();
        let obs: Vec<f32> = (0..12).map(|i| (i as f32 * 0.37).sin()).collect();
        let (mut s1, mut s2) = (Vec::new(), Vec::new());
        actor.sample(&obs, 50, &mut rng_for(7, 1), &mut s1).unwrap();
        actor.sample(&obs, 50, &mut rng_for(7, 1), &mut s2).unwrap();
        assert_eq!(s1.len(), 4 * 50 * 2);
        assert_eq!(s1, s2);
        for (i, x) in s1.iter().enumerate() {
            let d = i % 2;
            assert!(*x >= actor.low()[d] && *x <= actor.high()[d], "{x} dim {d}");
        }
        // The box is narrow relative to std = half * e^0, so clipping really happens.
        assert!(s1.iter().any(|&x| x == 0.3 || x == -0.3));
        let mut s3 = Vec::new();
        actor.sample(&obs, 50, &mut rng_for(8, 1), &mut s3).unwrap();
        assert_ne!(s1, s3);
    }

    #[test]
    fn sample_moments_match_dist() {
        let mut wrng = rng_for(2, 0);
        // std scales with the box, so "a wide box" means a small raw log-std: biasing it to -4
        // gives std ~ 0.02 * half while the mean stays near mid, 50 stds from either bound.
        let actor = GaussianActor::new(2, &[8], vec![-10.0; 2], vec![10.0; 2], &mut wrng).unwrap();
        let last = actor.net.layers.last().unwrap();
        last.b
            .set(&Tensor::new(&[0f32, 0.0, -4.0, -4.0], &Device::Cpu).unwrap())
            .unwrap();
        let obs = [0.5f32, -0.2, -1.0, 0.3];
        let k = 20_000;
        let mut s = Vec::new();
        actor.sample(&obs, k, &mut rng_for(3, 0), &mut s).unwrap();
        let (mean, std) = actor.dist(&t2(&obs, 2, 2)).unwrap();
        let mean = mean.to_vec2::<f32>().unwrap();
        let std = std.to_vec2::<f32>().unwrap();
        for b in 0..2 {
            for d in 0..2 {
                let xs: Vec<f64> = (0..k).map(|j| s[(b * k + j) * 2 + d] as f64).collect();
                let m = xs.iter().sum::<f64>() / k as f64;
                let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (k - 1) as f64;
                let (em, es) = (mean[b][d] as f64, std[b][d] as f64);
                assert!(em.abs() + 10.0 * es < 10.0, "clipping possible: {em} {es}");
                // Standard errors: std/sqrt(k) for the mean, ~std/sqrt(2k) for the std.
                assert!((m - em).abs() < 5.0 * es / (k as f64).sqrt(), "{m} vs {em}");
                assert!((v.sqrt() - es).abs() < 0.03 * es, "{} vs {es}", v.sqrt());
            }
        }
    }

    #[test]
    fn dist_respects_box_and_clamp() {
        let mut wrng = rng_for(4, 0);
        let actor = GaussianActor::new(1, &[4], vec![1.0], vec![3.0], &mut wrng).unwrap();
        // Large inputs drive the raw outputs far out: mean stays in the box, std in its clamp.
        let obs = t2(&[-1e4, -10.0, 0.0, 10.0, 1e4], 5, 1);
        let (mean, std) = actor.dist(&obs).unwrap();
        for m in mean.flatten_all().unwrap().to_vec1::<f32>().unwrap() {
            assert!((1.0..=3.0).contains(&m));
        }
        for s in std.flatten_all().unwrap().to_vec1::<f32>().unwrap() {
            assert!(s >= (-5f32).exp() * 0.999 && s <= 1f32.exp() * 1.001, "{s}");
        }
    }

    #[test]
    fn log_prob_closed_form() {
        let mean = t2(&[0.0, 1.0, -0.5, 2.0], 2, 2);
        let std = t2(&[1.0, 0.5, 2.0, 0.1], 2, 2);
        let acts = [0.3f32, 0.5, -1.0, 1.2, 0.0, 2.05, -2.5, 1.9];
        let at = Tensor::from_slice(&acts, (2, 2, 2), &Device::Cpu).unwrap();
        let lp = log_prob(&mean, &std, &at)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let (m, s) = ([[0.0, 1.0], [-0.5, 2.0]], [[1.0, 0.5], [2.0, 0.1]]);
        for b in 0..2 {
            for k in 0..2 {
                let mut want = 0f64;
                for d in 0..2 {
                    let x: f64 = acts[(b * 2 + k) * 2 + d] as f64;
                    let (mu, sd): (f64, f64) = (m[b][d], s[b][d]);
                    let dens = (-(x - mu).powi(2) / (2.0 * sd * sd)).exp()
                        / (sd * (2.0 * std::f64::consts::PI).sqrt());
                    want += dens.ln();
                }
                assert!(
                    (lp[b][k] as f64 - want).abs() < 1e-4,
                    "{} vs {want}",
                    lp[b][k]
                );
            }
        }
        // By hand: N(0.3; 0, 1) x N(0.5; 1, 0.5) -> -0.045 - 0.918939 + (-0.5 + ln 2 - 0.918939).
        let hand = -0.045 - 2.0 * HALF_LN_2PI - 0.5 + 2f64.ln();
        assert!((lp[0][0] as f64 - hand).abs() < 1e-5);
        let bad = Tensor::zeros((2, 2, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(matches!(log_prob(&mean, &std, &bad), Err(Error::Input(_))));
    }

    #[test]
    fn kl_helpers_hand_values() {
        let m0 = t2(&[0.0, 1.0, 2.0, -1.0], 2, 2);
        let s0 = t2(&[1.0, 0.5, 2.0, 0.25], 2, 2);
        assert!(scalar(&kl_mean(&m0, &m0, &s0).unwrap()).abs() < 1e-7);
        assert!(scalar(&kl_std(&s0, &s0).unwrap()).abs() < 1e-7);

        let m1 = t2(&[0.5, 1.0, 2.0, -0.5], 2, 2);
        // State 0: 0.5 * 0.25 / 1 = 0.125; state 1: 0.5 * 0.25 / 0.0625 = 2; mean 1.0625.
        let km = scalar(&kl_mean(&m0, &m1, &s0).unwrap());
        assert!((km - 1.0625).abs() < 1e-6, "{km}");

        let s1 = t2(&[2.0, 0.5, 1.0, 0.25], 2, 2);
        // State 0, d0: 0.5 * (1/4 - 1 + 2 ln 2); state 1, d0: 0.5 * (4 - 1 + 2 ln 0.5).
        let want = 0.5 * ((0.5 * (0.25 - 1.0 + 2.0 * 2f64.ln())) + (0.5 * (3.0 - 2.0 * 2f64.ln())));
        let ks = scalar(&kl_std(&s0, &s1).unwrap());
        assert!((ks - want).abs() < 1e-6, "{ks} vs {want}");
        // Closed-form KL(N(0, 1) || N(0, 2^2)) = ln 2 + 1/8 - 1/2 matches the d0 term of state 0.
        let one = kl_std(&t2(&[1.0], 1, 1), &t2(&[2.0], 1, 1)).unwrap();
        assert!((scalar(&one) - (2f64.ln() + 0.125 - 0.5)).abs() < 1e-6);

        // Non-negative on random pairs.
        let mut rng = rng_for(5, 0);
        let mut buf = vec![0f32; 4 * 3 * 2];
        fill_normal(&mut rng, &mut buf);
        for i in 0..4 {
            let o = i * 6;
            let ma = t2(&buf[o..o + 3], 1, 3);
            let mb = t2(&buf[o + 3..o + 6], 1, 3);
            let sa = ma.exp().unwrap();
            let sb = mb.exp().unwrap();
            assert!(scalar(&kl_mean(&ma, &mb, &sa).unwrap()) >= 0.0);
            assert!(scalar(&kl_std(&sa, &sb).unwrap()) >= 0.0);
        }
        assert!(kl_std(&s0, &t2(&[1.0], 1, 1)).is_err());
    }

    #[test]
    fn bad_construction_and_inputs() {
        let mut r = rng_for(6, 0);
        assert!(GaussianActor::new(2, &[4], vec![], vec![], &mut r).is_err());
        assert!(GaussianActor::new(2, &[4], vec![1.0], vec![1.0], &mut r).is_err());
        assert!(GaussianActor::new(2, &[4], vec![0.0], vec![f32::NAN], &mut r).is_err());
        let a = GaussianActor::new(2, &[4], vec![-1.0], vec![1.0], &mut r).unwrap();
        let mut out = Vec::new();
        assert!(a.sample(&[0.0; 3], 2, &mut r, &mut out).is_err());
        assert!(a.sample(&[0.0; 2], 0, &mut r, &mut out).is_err());
        assert!(a.sample(&[f32::NAN, 0.0], 2, &mut r, &mut out).is_err());
        assert!(a.dist(&t2(&[0.0; 3], 1, 3)).is_err());
        // duplicate / sync_from round trip.
        let b = a.duplicate().unwrap();
        let c = GaussianActor::new(2, &[4], vec![-1.0], vec![1.0], &mut r).unwrap();
        b.sync_from(&c).unwrap();
        let o = t2(&[0.3, -0.7], 1, 2);
        let (mb, sb) = b.dist(&o).unwrap();
        let (mc, sc) = c.dist(&o).unwrap();
        assert_eq!(mb.to_vec2::<f32>().unwrap(), mc.to_vec2::<f32>().unwrap());
        assert_eq!(sb.to_vec2::<f32>().unwrap(), sc.to_vec2::<f32>().unwrap());
        assert_eq!(a.named_vars("pi").len(), 4);
        assert_eq!(a.vars().len(), 4);
    }
}
