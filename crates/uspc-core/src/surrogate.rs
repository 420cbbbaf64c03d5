//! The pluggable cost surrogate C(s, a) of one constraint.
//!
//! The base algorithm only calls [`CostHead::update_critics`] and [`CostHead::update_ssn`] with
//! a batch and [`CostHead::value`] (or [`CostHead::value_host`]) where it needs C; which of the
//! three surrogates sits behind them is invisible to it:
//! - `critic`: one cost critic Q_c with a polyak target (OmniSafe's TD3Lag);
//! - `ucb`: M cost critics, each regressed on its **own** TD target from its **own** target
//!   network (no min over members, keeping the members independent as Assumption 1 needs), and
//!   C = mean + beta * std;
//! - `ssn`: the same ensemble plus the safe set network S and its EMA target, trained by
//!   Algorithm 1 ([`crate::ssn`]); C = S.
//!
//! `build_heads` makes one head per constraint from the run's config for either learner
//! family, and `score_heads` answers a safety query from them.

use candle_core::{Device, Tensor};

use crate::config::{Config, SurrogateKind};
use crate::error::{Error, Result};
use crate::nn::{
    ensemble_stats, ensemble_stats_host, layer_sizes, obs_act, tensor2, EnsembleMlp, HostMlp, Mlp,
    NamedVar,
};
use crate::optim::{Adam, AdamConfig};
use crate::problem::{ProblemSpec, Scores};
use crate::rng::CoreRng;
use crate::ssn::{
    sample_anchors, sample_anchors_from_policy, targets, AnchorSpec, Corners, SsnTargets,
    TargetParams,
};

/// Settings a head needs, resolved from the run's config.
#[derive(Debug, Clone)]
pub struct HeadConfig {
    /// Which surrogate.
    pub kind: SurrogateKind,
    /// Ensemble size (1 for `critic`).
    pub members: usize,
    /// Critic layer sizes `[obs + act, hidden..., 1]`.
    pub critic_sizes: Vec<usize>,
    /// SSN layer sizes.
    pub ssn_sizes: Vec<usize>,
    /// Critic optimizer.
    pub critic_opt: AdamConfig,
    /// SSN optimizer.
    pub ssn_opt: AdamConfig,
    /// Algorithm 1's scalars.
    pub target: TargetParams,
    /// Anchor sampling.
    pub anchors: AnchorSpec,
    /// SSN target EMA rate alpha.
    pub ssn_alpha: f64,
}

/// The safe set network, its EMA target and optimizer.
#[derive(Debug)]
pub struct Ssn {
    /// S(s, a).
    pub net: Mlp,
    /// S_target, an EMA of `net`.
    pub target: Mlp,
    /// Optimizer of `net`.
    pub opt: Adam,
}

/// One constraint's surrogate.
#[derive(Debug)]
pub struct CostHead {
    /// Settings.
    pub cfg: HeadConfig,
    /// The cost critic(s).
    pub critics: EnsembleMlp,
    /// One target network per member.
    pub critics_target: EnsembleMlp,
    /// Optimizer of `critics`.
    pub critic_opt: Adam,
    /// The safe set network, for `ssn`.
    pub ssn: Option<Ssn>,
}

impl CostHead {
    /// Fresh networks drawn from `rng`.
    pub fn new(cfg: HeadConfig, rng: &mut CoreRng, device: &Device) -> Result<Self> {
        let critics = EnsembleMlp::new(cfg.members, &cfg.critic_sizes, rng, device)?;
        let critics_target = critics.duplicate()?;
        let critic_opt = Adam::new(critics.vars(), cfg.critic_opt)?;
        let ssn = if cfg.kind == SurrogateKind::Ssn {
            let net = Mlp::new(&cfg.ssn_sizes, rng, device)?;
            let target = net.duplicate()?;
            let opt = Adam::new(net.vars(), cfg.ssn_opt)?;
            Some(Ssn { net, target, opt })
        } else {
            None
        };
        Ok(Self {
            cfg,
            critics,
            critics_target,
            critic_opt,
            ssn,
        })
    }

