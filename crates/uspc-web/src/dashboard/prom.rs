//! `/metrics`: Prometheus (OpenMetrics) text built per scrape from the store, so it always
//! matches the database and needs no background task; plus a process-lifetime counter of
//! dashboard requests by route.

use std::sync::atomic::AtomicU64;

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;

use super::data::RunSummary;

/// Label set of a series: (name, value) pairs.
pub type Labels = Vec<(String, String)>;

/// Content type of the exposition.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

type GaugeFamily = Family<Labels, Gauge<f64, AtomicU64>>;

/// Dashboard requests by route template and status code, for the life of the process.
#[derive(Debug, Clone, Default)]
pub struct RequestCounter {
    family: Family<Labels, Counter>,
}

impl RequestCounter {
    /// Counts one request to `route` (a route template such as `/runs/{id}`).
    pub fn inc(&self, route: &str, status: u16) {
        self.family
            .get_or_create(&vec![
                ("route".to_string(), route.to_string()),
                ("code".to_string(), status.to_string()),
            ])
            .inc();
    }
}

/// Encodes the gauges of `runs` and the request counter as OpenMetrics text.
pub fn render(runs: &[RunSummary], requests: &RequestCounter) -> Result<String, std::fmt::Error> {
    let mut registry = Registry::default();
    let gauges = RunGauges::register(&mut registry);
    registry.register(
        "uspc_dashboard_requests",
        "Dashboard HTTP requests by route and status code",
        requests.family.clone(),
    );
    for r in runs {
        gauges.set(r);
    }
    let mut out = String::new();
    encode(&mut out, &registry)?;
    Ok(out)
}

/// Registers an empty gauge family; the exposition lists families in registration order.
fn gauge(registry: &mut Registry, name: &str, help: &str) -> GaugeFamily {
    let f = GaugeFamily::default();
    registry.register(name, help, f.clone());
    f
}

/// The per-run gauge families, filled from each run's summary.
struct RunGauges {
    env_steps: GaugeFamily,
    updates: GaugeFamily,
    episodes: GaugeFamily,
    violation: GaugeFamily,
    lambda: GaugeFamily,
    cost_limit: GaugeFamily,
    sps: GaugeFamily,
    ups: GaugeFamily,
    status: GaugeFamily,
    mean_reward: GaugeFamily,
    mean_cost: GaugeFamily,
}

impl RunGauges {
    /// Registers every family, in the order the exposition shows them.
    fn register(registry: &mut Registry) -> Self {
        let env_steps = gauge(registry, "uspc_run_env_steps", "Environment steps taken");
        let updates = gauge(registry, "uspc_run_updates", "Learner updates done");
        let episodes = gauge(
            registry,
            "uspc_run_episodes",
            "Finished episodes by kind (train or eval)",
        );
        let violation = gauge(
            registry,
            "uspc_run_violation_rate",
            "Share of episodes whose cost return exceeded the limit, by split (train or eval)",
        );
        let lambda = gauge(
            registry,
            "uspc_run_lambda",
            "Lagrange multiplier per constraint (latest metrics)",
        );
        let cost_limit = gauge(
            registry,
            "uspc_run_cost_limit",
            "Episode cost limit per constraint",
        );
        let sps = gauge(
            registry,
            "uspc_run_env_steps_per_second",
            "Environment steps per second (latest metrics)",
        );
        let ups = gauge(
            registry,
            "uspc_run_updates_per_second",
            "Learner updates per second (latest metrics)",
        );
        let status = gauge(
            registry,
            "uspc_run_status",
            "1 for the run's current status",
        );
        let mean_reward = gauge(
            registry,
            "uspc_run_mean_reward_last10",
            "Mean reward return of the last 10 training episodes",
        );
        let mean_cost = gauge(
            registry,
            "uspc_run_mean_cost_last10",
            "Mean total cost return of the last 10 training episodes",
        );
        Self {
            env_steps,
            updates,
            episodes,
            violation,
            lambda,
            cost_limit,
            sps,
            ups,
            status,
            mean_reward,
            mean_cost,
        }
    }

    /// Sets the series of run `r`, labelled by its name and algorithm.
    fn set(&self, r: &RunSummary) {
        let base: Labels = vec![
            ("run".to_string(), r.name.clone()),
            ("algorithm".to_string(), r.algorithm.clone()),
        ];
        let with = |k: &str, v: &str| {
            let mut l = base.clone();
            l.push((k.to_string(), v.to_string()));
            l
        };
        self.env_steps.get_or_create(&base).set(r.env_steps as f64);
        self.updates.get_or_create(&base).set(r.updates as f64);
        self.episodes
            .get_or_create(&with("kind", "train"))
            .set(r.episodes as f64);
        self.episodes
            .get_or_create(&with("kind", "eval"))
            .set(r.eval_episodes as f64);
        // Unknown values are left out rather than exported as NaN.
        if let Some(v) = r.violation_rate_train {
            self.violation.get_or_create(&with("split", "train")).set(v);
        }
        if let Some(v) = r.violation_rate_eval {
            self.violation.get_or_create(&with("split", "eval")).set(v);
        }
        for (i, l) in r.lambdas.iter().enumerate() {
            self.lambda
                .get_or_create(&with("constraint", &i.to_string()))
                .set(*l);
        }
        for (i, l) in r.cost_limits.iter().enumerate() {
            self.cost_limit
                .get_or_create(&with("constraint", &i.to_string()))
                .set(*l);
        }
        if let Some(v) = r.env_steps_per_sec {
            self.sps.get_or_create(&base).set(v);
        }
        if let Some(v) = r.updates_per_sec {
            self.ups.get_or_create(&base).set(v);
        }
        if let Some(v) = r.mean_reward_last10.filter(|v| v.is_finite()) {
            self.mean_reward.get_or_create(&base).set(v);
        }
        if let Some(v) = r.mean_cost_last10.filter(|v| v.is_finite()) {
            self.mean_cost.get_or_create(&base).set(v);
        }
        self.status
            .get_or_create(&with("status", &r.status))
            .set(1.0);
    }
}
