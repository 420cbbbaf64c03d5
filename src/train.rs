//! One training run of a built-in environment through the real service: the run is created
//! over gRPC, built-in workers stream to it over loopback, progress comes from `WatchRun`, and
//! the summary is read back from the run and its stored evaluation episodes. `uspc train`
//! runs this against an in-process server.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use tokio::sync::watch;
use tokio::task::JoinSet;
use tonic::Status;
use uspc_core::config::{Algorithm, Config, Preset};
use uspc_core::env::ENV_NAMES;
use uspc_core::trainer::{EvalResult, Summary};

use crate::worker::{self, ShieldOptions, WorkerError, WorkerOptions, WorkerReport};
use uspc_server::proto;
use uspc_store::{Store, StoreError};

/// What can end a training job early.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// No built-in environment has this name.
    #[error("unknown environment {0:?}; known: {known}", known = ENV_NAMES.join(", "))]
    UnknownEnv(String),
    /// The config or environment refused.
    #[error("{0}")]
    Core(#[from] uspc_core::Error),
    /// The server refused a call.
    #[error("{what}: {}", status.message())]
    Rpc {
        /// The call.
        what: String,
        /// Its status.
        status: Status,
    },
    /// A worker failed.
    #[error("worker: {0}")]
    Worker(#[from] WorkerError),
    /// Reading the run's record failed.
    #[error("store: {0}")]
    Store(#[from] StoreError),
    /// The config could not be written as TOML for the run.
    #[error("config: {0}")]
    Toml(#[from] toml::ser::Error),
    /// A worker task panicked or was cancelled.
    #[error("worker task: {0}")]
    Join(#[from] tokio::task::JoinError),
    /// The learner failed.
    #[error("run {name:?} failed: {error}")]
    RunFailed {
        /// The run.
        name: String,
        /// Its recorded error.
        error: String,
    },
}

fn rpc(what: impl Into<String>) -> impl FnOnce(Status) -> TrainError {
    let what = what.into();
    move |status| TrainError::Rpc { what, status }
}

/// What a `uspc train` config is built from, in the order the layers apply: the preset's
/// defaults for a built-in task and algorithm, a TOML file (label, text), then explicit steps
/// and seed.
#[derive(Debug, Clone, Copy)]
pub struct ConfigLayers<'a> {
    /// Built-in environment name.
    pub env: &'a str,
    /// The algorithm (the paper preset's values depend on its family).
    pub algorithm: Algorithm,
    /// Where the defaults come from.
    pub preset: Preset,
    /// A TOML file's name and text.
    pub file: Option<(&'a str, &'a str)>,
    /// `--steps`.
    pub steps: Option<u64>,
    /// `--seed`.
    pub seed: Option<u64>,
}

impl<'a> ConfigLayers<'a> {
    /// Only the preset's defaults for `env` and `algorithm`.
    pub fn new(env: &'a str, algorithm: Algorithm, preset: Preset) -> Self {
        Self {
            env,
            algorithm,
            preset,
            file: None,
            steps: None,
            seed: None,
        }
    }
}

/// The config the layers make, validated.
pub fn resolve_config(layers: &ConfigLayers) -> Result<Config, TrainError> {
    if !ENV_NAMES.contains(&layers.env) {
        return Err(TrainError::UnknownEnv(layers.env.to_string()));
    }
    let mut cfg = Config::preset(layers.preset, layers.env, layers.algorithm);
    if let Some((_, text)) = layers.file {
        cfg = cfg.with_toml(text)?;
    }
    if let Some(steps) = layers.steps {
        cfg.train.steps = steps;
    }
    if let Some(seed) = layers.seed {
        cfg.seed = seed;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// One run to train.
#[derive(Debug, Clone)]
pub struct TrainJob {
    /// Built-in environment name.
    pub env: String,
    /// Algorithm.
    pub algorithm: Algorithm,
    /// Resolved hyperparameters (seed and step budget included).
    pub config: Config,
    /// Run name.
    pub name: String,
    /// Worker tasks attached over loopback.
    pub workers: usize,
    /// Environments per worker, stepped with one batched `Act`.
    pub envs_per_worker: usize,
    /// Attach to a run of this name if it exists (an interrupted run continues from its
    /// checkpoint), instead of refusing the name.
    pub attach: bool,
    /// The evaluating worker's shield (training workers filter too when it covers training).
    pub shield: ShieldOptions,
    /// CA certificate (PEM) of an `https://` server (`uspc experiment --server --tls-ca`).
    pub tls_ca: Option<PathBuf>,
    /// Bearer token of a server that wants one.
    pub token: Option<String>,
}

/// How a job ended.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// The run's summary (as the in-process trainer reports it).
    pub summary: Summary,
    /// Whether it was cancelled before its budget (it was checkpointed and can be resumed).
    pub interrupted: bool,
}

impl TrainJob {
    /// The default run name, `ALGO-ENV-sSEED`.
    pub fn default_name(algorithm: Algorithm, env: &str, seed: u64) -> String {
        format!("{}-{env}-s{seed}", algorithm.name())
    }

    fn worker_options(&self, url: &str, i: usize) -> Result<WorkerOptions, TrainError> {
        Ok(WorkerOptions {
            server: url.to_string(),
            run: self.name.clone(),
            env: self.env.clone(),
            algorithm: self.algorithm.name().to_string(),
            config_toml: toml::to_string(&self.config)?,
            preset: String::new(),
            seed: self.config.seed,
            num_envs: self.envs_per_worker.max(1),
            steps: None,
            // A resumed job's workers start their batch numbering again, so under new ids.
            worker_id: worker::fresh_worker_id(&format!("train-worker-{i}")),
            worker_index: i as u64,
            evaluate: i == 0,
            token: self.token.clone(),
            tls_ca: self.tls_ca.clone(),
            shield: self.shield,
        })
    }

    /// Creates the run, or with `attach` finds it (the server refuses one of another
    /// algorithm or environment).
    pub async fn create(&self, client: &mut worker::Client) -> Result<proto::Run, TrainError> {
        let probe = uspc_core::env::make(&self.env, 0)?;
        let req = proto::CreateRunRequest {
            name: self.name.clone(),
            algorithm: self.algorithm.name().to_string(),
            env: Some(worker::env_spec(probe.as_ref())),
            config_toml: toml::to_string(&self.config)?,
            seed: Some(self.config.seed),
            get_if_exists: self.attach,
            preset: String::new(),
        };
        let what = format!("creating run {:?}", self.name);
        // The server refuses to attach to a run of another algorithm or environment.
        Ok(client
            .create_run(req)
            .await
            .map_err(rpc(what))?
            .into_inner())
    }

    /// A client of the server at `url` with this job's token and CA, as its workers connect.
    pub async fn connect(&self, url: &str) -> Result<worker::Client, WorkerError> {
        let (token, ca) = (self.token.as_deref(), self.tls_ca.as_deref());
        worker::connect_with_ca(url, token, ca).await
    }

    /// Trains on the server at `url` (whose record is `store`) until the run's budget is
    /// collected or `cancel` turns true, calling `on_progress` with each `WatchRun` message.
    pub async fn run(
        &self,
        url: &str,
        store: &Store,
        on_progress: impl FnMut(&proto::Progress) + Send + 'static,
        cancel: watch::Receiver<bool>,
    ) -> Result<TrainOutcome, TrainError> {
        let mut client = self.connect(url).await?;
        let run = self.create(&mut client).await?;
        self.train(client, &run, url, store, on_progress, cancel)
            .await
    }

    /// [`TrainJob::run`] for a run already created (or found) with [`TrainJob::create`].
    pub async fn train(
        &self,
        mut client: worker::Client,
        run: &proto::Run,
        url: &str,
        store: &Store,
        mut on_progress: impl FnMut(&proto::Progress) + Send + 'static,
        mut cancel: watch::Receiver<bool>,
    ) -> Result<TrainOutcome, TrainError> {
        let started = Instant::now();
        let (stop_tx, stop_rx) = watch::channel(false);
        let mut workers = JoinSet::new();
        for i in 0..self.workers.max(1) {
            let opts = self.worker_options(url, i)?;
            workers.spawn(worker::run_worker(opts, stop_rx.clone()));
        }
        let req = proto::WatchRunRequest {
            run: self.name.clone(),
            interval_ms: 200,
        };
        let mut watch = client.watch_run(req).await.map_err(rpc("watching"))?;
        let watcher = tokio::spawn(async move {
            while let Ok(Some(p)) = watch.get_mut().message().await {
                on_progress(&p);
            }
        });
        // Workers end on their own at the run's budget (after the final evaluation round).
        let interrupted = tokio::select! {
            r = join_all(&mut workers) => { r?; false }
            _ = cancelled(&mut cancel) => true,
        };
        let _ = stop_tx.send(true);
        join_all(&mut workers).await?;
        if !interrupted {
            // The learner finishes its owed updates, checkpoints and stops the run.
            wait_stopped(&mut client, &self.name).await?;
        }
        watcher.abort();
        let summary = self.summary(&mut client, store, run, started).await?;
        Ok(TrainOutcome {
            summary,
            interrupted,
        })
    }

    async fn summary(
        &self,
        client: &mut worker::Client,
        store: &Store,
        run: &proto::Run,
        started: Instant,
    ) -> Result<Summary, TrainError> {
        let name = self.name.clone();
        let r = client
            .get_run(proto::RunRef { run: name.clone() })
            .await
            .map_err(rpc("reading the run"))?
            .into_inner();
        if r.status == proto::RunStatus::Failed as i32 {
            return Err(TrainError::RunFailed {
                name,
                error: r.error,
            });
        }
        let window = self.config.train.eval_episodes.max(1);
        Ok(Summary {
            algorithm: self.algorithm.name().to_string(),
            env: self.env.clone(),
            seed: self.config.seed,
            episodes: r.episodes as usize,
            mean_reward_last10: r.mean_reward_last10,
            mean_cost_last10: r.mean_cost_last10,
            violation_rate: r.violation_rate,
            env_steps: r.env_steps,
            updates: r.updates,
            seconds: started.elapsed().as_secs_f64(),
            cost_limits: run
                .env
                .as_ref()
                .map(|e| e.cost_limits.clone())
                .unwrap_or_default(),
            lambdas: r.lambdas.clone(),
            eval: last_eval_round(store, run.id, window).await?,
        })
    }
}

/// Resolves once `cancel` is true; never, if its sender goes away without setting it.
async fn cancelled(cancel: &mut watch::Receiver<bool>) {
    while !*cancel.borrow_and_update() {
        if cancel.changed().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}

async fn join_all(
    workers: &mut JoinSet<Result<WorkerReport, WorkerError>>,
) -> Result<(), TrainError> {
    while let Some(res) = workers.join_next().await {
        res??;
    }
    Ok(())
}

async fn wait_stopped(client: &mut worker::Client, name: &str) -> Result<(), TrainError> {
    loop {
        let r = client
            .get_run(proto::RunRef { run: name.into() })
            .await
            .map_err(rpc("reading the run"))?
            .into_inner();
        if r.status != proto::RunStatus::Running as i32 {
            return Ok(());
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The latest evaluation round: the run's last `window` evaluation episodes.
pub async fn last_eval_round(
    store: &Store,
    run_id: i64,
    window: u32,
) -> Result<Option<EvalResult>, StoreError> {
    let eps = store.episodes(run_id, window, Some(true)).await?;
    if eps.is_empty() {
        return Ok(None);
    }
    let n = eps.len() as f64;
    Ok(Some(EvalResult {
        env_step: eps.iter().map(|e| e.episode.env_step).max().unwrap_or(0),
        episodes: eps.len(),
        mean_reward: eps.iter().map(|e| e.episode.reward).sum::<f64>() / n,
        mean_cost: eps
            .iter()
            .map(|e| e.episode.costs.iter().sum::<f64>())
            .sum::<f64>()
            / n,
        violation_rate: eps.iter().filter(|e| e.episode.violated).count() as f64 / n,
    }))
}

/// One config value under its (section, key); top-level keys have section "".
type Setting = ((String, String), toml::Value);

/// Flattens a config to `(section, key) -> value`; top-level keys have section "".
fn flatten(cfg: &Config) -> Result<Vec<Setting>, TrainError> {
    let table = toml::Table::try_from(cfg)?;
    let mut out = Vec::new();
    for (k, v) in table {
        match v {
            toml::Value::Table(t) => {
                out.extend(t.into_iter().map(|(k2, v2)| ((k.clone(), k2), v2)));
            }
            v => out.push(((String::new(), k), v)),
        }
    }
    Ok(out)
}

/// The resolved config of [`resolve_config`] as TOML, each value commented with the layer that
/// set it: the paper's defaults, the preset's for the task, the file, or a flag.
pub fn annotated_config(layers: &ConfigLayers) -> Result<String, TrainError> {
    let paper = Config::paper();
    let bare = ConfigLayers {
        file: None,
        steps: None,
        seed: None,
        ..*layers
    };
    let task = resolve_config(&bare)?;
    let file = resolve_config(&ConfigLayers {
        file: layers.file,
        ..bare
    })?;
    let last = resolve_config(layers)?;
    let layers = [
        (
            flatten(&task)?,
            format!("preset {} for {}", layers.preset.name(), layers.env),
        ),
        (
            flatten(&file)?,
            layers.file.map_or(String::new(), |t| t.0.to_string()),
        ),
        (flatten(&last)?, "command line".to_string()),
    ];
    let base: std::collections::HashMap<_, _> = flatten(&paper)?.into_iter().collect();
    let mut out = String::from("# The resolved config; after each value, the layer that set it.\n");
    let mut section = String::new();
    // Top-level keys first: TOML puts every key after a table header inside that table.
    let mut keys: Vec<&Setting> = layers[2].0.iter().collect();
    keys.sort_by_key(|((s, _), _)| !s.is_empty());
    for (key, value) in keys {
        let mut source = "default (uspc-core's config/ names its source)".to_string();
        let mut prev = base.get(key);
        for (layer, name) in &layers {
            let v = layer.iter().find(|(k, _)| k == key).map(|(_, v)| v);
            if v != prev {
                source.clone_from(name);
            }
            prev = v;
        }
        if key.0 != section {
            section.clone_from(&key.0);
            out.push_str(&format!("\n[{section}]\n"));
        }
        out.push_str(&format!("{} = {value}  # {source}\n", key.1));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_annotated_config_parses_and_names_each_layer() {
        let layers = ConfigLayers {
            file: Some(("my.toml", "[uspc]\nbeta = 0.5")),
            steps: Some(70),
            ..toy()
        };
        let text = annotated_config(&layers).unwrap();
        let parsed: toml::Table = text.parse().unwrap();
        let back = Config::paper().with_toml(&text).unwrap();
        assert_eq!(back, resolve_config(&layers).unwrap());
        assert_eq!(parsed["train"]["steps"].as_integer(), Some(70));
        let line = |key: &str| {
            text.lines()
                .find(|l| l.starts_with(&format!("{key} = ")))
                .unwrap_or_else(|| panic!("no {key} in {text}"))
                .to_string()
        };
        let cases = [
            ("beta", "my.toml"),
            ("steps", "command line"),
            ("lipschitz", "preset auto for toy-1d"),
            ("gamma", "default (uspc-core's config/"),
        ];
        for (key, source) in cases {
            assert!(
                line(key).ends_with(source) || line(key).contains(source),
                "{key}: {}",
                line(key)
            );
        }
    }

    #[test]
    fn config_layers_apply_in_order() {
        let c = resolve_config(&ConfigLayers {
            file: Some(("f", "seed = 3\n[train]\nsteps = 50")),
            steps: Some(70),
            ..toy()
        })
        .unwrap();
        assert_eq!(
            (c.seed, c.train.steps),
            (3, 70),
            "explicit steps beat the file"
        );
        let c = resolve_config(&ConfigLayers {
            seed: Some(9),
            ..toy()
        })
        .unwrap();
        assert_eq!(c.seed, 9);
        assert!(matches!(
            resolve_config(&ConfigLayers {
                env: "nope",
                ..toy()
            }),
            Err(TrainError::UnknownEnv(_))
        ));
        let bad_file = ConfigLayers {
            file: Some(("f", "[nope]")),
            ..toy()
        };
        assert!(resolve_config(&bad_file).is_err());
    }

    #[test]
    fn the_paper_preset_gives_a_builtin_task_the_papers_sizes() {
        let paper = resolve_config(&ConfigLayers {
            preset: Preset::Paper,
            ..toy()
        })
        .unwrap();
        assert_eq!(paper.td3.hidden, vec![256, 256]);
        assert_eq!((paper.uspc.k_loc, paper.uspc.k_glob), (32, 32));
        assert_eq!(resolve_config(&toy()).unwrap(), Config::for_env("toy-1d"));
        let text = annotated_config(&ConfigLayers {
            preset: Preset::Paper,
            algorithm: Algorithm::Cvpo,
            ..toy()
        })
        .unwrap();
        assert!(
            text.contains("estep_kl = 0.02  # preset paper for toy-1d"),
            "FSRL's training config for CVPO: {text}"
        );
    }

    fn toy() -> ConfigLayers<'static> {
        ConfigLayers::new("toy-1d", Algorithm::UspcTd3Lag, Preset::Auto)
    }
}