    /// C(s, a) on `[N, obs + act]` inputs, differentiable in the action: `[N, 1]`.
    pub fn value(&self, x: &Tensor) -> Result<Tensor> {
        match (self.cfg.kind, &self.ssn) {
            (SurrogateKind::Ssn, Some(ssn)) => ssn.net.forward(x),
            (SurrogateKind::Ucb, _) => {
                let q = self.critics.forward(x)?;
                Ok(ensemble_stats(&q, self.cfg.target.beta as f64, self.cfg.target.eps as f64)?.2)
            }
            _ => Ok(self.critics.forward(x)?.get(0)?),
        }
    }

    /// Member outputs, `[M, N, 1]`.
    pub fn members(&self, x: &Tensor) -> Result<Tensor> {
        self.critics.forward(x)
    }

    /// Each member's own TD target, `[M, B, 1]`: member m bootstraps from target network m
    /// only (`not_done_gamma` is `gamma * (1 - terminated)`, `[B, 1]`).
    pub fn td_targets(
        &self,
        cost: &Tensor,
        not_done_gamma: &Tensor,
        next_x: &Tensor,
    ) -> Result<Tensor> {
        let q_next = self.critics_target.forward(next_x)?.detach();
        Ok(q_next
            .broadcast_mul(not_done_gamma)?
            .broadcast_add(cost)?
            .detach())
    }

    /// TD update of every member towards its own target:
    /// `y_m = c + gamma * (1 - terminated) * Q_m^target(s', pi_target(s'))`.
    pub fn update_critics(
        &mut self,
        x: &Tensor,
        cost: &Tensor,
        not_done_gamma: &Tensor,
        next_x: &Tensor,
    ) -> Result<f32> {
        let m = self.critics.members();
        let y = self.td_targets(cost, not_done_gamma, next_x)?;
        let q = self.critics.forward(x)?;
        let loss = ((q - y)?.sqr()?.mean_all()? * m as f64)?;
        let grads = loss.backward()?;
        self.critic_opt.step(&grads)?;
        Ok(loss.to_scalar::<f32>()?)
    }

    /// Algorithm 1 on a batch: anchors, safe filtering with S_target, targets from the (just
    /// updated) ensemble's UCB, one MSE step on S, then the EMA of S_target.
    ///
    /// `obs` `[B, obs_dim]`, `act` and `policy_act` `[B, act_dim]` are host copies of the
    /// batch; `policy_std` (`[B, act_dim]`), for a stochastic policy, draws the local anchors
    /// from the policy's own Gaussian instead of the fixed exploration noise; `x` is the same batch as the `[B, obs + act]` tensor.
    #[allow(clippy::too_many_arguments)]
    pub fn update_ssn(
        &mut self,
        rng: &mut CoreRng,
        obs: &[f32],
        act: &[f32],
        policy_act: &[f32],
        policy_std: Option<&[f32]>,
        x: &Tensor,
        scratch: &mut SsnScratch,
    ) -> Result<Option<(f32, f32, SsnTargets)>> {
        let Some(ssn) = self.ssn.as_mut() else {
            return Ok(None);
        };
        let spec = &self.cfg.anchors;
        let (d, a) = (spec.act_dim(), spec.per_query());
        let b = act.len() / d;
        match policy_std {
            Some(std) => {
                sample_anchors_from_policy(rng, spec, act, policy_act, std, &mut scratch.anchors)?
            }
            None => sample_anchors(rng, spec, act, policy_act, &mut scratch.anchors)?,
        }
        scratch.index_for(b, a);
        let s_host = ssn.target.to_host()?;
        let s_part = s_host.state_part(obs, b)?;
        scratch.s_vals.resize(b * a, 0.0);
        let s_dups = eval_anchors(
            &[&s_host],
            std::slice::from_ref(&s_part),
            &scratch.all_rows,
            &scratch.anchors,
            (a, spec),
            &mut scratch.s_vals,
        )?;
        let members: Vec<HostMlp> = self.critics.to_host()?;
        let nets: Vec<&HostMlp> = members.iter().collect();
        let parts = members
            .iter()
            .map(|m| m.state_part(obs, b))
            .collect::<Result<Vec<_>>>()?;
        let anchors = &scratch.anchors;
        let mut duplicates = 0;
        let mut t = targets(
            b,
            a,
            anchors,
            &scratch.s_vals,
            &self.cfg.target,
            members.len(),
            |rows, out| {
                duplicates = eval_anchors(&nets, &parts, rows, anchors, (a, spec), out)?;
                Ok(())
            },
        )?;
        t.duplicate_rows = duplicates;
        let s0 = &s_host.layers()[0];
        let s_per_row = d * s0.dout + s_host.macs_per_row() - s0.din * s0.dout;
        scratch.flops += 2 * ((b * a - s_dups) * s_per_row) as u64;
        let m0 = &members[0].layers()[0];
        let per_row = d * m0.dout + members[0].macs_per_row() - m0.din * m0.dout;
        scratch.flops += 2 * (members.len() * (t.evaluated_rows - duplicates) * per_row) as u64;
        let y = Tensor::from_slice(&t.y, (b, 1), x.device())?;
        let s = ssn.net.forward(x)?;
        let mean_s = s.mean_all()?.to_scalar::<f32>()?;
        let loss = (s - y)?.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        ssn.opt.step(&grads)?;
        ssn.target.polyak_from(&ssn.net, self.cfg.ssn_alpha)?;
        Ok(Some((loss.to_scalar::<f32>()?, mean_s, t)))
    }

