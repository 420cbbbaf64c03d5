//! One connection's worth of training: an environment pool stepped with one batched `Act`,
//! its transitions sent as one batch whose ack paces the next step, evaluation rounds every
//! `eval_every` training steps, and the final round once the run's budget is collected.

use tokio::sync::watch;
use tonic::{Code, Status};
use uspc_core::config::Config;
use uspc_core::env::make;

use super::eval::{check_actions, wait_until_finished, EvalRound};
use super::replay::{self, Origin};
use super::shield::maybe_filter;
use super::stream::{Columns, EnvSlot, Sender, SharedOutbox};
use super::{is_connection_loss, Client, WorkerError, WorkerOptions, WorkerReport};
use uspc_server::proto;

/// How a session ended.
pub(super) enum Outcome {
    /// The run or this worker's step limit is done.
    Done,
    /// The connection broke; reconnect.
    Lost(Status),
    /// The run is paused; try again later.
    Paused,
}

/// Classifies a failed call of a session.
fn outcome_of(s: Status) -> Result<Outcome, WorkerError> {
    if is_connection_loss(&s) {
        return Ok(Outcome::Lost(s));
    }
    if s.code() == Code::FailedPrecondition {
        if s.message().contains("paused") {
            return Ok(Outcome::Paused);
        }
        // Stopped, failed or its budget collected: nothing more to do.
        return Ok(Outcome::Done);
    }
    Err(WorkerError::Rpc(s))
}

/// What a session works with and keeps across its loop.
struct Session<'a> {
    opts: &'a WorkerOptions,
    run: &'a proto::Run,
    cfg: Config,
    envs: Vec<EnvSlot>,
    act_dim: usize,
    sender: Sender,
    /// The worker's outbox (unacknowledged batch, replays to upload).
    outbox: SharedOutbox,
    cols: Columns,
    /// The run's training steps as of the last ack.
    env_steps_seen: u64,
    /// Training step count at which the next evaluation round is due.
    next_eval: u64,
}

fn next_episode(counter: &mut u64) -> u64 {
    *counter += 1;
    *counter
}

/// Fresh environments for a session; their seeds differ per worker and per reconnection.
fn make_pool(
    opts: &WorkerOptions,
    reconnects: u64,
    episode_counter: &mut u64,
) -> Result<Vec<EnvSlot>, WorkerError> {
    let env_seed = |i: u64| {
        opts.seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(opts.worker_index.wrapping_mul(1_000_003))
            .wrapping_add(i)
            .wrapping_add(reconnects << 20)
    };
    (0..opts.num_envs.max(1))
        .map(|i| {
            let mut env = make(&opts.env, env_seed(i as u64))?;
            let obs = env.reset();
            let episode = next_episode(episode_counter);
            Ok(EnvSlot { env, obs, episode })
        })
        .collect()
}

/// Refuses a run whose observations do not match the environment's.
fn check_pool(opts: &WorkerOptions, run: &proto::Run, envs: &[EnvSlot]) -> Result<(), WorkerError> {
    let od = run.env.as_ref().map_or(0, |e| e.obs_dim as usize);
    let got = envs[0].env.spec().obs_dim;
    if od != got {
        return Err(WorkerError::Rpc(Status::failed_precondition(format!(
            "run {:?} expects observations of size {od}, environment {} gives {got}",
            run.name, opts.env
        ))));
    }
    Ok(())
}

/// Trains on `run` until its budget, this worker's limit or `cancel`; RPC failures end the
/// session with the [`Outcome`] they mean.
pub(super) async fn session(
    opts: &WorkerOptions,
    client: &mut Client,
    run: &proto::Run,
    report: &mut WorkerReport,
    episode_counter: &mut u64,
    cancel: &mut watch::Receiver<bool>,
    outbox: &SharedOutbox,
) -> Result<Outcome, WorkerError> {
    let cfg = Config::default().with_toml(&run.config_toml)?;
    let envs = make_pool(opts, report.reconnects, episode_counter)?;
    check_pool(opts, run, &envs)?;
    let sender = match Sender::open(client, outbox).await {
        Ok((s, resent)) => {
            report.steps += resent;
            s
        }
        Err(s) => return outcome_of(s),
    };
    // Replays a lost connection left unsent.
    if let Err(s) = replay::flush(client, outbox).await {
        return outcome_of(s);
    }
    let env_steps_seen = run.env_steps;
    let next_eval = if opts.evaluate && cfg.train.eval_every > 0 {
        (env_steps_seen / cfg.train.eval_every + 1) * cfg.train.eval_every
    } else {
        u64::MAX
    };
    let mut s = Session {
        opts,
        run,
        act_dim: envs[0].env.spec().act_dim(),
        cfg,
        envs,
        sender,
        outbox: outbox.clone(),
        cols: Columns::new(&run.name, &opts.worker_id),
        env_steps_seen,
        next_eval,
    };
    match s.drive(client, report, episode_counter, cancel).await {
        Err(WorkerError::Rpc(status)) => outcome_of(status),
        other => other,
    }
}

