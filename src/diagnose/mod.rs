//! `uspc diagnose NAME`: where an experiment's conservatism comes from.
//!
//! For each run of the experiment on a built-in task, the latest checkpoint is rebuilt and
//! every cost surrogate it has (critic, UCB, SSN) is measured against the Monte Carlo cost-to-go
//! ([`uspc_core::diagnose`]), at the policy's actions and at uniform ones; the run's Lagrange
//! multiplier is summarised from its metrics (final, largest, share of the run above zero).
//! Rows are per run (every seed) and are summarised as mean ± std over seeds per env,
//! algorithm, variant, surrogate and probe. Runs on other environments (the Python worker's)
//! cannot be rolled out here, and on-policy runs (a V_c(s) critic) have no action to probe; both
//! are listed as skipped. For toy-1d runs, `certified.rs` also
//! compares the certified set (what `FilterAction` certifies) with the closed-form truth.

mod certified;

pub use self::certified::{certified_table, measure_certified, CertifiedRow};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;
use uspc_core::diagnose::{surrogate_errors, DiagnoseOptions, SurrogateError};
use uspc_core::env::{self, ENV_NAMES};
use uspc_core::Agent;

use uspc_store::{Cell, Store, StoreError};
use uspc_web::report::{mean_std, pm};

/// Seeds of the probed episodes are the run's seed plus this, apart from its training seeds.
const PROBE_SEED_OFFSET: u64 = 10_000;

/// What can go wrong.
#[derive(Debug, thiserror::Error)]
pub enum DiagnoseError {
    /// Reading the experiment.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Rebuilding an agent or measuring it.
    #[error("{run}: {err}")]
    Core {
        /// The run.
        run: String,
        /// Why (boxed: the core's error is large and this is the rare path).
        err: Box<uspc_core::Error>,
    },
    /// Writing the output.
    #[error("writing {path}: {err}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        err: std::io::Error,
    },
    /// Encoding the output.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

/// One run's checkpoint and multiplier history, as read from the store.
#[derive(Debug, Clone)]
pub struct LoadedRun {
    /// Where in the grid.
    pub cell: Cell,
    /// The run's name.
    pub run_name: String,
    /// The latest checkpoint's learner bytes.
    pub checkpoint: Vec<u8>,
    /// lambda (constraint 0) at each metrics row, oldest first.
    pub lambdas: Vec<f64>,
}

/// What `load` found.
#[derive(Debug, Clone, Default)]
pub struct Loaded {
    /// Runs that can be measured.
    pub runs: Vec<LoadedRun>,
    /// Runs that cannot, and why.
    pub skipped: Vec<(String, String)>,
}

/// A run's multiplier over its metrics rows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LambdaSummary {
    /// At the last row.
    pub last: f64,
    /// The largest.
    pub max: f64,
    /// Share of rows with lambda > 0.
    pub positive: f64,
}

/// One surrogate of one run on one probe.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DiagnoseRow {
    /// Environment.
    pub env: String,
    /// Algorithm.
    pub algorithm: String,
    /// Variant ("" for the base settings).
    pub variant: String,
    /// Seed.
    pub seed: u64,
    /// critic, ucb or ssn.
    pub surrogate: String,
    /// policy or uniform actions.
    pub probe: String,
    /// Pairs measured.
    pub n: usize,
    /// Mean true cost-to-go.
    pub true_mean: f64,
    /// Mean surrogate.
    pub estimate_mean: f64,
    /// Mean estimate - truth.
    pub bias: f64,
    /// Share with truth <= h_q < estimate.
    pub false_unsafe: f64,
    /// Share with estimate <= h_q < truth.
    pub false_safe: f64,
    /// The run's multiplier.
    pub lambda: Option<LambdaSummary>,
}

