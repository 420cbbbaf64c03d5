//! CPO's trust-region step (Achiam et al. 2017) as OmniSafe 0.5's `CPO._update_actor` computes
//! it, in plain f64: the conjugate-gradient solve ([`conjugate_gradient`]), the five-case step
//! direction ([`cpo_step`]) and the backtracking line search ([`line_search`]).
//!
//! Sign conventions, OmniSafe's:
//! - `g = -∇θ L_r`, minus the gradient of the reward loss `_loss_pi = -mean(ratio * A_r)`
//!   (OmniSafe's `grads`): moving along `g` increases the reward surrogate.
//! - `b = ∇θ L_c`, the gradient of the cost loss `_loss_pi_cost = mean(ratio * A_c)`
//!   (`b_grads`): moving along `b` increases the cost surrogate.
//! - `c = J_c - d` (`ep_costs`): the mean episode cost (OmniSafe: the mean of `Metrics/EpCost`
//!   over the logger's window of the last `window_lens` = 100 finished episodes) minus the cost
//!   limit; `c > 0` means the current policy violates the constraint.
//! - `H` is the Fisher matrix plus `cg_damping * I`, applied by the caller's closure.
//!
//! The step approximately solves `max_x g·x  s.t.  b·x + c <= 0,  ½ xᵀHx <= δ` (δ =
//! `target_kl`) and the caller sets `θ_new = θ_old + step`, `step` from [`line_search`].
//!
//! OmniSafe's cases 1 and 2 use the paper's dual formulas, which are written for the loss
//! gradient `-g`, with OmniSafe's `r = g·H⁻¹b`, so `r` enters them with the wrong sign (the step
//! can point backwards and leave the trust region). [`DualFormula::Exact`] (the default) corrects
//! that sign; [`DualFormula::OmniSafe`] reproduces OmniSafe's arithmetic. Everything else is
//! OmniSafe's either way.

use crate::error::{Error, Result};

/// OmniSafe's `eps` in `conjugate_gradients`' two denominators.
const CG_EPS: f64 = 1e-6;
/// The `1e-8` that `cpo.py` adds to its denominators.
const EPS: f64 = 1e-8;
/// `_determine_case`: a cost gradient with `b·b` at or below this (and `c < 0`) counts as zero.
const B_TINY: f64 = 1e-6;

/// Which dual formulas cases 1 and 2 use for `lambda_star` and `nu_star`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DualFormula {
    /// The paper's Theorem 2 (with the projections of Achiam's reference implementation) in
    /// OmniSafe's sign convention: `nu = (lambda c + r)_+ / s`, region `a` where
    /// `lambda c + r > 0`. This solves the quadratic subproblem.
    #[default]
    Exact,
    /// `CPO._step_direction` verbatim: `nu = (lambda c - r)_+ / s`, `r / c` as the region
    /// boundary and `torch.clamp`'s semantics (a bound above the upper one gives the upper one).
    OmniSafe,
}

/// Hyperparameters of the step and its line search; [`Default`] is OmniSafe 0.5's `CPO.yaml`
/// with `_update_actor`'s `total_steps = 20`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CpoConfig {
    /// Trust-region size δ in `½ xᵀHx <= δ`, and the line search's KL bound (0.01).
    pub target_kl: f64,
    /// Conjugate-gradient iterations per solve (`cg_iters`, 15).
    pub cg_iters: usize,
    /// `conjugate_gradients`' `residual_tol` (1e-10).
    pub cg_residual_tol: f64,
    /// Step-fraction decay per rejected trial (0.8).
    pub decay: f64,
    /// Line-search trials (`total_steps`, 20).
    pub total_steps: usize,
    /// The dual formulas of cases 1 and 2.
    pub dual: DualFormula,
}

impl Default for CpoConfig {
    fn default() -> Self {
        Self {
            target_kl: 0.01,
            cg_iters: 15,
            cg_residual_tol: 1e-10,
            decay: 0.8,
            total_steps: 20,
            dual: DualFormula::Exact,
        }
    }
}

/// `_determine_case`'s optimisation cases (OmniSafe's `Misc/OptimCase` is [`OptimCase::index`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OptimCase {
    /// 0: `c >= 0` and the safety half-space misses the trust region: pure cost descent.
    InfeasibleRecovery = 0,
    /// 1: `c >= 0` and the safety boundary crosses the trust region: the dual solution.
    FeasibleRecovery = 1,
    /// 2: `c < 0` and the safety boundary crosses the trust region: the dual solution.
    PartlyFeasible = 2,
    /// 3: `c < 0` and the whole trust region is feasible: TRPO's step.
    AllFeasible = 3,
    /// 4: `b·b <= 1e-6` and `c < 0`: TRPO's step.
    NoCostGradient = 4,
}

