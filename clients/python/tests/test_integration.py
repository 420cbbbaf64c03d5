"""End to end against the real server: `uspc serve` on free loopback ports with a fresh
database, the worker for a bounded number of steps, then what reached SQLite.

Needs the server binary in USPC_BIN (scripts/ci/python.sh passes it)."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import grpc
import numpy as np
import pytest

from helpers import finish, free_port, progress_lines, start_worker, wait_for, wait_serving
from uspc_client import StreamError, UspcClient, WorkerIdReused, env_spec_from_spaces, pb

USPC_BIN = os.environ.get("USPC_BIN")
pytestmark = pytest.mark.skipif(
    not USPC_BIN,
    reason="USPC_BIN is not set: the integration tests need the uspc server binary "
    "(scripts/ci/python.sh PATH/TO/uspc, or USPC_BIN=PATH/TO/uspc)",
)

SMALL_CONFIG = """\
[train]
update_after = 500
start_steps = 500
batch_size = 64
[td3]
hidden = [64, 64]
[uspc]
ssn_hidden = [64, 64]
k_loc = 8
k_glob = 8
"""


class Server:
    def __init__(self, tmp: Path, token: str | None = None):
        self.tmp = tmp
        self.db = tmp / "uspc.db"
        self.data = tmp / "data"
        self.data.mkdir(exist_ok=True)
        self.grpc_port, self.http_port = free_port(), free_port()
        while self.http_port == self.grpc_port:
            self.http_port = free_port()
        self.address = f"127.0.0.1:{self.grpc_port}"
        self.log_path = tmp / "server.log"
        self.token = token
        self.proc: subprocess.Popen | None = None

    def start(self, ready_timeout: float = 60.0) -> None:
        cmd = [
            USPC_BIN, "serve",
            "--grpc", self.address,
            "--http", f"127.0.0.1:{self.http_port}",
            "--db", str(self.db),
            "--data-dir", str(self.data),
        ]
        if self.token:
            cmd += ["--token", self.token]
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)
        client = UspcClient(self.address, token=self.token, timeout=2.0)
        wait_serving(self.proc, client, ready_timeout, self.log)

    def log(self, tail: int = 8000) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return "(no server log)"
        return "---- server log (tail) ----\n" + text[-tail:]

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._log.close()

    def kill(self) -> None:
        """SIGKILL: a crash, with no chance to flush or checkpoint."""
        assert self.proc is not None and self.proc.poll() is None, "server is not running"
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)
        self._log.close()

    def sql(self, query: str, *params):
        con = sqlite3.connect(f"file:{self.db}?mode=ro", uri=True, timeout=10)
        try:
            return con.execute(query, params).fetchall()
        finally:
            con.close()


@pytest.fixture
def server(tmp_path):
    s = Server(tmp_path)
    s.start()
    yield s
    s.stop()


def _run_worker_and_check(server: Server, tmp_path: Path, env_id: str, run: str, steps: int, num_envs: int,
                          eval_every: int, timeout: float):
    config = tmp_path / "small.toml"
    config.write_text(SMALL_CONFIG)
    args = [
        "--server", server.address, "--run", run, "--env", env_id, "--num-envs", str(num_envs),
        "--steps", str(steps), "--config", str(config), "--seed", "7",
        "--eval-every", str(eval_every), "--eval-episodes", "1", "--log-every", "5",
    ]
    t0 = time.monotonic()
    rc, out = finish(start_worker(*args), timeout)
    elapsed = time.monotonic() - t0
    assert rc == 0, f"worker exited {rc}\n{out}\n{server.log()}"
    print(out[-3000:])

    client = UspcClient(server.address)
    live = client.get_run(run)
    # --steps counts training steps over the pool: exactly that many reach the run.
    assert live.env_steps == steps, f"server counted {live.env_steps} steps\n{out}\n{server.log()}"
    assert f"all {steps} training transitions acknowledged" in out, out
    assert live.updates > 0, f"the learner made no updates\n{server.log()}"

    rows = server.sql("SELECT id, env_steps, updates, episodes, eval_episodes FROM runs WHERE name = ?", run)
    assert rows, f"run {run} is not in SQLite\n{server.log()}"
    run_id = rows[0][0]
    # Counters reach SQLite asynchronously: wait for the learner's updates to show (bounded).
    wait_for(lambda: server.sql("SELECT updates FROM runs WHERE id = ?", run_id)[0][0] > 0, 60,
             f"runs.updates > 0 in SQLite\n{server.log()}", interval=0.5)
    episodes = server.sql(
        "SELECT worker_id, episode_id, eval, reward, costs, length, violated FROM episodes WHERE run_id = ?", run_id
    )
    train = [e for e in episodes if e[2] == 0]
    evals = [e for e in episodes if e[2] == 1]
    assert train, f"no training episode in SQLite\n{out}\n{server.log()}"
    for e in episodes:
        costs = json.loads(e[4])
        assert isinstance(costs, list) and len(costs) == 1, e
        assert e[5] > 0
    _, env_steps, updates, n_eps, n_eval = server.sql(
        "SELECT id, env_steps, updates, episodes, eval_episodes FROM runs WHERE id = ?", run_id
    )[0]
    summary = dict(
        env=env_id, worker_seconds=round(elapsed, 1), server_env_steps=live.env_steps, server_updates=live.updates,
        sqlite_env_steps=env_steps, sqlite_updates=updates, sqlite_episodes=n_eps, sqlite_eval_episodes=n_eval,
        train_rows=len(train), eval_rows=len(evals),
        mean_cost=float(np.mean([json.loads(e[4])[0] for e in train])),
        mean_reward=float(np.mean([e[3] for e in train])),
    )
    print("INTEGRATION", json.dumps(summary))
    client.close()
    return summary, train, evals


def test_safety_gymnasium_circle_worker(server, tmp_path):
    pytest.importorskip("safety_gymnasium", reason="safety-gymnasium 1.0.0 is on the Python 3.10 stack only")
    summary, train, evals = _run_worker_and_check(
        server, tmp_path, "SafetyPointCircle1-v0", "circle", steps=2500, num_envs=4, eval_every=1000, timeout=540
    )
    assert all(e[5] == 500 for e in train), train
    assert evals, f"no evaluation episode reached SQLite: {summary}\n{server.log()}"


def test_gymnasium_pendulum_cost_worker(server, tmp_path):
    summary, train, _ = _run_worker_and_check(
        server, tmp_path, "uspc_client.cost_envs:PendulumCost-v1", "pendulum", steps=1500, num_envs=2,
        eval_every=600, timeout=400,
    )
    assert all(e[5] == 200 for e in train), train
    assert sum(json.loads(e[4])[0] for e in train) > 0, "Pendulum's speed cost never reached SQLite"


ON_POLICY_CONFIG = """
[onpolicy]
steps_per_epoch = 400
update_iters = 2
batch_size = 64
hidden = [16, 16]
"""


@pytest.mark.parametrize("algo", ["ppo-lag", "cpo"])
def test_python_worker_trains_an_on_policy_run_epoch_by_epoch(server, tmp_path, algo):
    # Every exploring action of an epoch comes from its version; what another version acted is
    # counted as stale, never learned from, and each version's epoch had 400 of its own.
    config = tmp_path / "onpolicy.toml"
    config.write_text(ON_POLICY_CONFIG)
    steps = 1400
    args = [
        "--server", server.address, "--run", algo, "--algo", algo,
        "--env", "uspc_client.cost_envs:PendulumCost-v1", "--num-envs", "2", "--steps", str(steps),
        "--config", str(config), "--seed", "5", "--eval-every", "0", "--log-every", "5",
    ]
    rc, out = finish(start_worker(*args), 400)
    assert rc == 0, f"worker exited {rc}\n{out}\n{server.log()}"
    client = UspcClient(server.address)
    live = client.get_run(algo)
    client.close()
    assert live.algorithm == algo
    assert live.env_steps == steps, f"{live}\n{out}"
    assert live.updates >= 1, f"no epoch completed: {live}\n{server.log()}"
    fresh = steps - live.stale_transitions
    assert 400 * live.updates <= fresh, f"an epoch learned from fewer than 400 of its own: {live}"
    scorer = UspcClient(server.address)
    scorer.attach(algo)
    with pytest.raises(Exception, match="V_c"):
        scorer.score(np.zeros(3, np.float32), np.zeros((1, 1), np.float32))
    scorer.close()


def test_python_worker_paced_by_the_server_stops_at_exactly_steps(server, tmp_path):
    # An odd --steps over 2 environments, small batches and limit, evaluation on: the run must
    # end with exactly `steps` training transitions, and at every progress line (5 a second)
    # the worker may be ahead of the acknowledged env_steps by at most its unacked limit (the
    # server adds train.max_ahead between acks and the learner).
    config = tmp_path / "small.toml"
    config.write_text(SMALL_CONFIG)
    steps, limit = 1501, 48
    args = [
        "--server", server.address, "--run", "paced", "--env", "uspc_client.cost_envs:PendulumCost-v1",
        "--num-envs", "2", "--steps", str(steps), "--config", str(config), "--seed", "3",
        "--eval-every", "700", "--eval-episodes", "1", "--batch-size", "16", "--max-unacked", str(limit),
        "--flush-interval", "0.2", "--log-every", "0.2",
    ]
    rc, out = finish(start_worker(*args), 400)
    assert rc == 0, f"worker exited {rc}\n{out}\n{server.log()}"
    client = UspcClient(server.address)
    live = client.get_run("paced")
    client.close()
    assert live.env_steps == steps, f"server counted {live.env_steps} steps\n{out}\n{server.log()}"
    assert live.eval_episodes >= 1, f"{live}\n{out}"
    assert f"all {steps} training transitions acknowledged" in out, out
    assert "dropped" not in out, out
    import re

    max_ahead = int(re.search(r"(?m)^max_ahead\s*=\s*(\d+)", live.config_toml).group(1))
    lines = progress_lines(out)
    assert len(lines) >= 3, out
    for s, e, lag, max_lag, lim in lines:
        assert lim == limit
        assert s - e <= max_ahead + limit, (s, e, out)
        assert s - e == lag <= max_lag <= limit, (s, e, lag, max_lag, out)
    print("PACED", json.dumps(dict(lines=len(lines), max_lag=max(l[3] for l in lines), max_ahead=max_ahead,
                                  updates=live.updates)))


def _max_policy_lag(server: Server, run: str) -> tuple[int, int]:
    """The largest policy lag any metrics window of `run` saw, and how many windows had one."""
    rows = server.sql(
        "SELECT m.\"values\" FROM metrics m JOIN runs r ON r.id = m.run_id WHERE r.name = ?", run
    )
    lags = [json.loads(v[0]).get("policy_lag_max") for v in rows]
    lags = [int(x) for x in lags if x is not None]
    return (max(lags) if lags else 0), len(lags)


def test_python_and_builtin_workers_run_the_same_experiment(server, tmp_path):
    # toy-1d through the Python worker (Toy1dCost-v0, the same task in Gymnasium form) and
    # through the built-in Rust worker, with one config, seed and budget, on one server. Each
    # run ends with exactly `steps` transitions, and the policy lag of every arriving batch
    # (learner updates since the model that chose its first action) stays within what pacing
    # allows: utd x (train.max_ahead + the worker's unacknowledged transitions + the batch being
    # filled), here 32 + 48 + 16, whatever the transport buffers. Before pacing on acks the
    # Python worker ran 20000 steps ahead.
    steps, limit, batch = 1000, 48, 16
    config = tmp_path / "toy.toml"
    printed = subprocess.run(
        [USPC_BIN, "train", "--env", "toy-1d", "--algo", "uspc-td3lag", "--steps", str(steps), "--print-config"],
        check=True, capture_output=True, text=True,
    ).stdout
    config.write_text(printed)
    common = ["--server", server.address, "--algo", "uspc-td3lag", "--config", str(config), "--seed", "0",
              "--steps", str(steps), "--num-envs", "4"]
    rc, out = finish(start_worker(*common, "--run", "py", "--env", "uspc_client.cost_envs:Toy1dCost-v0",
                                  "--cost-limit", "0.1", "--batch-size", str(batch), "--max-unacked", str(limit),
                                  "--eval-every", "0"), 400)
    assert rc == 0, f"python worker exited {rc}\n{out}\n{server.log()}"
    builtin = subprocess.run([USPC_BIN, "worker", *common, "--run", "rust", "--env", "toy-1d", "--no-eval"],
                             capture_output=True, text=True, timeout=300)
    assert builtin.returncode == 0, f"uspc worker exited {builtin.returncode}\n{builtin.stderr}\n{server.log()}"
    client = UspcClient(server.address)
    try:
        runs = {name: client.get_run(name) for name in ("py", "rust")}
    finally:
        client.close()
    import re

    for name, run in runs.items():
        assert run.env_steps == steps, f"{name}: {run.env_steps} steps\n{server.log()}"
        assert re.search(r"(?m)^max_ahead = 32\b", run.config_toml), run.config_toml
        wait_for(lambda n=name: _max_policy_lag(server, n)[1] > 0, 60, f"{name}: a metrics row with a lag",
                 interval=0.5)
        lag, windows = _max_policy_lag(server, name)
        assert lag <= 32 + limit + batch, f"{name}: policy lag {lag} over {windows} windows\n{server.log()}"
        print("SAME-EXPERIMENT", name, json.dumps(dict(max_policy_lag=lag, windows=windows, updates=run.updates)))
    py_cfg, rust_cfg = runs["py"].config_toml, runs["rust"].config_toml
    assert py_cfg == rust_cfg, "both runs resolved the same config"


def test_client_api_against_server(server):
    import gymnasium

    Box = gymnasium.spaces.Box
    spec = env_spec_from_spaces(Box(-1, 1, (3,)), Box(-2, 2, (1,)), num_costs=1, cost_limits=[25.0],
                                episode_len=200, name="api")
    c = UspcClient(server.address, batch_size=8)
    run = c.create_run("api", "uspc-td3lag", spec, config_toml=SMALL_CONFIG, seed=1)
    assert run.name == "api" and run.env.obs_dim == 3 and run.status == pb.RUN_STATUS_RUNNING
    assert UspcClient(server.address).create_run("api", "uspc-td3lag", spec).id == run.id  # get_if_exists
    with pytest.raises(grpc.RpcError) as err:
        UspcClient(server.address).create_run("api", "uspc-td3lag", spec, get_if_exists=False)
    assert err.value.code() == grpc.StatusCode.ALREADY_EXISTS

    acts, version = c.act(np.zeros((5, 3)), explore=True)
    assert acts.shape == (5, 1) and np.all(np.abs(acts) <= 2.0)
    det, _ = c.act(np.zeros(3), explore=False)
    assert det.shape == (1,)
    scores = c.score(np.zeros((2, 3)), np.zeros((2, 4, 1)))
    assert len(scores) == 1 and scores.safe.shape == (2, 4)
    assert scores[0]["ucb"].shape == (2, 4)

    n = 8
    c.log_transitions(
        np.full(n, 1, dtype=np.uint64), np.zeros((n, 3)), np.zeros((n, 1)), np.ones(n), np.zeros((n, 1)),
        np.zeros((n, 3)), [False] * (n - 1) + [True], [False] * n,
    )
    assert c.flush(timeout=30)
    assert c.last_ack.accepted == n and c.last_ack.episodes_finished == 1

    # A batch with an action outside the box is refused whole.
    c.log_transitions(
        np.full(n, 2, dtype=np.uint64), np.zeros((n, 3)), np.full((n, 1), 5.0), np.ones(n), np.zeros((n, 1)),
        np.zeros((n, 3)), [False] * n, [False] * n,
    )
    with pytest.raises(StreamError) as serr:
        c.flush(timeout=30)
    assert serr.value.code == grpc.StatusCode.INVALID_ARGUMENT, serr.value
    c.reset_stream()

    paused = c.pause_run()
    assert paused.status == pb.RUN_STATUS_PAUSED
    c.log_transitions(
        np.full(n, 3, dtype=np.uint64), np.zeros((n, 3)), np.zeros((n, 1)), np.ones(n), np.zeros((n, 1)),
        np.zeros((n, 3)), [False] * n, [False] * n,
    )
    with pytest.raises(StreamError) as perr:
        c.flush(timeout=30)
    assert perr.value.code == grpc.StatusCode.FAILED_PRECONDITION, perr.value
    c.reset_stream()
    c.resume_run()
    assert c.get_run().status == pb.RUN_STATUS_RUNNING
    c.close()


def test_create_run_takes_a_preset(server):
    # The preset picks the defaults under config_toml: "small" gives a task id the paper's
    # settings with 64-wide networks; "paper" the paper's sizes; an unknown one is refused.
    import gymnasium
    import re

    Box = gymnasium.spaces.Box
    spec = env_spec_from_spaces(Box(-1, 1, (3,)), Box(-1, 1, (2,)), num_costs=1, cost_limits=[25.0],
                                episode_len=500, name="SafetyPointCircle1-v0")
    c = UspcClient(server.address)
    try:
        small = c.create_run("p-small", "uspc-cvpo", spec, preset="small", get_if_exists=False)
        paper = c.create_run("p-paper", "uspc-cvpo", spec, preset="paper", get_if_exists=False)
        for run, hidden in [(small, "[64, 64]"), (paper, "[256, 256]")]:
            assert re.search(r"(?m)^ssn_hidden = " + re.escape(hidden), run.config_toml), run.config_toml
            assert re.search(r"(?m)^reward_critics = 1$", run.config_toml), "FSRL's training config"
        with pytest.raises(grpc.RpcError) as err:
            c.create_run("p-bad", "uspc-cvpo", spec, preset="huge", get_if_exists=False)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "preset" in err.value.details()
        assert "p-bad" not in [r.name for r in c.list_runs()]
    finally:
        c.close()


def test_token_is_required_when_set(tmp_path):
    s = Server(tmp_path, token="t0ken-at-least-16-bytes")
    s.start()
    try:
        with pytest.raises(grpc.RpcError) as err:
            UspcClient(s.address).list_runs()
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert UspcClient(s.address, token="t0ken-at-least-16-bytes").list_runs() == []
    finally:
        s.stop()


def test_worker_survives_server_restart(tmp_path):
    s = Server(tmp_path)
    s.start()
    config = tmp_path / "small.toml"
    config.write_text(SMALL_CONFIG)
    proc = start_worker(
        "--server", s.address, "--run", "restart", "--env", "uspc_client.cost_envs:PendulumCost-v1",
        "--num-envs", "2", "--steps", "1200", "--config", str(config), "--eval-every", "0",
        "--flush-interval", "0.2", "--log-every", "2",
    )
    try:
        c = UspcClient(s.address)
        wait_for(lambda: any(r.name == "restart" and r.env_steps >= 300 for r in c.list_runs()), 120,
                 f"worker's first steps\n{s.log()}", interval=0.5)
        c.close()
        s.stop()
        time.sleep(1.0)
        s.start()
        rc, out = finish(proc, 300)
        assert rc == 0, f"{out}\n{s.log()}"
        assert "reconnect" in out, out
        rows = s.sql("SELECT env_steps FROM runs WHERE name = 'restart'")
        assert rows and rows[0][0] > 300, f"{rows}\n{out}\n{s.log()}"
    finally:
        if proc.poll() is None:
            proc.kill()
        s.stop()


# ----- exactly-once delivery across a server crash ------------------------------------------

EPISODE = 10  # transitions per logged episode


def _api_spec():
    import gymnasium

    Box = gymnasium.spaces.Box
    return env_spec_from_spaces(Box(-1, 1, (3,)), Box(-2, 2, (1,)), num_costs=1, cost_limits=[25.0],
                                episode_len=200, name="crash")


def _log_episodes(c: UspcClient, first: int, count: int) -> None:
    """Logs episodes first .. first + count - 1, EPISODE transitions each, every fourth one an
    evaluation episode; each ends terminated."""
    n = EPISODE
    for ep in range(first, first + count):
        obs = np.full((n, 3), ep / 1000.0)
        c.log_transitions(np.full(n, ep, dtype=np.uint64), obs, np.zeros((n, 1)), np.ones(n), np.zeros((n, 1)),
                          obs, [False] * (n - 1) + [True], [False] * n, eval=ep % 4 == 0)


def _deliver(c: UspcClient, timeout: float = 60.0) -> None:
    """Flushes until everything is acknowledged, reconnecting (resending) after a broken stream."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if c.flush(timeout=max(0.1, deadline - time.monotonic())):
                return
        except StreamError as err:
            assert err.code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL,
                                grpc.StatusCode.CANCELLED), err
            c.reset_stream()
            c.reconnect()
        assert time.monotonic() < deadline, f"not delivered in {timeout} s: {c.pending()}"