    /// C(s, a) without gradients on the fast host path, for `k` actions per state:
    /// `obs` `[B, obs]`, `acts` `[B * k, act]` -> `[B * k]` (the E-step of CVPO).
    pub fn value_host(&self, obs: &[f32], b: usize, acts: &[f32], k: usize) -> Result<Vec<f32>> {
        let idx: Vec<u32> = (0..b * k).map(|r| (r / k) as u32).collect();
        let mut out = vec![0f32; b * k];
        if let (SurrogateKind::Ssn, Some(ssn)) = (self.cfg.kind, &self.ssn) {
            let net = ssn.net.to_host()?;
            net.forward_split(&net.state_part(obs, b)?, &idx, acts, &mut out)?;
            return Ok(out);
        }
        let members = self.critics.to_host()?;
        let mut vals = vec![0f32; members.len() * b * k];
        for (m, net) in members.iter().enumerate() {
            let dst = &mut vals[m * b * k..(m + 1) * b * k];
            net.forward_split(&net.state_part(obs, b)?, &idx, acts, dst)?;
        }
        let n = b * k;
        for (r, o) in out.iter_mut().enumerate() {
            *o = match self.cfg.kind {
                SurrogateKind::Ucb => {
                    let t = &self.cfg.target;
                    ensemble_stats_host((0..members.len()).map(|m| vals[m * n + r]), t.beta, t.eps)
                        .2
                }
                _ => vals[r],
            };
        }
        Ok(out)
    }

    /// Every parameter of the head, named under `prefix`.
    pub fn named_vars(&self, prefix: &str) -> Vec<NamedVar<'_>> {
        let mut v = self.critics.named_vars(&format!("{prefix}.critics"));
        v.extend(
            self.critics_target
                .named_vars(&format!("{prefix}.critics_target")),
        );
        if let Some(ssn) = &self.ssn {
            v.extend(ssn.net.named_vars(&format!("{prefix}.ssn")));
            v.extend(ssn.target.named_vars(&format!("{prefix}.ssn_target")));
        }
        v
    }
}

/// One [`CostHead`] per constraint for either learner family: `hidden` sizes the critics,
/// `critic_opt` trains them, `local_sigma` is the fixed local-anchor std (unused by
/// stochastic policies, whose anchors use their own std).
#[allow(clippy::too_many_arguments)]
pub(crate) fn build_heads(
    kind: SurrogateKind,
    cfg: &Config,
    spec: &ProblemSpec,
    hidden: &[usize],
    critic_opt: AdamConfig,
    local_sigma: Vec<f32>,
    rng: &mut CoreRng,
    device: &Device,
) -> Result<Vec<CostHead>> {
    let input = spec.obs_dim + spec.act_dim();
    let sizes = |hidden: &[usize]| layer_sizes(input, hidden, 1);
    let h_q = cfg.thresholds_q(&spec.cost_limits, spec.episode_len)?;
    let u = &cfg.uspc;
    let ssn_opt = AdamConfig {
        lr: u.ssn_lr,
        ..critic_opt
    };
    (0..spec.num_costs)
        .map(|i| {
            let hc = HeadConfig {
                kind,
                members: if kind == SurrogateKind::Critic {
                    1
                } else {
                    u.ensemble_size
                },
                critic_sizes: sizes(hidden),
                ssn_sizes: sizes(&u.ssn_hidden),
                critic_opt,
                ssn_opt,
                target: TargetParams {
                    h_q: h_q[i] as f32,
                    lipschitz: u.lipschitz as f32,
                    beta: u.beta as f32,
                    eps: u.std_eps as f32,
                },
                anchors: AnchorSpec {
                    low: spec.act_low.clone(),
                    high: spec.act_high.clone(),
                    local_sigma: local_sigma.clone(),
                    k_loc: u.k_loc,
                    k_glob: u.k_glob,
                },
                ssn_alpha: u.ssn_alpha,
            };
            CostHead::new(hc, rng, device)
        })
        .collect()
}

