use super::passes::{act_batch, filter_batch, run_batch, score_batch};
use super::*;
use crate::service::query::{ActMode, Actions, ScoreOutcome};
use crate::service::testutil::live_run;

fn act_call(obs: Vec<f32>, mode: ActMode, stream: u64) -> ActCall {
    ActCall {
        rows: obs.len(),
        obs,
        mode,
        stream,
    }
}

fn score_call(obs: Vec<f32>, actions: Vec<f32>, k: usize) -> ScoreCall {
    ScoreCall {
        rows: obs.len() * k,
        obs,
        actions,
        k,
    }
}

/// A live run and its published snapshot.
fn run_and_snapshot() -> (Arc<LiveRun>, Arc<uspc_core::snapshot::InferenceSnapshot>) {
    let run = Arc::new(live_run());
    let snap = run.snapshot.load_full();
    (run, snap)
}

/// Queues the job `make` builds around a fresh answer channel, and returns its receiver.
fn queue<T>(
    jobs: &mut Vec<Job>,
    make: impl FnOnce(oneshot::Sender<T>) -> Job,
) -> oneshot::Receiver<T> {
    let (tx, rx) = oneshot::channel();
    jobs.push(make(tx));
    rx
}

fn close(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5)
}

/// Calls of every mode and candidate count in one gathered batch: each answer is what
/// the call gets alone (its own exploration stream, its own rows of the shared passes).
#[test]
fn a_gathered_batch_answers_each_call_as_it_would_be_answered_alone() {
    let (run, snap) = run_and_snapshot();
    let acts = [
        (
            "deterministic, 1 obs",
            act_call(vec![0.3], ActMode::Deterministic, 1),
        ),
        (
            "explore, 2 obs",
            act_call(vec![-0.5, 0.9], ActMode::Explore, 2),
        ),
        (
            "warm-up, 2 obs",
            act_call(vec![0.1, 0.2], ActMode::Warmup, 3),
        ),
        (
            "deterministic, 3 obs",
            act_call(vec![0.7, -0.2, 0.0], ActMode::Deterministic, 4),
        ),
    ];
    let scores = [
        ("k 1", score_call(vec![0.4], vec![0.5], 1)),
        (
            "k 2",
            score_call(vec![0.4, -0.6], vec![0.5, -0.1, 0.2, 0.9], 2),
        ),
        ("k 1 again", score_call(vec![-0.8, 0.1], vec![0.0, -1.0], 1)),
    ];
    let alone_acts: Vec<Actions> = (acts.iter())
        .map(|(_, c)| act_batch(&run, &snap, &[c]).pop().unwrap().unwrap())
        .collect();
    let alone_scores: Vec<ScoreOutcome> = (scores.iter())
        .map(|(_, c)| score_batch(&snap, &[c]).pop().unwrap().unwrap())
        .collect();
    let (mut jobs, mut act_rx, mut score_rx) = (Vec::new(), Vec::new(), Vec::new());
    // Interleaved, as calls arrive.
    let mut scores = scores.into_iter();
    for (name, c) in acts {
        act_rx.push((name, queue(&mut jobs, |tx| Job::Act(c, tx))));
        if let Some((name, c)) = scores.next() {
            score_rx.push((name, queue(&mut jobs, |tx| Job::Score(c, tx))));
        }
    }
    run_batch(&run, jobs);
    for ((name, mut rx), alone) in act_rx.into_iter().zip(alone_acts) {
        let got = rx.try_recv().unwrap().unwrap();
        assert!(
            close(&got.actions, &alone.actions),
            "{name}: {got:?} vs {alone:?}"
        );
    }
    for ((name, mut rx), alone) in score_rx.into_iter().zip(alone_scores) {
        let got = rx.try_recv().unwrap().unwrap();
        assert_eq!(got.safe.len(), alone.safe.len(), "{name}");
        for (g, a) in got.constraints.iter().zip(&alone.constraints) {
            assert!(close(&g.scores.mean, &a.scores.mean), "{name}");
            assert!(close(&g.scores.ucb, &a.scores.ucb), "{name}");
        }
    }
}