impl Session<'_> {
    async fn drive(
        &mut self,
        client: &mut Client,
        report: &mut WorkerReport,
        episode_counter: &mut u64,
        cancel: &mut watch::Receiver<bool>,
    ) -> Result<Outcome, WorkerError> {
        let budget = self.cfg.train.steps;
        loop {
            if *cancel.borrow() || self.opts.steps.is_some_and(|s| report.steps >= s) {
                return Ok(Outcome::Done);
            }
            if self.env_steps_seen >= budget {
                if self.env_steps_seen >= self.next_eval {
                    // The final round evaluates the finished policy: wait for the learner to
                    // do its owed updates (the run stops), then evaluate.
                    wait_until_finished(client, &self.run.name, cancel).await?;
                    self.evaluate(client, episode_counter, report).await?;
                }
                return Ok(Outcome::Done);
            }
            if self.env_steps_seen >= self.next_eval {
                self.next_eval += self.cfg.train.eval_every;
                self.evaluate(client, episode_counter, report).await?;
            }
            if !self.train_step(client, report, episode_counter).await? {
                return Ok(Outcome::Done);
            }
        }
    }

    /// One evaluation round; with a compared evaluation shield, the same episodes (same
    /// environment seeds) first without the shield, then with it. Then the episodes the
    /// round keeps are uploaded as replays.
    async fn evaluate(
        &mut self,
        client: &mut Client,
        episode_counter: &mut u64,
        report: &mut WorkerReport,
    ) -> Result<(), WorkerError> {
        let shield = self.opts.shield;
        let seed_base = *episode_counter;
        let round_env_step = self.env_steps_seen;
        let mut traces = Vec::with_capacity(2);
        let mut rounds = Vec::with_capacity(2);
        if !shield.mode.eval() || shield.compare {
            rounds.push(false);
        }
        if shield.mode.eval() {
            rounds.push(true);
        }
        for shielded in rounds {
            let round = EvalRound {
                opts: self.opts,
                run: self.run,
                cfg: &self.cfg,
                shielded,
                seed_base,
            };
            let trace = round
                .run(client, &mut self.sender, episode_counter, report)
                .await?;
            traces.push(trace);
        }
        let origin = Origin {
            run: &self.run.name,
            worker_id: &self.opts.worker_id,
            round_env_step,
        };
        replay::queue(&self.outbox, replay::uploads(&origin, &traces));
        replay::flush(client, &self.outbox).await?;
        Ok(())
    }

    /// How many environments may step: never more than the run's remaining budget or this
    /// worker's limit.
    fn active(&self, report: &WorkerReport) -> usize {
        let mut room = self.cfg.train.steps.saturating_sub(self.env_steps_seen);
        if let Some(s) = self.opts.steps {
            room = room.min(s - report.steps);
        }
        (self.envs.len() as u64).min(room) as usize
    }

    /// One batched `Act`, one step of the active environments, one acknowledged batch;
    /// false when there was nothing to send.
    async fn train_step(
        &mut self,
        client: &mut Client,
        report: &mut WorkerReport,
        episode_counter: &mut u64,
    ) -> Result<bool, WorkerError> {
        let obs: Vec<f32> = self
            .envs
            .iter()
            .flat_map(|e| e.obs.iter().copied())
            .collect();
        // The shield needs the observations again; copy them only when it is on.
        let shield_obs = self.opts.shield.mode.train().then(|| obs.clone());
        let req = proto::ActRequest {
            run: self.run.name.clone(),
            obs,
            explore: true,
        };
        let resp = client.act(req).await?.into_inner();
        let ad = self.act_dim;
        check_actions(&resp.actions, self.envs.len() * ad)?;
        let (acts, moves) = maybe_filter(client, &self.run.name, shield_obs, resp.actions).await?;
        let active = self.active(report);
        let mut finished = 0u64;
        for (i, slot) in self.envs.iter_mut().enumerate().take(active) {
            let a = &acts[i * ad..(i + 1) * ad];
            let step = slot.env.step(a)?;
            let shield = moves.as_ref().map(|m| m[i]);
            self.cols
                .push(slot.episode, &slot.obs, a, &step, false, shield);
            if step.terminated || step.truncated {
                slot.obs = slot.env.reset();
                slot.episode = next_episode(episode_counter);
                finished += 1;
            } else {
                slot.obs = step.obs;
            }
        }
        if self.cols.len() == 0 {
            return Ok(false);
        }
        self.cols.note_version(resp.model_version);
        let sent = self.cols.len() as u64;
        let ack = self.sender.send(self.cols.take()).await?;
        report.steps += sent;
        report.episodes += finished;
        self.env_steps_seen = ack.env_steps;
        Ok(true)
    }
}
