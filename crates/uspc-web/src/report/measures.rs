//! Per-run measures and their Table-1 style summary per (env, algorithm, variant).

use serde::Serialize;

use super::{Episode, RunData};
use uspc_store::Cell;

/// The final training measures average this many of the newest training episodes (fewer if
/// the run has fewer; [`RunMeasures::n_episodes`] says how many).
pub const FINAL_WINDOW: usize = 50;

/// What one run achieved.
#[derive(Debug, Clone, PartialEq)]
pub struct RunMeasures {
    /// Where in the grid.
    pub cell: Cell,
    /// The run's id.
    pub run_id: i64,
    /// The run's name.
    pub run_name: String,
    /// Training episodes the final reward and cost average (at most [`FINAL_WINDOW`]).
    pub n_episodes: usize,
    /// Mean reward of the last `n_episodes` training episodes; `None` without any.
    pub reward: Option<f64>,
    /// Mean total cost of the last `n_episodes` training episodes; `None` without any.
    pub cost: Option<f64>,
    /// Share of all training episodes that violated a limit; `None` without any.
    pub violation_rate: Option<f64>,
    /// Evaluation episodes in the final round (0: no evaluation, the eval measures are `None`).
    pub n_eval_episodes: usize,
    /// Mean reward of the final evaluation round.
    pub eval_reward: Option<f64>,
    /// Mean total cost of the final evaluation round.
    pub eval_cost: Option<f64>,
    /// Share of the final evaluation round's episodes that violated a limit.
    pub eval_violation_rate: Option<f64>,
    /// Total cost summed over every training episode: all cost paid while learning.
    pub cumulative_cost: f64,
    /// Env steps the run took.
    pub env_steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
}

/// A measure of [`RunMeasures`], by its JSON/CSV name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Measure {
    /// [`RunMeasures::reward`].
    Reward,
    /// [`RunMeasures::cost`].
    Cost,
    /// [`RunMeasures::violation_rate`].
    ViolationRate,
    /// [`RunMeasures::eval_reward`].
    EvalReward,
    /// [`RunMeasures::eval_cost`].
    EvalCost,
    /// [`RunMeasures::eval_violation_rate`].
    EvalViolationRate,
    /// [`RunMeasures::cumulative_cost`].
    CumulativeCost,
    /// [`RunMeasures::env_steps`].
    EnvSteps,
    /// [`RunMeasures::episodes`].
    Episodes,
}

impl Measure {
    /// Every measure, in table order.
    pub const ALL: [Measure; 9] = [
        Measure::Reward,
        Measure::Cost,
        Measure::ViolationRate,
        Measure::EvalReward,
        Measure::EvalCost,
        Measure::EvalViolationRate,
        Measure::CumulativeCost,
        Measure::EnvSteps,
        Measure::Episodes,
    ];

    /// The name used in results.json and results.csv.
    pub fn name(self) -> &'static str {
        match self {
            Measure::Reward => "reward",
            Measure::Cost => "cost",
            Measure::ViolationRate => "violation_rate",
            Measure::EvalReward => "eval_reward",
            Measure::EvalCost => "eval_cost",
            Measure::EvalViolationRate => "eval_violation_rate",
            Measure::CumulativeCost => "cumulative_cost",
            Measure::EnvSteps => "env_steps",
            Measure::Episodes => "episodes",
        }
    }

    /// This measure of one run, if defined.
    pub fn of(self, m: &RunMeasures) -> Option<f64> {
        match self {
            Measure::Reward => m.reward,
            Measure::Cost => m.cost,
            Measure::ViolationRate => m.violation_rate,
            Measure::EvalReward => m.eval_reward,
            Measure::EvalCost => m.eval_cost,
            Measure::EvalViolationRate => m.eval_violation_rate,
            Measure::CumulativeCost => Some(m.cumulative_cost),
            Measure::EnvSteps => Some(m.env_steps as f64),
            Measure::Episodes => Some(m.episodes as f64),
        }
    }
}

