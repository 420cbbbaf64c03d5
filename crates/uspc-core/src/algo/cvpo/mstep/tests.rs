use super::*;
use crate::nn::tensor2;
use crate::optim::AdamConfig;
use crate::rng::{fill_uniform, rng_for};

const OD: usize = 3;
const AD: usize = 2;

fn setup(seed: u64) -> (GaussianActor, GaussianActor, Adam) {
    let mut r = rng_for(seed, 0);
    let actor =
        GaussianActor::new(OD, &[32, 32], vec![-1.0; AD], vec![1.0; AD], &mut r).expect("actor");
    let old = actor.duplicate().expect("dup");
    let opt = Adam::new(actor.vars(), AdamConfig::with_lr(5e-4)).expect("adam");
    (actor, old, opt)
}

/// `b` observations from `seed`, on the host and as a tensor.
fn obs_batch(b: usize, seed: u64) -> (Vec<f32>, Tensor) {
    let mut v = vec![0f32; b * OD];
    fill_uniform(&mut rng_for(seed, 9), -1.0, 1.0, &mut v);
    let t = tensor2(&v, b, OD, &Device::Cpu).expect("obs");
    (v, t)
}

/// The actor, old policy and optimiser of `setup(seed)`, `b` observations from `seed`, and
/// `k` actions per observation sampled from the old policy with `rng_for(seed + 1, 0)`.
struct Sampled {
    actor: GaussianActor,
    old: GaussianActor,
    opt: Adam,
    obs: Tensor,
    acts: Vec<f32>,
}

fn sampled(b: usize, k: usize, seed: u64) -> Sampled {
    let (actor, old, opt) = setup(seed);
    let (obs_h, obs) = obs_batch(b, seed);
    let mut acts = Vec::new();
    old.sample(&obs_h, k, &mut rng_for(seed + 1, 0), &mut acts)
        .expect("sample");
    Sampled {
        actor,
        old,
        opt,
        obs,
        acts,
    }
}

/// Per-state softmax of `-|a - target|^2 / 0.01` over the k samples (max-shifted).
fn target_weights(acts: &[f32], b: usize, k: usize, target: &[f32]) -> Vec<f32> {
    let mut w = vec![0f32; b * k];
    for s in 0..b {
        let logits: Vec<f64> = (0..k)
            .map(|j| {
                let o = (s * k + j) * AD;
                -(0..AD)
                    .map(|d| ((acts[o + d] - target[d]) as f64).powi(2))
                    .sum::<f64>()
                    / 0.01
            })
            .collect();
        let mx = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = logits.iter().map(|l| (l - mx).exp()).sum();
        for j in 0..k {
            w[s * k + j] = ((logits[j] - mx).exp() / z) as f32;
        }
    }
    w
}