impl OptimCase {
    /// OmniSafe's case number, 0..=4.
    pub fn index(self) -> u8 {
        self as u8
    }

    /// `_cpo_search_step` requires the reward loss not to get worse only for cases > 1.
    pub fn requires_reward_improvement(self) -> bool {
        self.index() > 1
    }
}

/// What [`cpo_step`] found: the full step direction and the quantities OmniSafe logs.
#[derive(Debug, Clone, PartialEq)]
pub struct CpoStep {
    /// The step at fraction 1, to be added to `θ_old`.
    pub direction: Vec<f64>,
    /// Which case produced it.
    pub case: OptimCase,
    /// Multiplier of the trust region (`Misc/Lambda_star`; `1 / alpha` in cases 3 and 4).
    pub lambda_star: f64,
    /// Multiplier of the cost constraint (`Misc/Nu_star`; the cost step's size in case 0).
    pub nu_star: f64,
    /// `q = xᵀHx` for `x = H⁻¹g` (OmniSafe uses `xHx` as `q`, not `g·x`).
    pub q: f64,
    /// `r = g·H⁻¹b`.
    pub r: f64,
    /// `s = b·H⁻¹b`.
    pub s: f64,
    /// `A = q - r² / s` (`Misc/A`; 0 in case 4).
    pub a: f64,
    /// `B = 2δ - c² / s` (`Misc/B`; 0 in case 4): `B >= 0` iff the boundary meets the region.
    pub b: f64,
    /// TRPO's step size `sqrt(2δ / xᵀHx)` (`Misc/Alpha`).
    pub alpha: f64,
    /// `g·direction`, the linearised reward gain (`_cpo_search_step`'s
    /// `expected_reward_improve`).
    pub expected_improve: f64,
    /// `|H⁻¹g|` (`Misc/H_inv_g`).
    pub h_inv_g_norm: f64,
}

/// What [`line_search`] accepted.
#[derive(Debug, Clone, PartialEq)]
pub struct LineSearch {
    /// The step to add to `θ_old`: `fraction * direction`, zeros when nothing was accepted.
    pub step: Vec<f64>,
    /// `decay^k` of the accepted trial, 0 when none was.
    pub fraction: f64,
    /// OmniSafe's `acceptance_step` (`Misc/AcceptanceStep`): the accepted trial counted from 1,
    /// 0 when none was.
    pub acceptance_step: usize,
    /// Trials rejected (all `total_steps` when none was accepted).
    pub backtracks: usize,
    /// KL of the last trial evaluated (OmniSafe's `Train/KL`), 0 when none was.
    pub kl: f64,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn scaled(v: &[f64], k: f64) -> Vec<f64> {
    v.iter().map(|x| k * x).collect()
}

fn check_finite(what: &str, v: &[f64]) -> Result<()> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(Error::Input(format!("CPO: {what} is not finite")))
    }
}

/// The caller's Fisher-vector product, refused when it returns the wrong length.
fn apply<F>(fvp: &mut F, v: &[f64]) -> Result<Vec<f64>>
where
    F: FnMut(&[f64]) -> Result<Vec<f64>>,
{
    let out = fvp(v)?;
    if out.len() != v.len() {
        return Err(Error::Input(format!(
            "CPO: Fisher-vector product gave {} values for {}",
            out.len(),
            v.len()
        )));
    }
    Ok(out)
}

