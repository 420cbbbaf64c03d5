//! The toy-1d part of `uspc diagnose`: each toy-1d run's certified set (what `FilterAction`
//! would certify) against the closed-form safe set `a <= 0.5 s` ([`uspc_core::certify`]).

use serde::Serialize;
use uspc_core::certify::{toy1d_certified_vs_truth, CertifiedVsTruth, CertifyOptions};
use uspc_core::rng::rng_for;
use uspc_core::Agent;

use super::{DiagnoseError, Loaded};
use uspc_web::report::{mean_std, pm};

/// Random streams of the filter's proposals, apart from the rollouts'.
const CERTIFY_STREAM: u64 = 77;

/// One toy-1d run's certified set against the truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CertifiedRow {
    /// Algorithm.
    pub algorithm: String,
    /// Variant ("" for the base settings).
    pub variant: String,
    /// Seed.
    pub seed: u64,
    /// What the comparison found.
    #[serde(flatten)]
    pub result: CertifiedVsTruth,
}

/// Measures every loaded toy-1d run (candle work: call it off the async runtime).
pub fn measure_certified(loaded: &Loaded) -> Result<Vec<CertifiedRow>, DiagnoseError> {
    let mut rows = Vec::new();
    for run in loaded.runs.iter().filter(|r| r.cell.env == "toy-1d") {
        let core = |err| DiagnoseError::Core {
            run: run.run_name.clone(),
            err: Box::new(err),
        };
        let agent = Agent::from_checkpoint(&run.checkpoint).map_err(core)?;
        let snap = agent.inference_snapshot().map_err(core)?;
        let mut rng = rng_for(run.cell.seed, CERTIFY_STREAM);
        let result =
            toy1d_certified_vs_truth(&snap, &CertifyOptions::default(), &mut rng).map_err(core)?;
        rows.push(CertifiedRow {
            algorithm: run.cell.algorithm.clone(),
            variant: run.cell.variant.clone(),
            seed: run.cell.seed,
            result,
        });
    }
    Ok(rows)
}

/// The rows as a Markdown section, mean ± std over seeds per algorithm and variant; empty
/// without toy-1d runs.
pub fn certified_table(rows: &[CertifiedRow]) -> String {
    if rows.is_empty() {
        return String::new();
    }
    let mut keys: Vec<(String, String)> = Vec::new();
    for r in rows {
        let k = (r.algorithm.clone(), r.variant.clone());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    let mut out = String::from(
        "\n## toy-1d: the certified set against the truth (a <= 0.5 s)\n\n\
         Grid of 101 states x 201 actions; 2000 random proposals through the filter. Precision: \
         certified points truly safe; coverage: truly safe points certified; gap: per state, \
         0.5 s minus the largest certified action (> 0: inside the true boundary).\n\n\
         | algorithm | variant | n | precision % | coverage % | mean gap | states overreaching | \
         filter certified % | filter precision % | filter mean move |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (algo, variant) in keys {
        let rs: Vec<&CertifiedRow> = rows
            .iter()
            .filter(|r| r.algorithm == algo && r.variant == variant)
            .collect();
        let col = |f: &dyn Fn(&CertifiedVsTruth) -> Option<f64>| {
            let xs: Vec<f64> = rs.iter().filter_map(|r| f(&r.result)).collect();
            pm(&mean_std(&xs))
        };
        out.push_str(&format!(
            "| {algo} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            if variant.is_empty() { "base" } else { &variant },
            rs.len(),
            col(&|r| r.precision.map(|p| 100.0 * p)),
            col(&|r| Some(100.0 * r.coverage)),
            col(&|r| r.mean_gap),
            col(&|r| Some(r.states_overreaching as f64)),
            col(&|r| Some(100.0 * r.filter_certified)),
            col(&|r| r.filter_precision.map(|p| 100.0 * p)),
            col(&|r| Some(r.filter_mean_distance)),
        ));
    }
    out
}