#[test]
fn the_thread_answers_a_queued_call() {
    let run = Arc::new(live_run());
    let (tx, rx) = oneshot::channel();
    let call = act_call(vec![0.3], ActMode::Deterministic, 1);
    assert!(run.gather.submit(&run, Job::Act(call, tx)).is_ok());
    let got = rx.blocking_recv().unwrap().unwrap();
    assert_eq!(got.actions.len(), 1);
}

fn filter_call(obs: Vec<f32>, proposals: Vec<f32>, margin: f32, stream: u64) -> FilterCall {
    FilterCall {
        n: obs.len(),
        obs,
        proposals,
        opts: FilterOptions {
            margin,
            ..FilterOptions::default()
        },
        stream,
    }
}

/// `FilterAction` calls gathered with other calls: those with the same options share one
/// search, the odd one out gets its own, and each answer is what the call gets alone.
#[test]
fn gathered_filter_calls_get_what_each_gets_alone() {
    let (run, snap) = run_and_snapshot();
    let filters = [
        (
            "margin 0, 2 obs",
            filter_call(vec![0.9, -0.9], vec![1.0, -1.0], 0.0, 7),
        ),
        (
            "margin 0.05, 1 obs",
            filter_call(vec![0.2], vec![0.8], 0.05, 8),
        ),
        (
            "margin 0, 3 obs",
            filter_call(vec![-0.4, 0.0, 0.6], vec![0.9, -0.7, 0.3], 0.0, 9),
        ),
    ];
    let alone: Vec<FilterOutcome> = (filters.iter())
        .map(|(_, c)| filter_batch(&run, &snap, &[c]).pop().unwrap().unwrap())
        .collect();
    // The search itself is under test, not only certified proposals coming back.
    assert!(alone.iter().any(|f| f.modified.contains(&true)));
    let mut jobs = Vec::new();
    let explore = act_call(vec![0.3], ActMode::Explore, 1);
    let mut act_rx = queue(&mut jobs, |tx| Job::Act(explore, tx));
    let mut rxs = Vec::new();
    for (name, c) in filters {
        rxs.push((name, queue(&mut jobs, |tx| Job::Filter(c, tx))));
    }
    run_batch(&run, jobs);
    assert!(act_rx.try_recv().unwrap().is_ok());
    for ((name, mut rx), alone) in rxs.into_iter().zip(alone) {
        let got = rx.try_recv().unwrap().unwrap();
        assert_eq!(got.certified, alone.certified, "{name}");
        assert_eq!(got.modified, alone.modified, "{name}");
        assert_eq!(got.scores.safe, alone.scores.safe, "{name}");
        assert!(
            close(&got.actions, &alone.actions),
            "{name}: {got:?} vs {alone:?}"
        );
        assert!(close(&got.distance, &alone.distance), "{name}");
    }
}

/// A call as large as a whole gathered pass runs alone on the blocking pool, so it never
/// holds the run's inference thread; smaller calls go to that thread.
#[tokio::test]
async fn a_call_that_fills_a_pass_alone_bypasses_the_thread() {
    let run = Arc::new(live_run());
    let max = run.gather.settings.max_rows;
    let big = score_call(vec![0.1; max], vec![0.2; max], 1);
    let got = score(run.clone(), big).await.unwrap();
    assert_eq!(got.safe.len(), max);
    assert!(
        run.gather.queue.get().is_none(),
        "the big call went to the thread"
    );
    let small = score_call(vec![0.1], vec![0.2], 1);
    assert_eq!(score(run.clone(), small).await.unwrap().safe.len(), 1);
    assert!(run.gather.queue.get().is_some(), "a small call is gathered");
}
