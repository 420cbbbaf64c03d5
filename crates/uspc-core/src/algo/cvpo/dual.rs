//! The convex dual of CVPO's E-step, in f64.
//!
//! For B states with K sampled actions each, reward values `q[b*K + k]` and C constraint
//! values `c[i][b*K + k]`, the E-step target is, per state, `w_bk ∝ exp(z_bk / eta)` with
//! `z = q - sum_i lambda_i c_i`, where `(eta, lambda)` minimise over `eta > 0, lambda >= 0`
//!
//! ```text
//! g(eta, lambda) = eta*eps + sum_i lambda_i*h_i + eta * mean_b[ LSE_k(z_bk / eta) - ln K ].
//! ```
//!
//! `g` is convex, smooth and has only 1 + C variables, so [`solve`] minimises it by projected
//! Newton in a box ([`crate::optim::newton`]) rather than by the L-BFGS-B call FSRL makes
//! through SciPy. Every sum is
//! max-shifted so that tiny temperatures neither overflow nor lose the dominant action.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::optim::newton::{self, Eval, NonFiniteStart, Objective, Stop};

/// One E-step dual: the sampled values and the bounds they must respect.
#[derive(Debug, Clone)]
pub struct DualProblem<'a> {
    /// Reward values, `states * samples` long, state-major (`q[b*K + k]`).
    pub q: &'a [f32],
    /// One slice per constraint, laid out like `q`.
    pub c: Vec<&'a [f32]>,
    /// Number of states B.
    pub states: usize,
    /// Sampled actions per state K.
    pub samples: usize,
    /// Bound on the mean KL from the sampling distribution to the target, > 0.
    pub eps: f64,
    /// Threshold h_i of each constraint, as many as `c`.
    pub thresholds: Vec<f64>,
}

impl DualProblem<'_> {
    /// Number of constraints C.
    pub fn constraints(&self) -> usize {
        self.c.len()
    }

    /// Checks sizes, finiteness and `eps > 0`; every public entry point calls this.
    pub fn validate(&self) -> Result<()> {
        if self.states == 0 || self.samples == 0 {
            return Err(Error::Input(format!(
                "dual needs states >= 1 and samples >= 1, got {} x {}",
                self.states, self.samples
            )));
        }
        let n = self
            .states
            .checked_mul(self.samples)
            .ok_or_else(|| Error::Input("states * samples overflows".into()))?;
        if self.q.len() != n {
            return Err(Error::Input(format!(
                "q has {} values, expected states * samples = {n}",
                self.q.len()
            )));
        }
        if self.c.len() != self.thresholds.len() {
            return Err(Error::Input(format!(
                "{} constraint value slices but {} thresholds",
                self.c.len(),
                self.thresholds.len()
            )));
        }
        for (i, ci) in self.c.iter().enumerate() {
            if ci.len() != n {
                return Err(Error::Input(format!(
                    "constraint {i} has {} values, expected {n}",
                    ci.len()
                )));
            }
            if ci.iter().any(|v| !v.is_finite()) {
                return Err(Error::Input(format!(
                    "constraint {i} has a non-finite value"
                )));
            }
        }
        if self.q.iter().any(|v| !v.is_finite()) {
            return Err(Error::Input("q has a non-finite value".into()));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(Error::Input(format!(
                "KL bound eps must be finite and > 0, got {}",
                self.eps
            )));
        }
        if let Some(i) = self.thresholds.iter().position(|h| !h.is_finite()) {
            return Err(Error::Input(format!("threshold {i} is not finite")));
        }
        Ok(())
    }

    /// Checks a point `(eta, lambdas)` at which the dual is evaluated.
    fn check_point(&self, eta: f64, lambdas: &[f64]) -> Result<()> {
        if !(eta.is_finite() && eta > 0.0) {
            return Err(Error::Input(format!(
                "temperature eta must be finite and > 0, got {eta}"
            )));
        }
        if lambdas.len() != self.c.len() {
            return Err(Error::Input(format!(
                "{} multipliers for {} constraints",
                lambdas.len(),
                self.c.len()
            )));
        }
        if lambdas.iter().any(|l| !l.is_finite()) {
            return Err(Error::Input("a multiplier is not finite".into()));
        }
        Ok(())
    }
}

/// Stopping rule and box of [`solve`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DualSettings {
    /// Stop when the projected-gradient inf-norm is <= `tol * (1 + |g|)`.
    pub tol: f64,
    /// Newton iterations at most.
    pub max_iters: usize,
    /// Lower bound of eta (> 0: the dual is undefined at 0).
    pub eta_min: f64,
    /// Upper bound of eta.
    pub eta_max: f64,
    /// Upper bound of every lambda (an infeasible threshold drives lambda here).
    pub lambda_max: f64,
}

