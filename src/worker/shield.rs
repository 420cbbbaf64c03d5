//! The worker's shield: the policy's actions go through `FilterAction` before they reach the
//! environment, and each transition records what the shield did (sent with the batch, summed
//! per episode by the server as its interventions).

use std::fmt;
use std::str::FromStr;

use tonic::Status;

use super::Client;
use uspc_server::proto;

/// Which episodes the shield filters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ShieldMode {
    /// No shield.
    #[default]
    Off,
    /// Evaluation episodes only.
    Eval,
    /// Training episodes only.
    Train,
    /// Both.
    All,
}

impl ShieldMode {
    /// Whether training actions are filtered.
    pub fn train(self) -> bool {
        matches!(self, ShieldMode::Train | ShieldMode::All)
    }

    /// Whether evaluation actions are filtered.
    pub fn eval(self) -> bool {
        matches!(self, ShieldMode::Eval | ShieldMode::All)
    }
}

impl FromStr for ShieldMode {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "off" => Ok(ShieldMode::Off),
            "eval" => Ok(ShieldMode::Eval),
            "train" => Ok(ShieldMode::Train),
            "all" => Ok(ShieldMode::All),
            other => Err(format!(
                "unknown shield mode {other:?} (off, eval, train or all)"
            )),
        }
    }
}

impl fmt::Display for ShieldMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ShieldMode::Off => "off",
            ShieldMode::Eval => "eval",
            ShieldMode::Train => "train",
            ShieldMode::All => "all",
        })
    }
}

/// A worker's shield settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ShieldOptions {
    /// Which episodes are filtered.
    pub mode: ShieldMode,
    /// With an evaluation shield, every evaluation round also runs its episodes without it,
    /// on the same environment seeds, for a paired comparison (simulators only).
    pub compare: bool,
}

/// What the shield did to one batch of actions.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Filtered {
    /// The actions to execute, `[N, act_dim]`.
    pub actions: Vec<f32>,
    /// Per row: (modified, distance moved).
    pub moves: Vec<(bool, f32)>,
}

/// The actions to execute: `actions` themselves without a shield (`obs` is `None`), else the
/// filtered ones with what the shield did to each row.
pub(super) async fn maybe_filter(
    client: &mut Client,
    run: &str,
    obs: Option<Vec<f32>>,
    actions: Vec<f32>,
) -> Result<(Vec<f32>, Option<Vec<(bool, f32)>>), Status> {
    let Some(obs) = obs else {
        return Ok((actions, None));
    };
    let f = filter(client, run, obs, actions).await?;
    Ok((f.actions, Some(f.moves)))
}

/// Filters `actions` (one per observation) through the run's certified-action filter.
pub(super) async fn filter(
    client: &mut Client,
    run: &str,
    obs: Vec<f32>,
    actions: Vec<f32>,
) -> Result<Filtered, Status> {
    let (n_values, rows) = (actions.len(), obs.len());
    let resp = client
        .filter_action(proto::FilterRequest {
            run: run.to_string(),
            obs,
            actions,
            ..Default::default()
        })
        .await?
        .into_inner();
    let n = resp.modified.len();
    if resp.actions.len() != n_values || resp.distance.len() != n || n == 0 || rows % n != 0 {
        return Err(Status::internal(format!(
            "FilterAction answered {} actions for {n_values} proposals",
            resp.actions.len()
        )));
    }
    Ok(Filtered {
        moves: resp.modified.into_iter().zip(resp.distance).collect(),
        actions: resp.actions,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_parse_print_and_say_what_they_filter() {
        let cases = [
            ("off", ShieldMode::Off, false, false),
            ("eval", ShieldMode::Eval, false, true),
            ("train", ShieldMode::Train, true, false),
            ("all", ShieldMode::All, true, true),
        ];
        for (text, mode, train, eval) in cases {
            assert_eq!(text.parse::<ShieldMode>(), Ok(mode), "case {text}");
            assert_eq!(mode.to_string(), text, "case {text}");
            assert_eq!((mode.train(), mode.eval()), (train, eval), "case {text}");
        }
        assert!("sometimes".parse::<ShieldMode>().is_err());
    }
}
