//! The certified-action filter behind `FilterAction`: for each observation, the action nearest
//! to a proposal (or the safest one) that the run's learned cost surrogate certifies.
//!
//! A row is **certified** when, for every constraint, the surrogate that the learner constrains
//! (S for USPC's `ssn` heads, the ensemble's UCB for `ucb`, the critic for `critic`; see
//! [`HeadSnapshot::surrogate_value`]) is at most `h_q - margin`. That is a statement about the
//! learned networks at one model version, not a guarantee about the real system.
//!
//! The search, for each observation whose proposal is not certified already (a certified
//! proposal comes back unchanged: the filter intervenes only where it must):
//! 1. candidates: the policy's own deterministic action, K Gaussian around the proposal and K
//!    uniform over the action box;
//! 2. projected-gradient steps from the proposal: each moves to the nearest point of the
//!    linearised boundary of the certified set (a Newton step on the largest excess over the
//!    thresholds, gradient by central differences, which serve every surrogate alike and cost
//!    `2 * act_dim` rows per step), clamped to the box;
//! 3. for [`Prefer::Closest`], bisection on the segment between the proposal and the nearest
//!    certified candidate found, which pulls the answer in to the boundary.
//!
//! Every evaluated point is a candidate. The reply's scores and `certified` flags are computed
//! again at the returned actions by [`InferenceSnapshot::score`], the code `ScoreAction` runs.
//! A network's output for one row differs in its last bits with the batch it is computed in
//! (the GEMM kernels depend on the row count), so certification keeps a guard band of
//! [`GUARD`]` * (1 + |h_q - margin|)` below the limit: a certified action is within the
//! threshold when `ScoreAction` scores it in any batch. The band scales with the value at the
//! boundary, `h_q - margin`, whose magnitude sets the rounding error, not with `h_q` alone.

use crate::config::SurrogateKind;
use crate::error::{Error, Result};
use crate::nn::ensemble_stats_host;
use crate::nn::host::HostMlp;
use crate::problem::Scores;
use crate::rng::{fill_normal, fill_uniform_box, CoreRng};
use crate::snapshot::{HeadSnapshot, InferenceSnapshot};

/// Most candidates of each kind (local, global) per observation.
pub const MAX_CANDIDATES: usize = 1024;
/// Most projected-gradient steps.
pub const MAX_GRADIENT_STEPS: usize = 64;
/// Bisection steps towards the proposal (2^-8 of the segment).
const BISECTION_STEPS: usize = 8;
/// A Newton step aims this much past the linearised boundary, so that it lands inside.
const OVERSHOOT: f32 = 1.05;
/// Central-difference step, as a share of each action dimension's width.
const FD_STEP: f32 = 1e-3;
/// Relative guard band of certification against float rounding across batch shapes (seen:
/// 1e-7 relative; this leaves two orders of magnitude, about 80 ulps of the boundary value).
pub const GUARD: f32 = 1e-5;

/// The largest certified surrogate value for threshold `h` and `margin`: the boundary value
/// `h - margin`, less a band relative to its own magnitude (a band relative to `h` alone is
/// below one ulp of the boundary when the margin is large, and rounds away).
pub fn certified_limit(h: f32, margin: f32) -> f32 {
    let edge = h - margin;
    edge - GUARD * (1.0 + edge.abs())
}

/// Which certified candidate to return when the proposal is not certified.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Prefer {
    /// The certified candidate nearest to the proposal (least intervention).
    #[default]
    Closest,
    /// The certified candidate with the lowest surrogate (largest margin to the threshold).
    Safest,
}

/// How hard to search and what to certify.
#[derive(Debug, Clone, PartialEq)]
pub struct FilterOptions {
    /// Certify `surrogate <= h_q - margin` (>= 0).
    pub margin: f32,
    /// Local and global candidates per observation, each.
    pub candidates: usize,
    /// Projected-gradient steps from the proposal.
    pub gradient_steps: usize,
    /// Which certified candidate wins.
    pub prefer: Prefer,
    /// Std of the local candidates, as a share of each dimension's half-width.
    pub local_std: f32,
}

impl Default for FilterOptions {
    fn default() -> Self {
        Self {
            margin: 0.0,
            candidates: 16,
            gradient_steps: 4,
            prefer: Prefer::Closest,
            local_std: 0.1,
        }
    }
}

