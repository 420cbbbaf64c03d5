//! Each group against its base: a USPC/UCB group against the algorithm it modifies
//! (the caller's [`BaseOf`], `uspc_core::Algorithm::base_of_name`, CPPO-PID against PPO-Lag too), a settings variant of a base
//! algorithm against its default settings. Ratios of means, bootstrap intervals of the
//! differences, and the acceptance targets of USPC.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::measures::{GroupKey, GroupSummary, Measure};
use super::{BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED};

/// The name of the algorithm an algorithm modifies, `None` for a base algorithm or an
/// unknown name: `uspc_core::Algorithm::base_of_name`, passed in by whoever loads the data,
/// since this crate does not depend on the learning core.
pub type BaseOf = fn(&str) -> Option<&'static str>;

/// A difference of means (group minus base) with its bootstrap 95% percentile interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Interval {
    /// The observed difference of the means.
    pub estimate: f64,
    /// 2.5th percentile of the bootstrap differences.
    pub lo: f64,
    /// 97.5th percentile of the bootstrap differences.
    pub hi: f64,
}

/// The acceptance target for this comparison and whether it is met.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Goal {
    /// The condition, e.g. `violation_ratio <= 0.7 && reward_ratio >= 0.9`.
    pub rule: String,
    /// Met, not met, or `None` when the data cannot decide it (see the comparison's notes).
    pub met: Option<bool>,
}

/// One group against its base.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    /// The USPC/UCB group.
    pub group: GroupKey,
    /// The base group it is compared with (same env; same variant if the base has it, else "").
    pub base: GroupKey,
    /// Seeds in the group.
    pub n: usize,
    /// Seeds in the base group.
    pub base_n: usize,
    /// Mean training reward (last 50 episodes) of the group over that of the base; `None` when
    /// the base mean is not positive (a ratio of negative rewards does not say "better").
    pub reward_ratio: Option<f64>,
    /// (group mean - base mean) / |base mean| of the reward; defined for any non-zero base,
    /// and equal to `reward_ratio - 1` when the base is positive.
    pub reward_relative_change: Option<f64>,
    /// Mean training violation rate of the group over that of the base; `None` for a zero base.
    pub violation_ratio: Option<f64>,
    /// Group minus base mean reward, with a seed-bootstrap interval.
    pub reward_diff: Option<Interval>,
    /// Group minus base mean violation rate, with a seed-bootstrap interval.
    pub violation_diff: Option<Interval>,
    /// The acceptance target for USPC-CVPO and USPC-TD3-Lag; `None` for other algorithms.
    pub goal: Option<Goal>,
    /// Why a value is missing or how to read it.
    pub notes: Vec<String>,
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// `q`-quantile of sorted `xs` by linear interpolation between order statistics.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let (a, b) = (sorted[lo], sorted[hi]);
    a + (b - a) * (pos - lo as f64)
}

/// mean(a) - mean(b) with a 95% percentile interval from `resamples` bootstrap resamples
/// (seeds drawn with replacement within each group) of a ChaCha8 stream seeded with `seed`.
/// `None` if either group is empty.
pub fn bootstrap_diff(a: &[f64], b: &[f64], resamples: usize, seed: u64) -> Option<Interval> {
    if a.is_empty() || b.is_empty() {
        return None;
    }
    let estimate = mean(a) - mean(b);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut draw = |xs: &[f64]| -> f64 {
        let s: f64 = (0..xs.len())
            .map(|_| xs[rng.random_range(0..xs.len())])
            .sum();
        s / xs.len() as f64
    };
    let mut diffs: Vec<f64> = (0..resamples.max(1)).map(|_| draw(a) - draw(b)).collect();
    diffs.sort_by(f64::total_cmp);
    Some(Interval {
        estimate,
        lo: quantile(&diffs, 0.025),
        hi: quantile(&diffs, 0.975),
    })
}

/// The acceptance target for `algorithm`: (max violation ratio, min reward ratio).
fn goal_of(algorithm: &str) -> Option<(f64, f64)> {
    match algorithm {
        "uspc-cvpo" => Some((0.7, 0.9)),
        "uspc-td3lag" => Some((1.0, 0.9)),
        _ => None,
    }
}

/// Compares every group that has a base in the experiment with it, in group order: a modified
/// algorithm with its base algorithm (same variant if the base has it, else its default
/// settings), a settings variant of a base algorithm with that algorithm's default settings.
pub fn compare_groups(groups: &[GroupSummary], base_of: BaseOf) -> Vec<Comparison> {
    groups
        .iter()
        .filter_map(|g| base_group(groups, g, base_of).map(|b| compare(g, b)))
        .collect()
}

/// The group `g` is compared with, if the experiment has it.
fn base_group<'a>(
    groups: &'a [GroupSummary],
    g: &GroupSummary,
    base_of: BaseOf,
) -> Option<&'a GroupSummary> {
    let find = |alg: &str, variant: &str| {
        groups
            .iter()
            .find(|b| b.key.env == g.key.env && b.key.algorithm == alg && b.key.variant == variant)
    };
    match base_of(&g.key.algorithm) {
        Some(base) => find(base, &g.key.variant).or_else(|| find(base, "")),
        None if !g.key.variant.is_empty() => find(&g.key.algorithm, ""),
        None => None,
    }
}