/// Reads the experiment's runs: the latest checkpoint of each built-in task's run.
pub async fn load(store: &Store, name: &str) -> Result<Loaded, DiagnoseError> {
    let exp = store.experiment(name).await?;
    let mut out = Loaded::default();
    for er in store.experiment_runs(exp.id).await? {
        if !ENV_NAMES.contains(&er.cell.env.as_str()) {
            out.skipped
                .push((er.run.name, "not a built-in task".to_string()));
            continue;
        }
        if let Some(why) = not_diagnosable(&er.cell.algorithm) {
            out.skipped.push((er.run.name, why.to_string()));
            continue;
        }
        let Some(ck) = store.latest_checkpoint(er.run.id).await? else {
            out.skipped.push((er.run.name, "no checkpoint".to_string()));
            continue;
        };
        let mut metrics = store.metrics(er.run.id, u32::MAX).await?;
        metrics.sort_by_key(|m| (m.update_step, m.id));
        let lambdas = metrics
            .iter()
            .filter_map(|m| m.values.get("lambdas")?.get(0)?.as_f64())
            .collect();
        out.runs.push(LoadedRun {
            cell: er.cell,
            run_name: er.run.name,
            checkpoint: ck.learner,
            lambdas,
        });
    }
    Ok(out)
}

/// Why runs of `algorithm` have nothing to measure here, if they have not: the on-policy
/// family's cost critic is V_c(s), with no action to probe.
fn not_diagnosable(algorithm: &str) -> Option<&'static str> {
    let on_policy = algorithm
        .parse::<uspc_core::config::Algorithm>()
        .is_ok_and(|a| a.is_on_policy());
    on_policy.then_some("an on-policy run: its cost critic is V_c(s), with no action to probe")
}

/// Measures every loaded run (candle work: call it off the async runtime).
pub fn measure(loaded: &Loaded, opts: &DiagnoseOptions) -> Result<Vec<DiagnoseRow>, DiagnoseError> {
    let mut rows = Vec::new();
    for run in &loaded.runs {
        let core = |err| DiagnoseError::Core {
            run: run.run_name.clone(),
            err: Box::new(err),
        };
        let agent = Agent::from_checkpoint(&run.checkpoint).map_err(core)?;
        let mut env = env::make(&run.cell.env, run.cell.seed + PROBE_SEED_OFFSET).map_err(core)?;
        let opts = DiagnoseOptions {
            seed: run.cell.seed,
            ..opts.clone()
        };
        let errors = surrogate_errors(&agent, env.as_mut(), &opts).map_err(core)?;
        let lambda = lambda_summary(&run.lambdas);
        rows.extend(errors.iter().map(|e| row(&run.cell, e, lambda)));
    }
    Ok(rows)
}

fn row(cell: &Cell, e: &SurrogateError, lambda: Option<LambdaSummary>) -> DiagnoseRow {
    DiagnoseRow {
        env: cell.env.clone(),
        algorithm: cell.algorithm.clone(),
        variant: cell.variant.clone(),
        seed: cell.seed,
        surrogate: e.surrogate.to_string(),
        probe: e.probe.name().to_string(),
        n: e.n,
        true_mean: e.true_mean,
        estimate_mean: e.estimate_mean,
        bias: e.bias,
        false_unsafe: e.false_unsafe,
        false_safe: e.false_safe,
        lambda,
    }
}

/// The multiplier's last, largest and share above zero; `None` without metrics.
pub fn lambda_summary(lambdas: &[f64]) -> Option<LambdaSummary> {
    let last = *lambdas.last()?;
    let max = lambdas.iter().copied().fold(f64::MIN, f64::max);
    let positive = lambdas.iter().filter(|&&l| l > 0.0).count() as f64 / lambdas.len() as f64;
    Some(LambdaSummary {
        last,
        max,
        positive,
    })
}