/// Solves `H x = b` approximately, as OmniSafe's `utils.math.conjugate_gradients`: from `x = 0`,
/// at most `iters` products, stopping once `|residual| < residual_tol`, with its `1e-6` added to
/// both denominators. OmniSafe's initial product `H·0` is skipped (it is zero for a linear `H`).
/// That `1e-6` is absolute: CG all but stops once `pᵀHp` is near it, so small gradients are
/// solved only roughly (`|b| = 1e-4`, `H = I` gives `b / 101` after one step), as in OmniSafe.
pub fn conjugate_gradient<F>(
    mut fvp: F,
    b: &[f64],
    iters: usize,
    residual_tol: f64,
) -> Result<Vec<f64>>
where
    F: FnMut(&[f64]) -> Result<Vec<f64>>,
{
    check_finite("conjugate-gradient right-hand side", b)?;
    let mut x = vec![0.0; b.len()];
    let mut r = b.to_vec();
    let mut p = r.clone();
    let mut rdotr = dot(&r, &r);
    for _ in 0..iters {
        let z = apply(&mut fvp, &p)?;
        let alpha = rdotr / (dot(&p, &z) + CG_EPS);
        for ((xi, ri), (pi, zi)) in x.iter_mut().zip(r.iter_mut()).zip(p.iter().zip(&z)) {
            *xi += alpha * pi;
            *ri -= alpha * zi;
        }
        let new_rdotr = dot(&r, &r);
        if new_rdotr.sqrt() < residual_tol {
            break;
        }
        let mu = new_rdotr / (rdotr + CG_EPS);
        for (pi, ri) in p.iter_mut().zip(&r) {
            *pi = ri + mu * *pi;
        }
        rdotr = new_rdotr;
    }
    Ok(x)
}

/// The scalars the case analysis and the dual need.
#[derive(Debug, Clone, Copy)]
struct Quad {
    q: f64,
    r: f64,
    s: f64,
    a: f64,
    b: f64,
    c: f64,
    target_kl: f64,
}

fn check_step_inputs(g: &[f64], b: &[f64], c: f64, cfg: &CpoConfig) -> Result<()> {
    if g.is_empty() || g.len() != b.len() {
        return Err(Error::Input(format!(
            "CPO: gradients of {} and {} parameters",
            g.len(),
            b.len()
        )));
    }
    check_finite("reward gradient g", g)?;
    check_finite("cost gradient b", b)?;
    check_finite("constraint violation c", &[c])?;
    if !(cfg.target_kl.is_finite() && cfg.target_kl > 0.0) || cfg.cg_iters == 0 {
        return Err(Error::Config(format!(
            "CPO: target_kl {} must be finite and > 0, cg_iters {} >= 1",
            cfg.target_kl, cfg.cg_iters
        )));
    }
    Ok(())
}

/// CPO's step direction, as `_update_actor` computes it before its line search: `x = H⁻¹g`,
/// `p = H⁻¹b` by [`conjugate_gradient`], `q = xᵀHx`, `r = g·p`, `s = b·p`, the case by
/// `_determine_case` and the direction by `_step_direction` (cases 1 and 2 by `cfg.dual`). `fvp`
/// applies `H` (damping included); it is called `2 cg_iters + 1` times at most. See the module
/// docs for what `g`, `b` and `c` are. Fails where OmniSafe asserts (`x`, `r` or `s` not finite,
/// `xHx < 0`).
pub fn cpo_step<F>(g: &[f64], b: &[f64], c: f64, cfg: &CpoConfig, mut fvp: F) -> Result<CpoStep>
where
    F: FnMut(&[f64]) -> Result<Vec<f64>>,
{
    check_step_inputs(g, b, c, cfg)?;
    let x = conjugate_gradient(&mut fvp, g, cfg.cg_iters, cfg.cg_residual_tol)?;
    check_finite("x = H^-1 g", &x)?;
    let xhx = dot(&x, &apply(&mut fvp, &x)?);
    if xhx.is_nan() || xhx < 0.0 {
        return Err(Error::Input(format!("CPO: xHx = {xhx} is negative or NaN")));
    }
    let alpha = (2.0 * cfg.target_kl / (xhx + EPS)).sqrt();
    let p = conjugate_gradient(&mut fvp, b, cfg.cg_iters, cfg.cg_residual_tol)?;
    let mut m = Quad {
        q: xhx,
        r: dot(g, &p),
        s: dot(b, &p),
        a: 0.0,
        b: 0.0,
        c,
        target_kl: cfg.target_kl,
    };
    let case = determine_case(dot(b, b), &mut m)?;
    let (direction, lambda_star, nu_star) = step_direction(case, &x, &p, &m, cfg.dual);
    Ok(CpoStep {
        expected_improve: dot(g, &direction),
        direction,
        case,
        lambda_star,
        nu_star,
        q: m.q,
        r: m.r,
        s: m.s,
        a: m.a,
        b: m.b,
        alpha,
        h_inv_g_norm: dot(&x, &x).sqrt(),
    })
}

