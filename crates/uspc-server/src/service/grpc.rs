//! The `uspc.v1.Uspc` tonic service: thin handlers that unpack a request, call the registry,
//! ingest or query code, and pack the answer with `convert`. No domain logic lives here.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use super::convert;
use super::error::{ServiceError, ServiceResult};
use super::learner_thread::Control;
use super::registry::{Registry, RunHandle};
use super::{episode_media, episode_replay, filter, ingest, query};
use crate::proto;
use uspc_store::RunStatus;

/// The `uspc.v1.Uspc` service.
#[derive(Clone)]
pub struct UspcService {
    reg: Arc<Registry>,
}

impl UspcService {
    /// Serves `reg`.
    pub fn new(reg: Arc<Registry>) -> Self {
        Self { reg }
    }

    /// A pause or resume: `cmd` when the run is in `from`, nothing when it is in `to` already.
    async fn transition(
        &self,
        name: &str,
        (from, to, verb): (RunStatus, RunStatus, &str),
        cmd: fn(tokio::sync::oneshot::Sender<()>) -> Control,
    ) -> ServiceResult<proto::Run> {
        let run = self.reg.require_loaded(name).await?;
        match run.shared.status() {
            s if s == from => run.command(cmd).await?,
            s if s == to => {}
            s => {
                return Err(ServiceError::FailedPrecondition(format!(
                    "run {name:?} is {} and cannot be {verb}",
                    s.as_str()
                )))
            }
        }
        self.reg.run_by_name(name).await
    }

    async fn stop(&self, run: &RunHandle) -> ServiceResult<()> {
        if matches!(run.shared.status(), RunStatus::Running | RunStatus::Paused) {
            run.command(Control::Stop).await??;
        }
        Ok(())
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

fn reply<T>(r: ServiceResult<T>) -> Result<Response<T>, Status> {
    r.map(Response::new).map_err(Status::from)
}

#[tonic::async_trait]
impl proto::uspc_server::Uspc for UspcService {
    async fn create_run(
        &self,
        req: Request<proto::CreateRunRequest>,
    ) -> Result<Response<proto::Run>, Status> {
        if self.reg.shutting_down() {
            return Err(Status::unavailable("server is shutting down"));
        }
        reply(self.reg.create_run(req.into_inner()).await)
    }

    async fn get_run(&self, req: Request<proto::RunRef>) -> Result<Response<proto::Run>, Status> {
        reply(self.reg.run_by_name(&req.get_ref().run).await)
    }

    async fn list_runs(
        &self,
        _req: Request<proto::ListRunsRequest>,
    ) -> Result<Response<proto::ListRunsResponse>, Status> {
        let runs = self.reg.list_runs().await;
        reply(runs.map(|runs| proto::ListRunsResponse { runs }))
    }

    async fn pause_run(&self, req: Request<proto::RunRef>) -> Result<Response<proto::Run>, Status> {
        let edge = (RunStatus::Running, RunStatus::Paused, "paused");
        reply(
            self.transition(&req.get_ref().run, edge, Control::Pause)
                .await,
        )
    }

    async fn resume_run(
        &self,
        req: Request<proto::RunRef>,
    ) -> Result<Response<proto::Run>, Status> {
        let edge = (RunStatus::Paused, RunStatus::Running, "resumed");
        reply(
            self.transition(&req.get_ref().run, edge, Control::Resume)
                .await,
        )
    }

    async fn stop_run(&self, req: Request<proto::RunRef>) -> Result<Response<proto::Run>, Status> {
        let name = &req.get_ref().run;
        let run = self.reg.require_loaded(name).await?;
        self.stop(&run).await?;
        reply(self.reg.run_by_name(name).await)
    }

    async fn checkpoint(
        &self,
        req: Request<proto::RunRef>,
    ) -> Result<Response<proto::CheckpointInfo>, Status> {
        let run = self.reg.require_loaded(&req.get_ref().run).await?;
        let meta = run.command(Control::Checkpoint).await?;
        reply(meta.map(|m| convert::checkpoint_info(&m)))
    }

    async fn list_checkpoints(
        &self,
        req: Request<proto::RunRef>,
    ) -> Result<Response<proto::ListCheckpointsResponse>, Status> {
        let metas = self.reg.list_checkpoints(&req.get_ref().run).await;
        reply(metas.map(|m| proto::ListCheckpointsResponse {
            checkpoints: m.iter().map(convert::checkpoint_info).collect(),
        }))
    }

    type StreamTransitionsStream = BoxStream<proto::TransitionAck>;

    async fn stream_transitions(
        &self,
        req: Request<Streaming<proto::TransitionBatch>>,
    ) -> Result<Response<Self::StreamTransitionsStream>, Status> {
        let (tx, rx) = mpsc::channel(8);
        tokio::spawn(ingest::serve_stream(self.reg.clone(), req.into_inner(), tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn act(
        &self,
        req: Request<proto::ActRequest>,
    ) -> Result<Response<proto::ActResponse>, Status> {
        let req = req.into_inner();
        let run = self.reg.require_loaded(&req.run).await?.shared.clone();
        let actions = query::act(run, req.obs, req.explore).await;
        reply(actions.map(convert::act_response))
    }

    async fn score_action(
        &self,
        req: Request<proto::ScoreRequest>,
    ) -> Result<Response<proto::ScoreResponse>, Status> {
        let req = req.into_inner();
        let run = self.reg.require_loaded(&req.run).await?.shared.clone();
        let outcome = query::score(run, req.obs, req.actions, req.actions_per_obs).await;
        reply(outcome.map(convert::score_response))
    }

    async fn filter_action(
        &self,
        req: Request<proto::FilterRequest>,
    ) -> Result<Response<proto::FilterResponse>, Status> {
        let req = req.into_inner();
        let run = self.reg.require_loaded(&req.run).await?.shared.clone();
        let opts = convert::filter_options(&req);
        let outcome = filter::filter(run, req.obs, req.actions, opts).await;
        reply(outcome.map(convert::filter_response))
    }

    async fn put_replay(
        &self,
        req: Request<proto::ReplayUpload>,
    ) -> Result<Response<proto::ReplayInfo>, Status> {
        reply(episode_replay::put(&self.reg, req.into_inner()).await)
    }

    async fn put_episode_media(
        &self,
        req: Request<Streaming<proto::MediaChunk>>,
    ) -> Result<Response<proto::MediaInfo>, Status> {
        reply(episode_media::put(&self.reg, req.into_inner()).await)
    }

    type WatchRunStream = BoxStream<proto::Progress>;

    async fn watch_run(
        &self,
        req: Request<proto::WatchRunRequest>,
    ) -> Result<Response<Self::WatchRunStream>, Status> {
        let req = req.into_inner();
        let run = self.reg.require_loaded(&req.run).await?.shared.clone();
        let every = Duration::from_millis(match req.interval_ms {
            0 => 1000,
            ms => u64::from(ms.max(50)),
        });
        let (tx, rx) = mpsc::channel(4);
        let mut shutdown = self.reg.shutdown_signal();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    _ = shutdown.changed() => return,
                }
                let p = convert::progress(&run);
                let ended = !matches!(run.status(), RunStatus::Running | RunStatus::Paused);
                if tx.send(Ok(p)).await.is_err() || ended {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}