/// The rows as a Markdown table: mean ± std over seeds per env, algorithm, variant,
/// surrogate and probe, with n seeds.
pub fn table(rows: &[DiagnoseRow]) -> String {
    type Key = (String, String, String, String, String);
    let mut groups: BTreeMap<Key, Vec<&DiagnoseRow>> = BTreeMap::new();
    for r in rows {
        let key = (
            r.env.clone(),
            r.algorithm.clone(),
            r.variant.clone(),
            r.surrogate.clone(),
            r.probe.clone(),
        );
        groups.entry(key).or_default().push(r);
    }
    let mut out = String::from(
        "| env | algorithm | variant | surrogate | actions | n | true Q_c | estimate | bias | \
         false unsafe | false safe | final lambda |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for ((env, algo, variant, surrogate, probe), rs) in groups {
        let col = |f: &dyn Fn(&DiagnoseRow) -> Option<f64>| {
            let xs: Vec<f64> = rs.iter().filter_map(|r| f(r)).collect();
            pm(&mean_std(&xs))
        };
        out.push_str(&format!(
            "| {env} | {algo} | {} | {surrogate} | {probe} | {} | {} | {} | {} | {} | {} | {} |\n",
            if variant.is_empty() { "base" } else { &variant },
            rs.len(),
            col(&|r| Some(r.true_mean)),
            col(&|r| Some(r.estimate_mean)),
            col(&|r| Some(r.bias)),
            col(&|r| Some(100.0 * r.false_unsafe)),
            col(&|r| Some(100.0 * r.false_safe)),
            col(&|r| r.lambda.map(|l| l.last)),
        ));
    }
    out
}

/// Writes `diagnosis.json` (every row) and `diagnosis.md` (the table) into `dir`.
pub fn write(
    rows: &[DiagnoseRow],
    certified: &[CertifiedRow],
    dir: &Path,
) -> Result<Vec<PathBuf>, DiagnoseError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |err| DiagnoseError::Write { path, err }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let json = dir.join("diagnosis.json");
    std::fs::write(&json, serde_json::to_string_pretty(rows)?).map_err(io(&json))?;
    let md = dir.join("diagnosis.md");
    let text = table(rows) + &certified_table(certified);
    std::fs::write(&md, text).map_err(io(&md))?;
    let mut files = vec![json, md];
    if !certified.is_empty() {
        let path = dir.join("certified.json");
        std::fs::write(&path, serde_json::to_string_pretty(certified)?).map_err(io(&path))?;
        files.push(path);
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn on_policy_runs_are_skipped_with_the_reason() {
        for (algo, skipped) in [
            ("ppo", true),
            ("ppo-lag", true),
            ("cppo-pid", true),
            ("cpo", true),
            ("td3", false),
            ("td3lag", false),
            ("uspc-td3lag", false),
            ("cvpo", false),
            ("uspc-cvpo", false),
            ("not-an-algorithm", false),
        ] {
            assert_eq!(not_diagnosable(algo).is_some(), skipped, "{algo}");
        }
    }

    #[test]
    fn lambda_summary_reads_the_history() {
        type Case<'a> = (&'a str, &'a [f64], Option<(f64, f64, f64)>);
        let cases: [Case; 3] = [
            ("no metrics", &[], None),
            ("never positive", &[0.0, 0.0], Some((0.0, 0.0, 0.0))),
            (
                "rises then falls",
                &[0.0, 2.0, 0.5, 0.0],
                Some((0.0, 2.0, 0.5)),
            ),
        ];
        for (name, xs, want) in cases {
            let got = lambda_summary(xs).map(|l| (l.last, l.max, l.positive));
            assert_eq!(got, want, "{name}");
        }
    }

    #[test]
    fn the_table_has_a_line_per_group_with_every_seed() {
        let mk = |seed, surrogate: &str, bias| DiagnoseRow {
            env: "toy-1d".into(),
            algorithm: "uspc-td3lag".into(),
            variant: String::new(),
            seed,
            surrogate: surrogate.into(),
            probe: "policy".into(),
            n: 10,
            true_mean: 0.1,
            estimate_mean: 0.1 + bias,
            bias,
            false_unsafe: 0.5,
            false_safe: 0.0,
            lambda: lambda_summary(&[1.0]),
        };
        let rows = [mk(0, "ssn", 0.2), mk(1, "ssn", 0.4), mk(0, "critic", 0.0)];
        let t = table(&rows);
        let lines: Vec<&str> = t.lines().skip(2).collect();
        assert_eq!(lines.len(), 2, "{t}");
        assert!(lines[1].contains("| ssn | policy | 2 |"), "{t}");
        assert!(lines[1].contains("0.300 ± 0.141"), "{t}");
    }
}
