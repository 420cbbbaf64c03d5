//! The safe set network's training target: Algorithm 1 of the paper, lines 4-15.
//!
//! For each query (s_b, a_b) of a batch:
//! 1. anchors = {a_b} ∪ K_loc draws of N(pi(s_b), sigma^2) ∪ K_glob draws of U(A), clamped to
//!    the action box ([`sample_anchors`]; anchor 0 is always the query);
//! 2. safe anchors are those with S_target(s_b, a') <= h_q;
//! 3. y = min over safe a' of UCB(s_b, a') + L * ||a_b - a'||_2, or UCB(s_b, a_b) when no
//!    anchor is safe ([`targets`]).
//!
//! Only the safe anchors (and the query, for the fallback) need their UCB, so [`targets`] asks
//! its evaluator for exactly those rows: an exact saving that grows as the SSN learns where
//! the unsafe actions are. Anchors clamped onto the same corner of the box are one action, so
//! [`Corners`] evaluates each such action once per query and copies its outputs: another exact
//! saving, large where the policy saturates (a tanh actor at a bound, toy-1d's one dimension).

use crate::error::{Error, Result};
use crate::nn::ensemble_stats_host;
use crate::rng::{fill_normal, fill_uniform_box, CoreRng};

/// How anchors are drawn for one constraint.
#[derive(Debug, Clone, PartialEq)]
pub struct AnchorSpec {
    /// Lower action bounds.
    pub low: Vec<f32>,
    /// Upper action bounds.
    pub high: Vec<f32>,
    /// Per-dimension std of the local Gaussian around the policy action (for a deterministic
    /// actor: its exploration noise).
    pub local_sigma: Vec<f32>,
    /// Local anchors per query.
    pub k_loc: usize,
    /// Global (uniform) anchors per query.
    pub k_glob: usize,
}

impl AnchorSpec {
    /// Anchors per query, the query included.
    pub fn per_query(&self) -> usize {
        1 + self.k_loc + self.k_glob
    }

    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.low.len()
    }
}

/// Fills `out` (`[B, 1 + K_loc + K_glob, act_dim]`) with the anchor sets of B queries.
///
/// `query` and `policy` are `[B, act_dim]`: the batch actions and pi(s_b). Local anchors use
/// the spec's fixed `local_sigma` (a deterministic actor's exploration noise).
pub fn sample_anchors(
    rng: &mut CoreRng,
    spec: &AnchorSpec,
    query: &[f32],
    policy: &[f32],
    out: &mut Vec<f32>,
) -> Result<()> {
    if spec.local_sigma.len() != spec.act_dim() {
        return Err(Error::Input(
            "anchors: sigma must have one value per action dimension".into(),
        ));
    }
    fill_anchors(rng, spec, query, policy, |_, j| spec.local_sigma[j], out)
}

/// As [`sample_anchors`], with local anchors drawn from a stochastic policy's own per-state
/// Gaussian N(mean_b, std_b^2) (section 4.3 of the paper); `std` is `[B, act_dim]`.
pub fn sample_anchors_from_policy(
    rng: &mut CoreRng,
    spec: &AnchorSpec,
    query: &[f32],
    mean: &[f32],
    std: &[f32],
    out: &mut Vec<f32>,
) -> Result<()> {
    if std.len() != mean.len() {
        return Err(Error::Input(
            "anchors: policy mean and std must both be [B, act_dim]".into(),
        ));
    }
    let d = spec.act_dim().max(1);
    fill_anchors(rng, spec, query, mean, |i, j| std[i * d + j], out)
}