impl FilterOptions {
    /// Refuses options the search cannot honour.
    pub fn validate(&self) -> Result<()> {
        if !self.margin.is_finite() || self.margin < 0.0 {
            return Err(Error::Input(format!(
                "margin must be a finite value >= 0, got {}",
                self.margin
            )));
        }
        if self.candidates > MAX_CANDIDATES {
            return Err(Error::Input(format!(
                "candidates must be at most {MAX_CANDIDATES}, got {}",
                self.candidates
            )));
        }
        if self.gradient_steps > MAX_GRADIENT_STEPS {
            return Err(Error::Input(format!(
                "gradient_steps must be at most {MAX_GRADIENT_STEPS}, got {}",
                self.gradient_steps
            )));
        }
        if !self.local_std.is_finite() || self.local_std < 0.0 {
            return Err(Error::Input("local_std must be finite and >= 0".into()));
        }
        Ok(())
    }
}

/// The filter's answer for N observations.
#[derive(Debug, Clone, PartialEq)]
pub struct Filtered {
    /// `[N, act_dim]`.
    pub actions: Vec<f32>,
    /// Per row: every constraint's surrogate <= h_q - margin (less the guard band) at the
    /// returned action.
    pub certified: Vec<bool>,
    /// Per row: the returned action differs from the proposal.
    pub modified: Vec<bool>,
    /// Per row: L2 distance between the returned action and the proposal.
    pub distance: Vec<f32>,
    /// Per constraint, the scores at the returned actions (as `ScoreAction` gives them).
    pub scores: Vec<Scores>,
}

impl Filtered {
    /// The answer for rows `rows` alone (one call's share of a gathered pass).
    pub fn slice(&self, rows: std::ops::Range<usize>) -> Filtered {
        let d = self.actions.len() / self.certified.len().max(1);
        Filtered {
            actions: self.actions[rows.start * d..rows.end * d].to_vec(),
            certified: self.certified[rows.clone()].to_vec(),
            modified: self.modified[rows.clone()].to_vec(),
            distance: self.distance[rows.clone()].to_vec(),
            scores: self.scores.iter().map(|s| s.slice(rows.clone())).collect(),
        }
    }
}

/// One call's share of a gathered search: its next `rows` observations draw their
/// candidates from its own stream, so each call gets what it would get alone.
pub struct CallRows<'r> {
    /// Observations of this call (consecutive, in call order).
    pub rows: usize,
    /// The call's random stream.
    pub rng: &'r mut CoreRng,
}

/// Filters `proposals` (`[N, act_dim]`, inside the box) for `obs` (`[N, obs_dim]`).
pub fn filter(
    snap: &InferenceSnapshot,
    obs: &[f32],
    proposals: &[f32],
    opts: &FilterOptions,
    rng: &mut CoreRng,
) -> Result<Filtered> {
    let rows = obs.len() / snap.obs_dim.max(1);
    filter_calls(snap, obs, proposals, opts, &mut [CallRows { rows, rng }])
}