def test_client_resends_after_a_server_crash_and_nothing_counts_twice(tmp_path):
    s = Server(tmp_path)
    s.start()
    c = UspcClient(s.address, worker_id="crash-w", batch_size=16, max_unacked=64, flush_interval=1e9)
    try:
        c.create_run("crash", "uspc-td3lag", _api_spec(), config_toml=SMALL_CONFIG, seed=1)
        _log_episodes(c, 1, 16)
        _deliver(c)
        # Up to max_unacked in flight (some applied, some acked, some neither: whatever the
        # crash catches), then SIGKILL and a restart on the same database and data directory.
        _log_episodes(c, 17, 6)
        c._send_buffer()
        s.kill()
        s.start()
        _deliver(c)
        _log_episodes(c, 23, 10)
        _deliver(c)
        assert not c.pending() and not c.dropped, (c.pending(), c.dropped)
        assert c.acked_train == c.train_logged
        run = c.get_run()
        episodes = list(range(1, 33))
        train_eps = [e for e in episodes if e % 4 != 0]
        assert c.train_logged == EPISODE * len(train_eps)
        assert run.env_steps == c.train_logged, f"{run.env_steps} != {c.train_logged}\n{s.log()}"
        assert (run.episodes, run.eval_episodes) == (len(train_eps), len(episodes) - len(train_eps)), s.log()
        print(f"crash test: {c.batches_sent} batches, {c.batches_resent} resent, {c.duplicates} acked as duplicates")
    finally:
        c.close(timeout=5)
        s.stop()
    rows = s.sql("SELECT worker_id, episode_id, length FROM episodes WHERE run_id = ?", run.id)
    assert sorted(int(r[1]) for r in rows) == episodes and all(r[2] == EPISODE for r in rows), rows


