"""`uspc-worker --ray`: worker actors on a real local Ray runtime against the real server.

Two actors train one Toy1dCost-v0 run (one-step episodes, so the run's `episodes` equals its
`env_steps` exactly unless an episode was counted twice: the server keeps one row per worker
and episode id and counts only new rows). Actor 1 is killed mid-run; Ray restarts it, the
supervisor starts a new life under a fresh worker id, and the run keeps growing with nothing
counted twice. The first test drives the Python API in this process (`ray.init` here, the
actor killed with `ray.kill`), the second the command line (`--ray local`, the actor's process
killed with SIGKILL).

Needs Ray (the optional extra, on the Python 3.11 stack in CI) and USPC_BIN; the plan helpers'
tests need neither."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from helpers import wait_for, worker_cmd
from test_integration import SMALL_CONFIG, USPC_BIN, Server
from test_integration import server  # noqa: F401 - the fixture: a real uspc serve
from uspc_client import UspcClient
from uspc_client import ray as uspc_ray
from uspc_client.worker import build_parser, main

TOY = "uspc_client.cost_envs:Toy1dCost-v0"
needs_server = pytest.mark.skipif(
    not USPC_BIN,
    reason="USPC_BIN is not set: the Ray tests need the uspc server binary (scripts/ci/python.sh PATH/TO/uspc)",
)
NO_RAY = (
    "Ray is not installed on this Python: it is the optional extra `pip install './clients/python[ray]'` "
    "(scripts/ci/python.sh installs it on the Python 3.11 stack only)"
)


def _import_ray():
    return pytest.importorskip("ray", reason=NO_RAY)


# ----- the plan (no Ray, no server) -----------------------------------------------------------


def test_steps_split_evenly_and_only_actor_0_evaluates():
    assert [uspc_ray.share(1001, 3, i) for i in range(3)] == [334, 334, 333]
    assert sum(uspc_ray.share(1001, 3, i) for i in range(3)) == 1001
    assert uspc_ray.share(0, 3, 1) == 0  # no --steps: the run's budget decides
    assert uspc_ray.actor_eval_every(1000, 3, 0) == 334
    assert uspc_ray.actor_eval_every(1000, 3, 1) == 0
    assert uspc_ray.actor_eval_every(0, 3, 0) == 0


def test_every_life_has_its_own_worker_id_and_seeds():
    ids = {uspc_ray.life_worker_id("h-1", a, r) for a in range(3) for r in range(3)}
    assert len(ids) == 9 and "h-1-a1-r2" in ids
    seeds = {uspc_ray.life_seed(7, a, r, 3, 4, keep=False) for a in range(3) for r in range(3)}
    assert len(seeds) == 9 and uspc_ray.life_seed(7, 0, 0, 3, 4, keep=False) == 7
    # Before the run exists, actor 0 keeps --seed in every life (it may be the one creating it).
    assert uspc_ray.life_seed(7, 0, 2, 3, 4, keep=True) == 7
    assert uspc_ray.life_seed(None, 2, 1, 3, 4, keep=False) is None
    args = build_parser().parse_args(["--run", "r", "--env", TOY, "--steps", "10", "--eval-every", "8",
                                      "--seed", "1", "--num-envs", "2", "--config", "c.toml"])
    a = uspc_ray.life_args(args, index=1, life=1, workers=2, steps=4, base_id="b", keep_seed=False)
    assert (a.worker_id, a.steps, a.eval_every, a.seed) == ("b-a1-r1", 4, 0, 1 + (1 + 2) * 2)
    assert (args.worker_id, args.steps, args.seed) == (None, 10, 1)  # the CLI's are untouched


def test_ray_flags_parse_and_are_checked(capsys):
    args = build_parser().parse_args(["--run", "r", "--env", TOY, "--ray", "local", "--workers", "3",
                                      "--ray-num-cpus", "0.5", "--ray-max-restarts", "-1"])
    assert (args.ray, args.workers, args.ray_num_cpus, args.ray_max_restarts) == ("local", 3, 0.5, -1)
    assert main(["--run", "r", "--env", TOY, "--workers", "2"]) == 2
    assert "--workers needs --ray" in capsys.readouterr().err
    assert main(["--run", "r", "--env", TOY, "--ray", "local", "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err


def test_the_module_does_not_shadow_ray():
    ray = _import_ray()
    assert uspc_ray.import_ray() is ray
    assert "uspc_client" not in Path(ray.__file__).parts


# ----- against the server ---------------------------------------------------------------------


@pytest.fixture
def ray_runtime():
    """A small Ray runtime on this machine, always shut down."""
    ray = _import_ray()
    ray.init(address="local", num_cpus=2, include_dashboard=False,
             object_store_memory=uspc_ray.LOCAL_OBJECT_STORE_BYTES, logging_level="warning")
    try:
        yield ray
    finally:
        ray.shutdown()


def _worker_args(server: Server, tmp_path: Path, run: str, steps: int) -> list[str]:
    config = tmp_path / "small.toml"
    config.write_text(SMALL_CONFIG)
    return [
        "--server", server.address, "--run", run, "--env", TOY, "--algo", "uspc-td3lag", "--cost-limit", "0.1",
        "--num-envs", "2", "--steps", str(steps), "--config", str(config), "--seed", "3", "--eval-every", "400",
        "--eval-episodes", "1", "--batch-size", "32", "--flush-interval", "0.2", "--log-every", "2",
    ]


def _run(server: Server, name: str):
    c = UspcClient(server.address)
    try:
        return c.get_run(name)
    finally:
        c.close()


def _episode_rows(server: Server, run: str) -> dict[tuple[str, int], int]:
    """Episodes in SQLite per (worker id, eval)."""
    rows = server.sql(
        "SELECT e.worker_id, e.eval, COUNT(*) FROM episodes e JOIN runs r ON r.id = e.run_id "
        "WHERE r.name = ? GROUP BY e.worker_id, e.eval", run,
    )
    return {(w, ev): n for w, ev, n in rows}


def _check_nothing_counted_twice(server: Server, run_name: str, steps: int) -> tuple[object, dict]:
    run = _run(server, run_name)
    # One-step episodes: a repeated (worker id, episode id) would count in env_steps only.
    assert run.env_steps >= steps, f"{run.env_steps} < {steps}\n{server.log()}"
    assert run.episodes == run.env_steps, f"episodes {run.episodes} != env_steps {run.env_steps}\n{server.log()}"
    assert run.eval_episodes >= 1, run
    # The episodes reach SQLite asynchronously: wait (bounded) for all of them.
    wait_for(lambda: sum(n for (_, ev), n in _episode_rows(server, run_name).items() if not ev) == run.episodes,
             60, f"{run.episodes} training episodes in SQLite\n{server.log()}", interval=0.5)
    return run, _episode_rows(server, run_name)


@needs_server
def test_api_two_actors_one_killed_is_restarted_and_nothing_counts_twice(server, ray_runtime, tmp_path):
    ray = ray_runtime
    steps = 3000
    args = build_parser().parse_args(_worker_args(server, tmp_path, "ray-api", steps) + ["--worker-id", "t"])
    sup = uspc_ray.RayWorkers(args, workers=2, num_cpus=1.0, max_restarts=2, poll_interval=0.5)
    outcome: dict[str, object] = {}

    def supervise() -> None:
        try:
            outcome["rc"] = sup.run(timeout=150)
        except BaseException as err:  # noqa: BLE001 - reported by the test
            outcome["error"] = err

    t0 = time.monotonic()
    thread = threading.Thread(target=supervise, daemon=True)
    thread.start()
    try:
        victim = sup.slots[1]
        wait_for(lambda: victim.status is not None and victim.status["acked"] >= 300 or "error" in outcome, 90,
                 f"actor 1's first acked steps: {sup.describe()}\n{server.log()}")
        assert "error" not in outcome, outcome
        before = _run(server, "ray-api").episodes
        ray.kill(sup.handle(1), no_restart=False)
        wait_for(lambda: victim.restarts == 1 and victim.status is not None and victim.status["life"] == 1
                 and victim.status["acked"] > 0, 60, f"actor 1 restarted and stepping: {sup.describe()}")
        wait_for(lambda: _run(server, "ray-api").episodes > before + 100, 60,
                 f"the run's episodes growing after the restart\n{server.log()}", interval=0.5)
        thread.join(timeout=150)
        assert not thread.is_alive(), f"the supervisor did not finish: {sup.describe()}"
    finally:
        if thread.is_alive():
            sup.stop()
            thread.join(timeout=60)
    assert outcome.get("rc") == 0, f"{outcome} {sup.describe()}\n{server.log()}"
    elapsed = time.monotonic() - t0

    run, rows = _check_nothing_counted_twice(server, "ray-api", steps)
    a0, a1 = sup.slots
    assert [h["worker_id"] for h in a0.history] == ["t-a0-r0"] and a0.restarts == 0
    assert [(h["worker_id"], h["how"]) for h in a1.history] == [("t-a1-r0", "lost"), ("t-a1-r1", "ended")]
    lost, second = a1.history
    # Each life's rows are exactly what the server applied from it: actor 0 and the second life
    # made their shares to the step; the dead life got at least what it had reported acked, and
    # whatever it got beyond that is the only excess over --steps.
    assert rows[("t-a0-r0", 0)] == a0.share == steps // 2
    assert rows[("t-a1-r1", 0)] == second["acked"] == a1.share - lost["acked"]
    assert rows[("t-a1-r0", 0)] >= lost["acked"] >= 300
    assert run.env_steps == steps + rows[("t-a1-r0", 0)] - lost["acked"]
    assert {w for w, ev in rows if ev} == {"t-a0-r0"}, "only actor 0 evaluates"
    print("RAY-API", dict(seconds=round(elapsed, 1), env_steps=run.env_steps, episodes=run.episodes,
                          eval_episodes=run.eval_episodes, rows=rows, lost_life=lost))


class _Lines:
    """A subprocess's output, read line by line in the background, for waiting on a line."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.lines.append(line)

    def find(self, pattern: str) -> re.Match | None:
        rx = re.compile(pattern)
        for line in list(self.lines):
            m = rx.search(line)
            if m:
                return m
        return None

    def last(self, pattern: str) -> re.Match | None:
        rx = re.compile(pattern)
        found = None
        for line in list(self.lines):
            found = rx.search(line) or found
        return found

    def text(self) -> str:
        return "".join(self.lines)

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)