impl Default for DualSettings {
    fn default() -> Self {
        Self {
            tol: 1e-6,
            max_iters: 50,
            eta_min: 1e-6,
            eta_max: 1e6,
            lambda_max: 1e6,
        }
    }
}

impl DualSettings {
    /// Checks that the box is non-empty and the tolerance usable.
    pub fn validate(&self) -> Result<()> {
        if !(self.tol.is_finite() && self.tol >= 0.0) {
            return Err(Error::Config(format!(
                "dual tol must be finite and >= 0, got {}",
                self.tol
            )));
        }
        if !(self.eta_min.is_finite()
            && self.eta_max.is_finite()
            && self.eta_min > 0.0
            && self.eta_min <= self.eta_max)
        {
            return Err(Error::Config(format!(
                "dual needs 0 < eta_min <= eta_max < inf, got [{}, {}]",
                self.eta_min, self.eta_max
            )));
        }
        if !(self.lambda_max.is_finite() && self.lambda_max >= 0.0) {
            return Err(Error::Config(format!(
                "dual lambda_max must be finite and >= 0, got {}",
                self.lambda_max
            )));
        }
        Ok(())
    }
}

/// What [`solve`] found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DualSolution {
    /// Temperature.
    pub eta: f64,
    /// One multiplier per constraint.
    pub lambdas: Vec<f64>,
    /// Dual value g at `(eta, lambdas)`.
    pub value: f64,
    /// Newton steps taken.
    pub iterations: usize,
    /// Whether the projected-gradient test passed (else `max_iters` or a stalled line search).
    pub converged: bool,
    /// Projected-gradient inf-norm at the returned point.
    pub grad_norm: f64,
}

/// The dual value g at `(eta, lambdas)`; `lambdas` may be any finite values.
pub fn dual_value(p: &DualProblem, eta: f64, lambdas: &[f64]) -> Result<f64> {
    p.validate()?;
    p.check_point(eta, lambdas)?;
    let v = evaluate(p, eta, lambdas, false).value;
    finite_or_err(v)
}

/// Value, gradient (1 + C: eta first) and Hessian ((1 + C)^2, row-major by variable) of g.
pub fn dual_grad_hess(
    p: &DualProblem,
    eta: f64,
    lambdas: &[f64],
) -> Result<(f64, Vec<f64>, Vec<Vec<f64>>)> {
    p.validate()?;
    p.check_point(eta, lambdas)?;
    let e = evaluate(p, eta, lambdas, true);
    finite_or_err(e.value)?;
    if e.grad
        .iter()
        .chain(e.hess.iter().flatten())
        .any(|v| !v.is_finite())
    {
        return Err(Error::Input(
            "dual derivatives overflow at this point".into(),
        ));
    }
    Ok((e.value, e.grad, e.hess))
}

/// The E-step target weights `softmax_k((q - sum_i lambda_i c_i) / eta)` per state into `out`
/// (`states * samples` long); each state's weights sum to 1.
pub fn weights(p: &DualProblem, eta: f64, lambdas: &[f64], out: &mut [f32]) -> Result<()> {
    p.validate()?;
    p.check_point(eta, lambdas)?;
    if out.len() != p.q.len() {
        return Err(Error::Input(format!(
            "weights output has {} slots, expected {}",
            out.len(),
            p.q.len()
        )));
    }
    let k = p.samples;
    let mut z = vec![0.0; k];
    let mut w = vec![0.0; k];
    for b in 0..p.states {
        fill_z(p, lambdas, b, &mut z);
        let (_, s) = shifted_exp(&z, eta, &mut w);
        // s >= 1 because the max term is exp(0), so the division is safe.
        for (o, &wk) in out[b * k..(b + 1) * k].iter_mut().zip(&w) {
            *o = (wk / s) as f32;
        }
    }
    Ok(())
}