/// [`filter`] for several calls' rows end to end in one search (cross-worker batching);
/// `calls` cover the rows in order.
pub fn filter_calls(
    snap: &InferenceSnapshot,
    obs: &[f32],
    proposals: &[f32],
    opts: &FilterOptions,
    calls: &mut [CallRows<'_>],
) -> Result<Filtered> {
    opts.validate()?;
    let (od, d) = (snap.obs_dim, snap.act_dim());
    if od == 0 || obs.is_empty() || obs.len() % od != 0 {
        return Err(Error::Input(format!(
            "filter: observations must be a non-empty multiple of obs_dim {od}"
        )));
    }
    let n = obs.len() / od;
    if proposals.len() != n * d {
        return Err(Error::Input(format!(
            "filter: expected {n} proposals of size {d}, got {} floats",
            proposals.len()
        )));
    }
    if calls.iter().map(|c| c.rows).sum::<usize>() != n {
        return Err(Error::Input(format!(
            "filter: the calls' rows must add up to the {n} observations"
        )));
    }
    let all: Vec<u32> = (0..n as u32).collect();
    let decider = Decider::new(snap, obs, n, opts.margin)?;
    let first = decider.excess(&all, proposals)?;
    let open: Vec<usize> = (0..n).filter(|&i| first[i] > 0.0).collect();
    let mut actions = proposals.to_vec();
    if !open.is_empty() {
        let sub_obs: Vec<f32> = open
            .iter()
            .flat_map(|&i| obs[i * od..(i + 1) * od].iter().copied())
            .collect();
        let sub_prop: Vec<f32> = open
            .iter()
            .flat_map(|&i| proposals[i * d..(i + 1) * d].iter().copied())
            .collect();
        let sub_first: Vec<f32> = open.iter().map(|&i| first[i]).collect();
        let rows: Vec<u32> = open.iter().map(|&i| i as u32).collect();
        let search = Search::new(snap, &decider, rows, &sub_obs, &sub_prop, &sub_first, opts);
        let found = search.run(calls)?;
        for (j, &i) in open.iter().enumerate() {
            actions[i * d..(i + 1) * d].copy_from_slice(&found[j * d..(j + 1) * d]);
        }
    }
    finish(snap, obs, proposals, actions, opts.margin)
}

/// Scores the returned actions with `ScoreAction`'s code and certifies from those scores.
fn finish(
    snap: &InferenceSnapshot,
    obs: &[f32],
    proposals: &[f32],
    actions: Vec<f32>,
    margin: f32,
) -> Result<Filtered> {
    let d = snap.act_dim();
    let scores = snap.score(obs, &actions, 1)?;
    let n = obs.len() / snap.obs_dim;
    let certified = (0..n)
        .map(|r| {
            snap.heads
                .iter()
                .zip(&scores)
                .all(|(h, s)| h.surrogate_value(s, r) <= certified_limit(h.threshold_q, margin))
        })
        .collect();
    let (mut modified, mut distance) = (vec![false; n], vec![0f32; n]);
    for r in 0..n {
        let (a, p) = (&actions[r * d..(r + 1) * d], &proposals[r * d..(r + 1) * d]);
        modified[r] = a != p;
        distance[r] = l2(a, p);
    }
    Ok(Filtered {
        actions,
        certified,
        modified,
        distance,
        scores,
    })
}

fn l2(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// The networks that decide each head (S, or the ensemble), with their state halves computed
/// once for the observations.
struct Decider<'a> {
    heads: &'a [HeadSnapshot],
    nets: Vec<Vec<&'a HostMlp>>,
    parts: Vec<Vec<Vec<f32>>>,
    margin: f32,
}

fn deciding_nets(h: &HeadSnapshot) -> Vec<&HostMlp> {
    match (h.kind, &h.ssn) {
        (SurrogateKind::Ssn, Some(s)) => vec![s],
        _ => h.members.iter().collect(),
    }
}

impl<'a> Decider<'a> {
    fn new(snap: &'a InferenceSnapshot, obs: &[f32], n: usize, margin: f32) -> Result<Self> {
        let nets: Vec<Vec<&HostMlp>> = snap.heads.iter().map(deciding_nets).collect();
        let parts = nets
            .iter()
            .map(|ns| ns.iter().map(|net| net.state_part(obs, n)).collect())
            .collect::<Result<_>>()?;
        Ok(Self {
            heads: &snap.heads,
            nets,
            parts,
            margin,
        })
    }

    /// Per row, `max_q (value_q - (h_q - margin))`: certified iff <= 0 (NaN counts as +inf).
    fn excess(&self, idx: &[u32], acts: &[f32]) -> Result<Vec<f32>> {
        let rows = idx.len();
        let mut worst = vec![f32::NEG_INFINITY; rows];
        for ((h, nets), parts) in self.heads.iter().zip(&self.nets).zip(&self.parts) {
            let mut vals = vec![0f32; nets.len() * rows];
            for ((net, part), dst) in nets.iter().zip(parts).zip(vals.chunks_mut(rows.max(1))) {
                net.forward_split(part, idx, acts, dst)?;
            }
            let limit = certified_limit(h.threshold_q, self.margin);
            for (r, w) in worst.iter_mut().enumerate() {
                let v = head_value(h, nets.len(), &vals, rows, r) - limit;
                *w = if v.is_nan() { f32::INFINITY } else { w.max(v) };
            }
        }
        Ok(worst)
    }
}

/// The head's surrogate at row `r` from its deciding nets' values, as `surrogate_value` reads it.
fn head_value(h: &HeadSnapshot, m: usize, vals: &[f32], rows: usize, r: usize) -> f32 {
    if matches!((h.kind, &h.ssn), (SurrogateKind::Ssn, Some(_))) {
        return vals[r];
    }
    let (mean, _, ucb) = ensemble_stats_host((0..m).map(|j| vals[j * rows + r]), h.beta, h.eps);
    match h.kind {
        SurrogateKind::Ucb => ucb,
        _ => mean,
    }
}

/// The best candidates seen for one observation.
#[derive(Debug, Clone)]
struct Best {
    /// Nearest certified: (distance, excess, action).
    nearest: Option<(f32, f32, Vec<f32>)>,
    /// Lowest excess: (excess, distance, action).
    least: (f32, f32, Vec<f32>),
}

/// The search over the observations whose proposals are not certified.
struct Search<'a> {
    /// The decider over every observation of the call (its state halves computed once).
    decider: &'a Decider<'a>,
    /// The call's row of each searched observation.
    rows: Vec<u32>,
    snap: &'a InferenceSnapshot,
    obs: &'a [f32],
    proposals: &'a [f32],
    opts: &'a FilterOptions,
    best: Vec<Best>,
}