def test_a_reused_worker_id_is_refused_clearly(server):
    first = UspcClient(server.address, worker_id="same", batch_size=16)
    first.create_run("reuse", "uspc-td3lag", _api_spec(), config_toml=SMALL_CONFIG)
    _log_episodes(first, 1, 2)
    assert first.flush(timeout=30)
    first.close()
    # A second process under the same id starts its numbering at 1 again: already applied.
    second = UspcClient(server.address, worker_id="same", batch_size=16)
    second.attach("reuse")
    with pytest.raises(WorkerIdReused, match="fresh worker id"):
        _log_episodes(second, 3, 2)  # 2 batches: the first one's ack ends the stream
        second.flush(timeout=30)
    assert second.get_run().env_steps == first.train_logged  # nothing of the second applied
    second.close()
    assert second.dropped.transitions == second.transitions_logged and not second.pending()


def _chromium_plays(url: str, tmp_path: Path) -> bool:
    """Whether headless Chromium decodes the video on the dashboard page `url`: the page's
    script marks `data-playable="yes"` on the `<video>` once a frame is decoded ("no" on an
    error). Like the Rust browser tests, a missing Chromium fails unless USPC_SKIP_BROWSER=1
    (then this check is skipped, saying so)."""
    import re
    import shutil

    browser = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None)
    if browser is None:
        if os.environ.get("USPC_SKIP_BROWSER") == "1":
            print("USPC_SKIP_BROWSER=1: not checking playback in Chromium")
            return True
        pytest.fail("chromium not found: run scripts/ci/chromium.sh, or set USPC_SKIP_BROWSER=1 to skip")
    profile = tmp_path / f"chromium-{abs(hash(url))}"
    dom = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-dev-shm-usage",
         f"--user-data-dir={profile}", "--autoplay-policy=no-user-gesture-required",
         "--virtual-time-budget=5000", "--dump-dom", url],
        capture_output=True, text=True, timeout=60,
    ).stdout
    tag = re.search(r'<video[^>]*id="episode-video"[^>]*>', dom)
    assert tag, f"no video element on {url}: {dom[:2000]}"
    return 'data-playable="yes"' in tag.group(0)