/// Minimises g over `[eta_min, eta_max] x [0, lambda_max]^C` by projected Newton
/// ([`newton::minimize`]).
///
/// `warm` (clamped into the box) is the previous step's solution; without it the start is
/// `eta = 1, lambda = 0`.
pub fn solve(
    p: &DualProblem,
    warm: Option<(f64, &[f64])>,
    s: &DualSettings,
) -> Result<DualSolution> {
    p.validate()?;
    s.validate()?;
    let nc = p.constraints();
    let n = 1 + nc;
    let mut lo = vec![0.0; n];
    let mut hi = vec![s.lambda_max; n];
    lo[0] = s.eta_min;
    hi[0] = s.eta_max;
    let x = start_point(warm, nc)?;
    let stop = Stop {
        tol: s.tol,
        max_iters: s.max_iters,
    };
    let sol =
        newton::minimize(&Dual(p), x, &lo, &hi, &stop).map_err(|NonFiniteStart| overflow())?;
    Ok(DualSolution {
        eta: sol.x[0],
        lambdas: sol.x[1..].to_vec(),
        value: sol.value,
        iterations: sol.iterations,
        converged: sol.converged,
        grad_norm: sol.grad_norm,
    })
}

/// `(eta, lambda_1..lambda_C)` to start from: the warm start if given (checked, not yet
/// clamped), else `eta = 1, lambda = 0`.
fn start_point(warm: Option<(f64, &[f64])>, nc: usize) -> Result<Vec<f64>> {
    let mut x = vec![0.0; 1 + nc];
    match warm {
        Some((eta, lambdas)) => {
            if lambdas.len() != nc {
                return Err(Error::Input(format!(
                    "warm start has {} multipliers for {nc} constraints",
                    lambdas.len()
                )));
            }
            if !eta.is_finite() || lambdas.iter().any(|l| !l.is_finite()) {
                return Err(Error::Input("warm start is not finite".into()));
            }
            x[0] = eta;
            x[1..].copy_from_slice(lambdas);
        }
        None => x[0] = 1.0,
    }
    Ok(x)
}

/// g as a function of `x = (eta, lambda_1..lambda_C)`, for the box solver. The problem must
/// already be validated.
struct Dual<'p, 'a>(&'p DualProblem<'a>);

impl Objective for Dual<'_, '_> {
    fn value(&self, x: &[f64]) -> f64 {
        evaluate(self.0, x[0], &x[1..], false).value
    }

    fn eval(&self, x: &[f64]) -> Eval {
        evaluate(self.0, x[0], &x[1..], true)
    }
}

fn overflow() -> Error {
    Error::Input("dual value overflows at this point".into())
}

fn finite_or_err(v: f64) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(overflow())
    }
}

/// `z_k = q_bk - sum_i lambda_i c_ibk` for state `b`.
fn fill_z(p: &DualProblem, lambdas: &[f64], b: usize, z: &mut [f64]) {
    let r = b * p.samples..(b + 1) * p.samples;
    for (zk, &qk) in z.iter_mut().zip(&p.q[r.clone()]) {
        *zk = f64::from(qk);
    }
    for (ci, &li) in p.c.iter().zip(lambdas) {
        if li != 0.0 {
            for (zk, &cik) in z.iter_mut().zip(&ci[r.clone()]) {
                *zk -= li * f64::from(cik);
            }
        }
    }
}

/// Writes `exp((z_k - max z) / eta)` into `e`; returns `(max z, sum)`. The sum is >= 1.
fn shifted_exp(z: &[f64], eta: f64, e: &mut [f64]) -> (f64, f64) {
    let mz = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mut s = 0.0;
    for (ek, &zk) in e.iter_mut().zip(z) {
        *ek = ((zk - mz) / eta).exp();
        s += *ek;
    }
    (mz, s)
}

/// Scales `w` (shifted exponentials summing to `s`) into the softmax weights of one state;
/// returns `(E_w[z], E_w[max z - z])`.
fn normalize(w: &mut [f64], z: &[f64], mz: f64, s: f64) -> (f64, f64) {
    let inv_s = 1.0 / s;
    let mut ez = 0.0;
    let mut gap = 0.0;
    for (wk, &zk) in w.iter_mut().zip(z) {
        *wk *= inv_s;
        ez += *wk * zk;
        gap += *wk * (mz - zk);
    }
    (ez, gap)
}

/// The per-state sums behind g's gradient and Hessian.
struct Moments {
    /// Sum over states of the weights' entropy.
    sum_ent: f64,
    /// Sum over states of `E_w[c_i]`.
    sum_ec: Vec<f64>,
    /// Accumulated per-state weighted (co)variances of (z, c_1..c_C); scaled by eta at the end.
    cov: Vec<Vec<f64>>,
    /// Scratch of one state: `E_w[c_i]` and `c_i - E_w[c_i]`.
    ec: Vec<f64>,
    dc: Vec<f64>,
}