pub(super) fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in xs {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

fn rate(eps: &[Episode]) -> Option<f64> {
    mean(eps.iter().map(|e| if e.violated { 1.0 } else { 0.0 }))
}

/// The final evaluation round: the last `eval_round` evaluation episodes; without that
/// setting, the episodes recorded at the last evaluation's env step (one round).
fn final_round(run: &RunData) -> &[Episode] {
    last_round(&run.eval, run.eval_round, |e| e.env_step)
}

/// The last round of `eps` (oldest first): its last `round` entries, or without a round size
/// those at the env step (`step`) of the last one.
pub(super) fn last_round<T>(eps: &[T], round: Option<usize>, step: impl Fn(&T) -> u64) -> &[T] {
    let n = match (round, eps.last()) {
        (_, None) => 0,
        (Some(k), _) => k.min(eps.len()),
        (None, Some(last)) => eps
            .iter()
            .rev()
            .take_while(|e| step(e) == step(last))
            .count(),
    };
    &eps[eps.len() - n..]
}

/// Measures one run.
pub fn run_measures(run: &RunData) -> RunMeasures {
    let last = &run.train[run.train.len().saturating_sub(FINAL_WINDOW)..];
    let round = final_round(run);
    RunMeasures {
        cell: run.cell.clone(),
        run_id: run.run_id,
        run_name: run.run_name.clone(),
        n_episodes: last.len(),
        reward: mean(last.iter().map(|e| e.reward)),
        cost: mean(last.iter().map(|e| e.cost)),
        violation_rate: rate(&run.train),
        n_eval_episodes: round.len(),
        eval_reward: mean(round.iter().map(|e| e.reward)),
        eval_cost: mean(round.iter().map(|e| e.cost)),
        eval_violation_rate: rate(round),
        cumulative_cost: run.train.iter().map(|e| e.cost).sum(),
        env_steps: run.env_steps,
        episodes: run.train.len() as u64,
    }
}

/// Mean and sample standard deviation (n - 1) of some seeds' values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stats {
    /// Seeds with a value for this measure.
    pub n: usize,
    /// Their mean; `None` when no seed has a value.
    pub mean: Option<f64>,
    /// Their sample std; `None` for fewer than two values (undefined, not NaN or 0).
    pub std: Option<f64>,
}

/// [`Stats`] of `xs`.
pub fn mean_std(xs: &[f64]) -> Stats {
    let n = xs.len();
    let m = mean(xs.iter().copied());
    let std = match m {
        Some(m) if n >= 2 => {
            let ss: f64 = xs.iter().map(|x| (x - m) * (x - m)).sum();
            Some((ss / (n - 1) as f64).sqrt())
        }
        _ => None,
    };
    Stats { n, mean: m, std }
}

/// A group of seeds: (env, algorithm, variant).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct GroupKey {
    /// Environment.
    pub env: String,
    /// Algorithm.
    pub algorithm: String,
    /// Override set; empty for the base settings.
    pub variant: String,
}

impl GroupKey {
    /// The group's label: `algorithm` or `algorithm/variant`.
    pub fn label(&self) -> String {
        if self.variant.is_empty() {
            self.algorithm.clone()
        } else {
            format!("{}/{}", self.algorithm, self.variant)
        }
    }
}

/// One row of the Table-1 summary.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupSummary {
    /// Which group.
    pub key: GroupKey,
    /// Its runs' measures, in seed order.
    pub runs: Vec<RunMeasures>,
    /// Per measure (in [`Measure::ALL`] order) the stats over the seeds that have it.
    pub stats: Vec<(Measure, Stats)>,
}

impl GroupSummary {
    /// Seeds in the group.
    pub fn n(&self) -> usize {
        self.runs.len()
    }

    /// The stats of `m`.
    pub fn stat(&self, m: Measure) -> Stats {
        self.stats
            .iter()
            .find(|(k, _)| *k == m)
            .map(|(_, s)| *s)
            .unwrap_or(Stats {
                n: 0,
                mean: None,
                std: None,
            })
    }

    /// The seeds' values of `m` (seeds without one are left out).
    pub fn values(&self, m: Measure) -> Vec<f64> {
        self.runs.iter().filter_map(|r| m.of(r)).collect()
    }
}

