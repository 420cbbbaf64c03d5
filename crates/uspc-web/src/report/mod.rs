//! The results report of an experiment: paper-ready tables and plots comparing each USPC/UCB
//! variant with its base algorithm, seed by seed.
//!
//! This room owns reading an experiment's runs and episodes out of the [`Store`] ([`load`]),
//! the per-run measures and their Table-1 style summary ([`analyse`], `measures.rs`), the
//! comparisons with seed bootstraps (`compare.rs`), the plots (`plots.rs`: our own SVG with one
//! identifiable element per seed, rendered to PNG by resvg with an embedded font) and the
//! files `results.json`, `results.csv`, `results.md` and the plots ([`write`], `output.rs`). `uspc report`
//! and the dashboard's `/experiments` pages call it. Like the dashboard and the store, it knows
//! nothing of candle or the learner: it reads the rows the service wrote.
//!
//! Everything after [`load`] is a pure function of [`ExperimentData`], so it is unit-tested
//! without a database, and deterministic (the bootstrap uses a fixed-seed ChaCha stream).
//! Every run of the experiment is measured and plotted; nothing is dropped. A value that is
//! undefined (no evaluation episodes, the std of one seed, a ratio over a zero base) is `None`
//! (`null` in JSON), never NaN, and comparisons say why in their `notes`.

mod compare;
mod measures;
mod output;
mod plots;
mod shield;

use std::path::{Path, PathBuf};

use serde::Serialize;

use uspc_store::{Cell, Store, StoreError};

pub use compare::{bootstrap_diff, compare_groups, BaseOf, Comparison, Goal, Interval};
pub use measures::{
    mean_std, run_measures, summarise, GroupKey, GroupSummary, Measure, RunMeasures, Stats,
    FINAL_WINDOW,
};
pub use output::{num, pm, results_csv, results_json, summary_markdown, summary_table, NOTE};
pub use plots::{plots, render_png, seed_id, Plot, ROLLING_WINDOW};

/// Bootstrap resamples per interval.
pub const BOOTSTRAP_RESAMPLES: usize = 10_000;
/// Seed of the bootstrap's random stream (the report is deterministic).
pub const BOOTSTRAP_SEED: u64 = 0x5eed_u64;

/// Why a report could not be built or written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// Reading the store failed (or the experiment does not exist).
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Writing a file failed.
    #[error("writing {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The failure.
        source: std::io::Error,
    },
    /// Encoding the JSON or CSV failed.
    #[error("encoding {what}: {message}")]
    Encode {
        /// Which output.
        what: String,
        /// The failure.
        message: String,
    },
    /// Rendering a plot to PNG failed.
    #[error("rendering {plot} to PNG: {message}")]
    Render {
        /// The plot's name.
        plot: String,
        /// The failure.
        message: String,
    },
}

/// One finished episode, as the report needs it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Episode {
    /// Reward return.
    pub reward: f64,
    /// Cost return summed over constraints.
    pub cost: f64,
    /// Some cost return exceeded its limit.
    pub violated: bool,
    /// The run's env step count when it ended.
    pub env_step: u64,
}

/// One run of the experiment with its episodes, oldest first.
#[derive(Debug, Clone, PartialEq)]
pub struct RunData {
    /// Where in the grid.
    pub cell: Cell,
    /// The run's id.
    pub run_id: i64,
    /// The run's name.
    pub run_name: String,
    /// Env steps the run took.
    pub env_steps: u64,
    /// Cost limit per constraint (from the env spec); their sum is the limit on total cost.
    pub cost_limits: Vec<f64>,
    /// Episodes per evaluation round (`train.eval_episodes` of the resolved config), if set.
    pub eval_round: Option<usize>,
    /// Training episodes, oldest first.
    pub train: Vec<Episode>,
    /// Evaluation episodes without a shield, oldest first.
    pub eval: Vec<Episode>,
    /// Evaluation episodes through a shield (`FilterAction`), oldest first.
    pub eval_shielded: Vec<ShieldedEpisode>,
}

#[cfg(test)]
impl RunData {
    /// A toy-1d run of `algorithm` with no episodes yet: 100 env steps, one cost limit, run id
    /// and name from the seed.
    pub(crate) fn for_test(algorithm: &str, seed: u64, cost_limit: f64) -> Self {
        Self {
            cell: Cell {
                env: "toy-1d".into(),
                algorithm: algorithm.into(),
                variant: String::new(),
                seed,
            },
            run_id: seed as i64,
            run_name: format!("r{seed}"),
            env_steps: 100,
            cost_limits: vec![cost_limit],
            eval_round: None,
            train: Vec::new(),
            eval: Vec::new(),
            eval_shielded: Vec::new(),
        }
    }
}

/// A shielded evaluation episode and what the shield did in it.
#[derive(Debug, Clone, PartialEq)]
pub struct ShieldedEpisode {
    /// Its returns.
    pub episode: Episode,
    /// Share of its actions the shield changed.
    pub modified_share: f64,
    /// Mean L2 distance of a changed action (0 when none changed).
    pub mean_distance: f64,
}

