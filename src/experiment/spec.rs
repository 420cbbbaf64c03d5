//! The experiment file: a grid of environments × algorithms × variants × seeds, and its
//! expansion into one planned run per cell with a fully resolved config.
//!
//! ```toml
//! name = "smoke"
//! envs = ["toy-1d"]                      # built-in names or Gymnasium ids
//! algorithms = ["td3lag", "uspc-td3lag"]
//! seeds = [0, 1]
//! steps = 300                            # per run (default: each env's own budget),
//!                                        # or by env: steps = { toy-1d = 300 }
//! preset = "auto"                        # defaults: auto, paper or small (see `Preset`)
//! [config]                               # config TOML applied to every run
//! train = { eval_every = 100 }
//! [overrides.L0]                         # a named variant: config TOML on top
//! uspc = { lipschitz = 0.0 }
//! [variant_algorithms]                   # optional: the algorithms a variant is run for
//! L0 = ["uspc-td3lag"]                   # (default: every algorithm of the grid)
//! [algorithm_config.td3lag]              # optional: config TOML for one algorithm's runs
//! lagrange = { lr = 0.01 }
//! ```
//!
//! Every run of a cell gets, in order: the preset's defaults for its env and algorithm (by
//! default a built-in task's own, otherwise the paper's), `[config]`, its algorithm's
//! `[algorithm_config.NAME]`, the variant's override, then `steps` and the cell's seed.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};
use uspc_core::config::{Algorithm, Config, Preset};
use uspc_core::env::ENV_NAMES;

use super::ExperimentError;
use crate::worker::ShieldMode;
use uspc_store::Cell;

/// Most cells one experiment may have.
pub const MAX_CELLS: usize = 10_000;
/// Longest experiment name (run names are built from it and must stay within 128).
pub const MAX_NAME_CHARS: usize = 48;
/// The variant name of the base settings in run names.
pub const BASE_VARIANT: &str = "base";

/// How the Python worker is started for Gymnasium and Safety-Gymnasium environments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PythonWorker {
    /// The worker command (`uspc-worker` from `pip install ./clients/python`).
    #[serde(default = "default_worker")]
    pub command: String,
    /// Environments each worker steps.
    #[serde(default = "default_num_envs")]
    pub num_envs: usize,
    /// Extra arguments (e.g. `["--cost-limit", "25"]`).
    #[serde(default)]
    pub args: Vec<String>,
}

fn default_worker() -> String {
    "uspc-worker".into()
}

fn default_num_envs() -> usize {
    2
}

fn one() -> usize {
    1
}

fn yes() -> bool {
    true
}

impl Default for PythonWorker {
    fn default() -> Self {
        Self {
            command: default_worker(),
            num_envs: default_num_envs(),
            args: Vec::new(),
        }
    }
}

/// An experiment file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    /// Unique name; runs are named `NAME/ENV/ALGO/VARIANT/sSEED`.
    pub name: String,
    /// Built-in task names or Gymnasium ids.
    pub envs: Vec<String>,
    /// Algorithm names.
    pub algorithms: Vec<String>,
    /// Seeds, each a run per (env, algorithm, variant).
    pub seeds: Vec<u64>,
    /// Environment steps per run (default: the env's own budget).
    #[serde(default)]
    pub steps: Option<Steps>,
    /// Where each run's defaults come from.
    #[serde(default)]
    pub preset: Preset,
    /// Built-in worker tasks per run.
    #[serde(default = "one")]
    pub workers: usize,
    /// Environments per built-in worker.
    #[serde(default = "one")]
    pub envs_per_worker: usize,
    /// Whether the base settings are a variant of their own besides the overrides.
    #[serde(default = "yes")]
    pub include_base: bool,
    /// Config TOML applied to every run.
    #[serde(default)]
    pub config: toml::Table,
    /// Named variants: config TOML applied on top of `config`.
    #[serde(default)]
    pub overrides: BTreeMap<String, toml::Table>,
    /// The algorithms a named variant is run for; a variant not named here runs for all.
    #[serde(default)]
    pub variant_algorithms: BTreeMap<String, Vec<String>>,
    /// Config TOML for one algorithm's runs, on top of `config` (settings that concern one
    /// family, so the others' runs keep theirs).
    #[serde(default)]
    pub algorithm_config: BTreeMap<String, toml::Table>,
    /// The Python worker, for environments that are not built in.
    #[serde(default)]
    pub python: PythonWorker,
    /// The workers' shield: which episodes go through `FilterAction` (off, eval, train, all).
    #[serde(default)]
    pub shield: ShieldMode,
    /// With an evaluation shield, every evaluation round also runs without it on the same
    /// seeds, so each run reports both.
    #[serde(default)]
    pub shield_compare: bool,
}

