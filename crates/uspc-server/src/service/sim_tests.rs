//! The storage simulation of a whole run: the service (registry, ingest, learner thread,
//! checkpoints, start-up replay) on a simulated data directory (`vfs::sim`) and a real SQLite
//! file, driven through random cycles of two workers streaming batches concurrently, checkpoints
//! taken meanwhile, lost acks, a process kill or a power loss at a random moment, now and then
//! a failed write or fsync or a flipped bit on the disk, and a restart that resends what was
//! not acknowledged. After every restart each acknowledged transition is in the replay buffer
//! exactly once and each acknowledged episode in SQLite exactly once with its whole return; or
//! the run is refused (failed, not resumed), which only an injected failure or a flipped bit
//! may cause.
//!
//! What is real: the service's code, SQLite (WAL mode; its commits are taken as durable when
//! they return, the checkpoint's at `synchronous = FULL`: a power loss here does not roll the
//! database back). What is simulated: the data directory's file system, and a process kill,
//! which stops SQLite first (the pool closed, in-flight statements finished), then the files
//! (every later call of the old process fails), then ends the old learner threads.
//!
//! `USPC_RUN_FUZZ_CYCLES=N` runs N cycles (1,000 by default) and `USPC_RUN_FUZZ_SEED=S` starts
//! from seed S; a failure names the seed and cycle to rerun.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::watch;

use super::batching::Batching;
use super::durable::DataDir;
use super::ingest::ingest_batch;
use super::learner_thread::{CheckpointPolicy, Control};
use super::registry::{Registry, ServiceConfig};
use super::testutil::toy_request;
use crate::proto;
use uspc_store::{Retention, RunStatus, Store};
use uspc_wal::vfs::sim::{SimFs, SimOp};

/// Cycles per seed: a fresh simulated disk and database per seed.
const CYCLES_PER_SEED: u64 = 100;
/// Seeds run at once.
const SEEDS_AT_ONCE: usize = 4;
/// Batches each worker sends per cycle, at most.
const MAX_BATCHES: u32 = 6;
/// Transitions per batch, at most.
const MAX_ROWS: usize = 4;

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// What the workers sent and what the service acknowledged, for one run.
#[derive(Debug, Default)]
struct Ledger {
    /// Every transition id sent (obs[0] carries it).
    sent: BTreeSet<u32>,
    /// Transition ids of acknowledged batches.
    acked: BTreeSet<u32>,
    /// Every episode ended in a sent batch, with its length: (worker, episode) -> length.
    ended: BTreeMap<(String, u64), u64>,
    /// Episodes ended in acknowledged batches.
    acked_episodes: BTreeSet<(String, u64)>,
    /// Set when a failure was injected or a bit flipped: the run may be refused.
    may_refuse: bool,
}

/// One worker's stream: its seq, its open episode and the batches not yet acknowledged (the
/// oldest first, resent in order before anything new).
#[derive(Debug)]
struct Worker {
    id: String,
    seq: u64,
    episode: u64,
    open_len: u64,
    unacked: VecDeque<proto::TransitionBatch>,
}