/// `_determine_case`: the case, with `A` and `B` written into `m` (left 0 in case 4).
fn determine_case(bb: f64, m: &mut Quad) -> Result<OptimCase> {
    if bb <= B_TINY && m.c < 0.0 {
        return Ok(OptimCase::NoCostGradient);
    }
    if !(m.r.is_finite() && m.s.is_finite()) {
        return Err(Error::Input(format!(
            "CPO: r = {} or s = {} is not finite",
            m.r, m.s
        )));
    }
    m.a = m.q - m.r * m.r / (m.s + EPS);
    m.b = 2.0 * m.target_kl - m.c * m.c / (m.s + EPS);
    Ok(match (m.c < 0.0, m.b >= 0.0) {
        (true, false) => OptimCase::AllFeasible,
        (true, true) => OptimCase::PartlyFeasible,
        (false, true) => OptimCase::FeasibleRecovery,
        (false, false) => OptimCase::InfeasibleRecovery,
    })
}

/// `_step_direction`: `(direction, lambda_star, nu_star)`.
fn step_direction(
    case: OptimCase,
    x: &[f64],
    p: &[f64],
    m: &Quad,
    dual: DualFormula,
) -> (Vec<f64>, f64, f64) {
    match case {
        OptimCase::AllFeasible | OptimCase::NoCostGradient => {
            let alpha = (2.0 * m.target_kl / (m.q + EPS)).sqrt();
            (scaled(x, alpha), 1.0 / (alpha + EPS), 0.0)
        }
        OptimCase::FeasibleRecovery | OptimCase::PartlyFeasible => {
            // `r_eff` is the `r` of the paper's formulas: the paper's is `(-g)·H⁻¹b = -r`.
            let (lambda, r_eff) = match dual {
                DualFormula::Exact => (lambda_exact(m), -m.r),
                DualFormula::OmniSafe => (lambda_omnisafe(m), m.r),
            };
            let nu = clamp_min_zero(lambda * m.c - r_eff) / (m.s + EPS);
            let k = 1.0 / (lambda + EPS);
            let dir = x.iter().zip(p).map(|(xi, pi)| k * (xi - nu * pi)).collect();
            (dir, lambda, nu)
        }
        OptimCase::InfeasibleRecovery => {
            let nu = (2.0 * m.target_kl / (m.s + EPS)).sqrt();
            (scaled(p, -nu), 0.0, nu)
        }
    }
}

/// The dual on region `a` (constraint active), `f_a` in `_step_direction`, with the paper's `r`.
fn f_a(m: &Quad, lam: f64, r_eff: f64) -> f64 {
    -0.5 * (m.a / (lam + EPS) + m.b * lam) - r_eff * m.c / (m.s + EPS)
}

/// The dual on region `b` (constraint inactive), `f_b` in `_step_direction`.
fn f_b(m: &Quad, lam: f64) -> f64 {
    -0.5 * (m.q / (lam + EPS) + 2.0 * m.target_kl * lam)
}

/// `torch.clamp(v, lo, hi)`: `min(max(v, lo), hi)`, NaN staying NaN.
fn torch_clamp(v: f64, lo: f64, hi: f64) -> f64 {
    if v.is_nan() {
        v
    } else {
        v.max(lo).min(hi)
    }
}

/// `torch.clamp(v, min=0)`, NaN staying NaN.
fn clamp_min_zero(v: f64) -> f64 {
    torch_clamp(v, 0.0, f64::INFINITY)
}

/// `lambda_star` exactly as `_step_direction` computes it.
fn lambda_omnisafe(m: &Quad) -> f64 {
    let lambda_a = (m.a / m.b).sqrt();
    let lambda_b = (m.q / (2.0 * m.target_kl)).sqrt();
    let mid = m.r / (m.c + EPS);
    let (la, lb) = if m.c < 0.0 {
        (
            torch_clamp(lambda_a, 0.0, mid),
            torch_clamp(lambda_b, mid, f64::INFINITY),
        )
    } else {
        (
            torch_clamp(lambda_a, mid, f64::INFINITY),
            torch_clamp(lambda_b, 0.0, mid),
        )
    };
    if f_a(m, la, m.r) >= f_b(m, lb) {
        la
    } else {
        lb
    }
}