/// Ensemble member outputs, UCB and (for `ssn`) S of every head at `[N]` state-action rows.
pub(crate) fn score_heads(
    heads: &[CostHead],
    spec: &ProblemSpec,
    device: &Device,
    obs: &[f32],
    act: &[f32],
) -> Result<Vec<Scores>> {
    let (od, ad) = (spec.obs_dim, spec.act_dim());
    if obs.len() % od != 0 || act.len() != obs.len() / od * ad || obs.is_empty() {
        return Err(Error::Input(
            "score: obs and actions must be [N, obs_dim] and [N, act_dim]".into(),
        ));
    }
    let n = obs.len() / od;
    let x = critic_input(&tensor2(obs, n, od, device)?, &tensor2(act, n, ad, device)?)?;
    heads
        .iter()
        .map(|h| {
            let q = h.members(&x)?;
            let (mean, std, ucb) =
                crate::nn::ensemble_stats(&q, h.cfg.target.beta as f64, h.cfg.target.eps as f64)?;
            let ssn = match &h.ssn {
                Some(s) => Some(s.net.forward(&x)?.flatten_all()?.to_vec1()?),
                None => None,
            };
            Ok(Scores {
                mean: mean.flatten_all()?.to_vec1()?,
                std: std.flatten_all()?.to_vec1()?,
                ucb: ucb.flatten_all()?.to_vec1()?,
                ssn,
                threshold_q: h.cfg.target.h_q,
            })
        })
        .collect()
}

/// Buffers reused across updates so the anchor path does not reallocate every step.
#[derive(Debug, Default)]
pub struct SsnScratch {
    /// `[B, A, act_dim]` anchors.
    pub anchors: Vec<f32>,
    /// S_target at every anchor.
    pub s_vals: Vec<f32>,
    /// Every flat anchor index, `0..B * A`.
    pub all_rows: Vec<u32>,
    /// FLOPs spent on anchor evaluation since creation.
    pub flops: u64,
}

impl SsnScratch {
    fn index_for(&mut self, b: usize, a: usize) {
        if self.all_rows.len() != b * a {
            self.all_rows = (0..(b * a) as u32).collect();
        }
    }
}

/// `nets` (with their state halves `parts`) at the anchors `rows` (flat indices into the
/// `[B, a, act_dim]` anchors): `out` is `[nets, rows]`, member-major. Corner twins
/// ([`Corners`]) are computed once and copied; returns how many rows were copies.
fn eval_anchors(
    nets: &[&HostMlp],
    parts: &[Vec<f32>],
    rows: &[u32],
    anchors: &[f32],
    (a, spec): (usize, &AnchorSpec),
    out: &mut [f32],
) -> Result<usize> {
    let d = spec.act_dim();
    let corners = Corners::of(rows, anchors, a, &spec.low, &spec.high);
    let u = corners.unique.len();
    let idx: Vec<u32> = corners.unique.iter().map(|&r| r / a as u32).collect();
    let mut acts = Vec::with_capacity(u * d);
    for &r in &corners.unique {
        acts.extend_from_slice(&anchors[r as usize * d..(r as usize + 1) * d]);
    }
    let mut computed = vec![0f32; nets.len() * u];
    for ((net, part), dst) in nets.iter().zip(parts).zip(computed.chunks_mut(u.max(1))) {
        net.forward_split(part, &idx, &acts, dst)?;
    }
    corners.spread(&computed, out);
    Ok(corners.duplicates())
}

/// Convenience for callers: `[obs, act]` rows.
pub fn critic_input(obs: &Tensor, act: &Tensor) -> Result<Tensor> {
    obs_act(obs, act)
}