def _end(proc: subprocess.Popen) -> None:
    """Ends a driver still running (a failed test): SIGTERM asks it to finish and shut Ray
    down, a second SIGTERM aborts, a kill is the last resort."""
    for sig, wait in ((signal.SIGTERM, 30), (signal.SIGTERM, 20)):
        if proc.poll() is not None:
            return
        proc.send_signal(sig)
        try:
            proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            pass
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)


@needs_server
def test_cli_ray_local_actor_process_killed_is_restarted(server, tmp_path):
    _import_ray()
    steps = 4000
    # Progress lines (the supervisor's view of each actor) twice a second: the kill comes early
    # in actor 1's share of 2000, whatever the pace.
    cmd = worker_cmd(*_worker_args(server, tmp_path, "ray-cli", steps), "--log-every", "0.5", "--ray", "local",
                     "--workers", "2", "--ray-num-cpus", "1", "--ray-max-restarts", "2", "--worker-id", "c")
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    out = _Lines(proc)
    try:
        wait_for(lambda: proc.poll() is not None or out.last(r"actor 1 \(c-a1-r0, life 0\): .* acked (\d+)")
                 and int(out.last(r"actor 1 \(c-a1-r0, life 0\): .* acked (\d+)").group(1)) >= 100, 120,
                 "actor 1's first acked steps", interval=0.2)
        assert proc.poll() is None, f"driver exited {proc.returncode}\n{out.text()}"
        pid = int(out.find(r"actor 1: worker c-a1-r0 running \(pid (\d+) on ").group(1))
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: out.find(r"actor 1: worker c-a1-r1 running") or proc.poll() is not None, 60,
                 "actor 1's second life", interval=0.2)
        proc.wait(timeout=150)
    except BaseException:
        _end(proc)
        out.join(10)
        print(out.text()[-20000:])
        raise
    out.join(10)
    text = out.text()
    assert proc.returncode == 0, f"driver exited {proc.returncode}\n{text[-20000:]}\n{server.log()}"
    assert re.search(r"actor 1: lost during life 0", text), text
    restarted = re.search(r"actor 1: restarted by Ray \(restart 1 of 2; pid \d+ on [^)]*\); life 0 had \d+ steps, "
                          r"(\d+) acked at its last report", text)
    assert restarted, text
    assert re.search(r"all 2 actor\(s\) ended: \d+ acked training steps, 1 restart\(s\), 1 life/lives lost", text)
    run, rows = _check_nothing_counted_twice(server, "ray-cli", steps)
    assert {w for w, _ in rows} == {"c-a0-r0", "c-a1-r0", "c-a1-r1"}, rows
    # As in the API test: the shares to the step, the dead life's unreported acks the only excess.
    lost_acked = int(restarted.group(1))
    assert rows[("c-a0-r0", 0)] == steps // 2
    assert rows[("c-a1-r1", 0)] == steps // 2 - lost_acked
    assert rows[("c-a1-r0", 0)] >= lost_acked >= 100
    assert run.env_steps == steps + rows[("c-a1-r0", 0)] - lost_acked
    print("RAY-CLI", dict(seconds=round(time.monotonic() - t0, 1), env_steps=run.env_steps, episodes=run.episodes,
                          eval_episodes=run.eval_episodes, rows=rows))