def test_worker_records_evaluation_videos(server, tmp_path):
    """`--record-video 1` against the real server: two evaluation rounds (--eval-every 20,
    --steps 40), one 8-step 64 x 64 SafetyPointCircle1-v0 video each. Each is stored once (a
    `media` row and its file under the data directory), the dashboard serves the same bytes,
    and it decodes (PyAV) to 9 frames (reset + 8 steps) of 64 x 64 and in headless Chromium on
    its dashboard page; the run's training count is exactly --steps (the recorded episodes are
    no transitions)."""
    pytest.importorskip("safety_gymnasium", reason="safety-gymnasium 1.0.0 is on the Python 3.10 stack only")
    pytest.importorskip("av", reason="PyAV (the video extra) is not installed")
    import urllib.request

    from uspc_client import video

    config = tmp_path / "small.toml"
    config.write_text(SMALL_CONFIG)
    rc, out = finish(start_worker(
        "--server", server.address, "--run", "vid", "--env", "SafetyPointCircle1-v0", "--num-envs", "1",
        "--threads", "--steps", "40", "--config", str(config), "--seed", "5", "--eval-every", "20",
        "--record-video", "1", "--record-video-steps", "8", "--video-size", "64x64", "--log-every", "60",
    ), 240)
    assert rc == 0, f"worker exited {rc}\n{out}\n{server.log()}"
    assert "video: 2 uploaded (0 already stored), 0 dropped" in out, f"{out}\n{server.log()}"
    assert "all 40 training transitions acknowledged" in out, out
    run_id = server.sql("SELECT id FROM runs WHERE name = 'vid'")[0][0]
    rows = server.sql(
        "SELECT id, worker_id, round_env_step, episode, content_type, steps, path, bytes, model_version "
        "FROM media WHERE run_id = ? ORDER BY round_env_step", run_id)
    assert [(r[2], r[3], r[4], r[5]) for r in rows] == [(20, 0, "video/mp4", 8), (40, 0, "video/mp4", 8)], rows
    assert len({r[1] for r in rows}) == 1
    for mid, _w, _round, _ep, _ct, _steps, path, nbytes, _version in rows:
        data = (server.data / path).read_bytes()
        assert len(data) == nbytes and data[4:8] == b"ftyp"
        with urllib.request.urlopen(f"http://127.0.0.1:{server.http_port}/runs/{run_id}/media/{mid}.mp4",
                                    timeout=30) as resp:
            assert resp.read() == data
        frames = video.decode_mp4(data)
        assert len(frames) == 9 and frames[0].shape == (64, 64, 3), (len(frames), frames[0].shape)
        assert frames[0].std() > 1, "a blank frame"
        assert _chromium_plays(f"http://127.0.0.1:{server.http_port}/runs/{run_id}/media/{mid}", tmp_path), \
            "Chromium did not decode the recorded video on its page"
    # What the worker does after a lost answer: the same upload again is the stored one.
    c = UspcClient(server.address)
    mid, worker, round_step, ep, _ct, steps, path, nbytes, version = rows[0]
    again = c.put_episode_media(pb.MediaHeader(run="vid", worker_id=worker, round_env_step=round_step, episode=ep,
                                               model_version=version, steps=steps), (server.data / path).read_bytes())
    assert (again.id, again.bytes, again.duplicate) == (mid, nbytes, True)
    assert server.sql("SELECT COUNT(*) FROM media WHERE run_id = ?", run_id)[0][0] == 2
    assert c.get_run("vid").env_steps == 40
    c.close()
