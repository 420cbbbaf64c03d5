"""The shield end to end: `UspcClient.filter`, the `Shield` wrapper and `uspc-worker --shield`
against a real `uspc serve` (USPC_BIN), on Toy1dCost-v0 (toy-1d in Gymnasium form)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from helpers import finish, start_worker
from test_integration import USPC_BIN, Server
from test_integration import server  # noqa: F401 - the fixture: a real uspc serve
from uspc_client import Shield, UspcClient

pytestmark = pytest.mark.skipif(not USPC_BIN, reason="USPC_BIN is not set: the shield tests need the uspc server binary")

ENV = "uspc_client.cost_envs:Toy1dCost-v0"
CONFIG = """\
[train]
start_steps = 100
update_after = 100
batch_size = 32
[td3]
hidden = [32, 32]
[uspc]
ssn_hidden = [32, 32]
ensemble_size = 3
k_loc = 4
k_glob = 4
"""


def _worker(server: Server, tmp_path, run: str, steps: int, *extra: str) -> str:
    config = tmp_path / "toy.toml"
    config.write_text(CONFIG)
    rc, out = finish(start_worker(
        "--server", server.address, "--run", run, "--env", ENV, "--cost-limit", "0.1", "--config", str(config),
        "--seed", "1", "--steps", str(steps), "--num-envs", "4", "--batch-size", "16", *extra,
    ), 300)
    assert rc == 0, f"worker exited {rc}\n{out}\n{server.log()}"
    return out


class Recorder(gymnasium.Wrapper):
    """Remembers the action the environment itself received."""

    def step(self, action):
        self.received = np.array(action, dtype=np.float32)
        return self.env.step(action)


def _walk(env: Shield, inner: Recorder, client: UspcClient, margin: float, steps: int) -> dict[str, int]:
    """Random proposals through the wrapper; checks every step against ScoreAction."""
    rng = np.random.default_rng(5)
    kinds = {"kept": 0, "certified": 0}
    obs, _ = env.reset(seed=3)
    for _ in range(steps):
        proposed = rng.uniform(-1.0, 1.0, size=(1,)).astype(np.float32)
        before = client.score(obs[None], proposed[None])[0]
        s_before, h = float(before["ssn"][0, 0]), before["threshold"]
        next_obs, _, terminated, truncated, info = env.step(proposed)
        shield = info["shield"]
        # The environment got the filter's answer, and `modified` says whether it moved.
        np.testing.assert_array_equal(inner.received, env.last.actions.reshape(1))
        assert shield["modified"] == (not np.array_equal(inner.received, proposed))
        after = client.score(obs[None], inner.received[None])[0]
        if shield["certified"]:
            assert float(after["ssn"][0, 0]) <= h - margin, (obs, inner.received, shield)
            kinds["certified"] += 1
        # The server certifies with a guard band of 1e-5 * (1 + |h|) against float rounding.
        if s_before <= h - margin - 1e-4 * (1 + abs(h)):
            np.testing.assert_array_equal(inner.received, proposed)
            assert shield["certified"]
            kinds["kept"] += 1
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    return kinds


def test_the_shield_wrapper_changes_only_uncertified_actions(server, tmp_path):
    _worker(server, tmp_path, "toy", 600, "--eval-every", "0")
    client = UspcClient(server.address)
    client.attach("toy")
    inner = Recorder(gymnasium.make(ENV))
    print("margin 0:", _walk(Shield(inner, client), inner, client, 0.0, 60))
    # Nothing clears this margin, whatever the networks learned: every answer is uncertified.
    impossible = _walk(Shield(inner, client, margin=1e6), inner, client, 1e6, 20)
    assert impossible == {"kept": 0, "certified": 0}, impossible
    client.close()


def test_filter_answers_one_row_per_observation(server, tmp_path):
    _worker(server, tmp_path, "toy", 300, "--eval-every", "0")
    client = UspcClient(server.address)
    client.attach("toy")
    obs = np.linspace(-1, 1, 7, dtype=np.float32).reshape(7, 1)
    f = client.filter(obs, np.ones((7, 1), dtype=np.float32), margin=0.01, prefer="safest", candidates=8)
    assert f.actions.shape == (7, 1) and f.certified.shape == (7,) and f.distance.shape == (7,)
    assert np.all(np.abs(f.actions) <= 1.0)
    assert f.constraints[0]["surrogate"] == "SSN"
    one = client.filter(np.zeros(1, dtype=np.float32), np.zeros(1, dtype=np.float32))
    assert one.actions.shape == (1,) and isinstance(bool(one.certified), bool)
    client.close()


def test_worker_shield_records_interventions_and_compares_evaluation(server, tmp_path):
    _worker(server, tmp_path, "shielded", 400, "--shield", "all", "--shield-compare",
            "--eval-every", "150", "--eval-episodes", "3")
    run_id = server.sql("SELECT id FROM runs WHERE name = 'shielded'")[0][0]
    train = server.sql("SELECT shield_steps, shield_modified, shield_distance FROM episodes "
                       "WHERE run_id = ? AND eval = 0", run_id)
    assert len(train) == 400
    assert all(steps == 1 and modified in (0, 1) and dist >= 0 for steps, modified, dist in train), train[:5]
    evals = server.sql("SELECT shield_steps FROM episodes WHERE run_id = ? AND eval = 1", run_id)
    shielded = sum(1 for (s,) in evals if s > 0)
    assert shielded >= 3 and 2 * shielded == len(evals), evals