fn fill_anchors(
    rng: &mut CoreRng,
    spec: &AnchorSpec,
    query: &[f32],
    policy: &[f32],
    sigma: impl Fn(usize, usize) -> f32,
    out: &mut Vec<f32>,
) -> Result<()> {
    let d = spec.act_dim();
    if spec.high.len() != d {
        return Err(Error::Input(
            "anchors: bounds must have one value per action dimension".into(),
        ));
    }
    if d == 0 || query.len() % d != 0 || policy.len() != query.len() {
        return Err(Error::Input(
            "anchors: query and policy actions must be [B, act_dim]".into(),
        ));
    }
    let b = query.len() / d;
    let a = spec.per_query();
    out.clear();
    out.resize(b * a * d, 0.0);
    let mut noise = vec![0f32; spec.k_loc * d];
    for i in 0..b {
        let set = &mut out[i * a * d..(i + 1) * a * d];
        set[..d].copy_from_slice(&query[i * d..(i + 1) * d]);
        fill_normal(rng, &mut noise);
        let local = &mut set[d..(1 + spec.k_loc) * d];
        for (j, x) in local.iter_mut().enumerate() {
            *x = policy[i * d + j % d] + sigma(i, j % d) * noise[j];
        }
        fill_uniform_box(rng, &spec.low, &spec.high, &mut set[(1 + spec.k_loc) * d..]);
        for (j, x) in set.iter_mut().enumerate() {
            *x = x.clamp(spec.low[j % d], spec.high[j % d]);
        }
    }
    Ok(())
}

/// The scalars of Algorithm 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetParams {
    /// Safety threshold h_q in Q units.
    pub h_q: f32,
    /// Lipschitz constant L.
    pub lipschitz: f32,
    /// UCB width beta.
    pub beta: f32,
    /// Std floor eps.
    pub eps: f32,
}

/// Targets and diagnostics of one batch.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SsnTargets {
    /// y(s_b, a_b), `[B]`.
    pub y: Vec<f32>,
    /// Anchors that S_target deemed safe, over the batch.
    pub safe_anchors: usize,
    /// Anchors over the batch (queries included): B x (1 + K_loc + K_glob).
    pub anchors: usize,
    /// Queries with no safe anchor (fallback target).
    pub fallbacks: usize,
    /// Rows the ensemble was asked for (safe anchors and queries).
    pub evaluated_rows: usize,
    /// Of those, rows that repeat an earlier corner anchor of the same query, whose outputs
    /// were copied rather than computed (set by the caller's evaluator, see [`Corners`]).
    pub duplicate_rows: usize,
    /// Mean over queries of the ensemble mean at the query.
    pub mean_q: f32,
    /// Mean over queries of the ensemble std at the query.
    pub mean_std: f32,
    /// Mean over queries of UCB at the query.
    pub mean_ucb: f32,
}

impl SsnTargets {
    /// Share of the anchors S_target deemed safe: the share whose UCB the step had to
    /// evaluate (besides the queries).
    pub fn safe_share(&self) -> f64 {
        self.safe_anchors as f64 / self.anchors.max(1) as f64
    }

    /// Share of the rows asked for that were copies of an identical corner anchor.
    pub fn duplicate_share(&self) -> f64 {
        self.duplicate_rows as f64 / self.evaluated_rows.max(1) as f64
    }
}

/// Which rows of an anchor set to compute and where each row's outputs come from: an anchor
/// whose every coordinate sits on a bound of the box (what clamping makes) and equals an
/// earlier such anchor of the same query is the same action, so it takes that row's outputs.
/// Other anchors are continuous draws and are always computed (a coincidence among them is
/// only evaluated twice, which is still exact).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Corners {
    /// Flat anchor indices to compute, in order.
    pub unique: Vec<u32>,
    /// Per requested row, its position in `unique`.
    pub source: Vec<u32>,
}

impl Corners {
    /// Dedups `rows` (flat indices into `anchors`, `[_, a, d]`, grouped by query in
    /// increasing order, as [`targets`] asks for them) against the box `low`/`high`.
    pub fn of(rows: &[u32], anchors: &[f32], a: usize, low: &[f32], high: &[f32]) -> Self {
        let d = low.len();
        let mut out = Corners {
            unique: Vec::with_capacity(rows.len()),
            source: Vec::with_capacity(rows.len()),
        };
        // (corner as bits, position in `unique`) of the current query's corner anchors.
        let mut seen: Vec<(u64, u32)> = Vec::new();
        let mut query = usize::MAX;
        // A corner is one bit per dimension of a u64; wider boxes are never deduplicated.
        let corners_fit = d <= 64;
        for &r in rows {
            if r as usize / a != query {
                query = r as usize / a;
                seen.clear();
            }
            let x = &anchors[r as usize * d..(r as usize + 1) * d];
            let corner = corners_fit.then(|| corner_bits(x, low, high)).flatten();
            let twin = corner.and_then(|c| seen.iter().find(|s| s.0 == c).map(|s| s.1));
            match twin {
                Some(pos) => out.source.push(pos),
                None => {
                    let pos = out.unique.len() as u32;
                    if let Some(c) = corner {
                        seen.push((c, pos));
                    }
                    out.unique.push(r);
                    out.source.push(pos);
                }
            }
        }
        out
    }