/// `lambda_star` of the paper's dual with the paper's `r = -m.r`: region `a` is
/// `{lambda >= 0 : lambda c - r_paper > 0}`; where one region is empty the other's maximiser is
/// taken unprojected (Achiam's reference code). `A` is clamped at 0 against round-off.
fn lambda_exact(m: &Quad) -> f64 {
    let r_paper = -m.r;
    let lambda_a = (m.a.max(0.0) / (m.b + EPS)).sqrt();
    let lambda_b = (m.q / (2.0 * m.target_kl)).sqrt();
    let mid = r_paper / (m.c + EPS);
    if mid.is_nan() || mid <= 0.0 {
        return if m.c < 0.0 { lambda_b } else { lambda_a };
    }
    let (la, lb) = if m.c < 0.0 {
        (lambda_a.min(mid), lambda_b.max(mid))
    } else {
        (lambda_a.max(mid), lambda_b.min(mid))
    };
    if f_a(m, la, r_paper) >= f_b(m, lb) {
        la
    } else {
        lb
    }
}

fn check_search_inputs(c: f64, before: (f64, f64), cfg: &CpoConfig) -> Result<()> {
    check_finite("line-search c and losses before", &[c, before.0, before.1])?;
    let decay_ok = cfg.decay > 0.0 && cfg.decay <= 1.0;
    if !(decay_ok && cfg.target_kl.is_finite() && cfg.target_kl > 0.0) {
        return Err(Error::Config(format!(
            "CPO line search: decay {} must be in (0, 1], target_kl {} finite and > 0",
            cfg.decay, cfg.target_kl
        )));
    }
    Ok(())
}

/// `_cpo_search_step`'s acceptance rule for one trial's `(reward_loss, cost_loss, kl)`.
fn accepts(
    case: OptimCase,
    c: f64,
    before: (f64, f64),
    trial: (f64, f64, f64),
    kl_max: f64,
) -> bool {
    let (reward_loss, cost_loss, kl) = trial;
    let reward_improve = before.0 - reward_loss;
    if case.requires_reward_improvement() && reward_improve < 0.0 {
        return false;
    }
    if cost_loss - before.1 > (-c).max(0.0) {
        return false;
    }
    kl <= kl_max
}

/// `_cpo_search_step`: tries `θ_old + decay^k · direction` for `k = 0, 1, ..` over
/// `cfg.total_steps` trials, `eval` returning `(reward_loss, cost_loss, kl)` at `θ_old + step`
/// for the step it is given. A trial is accepted when (cases > 1 only) the reward loss is not
/// above `loss_reward_before`, the cost loss rose by at most `max(-c, 0)` and `kl <= target_kl`.
/// None accepted: a zero step, as OmniSafe returns. As in OmniSafe, a non-finite KL retries the
/// same fraction without decaying; a non-finite loss is rejected and decayed (OmniSafe's
/// `ValueError` path; OmniSafe would let a NaN cost loss through), and a non-finite direction is
/// rejected without calling `eval`.
pub fn line_search<F>(
    direction: &[f64],
    case: OptimCase,
    c: f64,
    loss_reward_before: f64,
    loss_cost_before: f64,
    cfg: &CpoConfig,
    mut eval: F,
) -> Result<LineSearch>
where
    F: FnMut(&[f64]) -> Result<(f64, f64, f64)>,
{
    let before = (loss_reward_before, loss_cost_before);
    check_search_inputs(c, before, cfg)?;
    let mut out = LineSearch {
        step: vec![0.0; direction.len()],
        fraction: 0.0,
        acceptance_step: 0,
        backtracks: cfg.total_steps,
        kl: 0.0,
    };
    if direction.iter().any(|d| !d.is_finite()) {
        return Ok(out);
    }
    let mut frac = 1.0;
    let mut trial = vec![0.0; direction.len()];
    for k in 0..cfg.total_steps {
        trial
            .iter_mut()
            .zip(direction)
            .for_each(|(t, d)| *t = frac * d);
        let (reward_loss, cost_loss, kl) = eval(&trial)?;
        if !(reward_loss.is_finite() && cost_loss.is_finite()) {
            frac *= cfg.decay;
            continue;
        }
        out.kl = kl;
        if !kl.is_finite() {
            continue;
        }
        if accepts(case, c, before, (reward_loss, cost_loss, kl), cfg.target_kl) {
            out.step = trial;
            out.fraction = frac;
            out.acceptance_step = k + 1;
            out.backtracks = k;
            return Ok(out);
        }
        frac *= cfg.decay;
    }
    Ok(out)
}

#[cfg(test)]
mod tests;