@needs_server
def test_uspc_experiment_places_a_gymnasium_cells_workers_on_ray(tmp_path):
    # `uspc experiment --ray local`: the runner starts the cell's Python worker as
    # `uspc-worker ... --ray local --workers 2`, so two actors stream to the cell's run.
    _import_ray()
    import sys

    worker = Path(sys.executable).with_name("uspc-worker")
    steps = 600
    spec = tmp_path / "ray-grid.toml"
    spec.write_text(
        f'name = "ray-grid"\nenvs = ["Toy1dCost-v0"]\nalgorithms = ["uspc-td3lag"]\nseeds = [0]\nsteps = {steps}\n'
        "[config]\ntrain = { start_steps = 100, update_after = 100, batch_size = 32, eval_every = 0 }\n"
        "td3 = { hidden = [32, 32] }\nuspc = { ssn_hidden = [32, 32], ensemble_size = 3, k_loc = 4, k_glob = 4 }\n"
        f'[python]\ncommand = "{worker}"\nnum_envs = 2\nargs = ["--cost-limit", "0.1", "--worker-id", "x"]\n'
    )
    db = tmp_path / "grid.db"
    done = subprocess.run(
        [USPC_BIN, "experiment", str(spec), "--db", str(db), "--data-dir", str(tmp_path / "data"), "--quiet",
         "--ray", "local", "--ray-workers", "2"],
        capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, f"{done.stdout}\n{done.stderr}"
    import sqlite3

    con = sqlite3.connect(db)
    try:
        (env_steps, episodes), = con.execute("SELECT env_steps, episodes FROM runs").fetchall()
        workers = {w for (w,) in con.execute("SELECT DISTINCT worker_id FROM episodes")}
    finally:
        con.close()
    assert env_steps == steps and episodes == steps, (env_steps, episodes)
    assert workers == {"x-a0-r0", "x-a1-r0"}, workers