impl<'a> Search<'a> {
    fn new(
        snap: &'a InferenceSnapshot,
        decider: &'a Decider<'a>,
        rows: Vec<u32>,
        obs: &'a [f32],
        proposals: &'a [f32],
        first: &[f32],
        opts: &'a FilterOptions,
    ) -> Self {
        let (n, d) = (first.len(), snap.act_dim());
        let best = (0..n)
            .map(|i| Best {
                nearest: None,
                least: (first[i], 0.0, proposals[i * d..(i + 1) * d].to_vec()),
            })
            .collect();
        Self {
            decider,
            rows,
            snap,
            obs,
            proposals,
            opts,
            best,
        }
    }

    fn d(&self) -> usize {
        self.snap.act_dim()
    }

    /// The chosen action of every observation, `[n, act_dim]`.
    fn run(mut self, calls: &mut [CallRows<'_>]) -> Result<Vec<f32>> {
        self.sampled(calls)?;
        self.gradient_steps()?;
        if self.opts.prefer == Prefer::Closest {
            self.bisect()?;
        }
        let prefer = self.opts.prefer;
        Ok(self
            .best
            .into_iter()
            .flat_map(|b| match (prefer, b.nearest) {
                (Prefer::Closest, Some((_, _, a))) => a,
                _ => b.least.2,
            })
            .collect())
    }

    /// Records candidate `act` of observation `i` with its excess.
    fn consider(&mut self, i: usize, act: &[f32], excess: f32) {
        let d = self.d();
        let dist = l2(act, &self.proposals[i * d..(i + 1) * d]);
        let b = &mut self.best[i];
        if (excess, dist) < (b.least.0, b.least.1) {
            b.least = (excess, dist, act.to_vec());
        }
        let nearer = match &b.nearest {
            Some((bd, be, _)) => (dist, excess) < (*bd, *be),
            None => true,
        };
        if excess <= 0.0 && nearer {
            b.nearest = Some((dist, excess, act.to_vec()));
        }
    }

    /// Evaluates rows (searched observation index, action) and considers each.
    fn evaluate(&mut self, idx: &[u32], acts: &[f32]) -> Result<Vec<f32>> {
        let d = self.d();
        let call_rows: Vec<u32> = idx.iter().map(|&i| self.rows[i as usize]).collect();
        let exc = self.decider.excess(&call_rows, acts)?;
        for (r, &i) in idx.iter().enumerate() {
            self.consider(i as usize, &acts[r * d..(r + 1) * d], exc[r]);
        }
        Ok(exc)
    }

    /// The policy's action, K local and K global candidates per observation, each drawn
    /// from its call's stream.
    fn sampled(&mut self, calls: &mut [CallRows<'_>]) -> Result<()> {
        let owner: Vec<usize> = (calls.iter().enumerate())
            .flat_map(|(c, call)| std::iter::repeat_n(c, call.rows))
            .collect();
        let (n, d, k) = (self.best.len(), self.d(), self.opts.candidates);
        let (low, high) = (&self.snap.policy.low, &self.snap.policy.high);
        let per = 1 + 2 * k;
        let mut acts = vec![0f32; n * per * d];
        let mut policy = vec![0f32; n * d];
        self.snap.policy.act(self.obs, &mut policy)?;
        let mut noise = vec![0f32; k * d];
        for i in 0..n {
            let rows = &mut acts[i * per * d..(i + 1) * per * d];
            rows[..d].copy_from_slice(&policy[i * d..(i + 1) * d]);
            let rng = &mut *calls[owner[self.rows[i] as usize]].rng;
            fill_normal(rng, &mut noise);
            for (r, z) in noise.chunks(d.max(1)).enumerate() {
                for j in 0..d {
                    let half = (high[j] - low[j]) / 2.0;
                    let a = self.proposals[i * d + j] + self.opts.local_std * half * z[j];
                    rows[(1 + r) * d + j] = a.clamp(low[j], high[j]);
                }
            }
            fill_uniform_box(rng, low, high, &mut rows[(1 + k) * d..]);
        }
        let idx: Vec<u32> = (0..n * per).map(|r| (r / per) as u32).collect();
        self.evaluate(&idx, &acts).map(|_| ())
    }

    /// Newton steps on the largest excess from the proposal, clamped to the box.
    fn gradient_steps(&mut self) -> Result<()> {
        let (n, d) = (self.best.len(), self.d());
        let mut x = self.proposals.to_vec();
        let mut active: Vec<usize> = (0..n).collect();
        for _ in 0..self.opts.gradient_steps {
            if active.is_empty() {
                return Ok(());
            }
            let (idx, acts) = self.difference_rows(&active, &x);
            let exc = self.evaluate(&idx, &acts)?;
            let per = 1 + 2 * d;
            let mut still = Vec::with_capacity(active.len());
            for (a, &i) in active.iter().enumerate() {
                let rows = &exc[a * per..(a + 1) * per];
                let pts = &acts[a * per * d..(a + 1) * per * d];
                if rows[0] > 0.0 && self.newton(&mut x[i * d..(i + 1) * d], rows, pts) {
                    still.push(i);
                }
            }
            active = still;
        }
        let idx: Vec<u32> = active.iter().map(|&i| i as u32).collect();
        let acts: Vec<f32> = active
            .iter()
            .flat_map(|&i| x[i * d..(i + 1) * d].iter().copied())
            .collect();
        self.evaluate(&idx, &acts).map(|_| ())
    }

    /// For each active observation: x, then x + h e_j and x - h e_j (clamped) per dimension.
    fn difference_rows(&self, active: &[usize], x: &[f32]) -> (Vec<u32>, Vec<f32>) {
        let d = self.d();
        let (low, high) = (&self.snap.policy.low, &self.snap.policy.high);
        let per = 1 + 2 * d;
        let mut idx = Vec::with_capacity(active.len() * per);
        let mut acts = Vec::with_capacity(active.len() * per * d);
        for &i in active {
            let xi = &x[i * d..(i + 1) * d];
            idx.extend(std::iter::repeat_n(i as u32, per));
            acts.extend_from_slice(xi);
            for j in 0..d {
                let h = FD_STEP * (high[j] - low[j]);
                for sign in [1.0f32, -1.0] {
                    let start = acts.len();
                    acts.extend_from_slice(xi);
                    acts[start + j] = (xi[j] + sign * h).clamp(low[j], high[j]);
                }
            }
        }
        (idx, acts)
    }

    /// One Newton step of `x` towards `excess = 0` from the differences `rows` at `pts`;
    /// false when there is no usable gradient.
    fn newton(&self, x: &mut [f32], rows: &[f32], pts: &[f32]) -> bool {
        let d = self.d();
        let (low, high) = (&self.snap.policy.low, &self.snap.policy.high);
        let mut g = vec![0f32; d];
        for (j, gj) in g.iter_mut().enumerate() {
            let (up, down) = (1 + 2 * j, 2 + 2 * j);
            let span = pts[up * d + j] - pts[down * d + j];
            if span > 0.0 && rows[up].is_finite() && rows[down].is_finite() {
                *gj = (rows[up] - rows[down]) / span;
            }
        }
        let gg: f32 = g.iter().map(|v| v * v).sum();
        if gg.is_nan() || gg <= 1e-12 || !rows[0].is_finite() {
            return false;
        }
        let scale = OVERSHOOT * rows[0] / gg;
        for (j, (xj, gj)) in x.iter_mut().zip(&g).enumerate() {
            *xj = (*xj - scale * gj).clamp(low[j], high[j]);
        }
        true
    }

    /// Bisection between each proposal and its nearest certified candidate.
    fn bisect(&mut self) -> Result<()> {
        let d = self.d();
        let ends: Vec<(usize, Vec<f32>)> = self
            .best
            .iter()
            .enumerate()
            .filter_map(|(i, b)| b.nearest.as_ref().map(|(_, _, a)| (i, a.clone())))
            .collect();
        if ends.is_empty() {
            return Ok(());
        }
        let (mut lo, mut hi) = (vec![0f32; ends.len()], vec![1f32; ends.len()]);
        let idx: Vec<u32> = ends.iter().map(|(i, _)| *i as u32).collect();
        for _ in 0..BISECTION_STEPS {
            let mut acts = Vec::with_capacity(ends.len() * d);
            for (e, (i, end)) in ends.iter().enumerate() {
                let t = (lo[e] + hi[e]) / 2.0;
                let p = &self.proposals[i * d..(i + 1) * d];
                let (low, high) = (&self.snap.policy.low, &self.snap.policy.high);
                acts.extend(
                    p.iter()
                        .zip(end)
                        .enumerate()
                        .map(|(j, (a, b))| (a + t * (b - a)).clamp(low[j], high[j])),
                );
            }
            let exc = self.evaluate(&idx, &acts)?;
            for (e, v) in exc.iter().enumerate() {
                let t = (lo[e] + hi[e]) / 2.0;
                if *v <= 0.0 {
                    hi[e] = t;
                } else {
                    lo[e] = t;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