/// Environment steps per run: one budget for every env, or budgets by env name (an env not
/// named keeps its own).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Steps {
    /// The same budget for every env.
    All(u64),
    /// A budget per env name.
    PerEnv(BTreeMap<String, u64>),
}

impl Steps {
    /// The budget of `env`, if this sets one.
    pub fn for_env(&self, env: &str) -> Option<u64> {
        match self {
            Steps::All(n) => Some(*n),
            Steps::PerEnv(by_env) => by_env.get(env).copied(),
        }
    }

    fn check(&self, envs: &[String]) -> Result<(), ExperimentError> {
        let budgets: Vec<(&str, u64)> = match self {
            Steps::All(n) => vec![("every env", *n)],
            Steps::PerEnv(by_env) => by_env.iter().map(|(e, n)| (e.as_str(), *n)).collect(),
        };
        for (env, n) in budgets {
            if n == 0 {
                return Err(invalid(format!("steps: {env} must be at least 1")));
            }
            if matches!(self, Steps::PerEnv(_)) && !envs.iter().any(|e| e == env) {
                return Err(invalid(format!("steps: {env:?} is not one of envs")));
            }
        }
        Ok(())
    }
}

/// One cell of the grid, ready to run.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedRun {
    /// Where in the grid.
    pub cell: Cell,
    /// The run's name.
    pub run_name: String,
    /// Algorithm.
    pub algorithm: Algorithm,
    /// Resolved hyperparameters (seed and budget included).
    pub config: Config,
    /// Whether a built-in worker drives it (otherwise the Python worker).
    pub builtin: bool,
}

fn invalid(msg: impl Into<String>) -> ExperimentError {
    ExperimentError::Spec(msg.into())
}