/// A run under test and its workers.
struct RunUnderTest {
    name: String,
    ledger: Arc<Mutex<Ledger>>,
    workers: Vec<Arc<Mutex<Worker>>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl RunUnderTest {
    fn new(name: String) -> Self {
        let workers = (0..2)
            .map(|w| {
                Arc::new(Mutex::new(Worker {
                    id: format!("w{w}"),
                    seq: 0,
                    episode: 1,
                    open_len: 0,
                    unacked: VecDeque::new(),
                }))
            })
            .collect();
        RunUnderTest {
            name,
            ledger: Arc::default(),
            workers,
        }
    }
}

/// The next batch of `w`: `rows` new transitions numbered from the ledger, episodes ending at
/// random; it joins the unacknowledged queue before it is sent.
fn next_batch(
    run: &str,
    w: &mut Worker,
    ledger: &Mutex<Ledger>,
    rng: &mut ChaCha8Rng,
) -> proto::TransitionBatch {
    let rows = rng.random_range(1..=MAX_ROWS);
    let mut b = proto::TransitionBatch {
        run: run.into(),
        worker_id: w.id.clone(),
        ..Default::default()
    };
    w.seq += 1;
    b.seq = w.seq;
    let mut l = lock(ledger);
    for _ in 0..rows {
        let id = l.sent.len() as u32 + 1;
        l.sent.insert(id);
        w.open_len += 1;
        let end = w.open_len >= 3 || rng.random_bool(0.3);
        b.episode_id.push(w.episode);
        b.obs.push(id as f32);
        b.action.push(rng.random_range(-1.0..1.0));
        b.reward.push(1.0);
        b.costs.push(0.0);
        b.next_obs.push(id as f32 + 0.5);
        b.terminated.push(end);
        b.truncated.push(false);
        if end {
            l.ended.insert((w.id.clone(), w.episode), w.open_len);
            w.episode += 1;
            w.open_len = 0;
        }
    }
    w.unacked.push_back(b.clone());
    b
}

/// Marks `b` acknowledged in the ledger.
fn acknowledge(ledger: &Mutex<Ledger>, b: &proto::TransitionBatch) {
    let mut l = lock(ledger);
    l.acked.extend(b.obs.iter().map(|&x| x as u32));
    for (i, &end) in b.terminated.iter().enumerate() {
        if end {
            l.acked_episodes
                .insert((b.worker_id.clone(), b.episode_id[i]));
        }
    }
}

/// One process of the service: its store, registry and file-system view.
struct Instance {
    store: Store,
    registry: Arc<Registry>,
    _shutdown: watch::Sender<bool>,
}

fn config(fs: SimFs) -> ServiceConfig {
    ServiceConfig {
        data_dir: DataDir {
            path: PathBuf::from("/data"),
            fs: Arc::new(fs),
        },
        // Checkpoints only when the test asks: their timing is the test's to choose.
        checkpoints: CheckpointPolicy {
            every_updates: 0,
            every: Duration::ZERO,
        },
        max_run_bytes: u64::MAX,
        durable_acks: true,
        retention: Retention {
            keep: 2,
            milestone_every: 0,
        },
        batching: Batching::default(),
    }
}

impl Instance {
    async fn start(db: &Path, fs: SimFs) -> Instance {
        let store = Store::open(db).await.expect("opening the store");
        let (tx, rx) = watch::channel(false);
        let registry = Arc::new(Registry::new(store.clone(), config(fs), rx));
        registry.resume_all().await.expect("resuming runs");
        Instance {
            store,
            registry,
            _shutdown: tx,
        }
    }

