"""`uspc-worker` end to end against the in-process fake server (no Rust server needed)."""

import re
import signal
import time

import grpc
import pytest

import fake_server
from fake_server import FakeServer, FakeUspc
from helpers import finish, free_port, progress_lines, start_worker, wait_for
from uspc_client import pb
from uspc_client.worker import Worker, _EnvState, build_parser

PENDULUM = "uspc_client.cost_envs:PendulumCost-v1"


def common(address, run="w", steps=1000, num_envs=2, *extra):
    return ["--server", address, "--run", run, "--env", PENDULUM, "--num-envs", str(num_envs),
            "--steps", str(steps), "--batch-size", "64", "--log-every", "1", *extra]


def check_episodes(servicer, num_envs):
    eps = servicer.episodes
    assert eps, "no episode finished"
    ids = [(w, e) for w, e, *_ in eps]
    assert len(ids) == len(set(ids)), "episode ids repeat"
    for _w, e, _ev, _ret, _costs, length in eps:
        assert e >> 32 < num_envs
        assert length == 200  # Pendulum is cut by its TimeLimit only
    for b in servicer.batches:
        assert not any(b.terminated)
    return eps


def test_worker_processes_with_eval():
    with FakeServer() as s:
        proc = start_worker(*common(s.address, "w", 1000, 2, "--eval-every", "300", "--eval-episodes", "1", "--seed", "1"))
        rc, out = finish(proc, 180)
        assert rc == 0, out
        run = s.servicer.runs["w"]
        assert run.env.obs_dim == 3 and list(run.env.act_low) == [-2.0] and run.env.episode_len == 200
        assert list(run.env.cost_limits) == [25.0] and run.env.name == PENDULUM and run.seed == 1
        eps = check_episodes(s.servicer, 2)
        train = [e for e in eps if not e[2]]
        evals = [e for e in eps if e[2]]
        assert len(train) >= 4 and len(evals) >= 1, out
        assert sum(e[4][0] for e in train) > 0, "costs from info never reached the server"
        assert False in s.servicer.explore_flags
        assert run.env_steps >= 1000
        # Every truncated step ends an episode; eval steps are flagged in whole episodes.
        assert sum(sum(b.truncated) for b in s.servicer.batches) == len(eps)


def test_worker_threads_plain_env_without_cost_warns_once():
    with FakeServer() as s:
        args = ["--server", s.address, "--run", "p", "--env", "Pendulum-v1", "--num-envs", "3",
                "--steps", "450", "--threads", "--eval-every", "0"]
        rc, out = finish(start_worker(*args), 120)
        assert rc == 0, out
        assert out.count("reports no cost") == 1, out
        assert all(c == 0.0 for b in s.servicer.batches for c in b.costs)
        assert s.servicer.runs["p"].env_steps >= 450
        assert all(s.servicer.explore_flags)


def test_worker_stops_when_server_says_done():
    with FakeServer(steps_budget=300) as s:
        rc, out = finish(start_worker(*common(s.address, "d", 0, 2, "--threads")), 120)
        assert rc == 0, out
        assert "step budget" in out
        assert 300 <= s.servicer.runs["d"].env_steps < 2000


def test_worker_reconnects_after_server_restart():
    port = free_port()
    addr = f"127.0.0.1:{port}"
    s = FakeServer(port)
    proc = start_worker(*common(addr, "rc", 1500, 2, "--threads", "--flush-interval", "0.2"))
    try:
        wait_for(lambda: s.servicer.runs.get("rc") is not None and s.servicer.runs["rc"].env_steps >= 200, 60, "first steps")
        s.stop()
        time.sleep(2.0)
        s = FakeServer(port)  # a fresh server: the worker must create the run again
        rc, out = finish(proc, 180)
        assert rc == 0, out
        assert "reconnect" in out, out
        run = s.servicer.runs["rc"]
        assert run.env_steps > 0, out
        ids = [(w, e) for w, e, *_ in s.servicer.episodes]
        assert len(ids) == len(set(ids))
    finally:
        if proc.poll() is None:
            proc.kill()
        s.stop()