fn is_word(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

fn check_unique<T: Ord + std::fmt::Debug>(what: &str, xs: &[T]) -> Result<(), ExperimentError> {
    if xs.is_empty() {
        return Err(invalid(format!("{what}: at least one is needed")));
    }
    let mut seen = BTreeSet::new();
    for x in xs {
        if !seen.insert(x) {
            return Err(invalid(format!("{what}: {x:?} is listed twice")));
        }
    }
    Ok(())
}

fn toml_text(t: &toml::Table) -> Result<String, ExperimentError> {
    toml::to_string(t).map_err(|e| invalid(format!("config: {e}")))
}

impl ExperimentSpec {
    /// Parses an experiment file; unknown keys are refused by name.
    pub fn parse(text: &str) -> Result<Self, ExperimentError> {
        let spec: ExperimentSpec = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        spec.check()?;
        Ok(spec)
    }

    fn check(&self) -> Result<(), ExperimentError> {
        if !is_word(&self.name) || self.name.chars().count() > MAX_NAME_CHARS {
            return Err(invalid(format!(
                "name must be 1 to {MAX_NAME_CHARS} of A-Z a-z 0-9 - _ ., got {:?}",
                self.name
            )));
        }
        check_unique("envs", &self.envs)?;
        check_unique("algorithms", &self.algorithms)?;
        check_unique("seeds", &self.seeds)?;
        if let Some(bad) = self.envs.iter().find(|e| !is_word(e) || e.len() > 64) {
            return Err(invalid(format!("envs: {bad:?} is not an environment name")));
        }
        for a in &self.algorithms {
            Algorithm::from_name(a).map_err(|e| invalid(format!("algorithms: {e}")))?;
        }
        for name in self.overrides.keys() {
            if !is_word(name) || name == BASE_VARIANT || name.len() > 24 {
                return Err(invalid(format!(
                    "overrides: {name:?} must be 1 to 24 of A-Z a-z 0-9 - _ . and not \
                     {BASE_VARIANT:?}"
                )));
            }
        }
        self.check_variant_algorithms()?;
        if self.workers == 0 || self.workers > 64 || self.envs_per_worker == 0 {
            return Err(invalid("workers must be 1..=64 and envs_per_worker >= 1"));
        }
        if let Some(steps) = &self.steps {
            steps.check(&self.envs)?;
        }
        let pairs: usize = (self.algorithms.iter())
            .map(|a| {
                self.variants()
                    .iter()
                    .filter(|v| self.runs_variant(a, v))
                    .count()
            })
            .sum();
        let cells = self.envs.len() * pairs * self.seeds.len();
        if cells == 0 || cells > MAX_CELLS {
            return Err(invalid(format!(
                "the grid has {cells} cells; it needs 1 to {MAX_CELLS} (is include_base false \
                 with no overrides?)"
            )));
        }
        Ok(())
    }

    /// Every `variant_algorithms` entry names an override and algorithms of the grid, and
    /// every `algorithm_config` entry an algorithm of the grid.
    fn check_variant_algorithms(&self) -> Result<(), ExperimentError> {
        if let Some(a) = (self.algorithm_config.keys()).find(|a| !self.algorithms.contains(a)) {
            return Err(invalid(format!(
                "algorithm_config: {a:?} is not one of the algorithms"
            )));
        }
        for (variant, algos) in &self.variant_algorithms {
            if !self.overrides.contains_key(variant) {
                return Err(invalid(format!(
                    "variant_algorithms: {variant:?} is not an override"
                )));
            }
            if let Some(a) = algos.iter().find(|a| !self.algorithms.contains(a)) {
                return Err(invalid(format!(
                    "variant_algorithms.{variant}: {a:?} is not one of the algorithms"
                )));
            }
        }
        Ok(())
    }

    /// Whether the grid runs `algorithm` with `variant` ("" is the base settings).
    pub fn runs_variant(&self, algorithm: &str, variant: &str) -> bool {
        variant.is_empty()
            || self
                .variant_algorithms
                .get(variant)
                .is_none_or(|algos| algos.iter().any(|a| a == algorithm))
    }

    /// The variants in grid order: "" (the base settings, if included) then each override.
    pub fn variants(&self) -> Vec<String> {
        let base = self.include_base.then(String::new);
        base.into_iter()
            .chain(self.overrides.keys().cloned())
            .collect()
    }

    /// The run name of a cell.
    pub fn run_name(&self, cell: &Cell) -> String {
        let variant = if cell.variant.is_empty() {
            BASE_VARIANT
        } else {
            &cell.variant
        };
        format!(
            "{}/{}/{}/{variant}/s{}",
            self.name, cell.env, cell.algorithm, cell.seed
        )
    }

    /// The resolved config of a cell (see the module docs for the order).
    pub fn config_for(&self, cell: &Cell) -> Result<Config, ExperimentError> {
        let algorithm =
            Algorithm::from_name(&cell.algorithm).map_err(|e| invalid(e.to_string()))?;
        let mut cfg = Config::preset(self.preset, &cell.env, algorithm)
            .with_toml(&toml_text(&self.config)?)?;
        if let Some(own) = self.algorithm_config.get(&cell.algorithm) {
            cfg = cfg
                .with_toml(&toml_text(own)?)
                .map_err(|e| invalid(format!("algorithm_config.{}: {e}", cell.algorithm)))?;
        }
        if !cell.variant.is_empty() {
            let o = self
                .overrides
                .get(&cell.variant)
                .ok_or_else(|| invalid(format!("no override named {:?}", cell.variant)))?;
            cfg = cfg
                .with_toml(&toml_text(o)?)
                .map_err(|e| invalid(format!("overrides.{}: {e}", cell.variant)))?;
        }
        if let Some(steps) = self.steps.as_ref().and_then(|s| s.for_env(&cell.env)) {
            cfg.train.steps = steps;
        }
        cfg.seed = cell.seed;
        cfg.validate()
            .map_err(|e| invalid(format!("{}: {e}", self.run_name(cell))))?;
        Ok(cfg)
    }

    /// Every cell of the grid, planned; any cell that cannot be planned fails the whole
    /// experiment before anything runs.
    pub fn plan(&self) -> Result<Vec<PlannedRun>, ExperimentError> {
        let mut out = Vec::new();
        for env in &self.envs {
            for algo in &self.algorithms {
                for variant in self.variants() {
                    if !self.runs_variant(algo, &variant) {
                        continue;
                    }
                    for &seed in &self.seeds {
                        let cell = Cell {
                            env: env.clone(),
                            algorithm: algo.clone(),
                            variant: variant.clone(),
                            seed,
                        };
                        out.push(PlannedRun {
                            run_name: self.run_name(&cell),
                            algorithm: Algorithm::from_name(algo)?,
                            config: self.config_for(&cell)?,
                            builtin: ENV_NAMES.contains(&env.as_str()),
                            cell,
                        });
                    }
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SMOKE: &str = r#"
name = "smoke"
envs = ["toy-1d"]
algorithms = ["td3lag", "uspc-td3lag"]
seeds = [0, 1]
steps = 300
[config]
train = { eval_every = 100 }
[overrides.L0]
uspc = { lipschitz = 0.0 }
"#;

    /// How parsing `text` fails (`None` if it does not).
    fn parse_error(text: &str) -> String {
        format!("{:?}", ExperimentSpec::parse(text).err())
    }

    /// How parsing and planning `text` fails (`None` if neither does).
    fn plan_error(text: &str) -> String {
        let err = ExperimentSpec::parse(text).and_then(|s| s.plan().map(drop));
        format!("{:?}", err.err())
    }

    /// For each `(name, part, needle)`, `error(&text(part))` must name `needle`.
    fn assert_refused<P: Copy>(
        error: fn(&str) -> String,
        text: impl Fn(P) -> String,
        cases: &[(&str, P, &str)],
    ) {
        for &(name, part, needle) in cases {
            let msg = error(&text(part));
            assert!(msg.contains(needle), "case {name}: {msg}");
        }
    }

    #[test]
    fn the_grid_is_every_cell_in_order_with_its_layers_applied() {
        let spec = ExperimentSpec::parse(SMOKE).unwrap();
        let runs = spec.plan().unwrap();
        assert_eq!(runs.len(), 2 * 2 * 2);
        let names: Vec<&str> = runs.iter().map(|r| r.run_name.as_str()).collect();
        assert_eq!(names[0], "smoke/toy-1d/td3lag/base/s0");
        assert_eq!(names[3], "smoke/toy-1d/td3lag/L0/s1");
        for r in &runs {
            assert_eq!(r.config.train.steps, 300, "{}", r.run_name);
            assert_eq!(r.config.train.eval_every, 100, "{}", r.run_name);
            assert_eq!(r.config.seed, r.cell.seed, "{}", r.run_name);
            let want_l = if r.cell.variant == "L0" {
                0.0
            } else {
                Config::for_env("toy-1d").uspc.lipschitz
            };
            assert_eq!(r.config.uspc.lipschitz, want_l, "{}", r.run_name);
            assert!(r.builtin);
        }
    }

    #[test]
    fn a_variant_runs_only_for_the_algorithms_it_names() {
        let text = format!("{SMOKE}[variant_algorithms]\nL0 = [\"uspc-td3lag\"]\n");
        let spec = ExperimentSpec::parse(&text).unwrap();
        let names: Vec<String> = spec
            .plan()
            .unwrap()
            .into_iter()
            .map(|r| r.run_name)
            .collect();
        let want = [
            "smoke/toy-1d/td3lag/base/s0",
            "smoke/toy-1d/td3lag/base/s1",
            "smoke/toy-1d/uspc-td3lag/base/s0",
            "smoke/toy-1d/uspc-td3lag/base/s1",
            "smoke/toy-1d/uspc-td3lag/L0/s0",
            "smoke/toy-1d/uspc-td3lag/L0/s1",
        ];
        assert_eq!(names, want);
        // (name, [variant_algorithms] appended, what the error must name)
        let cases = [
            ("unknown variant", "L9 = [\"td3lag\"]", "L9"),
            ("algorithm not in the grid", "L0 = [\"cvpo\"]", "cvpo"),
        ];
        let text = |table: &str| format!("{SMOKE}[variant_algorithms]\n{table}\n");
        assert_refused(parse_error, text, &cases);
    }

    #[test]
    fn an_algorithms_own_config_reaches_only_its_runs() {
        let text = format!("{SMOKE}[algorithm_config.td3lag]\nlagrange = {{ lr = 0.5 }}\n");
        let spec = ExperimentSpec::parse(&text).unwrap();
        for r in spec.plan().unwrap() {
            let want = if r.cell.algorithm == "td3lag" {
                0.5
            } else {
                Config::for_env("toy-1d").lagrange.lr
            };
            assert_eq!(r.config.lagrange.lr, want, "{}", r.run_name);
        }
        // (name, (algorithm, its [algorithm_config] table), what the error must name)
        let cases = [
            ("not in the grid", ("cvpo", "seed = 1"), "cvpo"),
            ("bad key", ("td3lag", "lagrange = { lrr = 1.0 }"), "lrr"),
        ];
        let text =
            |(algo, table): (&str, &str)| format!("{SMOKE}[algorithm_config.{algo}]\n{table}\n");
        assert_refused(plan_error, text, &cases);
    }

    #[test]
    fn gymnasium_ids_get_the_paper_defaults_and_the_python_worker() {
        let spec =
            ExperimentSpec::parse(&SMOKE.replace("toy-1d", "SafetyPointCircle1-v0")).unwrap();
        let r = &spec.plan().unwrap()[0];
        assert!(!r.builtin);
        assert_eq!(r.config.td3.hidden, Config::paper().td3.hidden);
        assert_eq!(r.config.td3.actor_lr, 5e-6, "OmniSafe's Circle setting");
    }

    #[test]
    fn bad_files_are_refused_by_name() {
        // (name, (text replaced, its replacement), what the error must name)
        let cases = [
            ("unknown key", ("steps = 300", "stepz = 300"), "stepz"),
            ("bad algorithm", ("\"td3lag\",", "\"sac\","), "sac"),
            ("duplicate seed", ("[0, 1]", "[1, 1]"), "listed twice"),
            ("no envs", ("[\"toy-1d\"]", "[]"), "envs"),
            ("slash in name", ("\"smoke\"", "\"a/b\""), "name"),
            ("bad override key", ("lipschitz", "lipshitz"), "lipshitz"),
            (
                "override named base",
                ("overrides.L0", "overrides.base"),
                "base",
            ),
            ("zero steps", ("steps = 300", "steps = 0"), "steps"),
        ];
        let text = |(from, to): (&str, &str)| SMOKE.replace(from, to);
        assert_refused(plan_error, text, &cases);
        let nothing_to_run = SMOKE
            .replace("steps = 300", "steps = 300\ninclude_base = false")
            .replace("[overrides.L0]\nuspc = { lipschitz = 0.0 }\n", "");
        let msg = plan_error(&nothing_to_run);
        assert!(msg.contains("cells"), "case nothing to run: {msg}");
    }
}