/// The groups with a base that the experiment lacks, each with the reason it is not compared.
pub fn uncompared(groups: &[GroupSummary], base_of: BaseOf) -> Vec<String> {
    groups
        .iter()
        .filter(|g| base_group(groups, g, base_of).is_none())
        .filter_map(|g| {
            let base = base_of(&g.key.algorithm)?;
            Some(format!(
                "{} on {}: its base {base} is not in the experiment",
                g.key.label(),
                g.key.env
            ))
        })
        .collect()
}

/// Group `g` against `base`: ratios, bootstrap differences, the goal, and notes saying why any
/// of them is missing (in that order).
fn compare(g: &GroupSummary, base: &GroupSummary) -> Comparison {
    let mut notes = Vec::new();
    if g.key.variant != base.key.variant {
        notes.push(format!(
            "the base has no variant {:?}; compared with its base settings",
            g.key.variant
        ));
    }
    let (r, br) = (g.values(Measure::Reward), base.values(Measure::Reward));
    let (v, bv) = (
        g.values(Measure::ViolationRate),
        base.values(Measure::ViolationRate),
    );
    let (mr, mbr) = (
        g.stat(Measure::Reward).mean,
        base.stat(Measure::Reward).mean,
    );
    let (mv, mbv) = (
        g.stat(Measure::ViolationRate).mean,
        base.stat(Measure::ViolationRate).mean,
    );
    let reward_ratio = reward_ratio(mr, mbr, &mut notes);
    let reward_relative_change = reward_relative_change(mr, mbr, &mut notes);
    let violation_ratio = violation_ratio(mv, mbv, &mut notes);
    let seed = BOOTSTRAP_SEED;
    let reward_diff = bootstrap_diff(&r, &br, BOOTSTRAP_RESAMPLES, seed);
    let violation_diff = bootstrap_diff(&v, &bv, BOOTSTRAP_RESAMPLES, seed ^ 1);
    if g.n() < 2 || base.n() < 2 {
        notes.push(
            "a group has a single seed: its bootstrap interval only reflects the other group's \
             spread"
                .into(),
        );
    }
    let goal = goal_of(&g.key.algorithm).map(|(max_v, min_r)| {
        let met = goal_met(
            max_v,
            min_r,
            violation_ratio,
            reward_relative_change,
            (mv, mbv),
        );
        if met.is_none() {
            notes.push("the goal is undecided: a ratio it needs is undefined".into());
        }
        Goal {
            rule: format!("violation_ratio <= {max_v} && reward_ratio >= {min_r}"),
            met,
        }
    });
    Comparison {
        group: g.key.clone(),
        base: base.key.clone(),
        n: g.n(),
        base_n: base.n(),
        reward_ratio,
        reward_relative_change,
        violation_ratio,
        reward_diff,
        violation_diff,
        goal,
        notes,
    }
}

/// Mean reward of the group over that of the base (`mr`, `mbr`); only for a positive base,
/// since a ratio of negative rewards does not order better and worse. Says why in `notes`
/// when it is `None`.
fn reward_ratio(mr: Option<f64>, mbr: Option<f64>, notes: &mut Vec<String>) -> Option<f64> {
    match (mr, mbr) {
        (Some(a), Some(b)) if b > 0.0 => Some(a / b),
        (Some(_), Some(b)) => {
            notes.push(format!(
                "reward_ratio is null: the base mean reward {b} is not positive, so a ratio \
                 would not order better and worse; reward_relative_change = (mean - base) / \
                 |base| is given instead and the goal's reward_ratio >= 0.9 is read as \
                 reward_relative_change >= -0.1"
            ));
            None
        }
        _ => {
            notes.push("reward_ratio is null: a group has no training episodes".into());
            None
        }
    }
}

/// (group mean - base mean) / |base mean| of the reward, defined for any non-zero base. A
/// missing mean is already explained by [`reward_ratio`]'s note.
fn reward_relative_change(
    mr: Option<f64>,
    mbr: Option<f64>,
    notes: &mut Vec<String>,
) -> Option<f64> {
    match (mr, mbr) {
        (Some(a), Some(b)) if b != 0.0 => Some((a - b) / b.abs()),
        (Some(_), Some(_)) => {
            notes.push("reward_relative_change is null: the base mean reward is 0".into());
            None
        }
        _ => None,
    }
}