def test_worker_ctrl_c_flushes_and_exits_zero():
    with FakeServer() as s:
        proc = start_worker(*common(s.address, "c", 0, 2, "--flush-interval", "0.2", "--batch-size", "100000"))
        try:
            wait_for(lambda: s.servicer.runs.get("c") is not None and s.servicer.runs["c"].env_steps >= 100, 90, "steps")
            proc.send_signal(signal.SIGINT)
            rc, out = finish(proc, 60)
            assert rc == 0, out
            logged = sum(len(b.episode_id) for b in s.servicer.batches)
            # what the worker counted was all flushed
            train_logged = logged - sum(sum(b.eval) for b in s.servicer.batches)
            assert f"steps {train_logged} " in out, out
        finally:
            if proc.poll() is None:
                proc.kill()


def test_worker_safety_gymnasium_six_tuple():
    import pytest

    pytest.importorskip("safety_gymnasium", reason="safety-gymnasium 1.0.0 is installed on the Python 3.10 stack only")
    with FakeServer() as s:
        args = ["--server", s.address, "--run", "sg", "--env", "SafetyPointCircle1-v0", "--num-envs", "2",
                "--steps", "1200", "--eval-every", "600", "--eval-episodes", "1", "--log-every", "2"]
        rc, out = finish(start_worker(*args), 300)
        assert rc == 0, out
        run = s.servicer.runs["sg"]
        assert run.env.obs_dim == 28 and len(run.env.act_low) == 2 and run.env.episode_len == 500
        assert list(run.env.cost_limits) == [25.0]
        eps = s.servicer.episodes
        assert len([e for e in eps if not e[2]]) >= 2, out
        assert all(e[5] == 500 for e in eps)
        assert "reports no cost" not in out


def test_worker_waits_while_paused_and_exits_zero_when_stopped():
    with FakeServer() as s:
        proc = start_worker(*common(s.address, "pz", 0, 2, "--threads", "--flush-interval", "0.1",
                                    "--backoff-max", "0.5"))
        try:
            wait_for(lambda: s.servicer.runs.get("pz") is not None and s.servicer.runs["pz"].env_steps >= 100, 60, "steps")
            with s.servicer.lock:
                s.servicer.runs["pz"].status = 2  # RUN_STATUS_PAUSED
            time.sleep(2.0)
            paused_at = s.servicer.runs["pz"].env_steps
            time.sleep(1.0)
            assert s.servicer.runs["pz"].env_steps == paused_at  # nothing applied while paused
            with s.servicer.lock:
                s.servicer.runs["pz"].status = 1  # RUNNING
            wait_for(lambda: s.servicer.runs["pz"].env_steps > paused_at + 100, 60, "steps after resume")
            with s.servicer.lock:
                s.servicer.runs["pz"].status = 3  # STOPPED: the fake refuses like a paused run
                s.servicer.stopped = True
            rc, out = finish(proc, 60)
            assert rc == 0, out
            assert "RUN_STATUS_PAUSED; waiting" in out and "resumed" in out and "is stopped" in out, out
        finally:
            if proc.poll() is None:
                proc.kill()


def test_worker_reports_an_unknown_env_and_exits_one():
    with FakeServer() as s:
        rc, out = finish(start_worker("--server", s.address, "--run", "x", "--env", "NoSuchEnv-v9", "--num-envs", "1",
                                      "--threads"), 60)
        assert rc == 1, out
        assert "NoSuchEnv-v9" in out and "failed to start" in out, out
        assert "x" not in s.servicer.runs


# ----- pacing on acks and the exit ---------------------------------------------------------