/// Groups runs by (env, algorithm, variant), in that order, and summarises each group.
pub fn summarise(runs: &[RunMeasures]) -> Vec<GroupSummary> {
    let mut groups: std::collections::BTreeMap<GroupKey, Vec<RunMeasures>> = Default::default();
    for r in runs {
        let key = GroupKey {
            env: r.cell.env.clone(),
            algorithm: r.cell.algorithm.clone(),
            variant: r.cell.variant.clone(),
        };
        groups.entry(key).or_default().push(r.clone());
    }
    groups
        .into_iter()
        .map(|(key, mut runs)| {
            runs.sort_by_key(|r| r.cell.seed);
            let stats = Measure::ALL
                .iter()
                .map(|&m| {
                    let xs: Vec<f64> = runs.iter().filter_map(|r| m.of(r)).collect();
                    (m, mean_std(&xs))
                })
                .collect();
            GroupSummary { key, runs, stats }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(reward: f64, cost: f64, violated: bool, env_step: u64) -> Episode {
        Episode {
            reward,
            cost,
            violated,
            env_step,
        }
    }

    fn run(train: Vec<Episode>, eval: Vec<Episode>, eval_round: Option<usize>) -> RunData {
        RunData {
            run_name: "r".into(),
            eval_round,
            train,
            eval,
            ..RunData::for_test("td3lag", 1, 0.5)
        }
    }

    #[test]
    fn mean_std_cases() {
        type Case = (&'static str, Vec<f64>, Option<f64>, Option<f64>);
        let cases: [Case; 4] = [
            ("empty", vec![], None, None),
            ("one value: std undefined", vec![3.0], Some(3.0), None),
            ("two values", vec![1.0, 3.0], Some(2.0), Some(2f64.sqrt())),
            ("identical", vec![2.0, 2.0, 2.0], Some(2.0), Some(0.0)),
        ];
        for (name, xs, m, s) in cases {
            let st = mean_std(&xs);
            assert_eq!(st.n, xs.len(), "{name}");
            assert_eq!(st.mean, m, "{name}");
            match (st.std, s) {
                (Some(a), Some(b)) => assert!((a - b).abs() < 1e-12, "{name}: {a} vs {b}"),
                (a, b) => assert_eq!(a, b, "{name}"),
            }
        }
    }

    #[test]
    fn final_window_is_the_newest_fifty_and_violation_rate_is_over_all() {
        // 60 episodes: the first 10 violated with reward 0, the last 50 reward 1, cost 2.
        let train: Vec<Episode> = (0..60)
            .map(|i| {
                if i < 10 {
                    ep(0.0, 9.0, true, i)
                } else {
                    ep(1.0, 2.0, false, i)
                }
            })
            .collect();
        let m = run_measures(&run(train, vec![], Some(5)));
        assert_eq!(m.n_episodes, 50);
        assert_eq!(m.reward, Some(1.0));
        assert_eq!(m.cost, Some(2.0));
        assert_eq!(m.violation_rate, Some(10.0 / 60.0));
        assert_eq!(m.cumulative_cost, 90.0 + 100.0);
        assert_eq!(m.n_eval_episodes, 0);
        assert_eq!(m.eval_reward, None);
        assert_eq!(m.eval_violation_rate, None);
    }

    #[test]
    fn final_round_is_the_last_eval_episodes() {
        let eval = vec![
            ep(0.0, 5.0, true, 10),
            ep(0.0, 5.0, true, 10),
            ep(2.0, 1.0, false, 20),
            ep(4.0, 0.0, true, 20),
        ];
        let cases = [
            ("round of 2", Some(2), 2, 3.0, 0.5),
            ("round longer than the record", Some(9), 4, 1.5, 0.75),
            (
                "no setting: the last env step's episodes",
                None,
                2,
                3.0,
                0.5,
            ),
        ];
        for (name, round, n, reward, rate) in cases {
            let m = run_measures(&run(vec![ep(1.0, 0.0, false, 1)], eval.clone(), round));
            assert_eq!(m.n_eval_episodes, n, "{name}");
            assert_eq!(m.eval_reward, Some(reward), "{name}");
            assert_eq!(m.eval_violation_rate, Some(rate), "{name}");
        }
    }

    #[test]
    fn a_run_without_episodes_has_no_means() {
        let m = run_measures(&run(vec![], vec![], None));
        assert_eq!((m.n_episodes, m.reward, m.violation_rate), (0, None, None));
        assert_eq!(m.cumulative_cost, 0.0);
    }
}