impl Moments {
    /// Zero sums for `nc` constraints.
    fn new(nc: usize) -> Self {
        let n = 1 + nc;
        Self {
            sum_ent: 0.0,
            sum_ec: vec![0.0; nc],
            cov: vec![vec![0.0; n]; n],
            ec: vec![0.0; nc],
            dc: vec![0.0; nc],
        }
    }

    /// Adds state `b`'s `E_w[c_i]` and centred second moments, given its softmax weights `w`
    /// and `ez = E_w[z]`.
    fn add_state(&mut self, p: &DualProblem, b: usize, w: &[f64], z: &[f64], ez: f64) {
        let k = p.samples;
        let nc = p.constraints();
        let (ec, dc, cov) = (&mut self.ec, &mut self.dc, &mut self.cov);
        let base = b * k;
        for (i, ci) in p.c.iter().enumerate() {
            ec[i] = w
                .iter()
                .zip(&ci[base..base + k])
                .map(|(&wk, &v)| wk * f64::from(v))
                .sum();
            self.sum_ec[i] += ec[i];
        }
        // Centred second moments: two passes keep the variances accurate when the means are
        // large compared with the spread.
        for kk in 0..k {
            let wk = w[kk];
            if wk == 0.0 {
                continue;
            }
            let dz = z[kk] - ez;
            cov[0][0] += wk * dz * dz;
            for i in 0..nc {
                dc[i] = f64::from(p.c[i][base + kk]) - ec[i];
                cov[0][1 + i] += wk * dz * dc[i];
                for j in 0..=i {
                    cov[1 + i][1 + j] += wk * dc[i] * dc[j];
                }
            }
        }
    }

    /// g's gradient and Hessian from the sums over all states (`inv_b = 1 / B`).
    fn grad_hess(
        &self,
        p: &DualProblem,
        eta: f64,
        inv_b: f64,
        ln_k: f64,
    ) -> (Vec<f64>, Vec<Vec<f64>>) {
        let nc = p.constraints();
        let n = 1 + nc;
        let cov = &self.cov;
        let mut grad = vec![0.0; n];
        grad[0] = p.eps + self.sum_ent * inv_b - ln_k;
        for i in 0..nc {
            grad[1 + i] = p.thresholds[i] - self.sum_ec[i] * inv_b;
        }
        // u = z / eta: Var(u)/eta = Var(z)/eta^3, Cov(c, u)/eta = Cov(c, z)/eta^2.
        let mut hess = vec![vec![0.0; n]; n];
        hess[0][0] = cov[0][0] * inv_b / (eta * eta * eta);
        for i in 0..nc {
            let v = cov[0][1 + i] * inv_b / (eta * eta);
            hess[0][1 + i] = v;
            hess[1 + i][0] = v;
            for j in 0..=i {
                let v = cov[1 + i][1 + j] * inv_b / eta;
                hess[1 + i][1 + j] = v;
                hess[1 + j][1 + i] = v;
            }
        }
        (grad, hess)
    }
}

/// g and, if `derivs`, its gradient and Hessian. Inputs must already be validated.
fn evaluate(p: &DualProblem, eta: f64, lambdas: &[f64], derivs: bool) -> Eval {
    let k = p.samples;
    let ln_k = (k as f64).ln();
    let mut z = vec![0.0; k];
    let mut w = vec![0.0; k];
    let mut sum_val = 0.0;
    let mut moments = Moments::new(p.constraints());
    for b in 0..p.states {
        fill_z(p, lambdas, b, &mut z);
        let (mz, s) = shifted_exp(&z, eta, &mut w);
        let ln_s = s.ln();
        // eta * LSE(z/eta) = max z + eta * ln(sum): no huge LSE is formed for tiny eta.
        sum_val += mz + eta * (ln_s - ln_k);
        if !derivs {
            continue;
        }
        let (ez, gap) = normalize(&mut w, &z, mz, s);
        // LSE(u) - E_w[u] is the entropy of w; written this way it never subtracts two
        // huge numbers.
        moments.sum_ent += ln_s + gap / eta;
        moments.add_state(p, b, &w, &z, ez);
    }
    let inv_b = 1.0 / p.states as f64;
    let lin: f64 = lambdas.iter().zip(&p.thresholds).map(|(l, h)| l * h).sum();
    let value = eta * p.eps + lin + sum_val * inv_b;
    if !derivs {
        return Eval {
            value,
            grad: Vec::new(),
            hess: Vec::new(),
        };
    }
    let (grad, hess) = moments.grad_hess(p, eta, inv_b, ln_k);
    Eval { value, grad, hess }
}

#[cfg(test)]
mod tests;