def _slow_exit_worker(s, run, steps, max_unacked, ack_timeout):
    # The fake acks batches until (steps - max_unacked) transitions are acked, then holds: the
    # worker reaches --steps owing up to max_unacked transitions. (Batches are mostly 10, but an
    # environment still resetting makes a round of 1, so not always.)
    s.servicer.ack_until = steps - max_unacked
    return start_worker(*common(s.address, run, steps, 2, "--threads", "--eval-every", "0", "--batch-size", "10",
                                "--max-unacked", str(max_unacked), "--flush-interval", "1000",
                                "--log-every", "0.2", "--ack-timeout", str(ack_timeout)))


def test_worker_paces_on_acks_and_waits_at_exit_for_a_slow_server():
    ack_timeout = 5.0
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        proc = _slow_exit_worker(s, "slow", 400, 120, ack_timeout)
        try:
            # Everything stepped has been sent, and some of it is unacknowledged: the worker is
            # at its exit, waiting.
            srv.wait_until(lambda: srv.received_transitions == 400, 120, "all 400 transitions")
            srv.hold()
            owed, owed_batches = srv.unacked_transitions, srv.received_batches - srv.acked_batches
            assert 0 < owed <= 120 and owed == 400 - srv.acked_transitions
            assert owed_batches >= 11, owed_batches  # >= 110 owed in batches of at most 10
            # Acks trickle in, one batch every 0.6 s: longer in all than --ack-timeout, but
            # never that long without one. A fixed give-up after --ack-timeout would drop some.
            t0 = time.monotonic()
            while srv.acked_transitions < 400:
                time.sleep(0.6)
                srv.release(1)
                srv.wait_until(lambda: srv.ack_credits == 0, 30, "the released ack")
            waited = time.monotonic() - t0
            rc, out = finish(proc, 60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert rc == 0, out
        assert waited > ack_timeout, waited
        assert srv.runs["slow"].env_steps == 400, out
        # The exit message is a snapshot taken as the worker stops stepping: its last partial
        # batch may still be unsent then, and an ack may still be on its way, so it can owe more
        # than the server counted later, and split it differently, but it must add up.
        said = re.search(r"waiting for the server to acknowledge (\d+) transition\(s\) \((\d+) training\): "
                         r"(\d+) sent in (\d+) unacknowledged batch\(es\)(?:, (\d+) never sent)?", out)
        assert said, out
        total, train, sent, batches, unsent = (int(g or 0) for g in said.groups())
        assert owed <= total <= 120 and train == total and sent + unsent == total, (said.group(0), owed)
        assert 0 < batches <= sent and sent <= 10 * batches, said.group(0)
        assert "all 400 training transitions acknowledged" in out, out
        assert "dropped" not in out, out
        assert srv.max_unacked_seen <= 120
        lines = progress_lines(out)
        assert lines, out
        for steps, env_steps, lag, max_lag, limit in lines:
            assert limit == 120
            assert steps - env_steps == lag <= max_lag <= limit, (steps, env_steps, lag, max_lag)


def test_worker_reports_exactly_what_a_failed_stream_dropped_at_exit():
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        proc = _slow_exit_worker(s, "fail", 400, 120, 600)
        try:
            srv.wait_until(lambda: srv.received_transitions == 400, 120, "all 400 transitions")
            srv.hold()
            before = srv.acked_batches
            srv.release(2)
            srv.wait_until(lambda: srv.acked_batches == before + 2, 30, "2 more acks")
            lost, lost_batches = 400 - srv.acked_transitions, srv.received_batches - srv.acked_batches
            assert lost > 0 and lost_batches > 0
            srv.fail_streams(grpc.StatusCode.INTERNAL, "fake failure")
            rc, out = finish(proc, 60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert rc == 0, out
        assert srv.runs["fail"].env_steps == 400 - lost
        assert f"dropped {lost} transition(s) ({lost} training): {lost} sent in {lost_batches} unacknowledged " \
               f"batch(es), 0 never sent" in out, out
        assert "fake failure" in out, out
        assert f"{400 - lost} of 400 training transitions acknowledged, {lost} dropped" in out, out
        assert "unaccounted" not in out, out


def test_worker_resends_after_a_broken_stream_and_counts_every_step_once():
    with FakeServer(gate_acks=True) as s:
        srv = s.servicer
        proc = start_worker(*common(s.address, "resend", 600, 2, "--threads", "--batch-size", "20",
                                    "--backoff-initial", "0.1"))
        try:
            srv.wait_until(lambda: srv.acked_transitions >= 200, 120, "the first 200 acks")
            # The next batch is applied and its ack lost with the stream: it must come again,
            # acked as a duplicate, and count once.
            srv.fail_after_apply = (grpc.StatusCode.UNAVAILABLE, "crash before the ack")
            rc, out = finish(proc, 120)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert rc == 0, out
        assert "reconnecting, resending" in out, out
        assert srv.fail_after_apply is None and srv.duplicate_acks >= 1, out
        assert srv.runs["resend"].env_steps == 600, out
        assert "all 600 training transitions acknowledged" in out and "dropped" not in out, out
        seqs = [b.seq for b in srv.batches]
        assert seqs == sorted(set(seqs)), "a batch applied twice or out of order"


def test_worker_stops_at_exactly_steps_with_an_odd_count_and_evaluation():
    with FakeServer() as s:
        rc, out = finish(start_worker(*common(s.address, "odd", 701, 3, "--threads", "--eval-every", "300",
                                              "--seed", "3")), 180)
        assert rc == 0, out
        run = s.servicer.runs["odd"]
        assert run.env_steps == 701, out  # training steps over the pool; evaluation not counted
        assert run.eval_episodes >= 1, out
        assert "all 701 training transitions acknowledged" in out, out


# ----- --shield-compare: paired evaluation seeds ----------------------------------------------

class _CertifyingFake(FakeUspc):
    """The fake server with a FilterAction that certifies every proposal unchanged."""

    def FilterAction(self, request, context):
        run = self._run(request.run, context)
        n = len(request.obs) // run.env.obs_dim
        return pb.FilterResponse(actions=request.actions, certified=[True] * n, modified=[False] * n,
                                 distance=[0.0] * n, model_version=run.updates)


@pytest.fixture
def certifying_server(monkeypatch):
    monkeypatch.setattr(fake_server, "FakeUspc", _CertifyingFake)
    with FakeServer() as s:
        yield s


def _first_observations(servicer, evaluation):
    """(first observation, shielded) of each episode, evaluation or training, in the order the
    episodes started (their first transitions reached the server)."""
    seen = {}
    for b in servicer.batches:
        d = len(b.obs) // len(b.episode_id)
        for j, e in enumerate(b.episode_id):
            ev = bool(b.eval[j]) if len(b.eval) else False
            if ev == evaluation and (b.worker_id, e) not in seen:
                shielded = bool(b.shielded[j]) if len(b.shielded) else False
                seen[(b.worker_id, e)] = (tuple(b.obs[j * d:(j + 1) * d]), shielded)
    return list(seen.values())


def _compare_rounds(s, run, n, *seed):
    # Toy1d: one-step episodes whose observation reset(seed=s) draws from s. Rounds every 40
    # training steps are far apart: a round's 2n episodes all start before the next round's.
    rc, out = finish(start_worker("--server", s.address, "--run", run, "--env", "Toy1dCost-v0",
                                  "--cost-limit", "0.1", "--num-envs", "3", "--threads", "--steps", "400",
                                  "--eval-every", "40", "--eval-episodes", str(n), "--shield", "eval",
                                  "--shield-compare", "--batch-size", "32", "--log-every", "1", *seed), 180)
    assert rc == 0, out
    evals = _first_observations(s.servicer, True)
    rounds = [evals[r:r + 2 * n] for r in range(0, len(evals) - 2 * n + 1, 2 * n)]  # the whole ones
    assert len(rounds) >= 5, (len(evals), out)
    train = [o for o, _ in _first_observations(s.servicer, False)]
    return rounds, train, out


@pytest.mark.parametrize("seed", [[], ["--seed", "5"]], ids=["no-seed", "seed"])
def test_worker_shield_compare_pairs_the_evaluation_seeds(certifying_server, seed):
    n = 3
    rounds, train, out = _compare_rounds(certifying_server, "pair", n, *seed)
    for k, episodes in enumerate(rounds):
        plain = sorted(o for o, shielded in episodes if not shielded)
        shielded = sorted(o for o, shielded in episodes if shielded)
        # Episode k without the shield and episode k with it start from the same seed.
        assert len(plain) == len(shielded) == n and plain == shielded, (k, episodes, out)
        assert len(set(plain)) == n, (k, episodes)  # n different episodes
    starts = [o for r in rounds for o, _ in r]
    assert len(set(starts)) == n * len(rounds), "two rounds share a seed"
    # The environments that ran a paired episode are seeded afresh afterwards: two of them do
    # not go on with the same training episodes (at most a chance float32 collision or two).
    assert len(train) - len(set(train)) <= 2, sorted(train)
    if seed:
        # With --seed the rounds' seeds repeat in another run.
        again, _, _ = _compare_rounds(certifying_server, "pair-again", n, *seed)
        m = min(len(rounds), len(again))
        assert [sorted(o for o, _ in r) for r in rounds[:m]] == [sorted(o for o, _ in r) for r in again[:m]]


class _RecordingPool:
    def __init__(self):
        self.resets = []

    def send_reset(self, i, seed=None):
        self.resets.append((i, seed))


def test_a_compared_round_resets_twins_alike_and_reseeds_their_environments_afterwards():
    def worker(*extra):
        w = Worker(build_parser().parse_args(["--run", "r", "--env", "e", "--num-envs", "4", "--eval-episodes", "2",
                                              "--shield", "eval", *extra]))
        w.pool = _RecordingPool()
        return w, [_EnvState() for _ in range(4)]

    w, states = worker("--shield-compare", "--seed", "5")
    w._schedule_eval()
    for i, st in enumerate(states):  # four resets came back: each takes the next episode
        w._new_episode(i, st)
    assert [(st.eval, st.shielded, st.busy) for st in states] == [(True, False, "reset")] * 2 + [(True, True, "reset")] * 2
    (i0, a), (i1, b), (i2, a2), (i3, b2) = w.pool.resets  # each reset again, with its paired seed
    assert (i0, i1, i2, i3) == (0, 1, 2, 3) and a == a2 and b == b2 and a != b
    # The paired resets' observations start the episodes (no new episode is taken for them);
    # when the episodes end, each environment is seeded afresh (no two alike), then goes on.
    w.pool.resets.clear()
    for i, st in enumerate(states):
        w._send_reset(i, st)
    fresh = [seed for _, seed in w.pool.resets]
    assert None not in fresh and len(set(fresh) | {a, b}) == 6
    w._send_reset(0, states[0])
    assert w.pool.resets[-1] == (0, None)
    # The same --seed gives the same round seeds; the next round has others.
    w2, _ = worker("--shield-compare", "--seed", "5")
    w2._schedule_eval()
    assert [seed for _, seed in w2.eval_queue] == [a, b, a, b]
    w2._schedule_eval()
    assert not {seed for _, seed in list(w2.eval_queue)[4:]} & {a, b}
    # Without --shield-compare evaluation episodes keep their environment's stream.
    w3, states3 = worker()
    w3._schedule_eval()
    w3._new_episode(0, states3[0])
    assert states3[0].eval and states3[0].shielded and states3[0].busy is None and not w3.pool.resets
