//! `uspc export --tensorboard`: one directory per run (the run's name, whose segments an
//! experiment's runs already spell as `EXPERIMENT/ENV/ALGORITHM/VARIANT/sSEED`), each with one
//! event file that an export rewrites whole and `follow` appends to.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use uspc_store::{RunRow, RunStatus, Store, StoreError};

use crate::scalars::{episode_kind, episode_scalars, metric_event, summary_event, Rounds};
use crate::tfrecord::EventFile;
use crate::ExportError;

/// Rows read from the store at a time.
const PAGE: u32 = 1000;

/// What to export: an experiment's runs, or one run by name or id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// Every run of the experiment of this name.
    Experiment(String),
    /// One run.
    Run(i64),
}

impl Target {
    /// An experiment of this name, else a run of this name, else a run of this id.
    pub async fn resolve(store: &Store, name: &str) -> Result<Self, ExportError> {
        match store.experiment(name).await {
            Ok(_) => return Ok(Self::Experiment(name.to_string())),
            Err(StoreError::NotFound(_)) => {}
            Err(e) => return Err(e.into()),
        }
        match store.get_run_by_name(name).await {
            Ok(run) => return Ok(Self::Run(run.id)),
            Err(StoreError::NotFound(_)) => {}
            Err(e) => return Err(e.into()),
        }
        let id = name
            .parse::<i64>()
            .map_err(|_| ExportError::NotFound(name.to_string()))?;
        match store.get_run(id).await {
            Ok(run) => Ok(Self::Run(run.id)),
            Err(StoreError::NotFound(_)) => Err(ExportError::NotFound(name.to_string())),
            Err(e) => Err(e.into()),
        }
    }

    /// The target's runs as they stand now (an experiment gains runs as its cells start).
    async fn runs(&self, store: &Store) -> Result<Vec<RunRow>, ExportError> {
        Ok(match self {
            Self::Experiment(name) => {
                let exp = store.experiment(name).await?;
                let runs = store.experiment_runs(exp.id).await?;
                runs.into_iter().map(|r| r.run).collect()
            }
            Self::Run(id) => vec![store.get_run(*id).await?],
        })
    }
}

/// Where and how to export.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// The TensorBoard log directory (`tensorboard --logdir DIR`).
    pub dir: PathBuf,
    /// Keep exporting until every run has finished.
    pub follow: bool,
    /// With `follow`, the wait between reads of the store.
    pub poll: Duration,
}

/// What an export wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExportSummary {
    /// Runs exported.
    pub runs: usize,
    /// Events written, file-version events not counted.
    pub events: u64,
}

/// Exports `target`'s runs into `opts.dir`; with `opts.follow`, keeps appending what the runs
/// record until all of them have stopped or failed.
pub async fn export_tensorboard(
    store: &Store,
    target: &Target,
    opts: &ExportOptions,
) -> Result<ExportSummary, ExportError> {
    let mut open: HashMap<i64, RunExport> = HashMap::new();
    loop {
        let runs = target.runs(store).await?;
        let mut wrote = 0;
        for run in &runs {
            let export = match open.entry(run.id) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(v) => {
                    v.insert(RunExport::create(&opts.dir, run)?)
                }
            };
            wrote += export.catch_up(store).await?;
        }
        let finished = runs
            .iter()
            .all(|r| matches!(r.status, RunStatus::Stopped | RunStatus::Failed));
        if !opts.follow || (finished && wrote == 0) {
            break;
        }
        tokio::time::sleep(opts.poll).await;
    }
    Ok(ExportSummary {
        runs: open.len(),
        events: open.values().map(|r| r.events).sum(),
    })
}

/// One run's event file and how far into the run's rows it has got.
#[derive(Debug)]
struct RunExport {
    run_id: i64,
    file: EventFile,
    after_episode: i64,
    after_metric: i64,
    /// Evaluation rounds without and with a shield.
    rounds: [Rounds; 2],
    events: u64,
}

impl RunExport {
    /// The run's directory and a fresh event file in it.
    fn create(dir: &Path, run: &RunRow) -> Result<Self, ExportError> {
        let run_dir = run_dir(dir, &run.name);
        std::fs::create_dir_all(&run_dir).map_err(|source| ExportError::Write {
            path: run_dir.clone(),
            source,
        })?;
        // Named by the run's creation time, so exporting again replaces the file rather than
        // adding a second copy of every event beside it.
        let secs = run.created_ms.div_euclid(1000);
        let path = run_dir.join(format!("events.out.tfevents.{secs}.uspc"));
        let size = run
            .config
            .pointer("/train/eval_episodes")
            .and_then(|v| v.as_u64())
            .and_then(|n| usize::try_from(n).ok())
            .unwrap_or(0);
        Ok(Self {
            run_id: run.id,
            file: EventFile::create(&path, run.created_ms as f64 / 1000.0)?,
            after_episode: 0,
            after_metric: 0,
            rounds: [Rounds::new(size), Rounds::new(size)],
            events: 0,
        })
    }

    /// Writes every row recorded since the last call; returns how many events that was.
    async fn catch_up(&mut self, store: &Store) -> Result<u64, ExportError> {
        let before = self.events;
        loop {
            let page = store
                .metrics_after(self.run_id, self.after_metric, PAGE)
                .await?;
            let Some(last) = page.last() else { break };
            self.after_metric = last.id;
            for m in &page {
                self.file.append(&metric_event(m))?;
                self.events += 1;
            }
        }
        loop {
            let page = store
                .episodes_after(self.run_id, self.after_episode, PAGE)
                .await?;
            let Some(last) = page.last() else { break };
            self.after_episode = last.id;
            for e in &page {
                self.episode(e)?;
            }
        }
        self.file.flush()?;
        Ok(self.events - before)
    }

    /// An episode's event, and its round's when it completes one.
    fn episode(&mut self, e: &uspc_store::EpisodeRow) -> Result<(), ExportError> {
        let (step, ms) = (e.episode.env_step, e.ended_ms);
        self.file
            .append(&summary_event(step, ms, episode_scalars(e)))?;
        self.events += 1;
        let kind = episode_kind(e);
        let round = match kind {
            "eval" => self.rounds[0].push(kind, e),
            "eval_shielded" => self.rounds[1].push(kind, e),
            _ => None,
        };
        if let Some(scalars) = round {
            self.file.append(&summary_event(step, ms, scalars))?;
            self.events += 1;
        }
        Ok(())
    }
}

/// `dir` joined with the run's name, segment by segment, each kept to `[A-Za-z0-9._-]` and
/// never `.` or `..`, so no name reaches outside `dir`.
pub(crate) fn run_dir(dir: &Path, name: &str) -> PathBuf {
    let mut out = dir.to_path_buf();
    for seg in name.split('/') {
        let clean: String = seg
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        out.push(if clean.chars().all(|c| c == '.') {
            format!("_{clean}")
        } else {
            clean
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_names_stay_inside_the_log_dir() {
        let d = Path::new("/logs");
        for (name, want) in [
            (
                "builtin/toy-1d/td3/base/s0",
                "/logs/builtin/toy-1d/td3/base/s0",
            ),
            ("my run", "/logs/my_run"),
            ("../../etc", "/logs/_../_../etc"),
            ("a//b", "/logs/a/_/b"),
            ("/abs", "/logs/_/abs"),
            ("λ=1", "/logs/__1"),
        ] {
            assert_eq!(run_dir(d, name), PathBuf::from(want), "{name}");
        }
    }
}