    /// The process dies: SQLite first (in-flight statements finish, nothing new starts), then
    /// the files (a kill keeps the page cache, a power loss only what was flushed), then the
    /// old learner threads, whose last calls all fail.
    async fn kill(self, fs: &SimFs, power_loss: bool) {
        self.store.close().await;
        match power_loss {
            true => fs.power_loss(),
            false => fs.crash(),
        }
        self.registry.shutdown_all().await;
    }
}

async fn create(reg: &Registry, name: &str) {
    // No updates: the learner's numbers are not under test, its checkpoints are.
    let config = "[train]\nbuffer_capacity = 100000\nsteps = 100000000\n\
                  start_steps = 100000000\nupdate_after = 100000000\n[td3]\nhidden = [8]";
    (reg.create_run(toy_request(name, config)).await).expect("creating the run");
}

/// What a restart found.
#[derive(Debug, PartialEq)]
enum Found {
    Whole,
    Refused,
}

/// Checks the run after a restart: whole (every acknowledged transition and episode exactly
/// once, nothing never sent) or refused.
async fn check(inst: &Instance, run: &RunUnderTest, at: &str) -> Found {
    let row = inst
        .store
        .get_run_by_name(&run.name)
        .await
        .expect("the run's row");
    let Some(handle) = inst.registry.loaded(&run.name) else {
        assert_eq!(
            row.status,
            RunStatus::Failed,
            "{at}: not loaded, yet {:?}",
            row.status
        );
        assert!(
            lock(&run.ledger).may_refuse,
            "{at}: refused without a fault: {:?}",
            row.error
        );
        assert!(row.error.is_some(), "{at}: failed without saying why");
        return Found::Refused;
    };
    assert_eq!(
        handle.shared.status(),
        RunStatus::Running,
        "{at}: {:?}",
        row.error
    );
    let episodes = inst
        .store
        .episodes(row.id, u32::MAX, None)
        .await
        .expect("episodes");
    let l = lock(&run.ledger);
    let (ids, env_steps) = {
        let d = handle.shared.lock_ingest();
        let ids: Vec<u32> = (0..d.buffer.len())
            .map(|s| d.buffer.get(s).expect("a stored slot").obs[0] as u32)
            .collect();
        (ids, d.env_steps)
    };
    let set: BTreeSet<u32> = ids.iter().copied().collect();
    assert_eq!(
        set.len(),
        ids.len(),
        "{at}: a transition is in the buffer twice"
    );
    let lost: Vec<_> = l.acked.difference(&set).take(5).collect();
    assert!(lost.is_empty(), "{at}: acked transitions lost: {lost:?}");
    assert!(set.is_subset(&l.sent), "{at}: transitions never sent");
    assert_eq!(
        env_steps,
        ids.len() as u64,
        "{at}: env_steps against the buffer"
    );
    let mut keys = BTreeSet::new();
    for e in &episodes {
        let key = (
            e.episode.worker_id.clone(),
            e.episode.episode_id.parse::<u64>().expect("an id"),
        );
        let len = l.ended.get(&key).copied();
        assert_eq!(
            Some(e.episode.length),
            len,
            "{at}: episode {key:?} has the wrong length"
        );
        assert_eq!(
            e.episode.reward, e.episode.length as f64,
            "{at}: episode {key:?}'s return"
        );
        assert!(
            keys.insert(key.clone()),
            "{at}: episode {key:?} stored twice"
        );
    }
    let missing: Vec<_> = l.acked_episodes.difference(&keys).take(5).collect();
    assert!(missing.is_empty(), "{at}: acked episodes lost: {missing:?}");
    assert_eq!(row.episodes, keys.len() as u64, "{at}: the episode counter");
    Found::Whole
}

/// One worker's part of a cycle: its unacknowledged batches again, in order, then new ones;
/// now and then an acknowledged batch is sent again (its ack was "lost") and must come back
/// `duplicate`. Stops at the first error (the run failed, or the process died).
async fn drive_worker(
    reg: Arc<Registry>,
    run_name: String,
    worker: Arc<Mutex<Worker>>,
    ledger: Arc<Mutex<Ledger>>,
    seed: u64,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let Ok(handle) = reg.require_loaded(&run_name).await else {
        return;
    };
    let live = handle.shared.clone();
    let new = rng.random_range(0..=MAX_BATCHES);
    let resends = lock(&worker).unacked.len();
    for i in 0..resends + new as usize {
        let b = {
            let mut w = lock(&worker);
            match i < resends {
                true => w.unacked[i].clone(),
                false => next_batch(&run_name, &mut w, &ledger, &mut rng),
            }
        };
        let Ok(ack) = ingest_batch(&reg, &live, b.clone()).await else {
            return;
        };
        assert_eq!(ack.seq, b.seq);
        acknowledge(&ledger, &b);
        if rng.random_bool(0.1) {
            let again = ingest_batch(&reg, &live, b.clone()).await;
            if let Ok(a) = again {
                assert!(a.duplicate, "a resent acked batch was applied again");
            }
        }
        tokio::task::yield_now().await;
    }
}

/// Drops the batches acknowledged so far from each worker's queue (they are sent in order, so
/// the acknowledged ones are a prefix).
fn forget_acked(run: &RunUnderTest) {
    let l = lock(&run.ledger);
    for w in &run.workers {
        let mut w = lock(w);
        while w
            .unacked
            .front()
            .is_some_and(|b| l.acked.contains(&(b.obs[0] as u32)))
        {
            w.unacked.pop_front();
        }
    }
}

/// What one seed's cycles exercised, so a simulation that exercises nothing fails.
#[derive(Debug, Default)]
struct Tally {
    whole: u64,
    refused: u64,
    checkpoints: u64,
    power_losses: u64,
    acked: usize,
}

/// A cycle's faults and moments, drawn from the seed.
struct Plan {
    fault: Option<SimOp>,
    checkpoints: u32,
    kill_after_ms: Option<u64>,
    power_loss: bool,
    flip: bool,
}

fn draw_plan(rng: &mut ChaCha8Rng) -> Plan {
    let ops = [SimOp::Write, SimOp::Sync, SimOp::SyncDir];
    Plan {
        fault: rng
            .random_bool(0.08)
            .then(|| ops[rng.random_range(0..ops.len())]),
        checkpoints: rng.random_range(0..=2),
        // Half the cycles die mid-flight, the rest once the workers are done.
        kill_after_ms: rng.random_bool(0.5).then(|| rng.random_range(0..4)),
        power_loss: rng.random_bool(0.4),
        flip: rng.random_bool(0.04),
    }
}

/// Flips a random bit of a random file of the run's directory, on the disk.
fn flip_a_bit(fs: &SimFs, rng: &mut ChaCha8Rng) -> bool {
    let files = fs.durable_files(Path::new("/data"));
    if files.is_empty() {
        return false;
    }
    let path = &files[rng.random_range(0..files.len())];
    let len = fs.durable(path).map_or(0, |d| d.len());
    if len == 0 {
        return false;
    }
    fs.flip_bit(path, rng.random_range(0..len), rng.random_range(0..8))
}

/// Sends the workers off, takes checkpoints meanwhile, and injects the cycle's fault.
async fn drive(
    inst: &Instance,
    run: &RunUnderTest,
    fs: &SimFs,
    plan: &Plan,
    seed: u64,
    tally: &Arc<Mutex<Tally>>,
) {
    if let Some(op) = plan.fault {
        lock(&run.ledger).may_refuse = true;
        fs.fail_next(op);
    }
    let mut tasks = tokio::task::JoinSet::new();
    for (i, w) in run.workers.iter().enumerate() {
        tasks.spawn(drive_worker(
            inst.registry.clone(),
            run.name.clone(),
            w.clone(),
            run.ledger.clone(),
            seed * 2 + i as u64,
        ));
    }
    for _ in 0..plan.checkpoints {
        let reg = inst.registry.clone();
        let (name, tally) = (run.name.clone(), tally.clone());
        tasks.spawn(async move {
            tokio::task::yield_now().await;
            if let Ok(h) = reg.require_loaded(&name).await {
                if let Ok(Ok(_)) = h.command(Control::Checkpoint).await {
                    lock(&tally).checkpoints += 1;
                }
            }
        });
    }
    match plan.kill_after_ms {
        Some(ms) => {
            tokio::time::sleep(Duration::from_millis(ms)).await;
            tasks.abort_all();
        }
        None => while tasks.join_next().await.is_some() {},
    }
    while let Some(done) = tasks.join_next().await {
        if let Err(e) = done {
            assert!(e.is_cancelled(), "a task panicked: {e}");
        }
    }
}

/// A directory for the database: in memory where the OS offers one (SQLite's own fsyncs are
/// not what is under test, and the cycles are many), else the usual temporary directory.
fn db_dir() -> tempfile::TempDir {
    tempfile::tempdir_in("/dev/shm")
        .or_else(|_| tempfile::tempdir())
        .expect("a temporary directory")
}

async fn fuzz_seed(seed: u64, cycles: u64) -> Tally {
    let tmp = db_dir();
    let db = tmp.path().join("uspc.db");
    let fs = SimFs::new(seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let tally = Arc::new(Mutex::new(Tally::default()));
    let (mut runs, mut run) = (0, None::<RunUnderTest>);
    for cycle in 0..=cycles {
        let at = format!("seed {seed} cycle {cycle}");
        let inst = Instance::start(&db, fs.process()).await;
        if let Some(r) = &run {
            let found = check(&inst, r, &at).await;
            let mut t = lock(&tally);
            match found {
                Found::Whole => t.whole += 1,
                Found::Refused => t.refused += 1,
            }
            t.acked += lock(&r.ledger).acked.len();
            if found == Found::Refused {
                run = None;
            }
        }
        if cycle == cycles {
            inst.kill(&fs, false).await;
            break;
        }
        let r = match run.take() {
            Some(r) => r,
            None => {
                runs += 1;
                let r = RunUnderTest::new(format!("sim-{runs}"));
                create(&inst.registry, &r.name).await;
                r
            }
        };
        let plan = draw_plan(&mut rng);
        drive(&inst, &r, &fs, &plan, seed * 1_000_003 + cycle, &tally).await;
        inst.kill(&fs, plan.power_loss).await;
        lock(&tally).power_losses += u64::from(plan.power_loss);
        forget_acked(&r);
        if plan.flip && flip_a_bit(&fs, &mut rng) {
            lock(&r.ledger).may_refuse = true;
        }
        run = Some(r);
    }
    let t = std::mem::take(&mut *lock(&tally));
    t
}

/// One seed's cycles, and a check that they exercised something: acked data, checkpoints,
/// power losses, and restarts that mostly found the run whole.
async fn fuzz_and_tally(seed: u64, n: u64) {
    eprintln!("run fuzz: seed {seed}, {n} cycles (USPC_RUN_FUZZ_SEED={seed} to rerun)");
    let t = fuzz_seed(seed, n).await;
    eprintln!("run fuzz: seed {seed}: {t:?}");
    assert!(t.whole >= n / 2, "seed {seed}: {t:?}");
    assert!(
        t.checkpoints > 0 && t.power_losses > 0 && t.acked > 0,
        "seed {seed}: {t:?}"
    );
}

/// One seed on a runtime of its own (as one server process has).
fn fuzz_on_own_runtime(seed: u64, n: u64) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("a runtime");
    rt.block_on(fuzz_and_tally(seed, n));
}

#[test]
fn acked_data_survives_simulated_crashes_power_losses_and_faults_of_a_whole_run() {
    let cycles = env_u64("USPC_RUN_FUZZ_CYCLES", 1000);
    let first = env_u64("USPC_RUN_FUZZ_SEED", 0);
    let seeds: Vec<u64> = (first..first + cycles.div_ceil(CYCLES_PER_SEED)).collect();
    // Seeds are independent (a disk and a database each): a few at a time, since a cycle
    // mostly waits on threads starting and stopping.
    for group in seeds.chunks(SEEDS_AT_ONCE) {
        let threads: Vec<_> = group
            .iter()
            .map(|&seed| {
                let n = CYCLES_PER_SEED.min(cycles - (seed - first) * CYCLES_PER_SEED);
                std::thread::spawn(move || fuzz_on_own_runtime(seed, n))
            })
            .collect();
        for t in threads {
            if let Err(panic) = t.join() {
                std::panic::resume_unwind(panic);
            }
        }
    }
}

/// Found by the simulation: after a restart with nothing new, a checkpoint has the counts of
/// the last one and so its replay file's name. Writing it replaced the file the committed row
/// names (with other bytes: stream ids and metadata order differ), and a kill before the new
/// row left a run refused as damaged. Each checkpoint now gets a file of its own.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_checkpoint_at_the_same_counts_never_replaces_the_last_ones_replay_file() {
    let tmp = tempfile::tempdir().unwrap();
    let db = tmp.path().join("uspc.db");
    let fs = SimFs::new(7);
    let run = RunUnderTest::new("same-counts".into());
    let inst = Instance::start(&db, fs.process()).await;
    create(&inst.registry, &run.name).await;
    for seed in 0..20 {
        let (w, l) = (run.workers[0].clone(), run.ledger.clone());
        drive_worker(inst.registry.clone(), run.name.clone(), w, l, seed).await;
    }
    assert!(!lock(&run.ledger).acked.is_empty());
    let h = inst.registry.loaded(&run.name).unwrap();
    h.command(Control::Checkpoint).await.unwrap().unwrap();
    inst.kill(&fs, false).await;
    let inst = Instance::start(&db, fs.process()).await;
    assert_eq!(
        check(&inst, &run, "after the first restart").await,
        Found::Whole
    );
    // A second checkpoint with nothing new: its file is written, its row never committed.
    inst.store.close().await;
    let h = inst.registry.loaded(&run.name).unwrap();
    assert!(h.command(Control::Checkpoint).await.unwrap().is_err());
    inst.kill(&fs, false).await;
    let inst = Instance::start(&db, fs.process()).await;
    assert_eq!(
        check(&inst, &run, "after the second restart").await,
        Found::Whole
    );
}
