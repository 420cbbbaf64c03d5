//! Every kind of bad request gets a clear status, and none changes anything: one table, each
//! case named, every failing case reported at once.

use tonic::{Code, Status};
use uspc_server::proto::{
    ActRequest, CreateRunRequest, FilterRequest, ReplayScene, ReplayUpload, RunRef, ScoreRequest,
    TransitionBatch,
};

use crate::common::*;

/// One request to make.
enum Call {
    Create(CreateRunRequest),
    Get(&'static str),
    Pause(&'static str),
    Act(ActRequest),
    Score(ScoreRequest),
    Filter(FilterRequest),
    Stream(Vec<TransitionBatch>),
    PutReplay(ReplayUpload),
}

/// A request and what it must get: a status code and words its message contains.
struct Case {
    name: &'static str,
    call: Call,
    code: Code,
    needle: &'static str,
}

async fn make(app: &mut TestApp, call: Call) -> Result<(), Status> {
    let c = &mut app.client;
    match call {
        Call::Create(r) => c.create_run(r).await.map(drop),
        Call::Get(run) => c.get_run(RunRef { run: run.into() }).await.map(drop),
        Call::Pause(run) => c.pause_run(RunRef { run: run.into() }).await.map(drop),
        Call::Act(r) => c.act(r).await.map(drop),
        Call::Score(r) => c.score_action(r).await.map(drop),
        Call::Filter(r) => c.filter_action(r).await.map(drop),
        Call::Stream(b) => send_all(c, b).await.map(drop),
        Call::PutReplay(r) => c.put_replay(r).await.map(drop),
    }
}

fn act(run: &str, obs: Vec<f32>) -> Call {
    Call::Act(ActRequest {
        run: run.into(),
        obs,
        explore: false,
    })
}

fn score(obs: Vec<f32>, actions: Vec<f32>) -> Call {
    Call::Score(ScoreRequest {
        run: "r".into(),
        obs,
        actions,
        actions_per_obs: 1,
    })
}

fn filter(edit: impl FnOnce(&mut FilterRequest)) -> Call {
    let mut r = FilterRequest {
        run: "r".into(),
        obs: vec![0.5],
        actions: vec![0.1],
        ..Default::default()
    };
    edit(&mut r);
    Call::Filter(r)
}

fn batch(edit: impl FnOnce(&mut TransitionBatch)) -> Call {
    let mut b = toy_batch("r", "w", 100, 0.5, 0.1);
    edit(&mut b);
    Call::Stream(vec![b])
}

/// A one-step toy-1d episode replay for run "r", edited.
fn put_replay(edit: impl FnOnce(&mut ReplayUpload)) -> Call {
    let mut r = ReplayUpload {
        run: "r".into(),
        worker_id: "w".into(),
        pick: uspc_server::proto::ReplayPick::Costliest as i32,
        scene: Some(ReplayScene {
            kind: "toy-1d".into(),
            ..Default::default()
        }),
        frame_names: vec!["state".into()],
        frames: vec![0.5, 0.5],
        actions: vec![0.1],
        rewards: vec![0.1],
        costs: vec![0.0],
        ..Default::default()
    };
    edit(&mut r);
    Call::PutReplay(r)
}

fn create(edit: impl FnOnce(&mut CreateRunRequest)) -> Call {
    let mut r = create_req("x", "td3lag", SMALL);
    edit(&mut r);
    Call::Create(r)
}

/// A second toy row appended to a one-row batch.
fn push_row(b: &mut TransitionBatch, reward: f32) {
    b.episode_id.push(101);
    b.obs.push(0.5);
    b.action.push(0.2);
    b.reward.push(reward);
    b.costs.push(0.0);
    b.next_obs.push(0.5);
    b.terminated.push(true);
    b.truncated.push(false);
}

fn cases() -> Vec<Case> {
    use Code::*;
    let case = |name, call, code, needle| Case {
        name,
        call,
        code,
        needle,
    };
    vec![
        // Run management.
        case(
            "duplicate name",
            create(|r| r.name = "r".into()),
            AlreadyExists,
            "\"r\"",
        ),
        case(
            "unknown algorithm",
            create(|r| r.algorithm = "sac".into()),
            InvalidArgument,
            "\"sac\"",
        ),
        case(
            "negative beta",
            create(|r| r.config_toml = "[uspc]\nbeta = -1.0".into()),
            InvalidArgument,
            "beta",
        ),
        case(
            "zero batch size",
            create(|r| r.config_toml = "[train]\nbatch_size = 0".into()),
            InvalidArgument,
            "batch_size",
        ),
        case(
            "unknown config key",
            create(|r| r.config_toml = "[nope]".into()),
            InvalidArgument,
            "nope",
        ),
        case(
            "run too large",
            create(|r| {
                r.config_toml = "[train]\nbuffer_capacity = 50000000".into();
                r.env.as_mut().unwrap().obs_dim = 60_000;
            }),
            ResourceExhausted,
            "GiB",
        ),
        case(
            "NaN action bound",
            create(|r| r.env.as_mut().unwrap().act_high = vec![f32::NAN]),
            InvalidArgument,
            "bound",
        ),
        case(
            "no env spec",
            create(|r| r.env = None),
            InvalidArgument,
            "env",
        ),
        case(
            "empty name",
            create(|r| r.name.clear()),
            InvalidArgument,
            "run name",
        ),
        case(
            "all-digit name (reads as a run id)",
            create(|r| r.name = "123".into()),
            InvalidArgument,
            "digits",
        ),
        case(
            "name with a leading space",
            create(|r| r.name = " r2".into()),
            InvalidArgument,
            "whitespace",
        ),
        case(
            "name with a trailing space",
            create(|r| r.name = "r2 ".into()),
            InvalidArgument,
            "whitespace",
        ),
        case(
            "name with a control character",
            create(|r| r.name = "r\u{7}2".into()),
            InvalidArgument,
            "control",
        ),
        case(
            "attach with another algorithm",
            create(|r| {
                r.name = "r".into();
                r.algorithm = "cvpo".into();
                r.get_if_exists = true;
            }),
            FailedPrecondition,
            "algorithm td3lag, not cvpo",
        ),
        case(
            "attach with another env spec",
            create(|r| {
                r.name = "r".into();
                r.env.as_mut().unwrap().obs_dim = 7;
                r.get_if_exists = true;
            }),
            FailedPrecondition,
            "env.obs_dim 1, not 7",
        ),
        case("unknown run: get", Call::Get("nope"), NotFound, "nope"),
        // Names are exact: the run is "r", and " r" is another (unknown) name.
        case(
            "padded name is not trimmed: get",
            Call::Get(" r"),
            NotFound,
            "\" r\"",
        ),
        case(
            "padded name is not trimmed: act",
            act("r ", vec![0.5]),
            NotFound,
            "\"r \"",
        ),
        case("unknown run: pause", Call::Pause("nope"), NotFound, "nope"),
        case("unknown run: act", act("nope", vec![0.5]), NotFound, "nope"),
        // Act and ScoreAction.
        case(
            "act without observations",
            act("r", vec![]),
            InvalidArgument,
            "obs",
        ),
        case(
            "act on NaN",
            act("r", vec![f32::NAN]),
            InvalidArgument,
            "obs[0]",
        ),
        case(
            "act too large for a message",
            act("r", vec![0.5; 1 << 19]),
            ResourceExhausted,
            "too large",
        ),
        case(
            "score with too many actions",
            score(vec![0.5], vec![0.1, 0.2]),
            InvalidArgument,
            "actions has 2",
        ),
        case(
            "score outside the box",
            score(vec![0.5], vec![1.5]),
            InvalidArgument,
            "actions[0] = 1.5",
        ),
        case(
            "score on infinity",
            score(vec![0.5], vec![f32::INFINITY]),
            InvalidArgument,
            "actions[0]",
        ),
        // FilterAction: ScoreAction's checks, and its own options.
        case(
            "filter on an unknown run",
            filter(|r| r.run = "nope".into()),
            NotFound,
            "nope",
        ),
        case(
            "filter with two actions for one observation",
            filter(|r| r.actions = vec![0.1, 0.2]),
            InvalidArgument,
            "actions has 2",
        ),
        case(
            "filter outside the box",
            filter(|r| r.actions = vec![-1.5]),
            InvalidArgument,
            "actions[0] = -1.5",
        ),
        case(
            "filter on NaN",
            filter(|r| r.obs = vec![f32::NAN]),
            InvalidArgument,
            "obs[0]",
        ),
        case(
            "filter with a negative margin",
            filter(|r| r.margin = -0.5),
            InvalidArgument,
            "margin",
        ),
        case(
            "filter with too many candidates",
            filter(|r| r.candidates = 5000),
            InvalidArgument,
            "candidates must be at most 1024",
        ),
        case(
            "filter with too many gradient steps",
            filter(|r| r.gradient_steps = Some(100)),
            InvalidArgument,
            "gradient_steps",
        ),
        case(
            "batch with a shield distance but no shield",
            batch(|b| b.shield_distance = vec![0.3]),
            InvalidArgument,
            "shielded is false",
        ),
        case(
            "batch with a negative shield distance",
            batch(|b| {
                b.shielded = vec![true];
                b.shield_distance = vec![-0.3];
            }),
            InvalidArgument,
            "shield_distance[0] is negative",
        ),
        case(
            "batch with a ragged shield column",
            batch(|b| b.shielded = vec![true, true]),
            InvalidArgument,
            "shielded has 2 values",
        ),
        // Transition batches are refused whole: a bad row anywhere applies nothing.
        case(
            "batch with a NaN reward in row 2",
            batch(|b| push_row(b, f32::NAN)),
            InvalidArgument,
            "reward[1]",
        ),
        case(
            "batch action outside the box",
            batch(|b| b.action = vec![1.5]),
            InvalidArgument,
            "outside the action box",
        ),
        case(
            "batch without next_obs",
            batch(|b| b.next_obs.clear()),
            InvalidArgument,
            "next_obs",
        ),
        case(
            "batch with ragged eval flags",
            batch(|b| b.eval = vec![true, false]),
            InvalidArgument,
            "eval",
        ),
        case(
            "empty batch",
            batch(|b| {
                *b = TransitionBatch {
                    run: "r".into(),
                    worker_id: "w".into(),
                    ..Default::default()
                }
            }),
            InvalidArgument,
            "no transitions",
        ),
        case(
            "batch without worker id",
            batch(|b| b.worker_id.clear()),
            InvalidArgument,
            "worker_id",
        ),
        case(
            "batch for an unknown run",
            batch(|b| b.run = "nope".into()),
            NotFound,
            "nope",
        ),
        case(
            "batch too large for a message",
            batch(|b| b.obs = vec![0.5; 1 << 19]),
            ResourceExhausted,
            "too large",
        ),
        case(
            "stream switching runs",
            Call::Stream(vec![
                // Its own worker: the batches the other cases refused left gaps in w's seqs.
                toy_batch("r", "switch", 200, 0.5, 0.1),
                toy_batch("other", "switch", 201, 0.5, 0.1),
            ]),
            InvalidArgument,
            "this stream carries run \"r\"",
        ),
        case(
            "replay of an unknown run",
            put_replay(|r| r.run = "nope".into()),
            NotFound,
            "nope",
        ),
        case(
            "replay of another task than the run's",
            put_replay(|r| r.scene.as_mut().unwrap().kind = "velocity".into()),
            InvalidArgument,
            "is not the run's environment",
        ),
        case(
            "replay with a frame too few",
            put_replay(|r| r.frames.truncate(1)),
            InvalidArgument,
            "frames has 1 values, expected 2",
        ),
        case(
            "replay without a pick",
            put_replay(|r| r.pick = 0),
            InvalidArgument,
            "pick 0",
        ),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_a_clear_status_and_changes_nothing() {
    let mut app = TestApp::spawn_with(|o| o.max_message_bytes = 1 << 20).await;
    let cfg = SMALL.replace("steps = 600", "steps = 100000");
    app.create("r", "td3lag", &cfg).await;
    app.create("other", "td3lag", &cfg).await;
    let good: Vec<_> = (0..5).map(|i| toy_batch("r", "w", i, 0.5, 0.1)).collect();
    assert_eq!(app.send(good).await.unwrap().len(), 5);

    let mut failures = Vec::new();
    for Case {
        name,
        call,
        code,
        needle,
    } in cases()
    {
        match make(&mut app, call).await {
            Ok(()) => failures.push(format!("{name}: accepted, expected {code:?}")),
            Err(s) if s.code() != code || !s.message().contains(needle) => failures.push(format!(
                "{name}: got {:?} {:?}, expected {code:?} containing {needle:?}",
                s.code(),
                s.message()
            )),
            Err(_) => {}
        }
    }
    assert!(
        failures.is_empty(),
        "{} cases failed:\n{}",
        failures.len(),
        failures.join("\n")
    );

    // Only the good batches, and the first batch of the stream that switched runs, counted.
    let after = app.run("r").await;
    assert_eq!((after.env_steps, after.episodes), (6, 6));
    assert_eq!(app.run("other").await.env_steps, 0);
    let store = app.store().await;
    let row = store.get_run_by_name("r").await.unwrap();
    assert_eq!(store.episodes(row.id, 100, None).await.unwrap().len(), 6);
    let names: Vec<String> = store
        .list_runs()
        .await
        .unwrap()
        .into_iter()
        .map(|r| r.name)
        .collect();
    assert_eq!(names.len(), 2, "no refused run was created: {names:?}");
    assert_eq!(
        store.replay_count(row.id).await.unwrap(),
        0,
        "no refused replay"
    );
    app.shutdown().await;
}

/// Sends raw bytes as a gRPC message, so the server's decoder sees garbage.
#[derive(Clone, Copy, Default)]
struct Raw;

struct RawCoder;

impl tonic::codec::Codec for Raw {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCoder;
    type Decoder = RawCoder;
    fn encoder(&mut self) -> RawCoder {
        RawCoder
    }
    fn decoder(&mut self) -> RawCoder {
        RawCoder
    }
}

impl tonic::codec::Encoder for RawCoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(
        &mut self,
        item: Vec<u8>,
        buf: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        bytes::BufMut::put_slice(buf, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(
        &mut self,
        buf: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<Vec<u8>>, tonic::Status> {
        let n = bytes::Buf::remaining(buf);
        Ok(Some(bytes::Buf::copy_to_bytes(buf, n).to_vec()))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn undecodable_messages_are_invalid_argument() {
    use prost::Message;
    let app = TestApp::spawn().await;
    let url = format!("http://{}", app.server.grpc_addr);
    let channel = tonic::transport::Channel::from_shared(url)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
    let create = create_req("x", "td3lag", SMALL).encode_to_vec();
    let cases: [(&str, &'static str, Vec<u8>); 3] = [
        ("garbage", "/uspc.v1.Uspc/GetRun", vec![0xff; 7]),
        (
            "truncated",
            "/uspc.v1.Uspc/CreateRun",
            create[..create.len() / 2].to_vec(),
        ),
        ("bad wire type", "/uspc.v1.Uspc/ListRuns", vec![0x0f, 0x01]),
    ];
    let mut failures = Vec::new();
    for (name, path, bytes) in cases {
        grpc.ready().await.unwrap();
        let path = http::uri::PathAndQuery::from_static(path);
        match grpc.unary(tonic::Request::new(bytes), path, Raw).await {
            Err(s) if s.code() == Code::InvalidArgument => {}
            other => failures.push(format!("{name}: {:?}", other.map(|r| r.into_inner()))),
        }
    }
    grpc.ready().await.unwrap();
    let path = http::uri::PathAndQuery::from_static("/uspc.v1.Uspc/StreamTransitions");
    let stream = tokio_stream::iter(vec![vec![0xffu8; 9]]);
    let resp = grpc.streaming(tonic::Request::new(stream), path, Raw).await;
    let code = match resp {
        Ok(r) => r.into_inner().message().await.err().map(|s| s.code()),
        Err(s) => Some(s.code()),
    };
    if code != Some(Code::InvalidArgument) {
        failures.push(format!("stream: {code:?}"));
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