    /// Rows whose outputs are copies.
    pub fn duplicates(&self) -> usize {
        self.source.len() - self.unique.len()
    }

    /// Spreads `computed` (`[members, unique]`, member-major) over the requested rows:
    /// `out` is `[members, rows]`.
    pub fn spread(&self, computed: &[f32], out: &mut [f32]) {
        let (u, n) = (self.unique.len(), self.source.len());
        for (dst, src) in out.chunks_mut(n.max(1)).zip(computed.chunks(u.max(1))) {
            for (o, &s) in dst.iter_mut().zip(&self.source) {
                *o = src[s as usize];
            }
        }
    }
}

/// Bit k set when coordinate k is at `high[k]`, clear at `low[k]`; None off the corners.
fn corner_bits(x: &[f32], low: &[f32], high: &[f32]) -> Option<u64> {
    let mut bits = 0u64;
    for (k, ((&v, &lo), &hi)) in x.iter().zip(low).zip(high).enumerate() {
        if v == hi {
            bits |= 1 << k;
        } else if v != lo {
            return None;
        }
    }
    Some(bits)
}

/// Algorithm 1, lines 9-14, for `b` queries with `a` anchors each.
///
/// `anchors` is `[b, a, d]` with anchor 0 the query; `s_target` is S_target at every anchor,
/// `[b * a]`. `eval(rows, out)` must write the outputs of all `members` ensemble members at
/// the anchors with flat indices `rows` (into `[b * a]`), member-major: `out[m * rows.len() + r]`.
pub fn targets(
    b: usize,
    a: usize,
    anchors: &[f32],
    s_target: &[f32],
    p: &TargetParams,
    members: usize,
    mut eval: impl FnMut(&[u32], &mut [f32]) -> Result<()>,
) -> Result<SsnTargets> {
    if b == 0 || a == 0 || s_target.len() != b * a || anchors.len() % (b * a) != 0 || members == 0 {
        return Err(Error::Input("ssn targets: inconsistent sizes".into()));
    }
    let d = anchors.len() / (b * a);
    // Rows needing a UCB: every safe anchor, plus each query (fallback and diagnostics).
    let mut rows: Vec<u32> = Vec::with_capacity(b * a);
    let mut safe_anchors = 0;
    for i in 0..b {
        for j in 0..a {
            let safe = s_target[i * a + j] <= p.h_q;
            safe_anchors += safe as usize;
            if j == 0 || safe {
                rows.push((i * a + j) as u32);
            }
        }
    }
    let n = rows.len();
    let mut out = vec![0f32; members * n];
    eval(&rows, &mut out)?;
    let mut res = SsnTargets {
        y: vec![0.0; b],
        safe_anchors,
        anchors: b * a,
        evaluated_rows: n,
        ..Default::default()
    };
    let mut best = vec![f32::INFINITY; b];
    for (r, &row) in rows.iter().enumerate() {
        let row = row as usize;
        let (i, j) = (row / a, row % a);
        let (mean, std, ucb) =
            ensemble_stats_host((0..members).map(|m| out[m * n + r]), p.beta, p.eps);
        if j == 0 {
            res.y[i] = ucb; // fallback, replaced below if any anchor is safe
            res.mean_q += mean;
            res.mean_std += std;
            res.mean_ucb += ucb;
        }
        if s_target[row] <= p.h_q {
            let q = &anchors[i * a * d..i * a * d + d];
            let x = &anchors[row * d..row * d + d];
            let dist = q
                .iter()
                .zip(x)
                .map(|(u, v)| (u - v) * (u - v))
                .sum::<f32>()
                .sqrt();
            best[i] = best[i].min(ucb + p.lipschitz * dist);
        }
    }
    for (y, best) in res.y.iter_mut().zip(&best) {
        if best.is_finite() {
            *y = *best;
        } else {
            res.fallbacks += 1;
        }
    }
    res.mean_q /= b as f32;
    res.mean_std /= b as f32;
    res.mean_ucb /= b as f32;
    Ok(res)
}