/// An experiment's runs, read once from the store.
#[derive(Debug, Clone)]
pub struct ExperimentData {
    /// Its name.
    pub name: String,
    /// The experiment file, as JSON.
    pub spec: serde_json::Value,
    /// Every run, in grid order (env, algorithm, variant, seed).
    pub runs: Vec<RunData>,
    /// Which algorithm each one modifies, for the comparisons.
    pub base_of: BaseOf,
}

/// Everything computed from an experiment: per-run measures, group summaries, comparisons.
#[derive(Debug, Clone, PartialEq)]
pub struct Analysis {
    /// The experiment's name.
    pub name: String,
    /// One per (env, algorithm, variant), in grid order, with its runs' measures.
    pub groups: Vec<GroupSummary>,
    /// Each group against its base.
    pub comparisons: Vec<Comparison>,
    /// Groups whose base the experiment lacks, and why they are not compared.
    pub uncompared: Vec<String>,
}

/// Reads the experiment `name` and all episodes of its runs; `base_of` pairs each algorithm
/// with the one it modifies (`uspc_core::Algorithm::base_of_name`).
pub async fn load(
    store: &Store,
    name: &str,
    base_of: BaseOf,
) -> Result<ExperimentData, StoreError> {
    let exp = store.experiment(name).await?;
    let mut runs = Vec::new();
    for er in store.experiment_runs(exp.id).await? {
        let mut rows = store.episodes(er.run.id, u32::MAX, None).await?;
        // The store answers newest first; curves and rounds read oldest first.
        rows.sort_by_key(|e| e.id);
        let (mut train, mut eval, mut eval_shielded) = (Vec::new(), Vec::new(), Vec::new());
        for e in rows {
            let ep = Episode {
                reward: e.episode.reward,
                cost: e.episode.costs.iter().sum(),
                violated: e.episode.violated,
                env_step: e.episode.env_step,
            };
            match (e.episode.eval, e.episode.shield.modified_share()) {
                (true, Some(share)) => eval_shielded.push(ShieldedEpisode {
                    episode: ep,
                    modified_share: share,
                    mean_distance: e.episode.shield.mean_distance().unwrap_or(0.0),
                }),
                (true, None) => eval.push(ep),
                (false, _) => train.push(ep),
            }
        }
        let cost_limits = er
            .run
            .env_spec
            .get("cost_limits")
            .and_then(|v| v.as_array())
            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default();
        let eval_round = er
            .run
            .config
            .pointer("/train/eval_episodes")
            .and_then(|v| v.as_u64())
            .and_then(|n| usize::try_from(n).ok())
            .filter(|&n| n > 0);
        runs.push(RunData {
            cell: er.cell,
            run_id: er.run.id,
            run_name: er.run.name,
            env_steps: er.run.env_steps,
            cost_limits,
            eval_round,
            train,
            eval,
            eval_shielded,
        });
    }
    Ok(ExperimentData {
        name: exp.name,
        spec: exp.spec,
        runs,
        base_of,
    })
}

/// Measures every run, summarises the groups and compares each USPC/UCB group with its base.
pub fn analyse(data: &ExperimentData) -> Analysis {
    let measures: Vec<RunMeasures> = data.runs.iter().map(run_measures).collect();
    let groups = summarise(&measures);
    let comparisons = compare_groups(&groups, data.base_of);
    let uncompared = compare::uncompared(&groups, data.base_of);
    Analysis {
        name: data.name.clone(),
        groups,
        comparisons,
        uncompared,
    }
}

/// What [`write`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Written {
    /// The analysis the files show.
    pub analysis: Analysis,
    /// Every file written, in order.
    pub files: Vec<PathBuf>,
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ReportError> {
    std::fs::write(path, bytes).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes `results.json`, `results.csv`, `results.md` and every plot as `.svg` and `.png` into `out_dir`
/// (created if missing).
pub fn write(data: &ExperimentData, out_dir: &Path) -> Result<Written, ReportError> {
    std::fs::create_dir_all(out_dir).map_err(|source| ReportError::Io {
        path: out_dir.to_path_buf(),
        source,
    })?;
    let analysis = analyse(data);
    let mut files = Vec::new();
    let json = serde_json::to_string_pretty(&results_json(&analysis)).map_err(|e| {
        ReportError::Encode {
            what: "results.json".into(),
            message: e.to_string(),
        }
    })?;
    let path = out_dir.join("results.json");
    write_file(&path, json.as_bytes())?;
    files.push(path);
    let csv = results_csv(&analysis).map_err(|e| ReportError::Encode {
        what: "results.csv".into(),
        message: e.to_string(),
    })?;
    let path = out_dir.join("results.csv");
    write_file(&path, csv.as_bytes())?;
    files.push(path);
    let path = out_dir.join("results.md");
    let mut md = summary_markdown(&analysis);
    if let Some(table) = shield::shield_markdown(data) {
        md.push_str(&table);
    }
    write_file(&path, md.as_bytes())?;
    files.push(path);
    for plot in plots(data) {
        let path = out_dir.join(format!("{}.svg", plot.name));
        write_file(&path, plot.svg.as_bytes())?;
        files.push(path);
        let png = render_png(&plot.svg).map_err(|e| ReportError::Render {
            plot: plot.name.clone(),
            message: e.to_string(),
        })?;
        let path = out_dir.join(format!("{}.png", plot.name));
        write_file(&path, &png)?;
        files.push(path);
    }
    Ok(Written { analysis, files })
}