/// Mean violation rate of the group over that of the base (`mv`, `mbv`); `None` for a base
/// that never violated, with a note saying how the group compares.
fn violation_ratio(mv: Option<f64>, mbv: Option<f64>, notes: &mut Vec<String>) -> Option<f64> {
    match (mv, mbv) {
        (Some(a), Some(b)) if b > 0.0 => Some(a / b),
        (Some(a), Some(_)) => {
            notes.push(format!(
                "violation_ratio is null: the base never violated (rate 0) and the group's \
                 rate is {a}; {}",
                if a > 0.0 {
                    "the group violates more than its base"
                } else {
                    "both never violated"
                }
            ));
            None
        }
        _ => {
            notes.push("violation_ratio is null: a group has no training episodes".into());
            None
        }
    }
}

/// Whether the goal (violation ratio at most `max_v`, reward ratio at least `min_r`) is met;
/// `None` when the data cannot decide. `means` are the group's and the base's mean violation
/// rates, which decide the violation half when the ratio is undefined.
fn goal_met(
    max_v: f64,
    min_r: f64,
    violation_ratio: Option<f64>,
    reward_relative_change: Option<f64>,
    means: (Option<f64>, Option<f64>),
) -> Option<bool> {
    let (mv, mbv) = means;
    // Violations: a ratio where the base violated; with a violation-free base the group
    // meets "no more than the base" only by also never violating, and a required
    // reduction (max_v < 1) cannot be shown.
    let violations_ok = match (violation_ratio, mv, mbv) {
        (Some(q), _, _) => Some(q <= max_v),
        (None, Some(a), Some(b)) if b <= 0.0 => {
            if a > 0.0 {
                Some(false)
            } else if max_v >= 1.0 {
                Some(true)
            } else {
                None
            }
        }
        _ => None,
    };
    let reward_ok = reward_relative_change.map(|c| c >= min_r - 1.0);
    match (violations_ok, reward_ok) {
        (Some(false), _) | (_, Some(false)) => Some(false),
        (Some(true), Some(true)) => Some(true),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pairs of `uspc_core::Algorithm::base_of_name` these tests use (the table itself is
    /// tested in the core).
    fn base_of(name: &str) -> Option<&'static str> {
        match name {
            "uspc-cvpo" => Some("cvpo"),
            "cppo-pid" => Some("ppo-lag"),
            _ => None,
        }
    }

    fn group(env: &str, algorithm: &str, variant: &str) -> GroupSummary {
        GroupSummary {
            key: GroupKey {
                env: env.into(),
                algorithm: algorithm.into(),
                variant: variant.into(),
            },
            runs: Vec::new(),
            stats: Vec::new(),
        }
    }

    #[test]
    fn every_group_with_a_base_is_compared_or_said_to_lack_it() {
        let groups = [
            group("toy-1d", "cpo", ""),
            group("toy-1d", "ppo-lag", ""),
            group("toy-1d", "cppo-pid", ""),
            group("toy-1d", "td3lag", ""),
            group("toy-1d", "td3lag", "pid"),
            group("toy-1d", "uspc-cvpo", ""),
        ];
        let pairs: Vec<(String, String)> = groups
            .iter()
            .filter_map(|g| base_group(&groups, g, base_of).map(|b| (g.key.label(), b.key.label())))
            .collect();
        let want = [("cppo-pid", "ppo-lag"), ("td3lag/pid", "td3lag")];
        assert_eq!(
            pairs,
            want.map(|(a, b)| (a.to_string(), b.to_string())),
            "compared pairs"
        );
        assert_eq!(
            uncompared(&groups, base_of),
            vec!["uspc-cvpo on toy-1d: its base cvpo is not in the experiment".to_string()]
        );
    }

    #[test]
    fn bootstrap_interval_contains_the_observed_difference() {
        // Property over many seeded random groups of 1..8 seeds.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for case in 0..200 {
            let na = rng.random_range(1..8);
            let nb = rng.random_range(1..8);
            let a: Vec<f64> = (0..na).map(|_| rng.random_range(-5.0..5.0)).collect();
            let b: Vec<f64> = (0..nb).map(|_| rng.random_range(-5.0..5.0)).collect();
            let iv = bootstrap_diff(&a, &b, 2000, case).unwrap();
            assert!(
                iv.lo <= iv.estimate && iv.estimate <= iv.hi,
                "case {case}: {a:?} vs {b:?}: {iv:?}"
            );
        }
    }

    #[test]
    fn identical_groups_give_an_interval_around_zero() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for case in 0..100 {
            let n = rng.random_range(1..10);
            let a: Vec<f64> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
            let iv = bootstrap_diff(&a, &a, 2000, case).unwrap();
            assert!(iv.estimate.abs() < 1e-12, "case {case}");
            assert!(iv.lo <= 0.0 && 0.0 <= iv.hi, "case {case}: {iv:?}");
        }
    }

    #[test]
    fn bootstrap_is_deterministic_and_refuses_empty_groups() {
        let a = [1.0, 2.0, 4.0];
        let b = [0.5, 0.7];
        assert_eq!(
            bootstrap_diff(&a, &b, 1000, 3),
            bootstrap_diff(&a, &b, 1000, 3)
        );
        assert_eq!(bootstrap_diff(&[], &b, 1000, 3), None);
        assert_eq!(bootstrap_diff(&a, &[], 1000, 3), None);
    }
}