fn mean_dist_to(actor: &GaussianActor, obs: &Tensor, target: &[f32]) -> f64 {
    let (m, _) = actor.dist(obs).expect("dist");
    let m = m.to_vec2::<f32>().expect("vec");
    m.iter()
        .map(|row| {
            row.iter()
                .zip(target)
                .map(|(x, t)| ((x - t) as f64).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .sum::<f64>()
        / m.len() as f64
}

/// Outcome of [`synthetic`]: start/end distance of the mean to the target, worst KL / eps
/// ratios over the M-steps, and the largest multipliers used.
#[derive(Debug)]
struct Run {
    d0: f64,
    d1: f64,
    worst_m: f64,
    worst_s: f64,
    max_am: f64,
    max_as: f64,
    min_kept: f64,
    backtracked: usize,
}

/// 30 updates of a target 0.8 away (per dimension) from the initial mean, each with the old
/// policy synced to the previous actor and fresh samples from it.
fn synthetic(lr: f64, cfg: MStepConfig, updates: usize, sync_every: usize) -> Run {
    let (b, k) = (32, 16);
    let (actor, old, _) = setup(11);
    let mut opt = Adam::new(actor.vars(), AdamConfig::with_lr(lr)).expect("adam");
    let (obs_h, obs) = obs_batch(b, 11);
    let mut ms = MStep::new(cfg).expect("mstep");
    let (m0, _) = actor.dist(&obs).expect("dist");
    let m0 = m0.mean(0).expect("m").to_vec1::<f32>().expect("v");
    let target: Vec<f32> = m0.iter().map(|m| m + 0.8).collect();
    let d0 = mean_dist_to(&actor, &obs, &target);
    let mut rng = rng_for(12, 3);
    let mut acts = Vec::new();
    let mut r = Run {
        d0,
        d1: d0,
        worst_m: 0.0,
        worst_s: 0.0,
        max_am: 0.0,
        max_as: 0.0,
        min_kept: 1.0,
        backtracked: 0,
    };
    for u in 0..updates {
        if u % sync_every == 0 {
            old.sync_from(&actor).expect("sync");
        }
        old.sample(&obs_h, k, &mut rng, &mut acts).expect("sample");
        let w = target_weights(&acts, b, k, &target);
        let st = ms
            .run(&actor, &old, &mut opt, &obs, &acts, &w, k)
            .expect("run");
        r.worst_m = r.worst_m.max(st.kl_mean / cfg.eps_mean);
        r.worst_s = r.worst_s.max(st.kl_std / cfg.eps_std);
        r.max_am = r.max_am.max(st.alpha_mean);
        r.max_as = r.max_as.max(st.alpha_std);
        r.min_kept = r.min_kept.min(st.step_kept);
        r.backtracked += usize::from(st.step_kept < 1.0);
    }
    r.d1 = mean_dist_to(&actor, &obs, &target);
    r
}

#[test]
fn moves_toward_target_within_both_kl_bounds() {
    let cfg = MStepConfig::default();
    let r = synthetic(5e-4, cfg, 30, 1);
    eprintln!("SYN {r:?}");
    // Measured (seeded, FSRL's 1/(B K) likelihood, safeguard at 1.5): d 1.137 -> 0.553,
    // worst KL_mean 0.18 x eps_mean, worst KL_std 1.43 x eps_std; the safeguard acted in
    // 29 of 30 M-steps, keeping at least 1/4 of the step. The std bound is the one that
    // binds: the mean and std share the network, so pulling the std back slows the mean.
    // With the safeguard holding the KLs, the clipped multipliers of the last iteration
    // stay at 0 here (the raw values, not reset between these M-steps, are <= 0).
    assert!(r.d1 < r.d0 - 0.4, "mean did not move toward target: {r:?}");
    assert!(r.worst_m <= 1.5, "KL_mean exceeded 1.5 x eps_mean: {r:?}");
    assert!(r.worst_s <= 1.5, "KL_std exceeded 1.5 x eps_std: {r:?}");
    assert!(
        r.min_kept > 0.0,
        "the safeguard fell back to the old policy: {r:?}"
    );
}

#[test]
fn fsrl_multipliers_alone_do_not_hold_the_std_bound() {
    // The reason for the safeguard. Measured without it: d 1.137 -> 0.068, worst KL_mean
    // 1.19 x eps_mean but worst KL_std 37.7 x eps_std with alpha_std at its clip 0.5 (and
    // 87 x with MPO's sum-over-k likelihood instead of FSRL's mean).
    let cfg = MStepConfig {
        kl_tolerance: f64::INFINITY,
        ..MStepConfig::default()
    };
    let r = synthetic(5e-4, cfg, 30, 1);
    eprintln!("OFF {r:?}");
    assert!(r.d1 < r.d0 - 0.9, "{r:?}");
    assert!(r.worst_s > 10.0, "{r:?}");
    assert!(
        r.max_as > 0.0,
        "alpha_std must rise while the std bound binds: {r:?}"
    );
    assert_eq!((r.min_kept, r.backtracked), (1.0, 0), "{r:?}");
}

#[test]
fn uniform_weights_barely_move() {
    let (b, k) = (64, 16);
    let mut fx = sampled(b, k, 21);
    let w = vec![1.0 / k as f32; b * k];
    let mut ms = MStep::new(MStepConfig::default()).expect("mstep");
    let st = ms
        .run(&fx.actor, &fx.old, &mut fx.opt, &fx.obs, &fx.acts, &w, k)
        .expect("run");
    eprintln!("{st:?}");
    // Five Adam steps of lr 5e-4 move the std to 2.5 x eps_std before any multiplier can
    // react; the safeguard halves the step once, leaving (measured) KL_mean 0.006 x
    // eps_mean and KL_std 0.62 x eps_std.
    assert_eq!(st.step_kept, 0.5, "{st:?}");
    assert!(st.kl_mean <= ms.cfg.eps_mean, "{st:?}");
    assert!(st.kl_std <= ms.cfg.eps_std, "{st:?}");
    assert!(
        st.kl_mean > 0.0 && st.kl_std > 0.0,
        "policy did not change: {st:?}"
    );
    // The returned KLs are those of the actor handed on.
    let (m_old, s_old) = fx.old.dist(&fx.obs).expect("dist");
    let (m, sd) = fx.actor.dist(&fx.obs).expect("dist");
    let km = scalar(&kl_mean(&m_old, &m, &s_old).expect("kl")).expect("s");
    let ks = scalar(&kl_std(&s_old, &sd).expect("kl")).expect("s");
    assert!((km - st.kl_mean).abs() <= 1e-12 && (ks - st.kl_std).abs() <= 1e-12);
    let (am, as_) = ms.multipliers();
    assert!(am <= 1e-9 && as_ <= 1e-9, "{am} {as_}");
}

#[test]
fn safeguard_falls_back_to_the_old_policy() {
    // A bound no 2^-12 fraction of the step meets: the actor becomes the old policy.
    let (b, k) = (16, 8);
    let mut fx = sampled(b, k, 41);
    let mut w = vec![0f32; b * k];
    for row in w.chunks_mut(k) {
        row[0] = 1.0;
    }
    let cfg = MStepConfig {
        eps_mean: 1e-30,
        eps_std: 1e-30,
        kl_tolerance: 1.0,
        ..MStepConfig::default()
    };
    let mut ms = MStep::new(cfg).expect("mstep");
    let st = ms
        .run(&fx.actor, &fx.old, &mut fx.opt, &fx.obs, &fx.acts, &w, k)
        .expect("run");
    assert_eq!(
        (st.step_kept, st.kl_mean, st.kl_std),
        (0.0, 0.0, 0.0),
        "{st:?}"
    );
    assert!(fx.opt.step_count() > 0);
    let (m_old, _) = fx.old.dist(&fx.obs).expect("dist");
    let (m, _) = fx.actor.dist(&fx.obs).expect("dist");
    let diff = (m - m_old)
        .expect("d")
        .abs()
        .expect("a")
        .max_all()
        .expect("m");
    assert_eq!(diff.to_scalar::<f32>().expect("s"), 0.0);
}

#[test]
fn dual_rule_is_fsrl_adam() {
    // A hand-run of two Adam steps on a raw multiplier from 0 with gradient eps - kl.
    let mut s = ScalarAdam::default();
    let d1 = s.delta(-0.01, 1, 0.1);
    // First Adam step is lr * sign(g) (up to eps): raw goes 0 -> +0.1.
    assert!((d1 + 0.1).abs() < 1e-6, "{d1}");
    let d2 = s.delta(-0.02, 2, 0.1);
    let m = 0.9 * (0.1 * -0.01) + 0.1 * -0.02;
    let v = 0.999 * (0.001 * 1e-4) + 0.001 * 4e-4;
    let want = 0.1 / (1.0 - 0.81) * m / ((v / (1.0 - 0.999f64.powi(2))).sqrt() + 1e-8);
    assert!((d2 - want).abs() < 1e-9, "{d2} vs {want}");
    let mut ms = MStep::new(MStepConfig::default()).expect("mstep");
    ms.alpha_mean = 3.0;
    ms.alpha_std = -2.0;
    assert_eq!(ms.multipliers(), (0.5, 0.0));
    ms.reset();
    assert_eq!((ms.alpha_mean, ms.alpha_std), (0.0, 0.0));
}

#[test]
fn bad_inputs_are_errors() {
    let (b, k) = (4, 3);
    let (actor, old, mut opt) = setup(31);
    let (obs_h, obs) = obs_batch(b, 31);
    let acts = vec![0.1f32; b * k * AD];
    let w = vec![1.0 / k as f32; b * k];
    let mut ms = MStep::new(MStepConfig::default()).expect("mstep");
    let bad = |r: Result<MStepStats>| matches!(r, Err(Error::Input(_)));
    assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &w[1..], k)));
    assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts[1..], &w, k)));
    let mut wn = w.clone();
    wn[2] = f32::NAN;
    assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &wn, k)));
    let mut an = acts.clone();
    an[0] = f32::INFINITY;
    assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &an, &w, k)));
    let mut wu = w.clone();
    wu[0] = 0.9;
    assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &wu, k)));
    let mut wneg = w.clone();
    wneg[0] = -0.1;
    wneg[1] += 0.1;
    wneg[2] += 0.0;
    assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &wneg, k)));
    assert!(bad(ms.run(&actor, &old, &mut opt, &obs, &acts, &w, 0)));
    let obs_bad = tensor2(&obs_h[..b * 2], b, 2, &Device::Cpu).expect("obs");
    assert!(bad(ms.run(&actor, &old, &mut opt, &obs_bad, &acts, &w, k)));
    // Nothing was stepped by the rejected calls.
    assert_eq!(opt.step_count(), 0);
    let cfg = MStepConfig {
        iterations: 0,
        ..MStepConfig::default()
    };
    assert!(matches!(MStep::new(cfg), Err(Error::Config(_))));
    let cfg = MStepConfig {
        eps_std: -1.0,
        ..MStepConfig::default()
    };
    assert!(matches!(MStep::new(cfg), Err(Error::Config(_))));
    for tol in [0.5, f64::NAN] {
        let cfg = MStepConfig {
            kl_tolerance: tol,
            ..MStepConfig::default()
        };
        assert!(matches!(MStep::new(cfg), Err(Error::Config(_))));
    }
    let cfg = MStepConfig {
        kl_tolerance: f64::INFINITY,
        ..MStepConfig::default()
    };
    assert!(MStep::new(cfg).is_ok());
}
