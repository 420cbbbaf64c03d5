//! Shared helpers of the service tests: a real server on loopback port 0 with a real SQLite
//! file, clients, and small runs of the built-in toy task.

#![allow(dead_code)]

use std::path::Path;
use std::time::Duration;

use uspc::worker::{self, Client};
use uspc_server::proto;
use uspc_server::server::{RunningServer, ServeOptions};
use uspc_server::service::learner_thread::CheckpointPolicy;

/// Small and fast: learns within a few hundred steps on toy-1d.
pub const SMALL: &str = "[train]
steps = 600
start_steps = 100
update_after = 100
batch_size = 32
buffer_capacity = 5000
eval_every = 200
eval_episodes = 5
max_ahead = 50
[td3]
hidden = [32, 32]
[uspc]
ssn_hidden = [32, 32]
ensemble_size = 3
k_loc = 4
k_glob = 4
";

pub fn options(dir: &Path) -> ServeOptions {
    let mut o = ServeOptions::local(dir.join("uspc.db"), dir.join("data"));
    o.checkpoints = CheckpointPolicy {
        every_updates: 100,
        every: Duration::ZERO,
    };
    o
}

pub async fn start(dir: &Path) -> RunningServer {
    uspc_server::server::start(options(dir))
        .await
        .expect("server starts")
}

pub async fn client(server: &RunningServer) -> Client {
    worker::connect(&format!("http://{}", server.grpc_addr), None)
        .await
        .expect("connects")
}

pub fn toy_spec() -> proto::EnvSpec {
    let env = uspc_core::env::make("toy-1d", 0).expect("env");
    worker::env_spec(env.as_ref())
}

pub fn create_req(name: &str, algo: &str, config: &str) -> proto::CreateRunRequest {
    proto::CreateRunRequest {
        name: name.into(),
        algorithm: algo.into(),
        env: Some(toy_spec()),
        config_toml: config.into(),
        seed: Some(7),
        get_if_exists: false,
        preset: String::new(),
    }
}

/// The next batch number of `worker` on `run`: 1, 2, 3, ... (the server refuses gaps). Counted
/// per test thread, where each test builds its batches, so tests that share names never
/// interleave their sequences.
pub fn next_seq(run: &str, worker: &str) -> u64 {
    thread_local! {
        static SEQS: std::cell::RefCell<std::collections::HashMap<(String, String), u64>> =
            Default::default();
    }
    SEQS.with(|s| {
        let mut s = s.borrow_mut();
        let n = s.entry((run.to_string(), worker.to_string())).or_insert(0);
        *n += 1;
        *n
    })
}

/// A one-transition toy-1d batch: observation `s`, action `a`, its own episode, a fresh seq.
pub fn toy_batch(run: &str, worker: &str, episode: u64, s: f32, a: f32) -> proto::TransitionBatch {
    proto::TransitionBatch {
        run: run.into(),
        worker_id: worker.into(),
        episode_id: vec![episode],
        obs: vec![s],
        action: vec![a],
        reward: vec![a],
        costs: vec![(a > 0.5 * s) as u8 as f32],
        next_obs: vec![s],
        terminated: vec![true],
        truncated: vec![false],
        eval: vec![],
        model_version: None,
        seq: next_seq(run, worker),
        ..Default::default()
    }
}

/// Sends batches on one stream and returns the acks (or the status that ended it).
pub async fn send_all(
    client: &mut Client,
    batches: Vec<proto::TransitionBatch>,
) -> Result<Vec<proto::TransitionAck>, tonic::Status> {
    let n = batches.len();
    let mut acks = client
        .stream_transitions(tokio_stream::iter(batches))
        .await?
        .into_inner();
    let mut out = Vec::with_capacity(n);
    while let Some(a) = acks.message().await? {
        out.push(a);
    }
    Ok(out)
}

pub async fn get_run(client: &mut Client, name: &str) -> proto::Run {
    client
        .get_run(proto::RunRef { run: name.into() })
        .await
        .expect("get run")
        .into_inner()
}

/// Polls until `pred` holds for the run (bounded: 60 s).
pub async fn wait_run(
    client: &mut Client,
    name: &str,
    pred: impl Fn(&proto::Run) -> bool,
) -> proto::Run {
    for _ in 0..1200 {
        let r = get_run(client, name).await;
        if pred(&r) {
            return r;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!(
        "run {name} never reached the expected state: {:?}",
        get_run(client, name).await
    );
}

/// A real server on loopback with its own SQLite file and data directory, and a client:
/// zero2prod's `spawn_app`. Dropping it deletes the directory; call `shutdown` to stop the
/// server cleanly first.
pub struct TestApp {
    /// The server.
    pub server: RunningServer,
    /// A client connected to it.
    pub client: Client,
    /// Holds the database and data directory.
    pub dir: tempfile::TempDir,
}

impl TestApp {
    /// A server with the test defaults of [`options`].
    pub async fn spawn() -> Self {
        Self::spawn_with(|_| {}).await
    }

    /// A server with the test defaults, edited by `edit`.
    pub async fn spawn_with(edit: impl FnOnce(&mut ServeOptions)) -> Self {
        let dir = tempfile::tempdir().expect("temp dir");
        let mut opts = options(dir.path());
        edit(&mut opts);
        let server = uspc_server::server::start(opts)
            .await
            .expect("server starts");
        let client = client(&server).await;
        TestApp {
            server,
            client,
            dir,
        }
    }

    /// Creates a toy-1d run, which must succeed.
    pub async fn create(&mut self, name: &str, algo: &str, config: &str) -> proto::Run {
        self.client
            .create_run(create_req(name, algo, config))
            .await
            .expect("run created")
            .into_inner()
    }

    /// Sends batches on one stream: the acks, or the status that ended it.
    pub async fn send(
        &mut self,
        batches: Vec<proto::TransitionBatch>,
    ) -> Result<Vec<proto::TransitionAck>, tonic::Status> {
        send_all(&mut self.client, batches).await
    }

    /// The run's wire message, which must exist.
    pub async fn run(&mut self, name: &str) -> proto::Run {
        get_run(&mut self.client, name).await
    }

    /// A second handle on the server's SQLite file, to check what reached it.
    pub async fn store(&self) -> uspc_store::Store {
        uspc_store::Store::open(self.dir.path().join("uspc.db"))
            .await
            .expect("store opens")
    }

    /// Stops the server cleanly.
    pub async fn shutdown(self) {
        self.server.shutdown().await.expect("clean shutdown");
    }
}
