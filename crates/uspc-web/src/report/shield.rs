//! The shield table of `results.md`: each group's final evaluation round without and with the
//! shield (`FilterAction` before every action), for experiments run with `shield = "eval"`
//! and `shield_compare = true`.

use std::collections::BTreeMap;

use super::measures::{last_round, mean, mean_std, Stats};
use super::output::{markdown, pm};
use super::{Episode, ExperimentData, RunData};

/// One run's final round with and without the shield.
struct Paired {
    plain: [Option<f64>; 3],
    shielded: [Option<f64>; 3],
    modified_share: Option<f64>,
    mean_distance: Option<f64>,
}

/// Reward, cost and violation rate of a round.
fn round_measures<'a>(eps: impl Iterator<Item = &'a Episode> + Clone) -> [Option<f64>; 3] {
    [
        mean(eps.clone().map(|e| e.reward)),
        mean(eps.clone().map(|e| e.cost)),
        mean(eps.map(|e| f64::from(u8::from(e.violated)))),
    ]
}

fn paired(run: &RunData) -> Option<Paired> {
    let shielded = last_round(&run.eval_shielded, run.eval_round, |e| e.episode.env_step);
    if shielded.is_empty() {
        return None;
    }
    let plain = last_round(&run.eval, run.eval_round, |e| e.env_step);
    Some(Paired {
        plain: round_measures(plain.iter()),
        shielded: round_measures(shielded.iter().map(|e| &e.episode)),
        modified_share: mean(shielded.iter().map(|e| e.modified_share)),
        mean_distance: mean(shielded.iter().map(|e| e.mean_distance)),
    })
}

fn stats(runs: &[Paired], f: impl Fn(&Paired) -> Option<f64>) -> Stats {
    let xs: Vec<f64> = runs.iter().filter_map(f).collect();
    mean_std(&xs)
}

/// The Markdown section, or `None` when no run has shielded evaluation episodes.
pub fn shield_markdown(data: &ExperimentData) -> Option<String> {
    let mut groups: BTreeMap<(String, String, String), Vec<Paired>> = BTreeMap::new();
    let mut order = Vec::new();
    for run in &data.runs {
        let Some(p) = paired(run) else { continue };
        let key = (
            run.cell.env.clone(),
            run.cell.algorithm.clone(),
            run.cell.variant.clone(),
        );
        if !groups.contains_key(&key) {
            order.push(key.clone());
        }
        groups.entry(key).or_default().push(p);
    }
    if groups.is_empty() {
        return None;
    }
    let mut rows = vec![[
        "env",
        "algorithm",
        "variant",
        "seeds",
        "eval reward",
        "eval reward, shield",
        "eval cost",
        "eval cost, shield",
        "eval violation",
        "eval violation, shield",
        "actions changed",
        "mean move",
    ]
    .map(String::from)
    .to_vec()];
    for key in order {
        let Some(runs) = groups.get(&key) else {
            continue;
        };
        let variant = if key.2.is_empty() {
            "base".into()
        } else {
            key.2
        };
        let mut row = vec![key.0, key.1, variant, runs.len().to_string()];
        for m in 0..3 {
            row.push(pm(&stats(runs, |p| p.plain[m])));
            row.push(pm(&stats(runs, |p| p.shielded[m])));
        }
        row.push(pm(&stats(runs, |p| p.modified_share)));
        row.push(pm(&stats(runs, |p| p.mean_distance)));
        rows.push(row);
    }
    Some(format!(
        "\n## Evaluation without and with the shield\n\n\
         The final evaluation round of each run, deterministic policy, run twice: as is, and with \
         every action passed through `FilterAction` (the nearest action the run's learned \
         surrogate certifies, margin 0). Mean ± std over seeds. \"Actions changed\" is the share \
         of shielded actions the filter moved; \"mean move\" the mean L2 distance of a moved \
         action. Certified means certified by the learned networks, not safe in the real \
         system.\n\n{}",
        markdown(&rows)
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::ShieldedEpisode;

    fn ep(reward: f64, cost: f64, violated: bool) -> Episode {
        Episode {
            reward,
            cost,
            violated,
            env_step: 100,
        }
    }

    fn run(seed: u64, shielded_cost: f64) -> RunData {
        RunData {
            eval_round: Some(2),
            // An older round, then the final one.
            eval: vec![ep(9.0, 9.0, true), ep(1.0, 1.0, true), ep(3.0, 0.0, false)],
            eval_shielded: [0.5, 0.0]
                .iter()
                .map(|m| ShieldedEpisode {
                    episode: ep(1.0, shielded_cost, false),
                    modified_share: *m,
                    mean_distance: 2.0 * m,
                })
                .collect(),
            ..RunData::for_test("uspc-td3lag", seed, 0.1)
        }
    }

    #[test]
    fn the_table_pairs_each_final_round_with_its_shielded_twin() {
        let data = ExperimentData {
            name: "s".into(),
            spec: serde_json::json!({}),
            runs: vec![run(0, 0.0), run(1, 0.2)],
            base_of: |_| None,
        };
        let md = shield_markdown(&data).expect("a table");
        let row = md.lines().find(|l| l.starts_with("| toy-1d")).unwrap();
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        // env, algorithm, variant, seeds, then reward / shielded, cost / shielded, ...
        assert_eq!(cells[4], "2", "{row}");
        assert_eq!(
            cells[5], "2 ± 0",
            "final-round reward without the shield: {row}"
        );
        assert_eq!(cells[8], "0.100 ± 0.141", "shielded cost over seeds: {row}");
        assert_eq!(
            cells[9], "0.500 ± 0",
            "violation rate of the final round: {row}"
        );
        assert_eq!(cells[11], "0.250 ± 0", "share changed: {row}");
    }

    #[test]
    fn experiments_without_a_shield_get_no_table() {
        let mut r = run(0, 0.0);
        r.eval_shielded.clear();
        let data = ExperimentData {
            name: "s".into(),
            spec: serde_json::json!({}),
            runs: vec![r],
            base_of: |_| None,
        };
        assert!(shield_markdown(&data).is_none());
    }
}
