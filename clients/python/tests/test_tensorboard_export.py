"""`uspc export --tensorboard` read back by TensorBoard's own reader (EventAccumulator, as
`tensorboard --logdir` loads scalars): every metrics row, episode and evaluation round of a
real run, value for value against the SQLite file the run wrote.

Needs the uspc binary in USPC_BIN (scripts/ci/python.sh passes it) and the tensorboard package
(on the Python 3.11 stack)."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

USPC_BIN = os.environ.get("USPC_BIN")
pytestmark = pytest.mark.skipif(not USPC_BIN, reason="USPC_BIN is not set")


def flatten(tag: str, v, out: dict) -> None:
    """The export's rule: numbers, booleans as 0/1, arrays by index, objects by key."""
    if isinstance(v, bool):
        out[tag] = float(v)
    elif isinstance(v, (int, float)):
        out[tag] = float(v)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            flatten(f"{tag}/{i}", x, out)
    elif isinstance(v, dict):
        for k, x in v.items():
            flatten(f"{tag}/{k}", x, out)


def expected(db: Path, name: str) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] in recording order, straight from the database."""
    con = sqlite3.connect(db)
    run_id, config = con.execute("SELECT id, config FROM runs WHERE name = ?", (name,)).fetchone()
    round_size = json.loads(config)["train"]["eval_episodes"]
    want: dict[str, list] = defaultdict(list)
    for step, values in con.execute(
        'SELECT env_step, "values" FROM metrics WHERE run_id = ? ORDER BY id', (run_id,)
    ):
        flat: dict = {}
        flatten("metrics", json.loads(values), flat)
        for tag, x in flat.items():
            want[tag].append((step, x))
    pending: list = []
    rows = con.execute(
        "SELECT eval, reward, costs, violated, length, env_step, shield_steps"
        " FROM episodes WHERE run_id = ? ORDER BY id",
        (run_id,),
    )
    for ev, reward, costs, violated, length, step, shield_steps in rows:
        assert shield_steps == 0, "this run has no shield"
        kind = "eval" if ev else "train"
        cost = sum(json.loads(costs))
        for tag, x in [("reward", reward), ("cost", cost), ("violated", violated), ("length", length)]:
            want[f"{kind}/{tag}"].append((step, float(x)))
        if ev:
            pending.append((reward, cost, violated))
            if len(pending) == round_size:
                for i, tag in enumerate(["reward", "cost", "violation_rate"]):
                    want[f"eval_round/{tag}"].append((step, float(np.mean([p[i] for p in pending]))))
                pending = []
    return want


def test_export_reads_back_in_tensorboard_value_for_value(tmp_path: Path):
    event_accumulator = pytest.importorskip(
        "tensorboard.backend.event_processing.event_accumulator"
    )
    db, name = tmp_path / "uspc.db", "tb/toy-1d/td3lag/s0"
    # toy-1d evaluates 100 episodes every 1000 steps: 2 rounds in 2000 steps.
    subprocess.run(
        [USPC_BIN, "train", "--env", "toy-1d", "--algo", "td3lag", "--steps", "2000",
         "--db", str(db), "--name", name, "--quiet"],
        check=True, timeout=600,
    )
    out = tmp_path / "logs"
    subprocess.run(
        [USPC_BIN, "export", name, "--tensorboard", str(out), "--db", str(db)],
        check=True, timeout=120,
    )
    files = list((out / "tb" / "toy-1d" / "td3lag" / "s0").glob("events.out.tfevents.*"))
    assert len(files) == 1, files
    acc = event_accumulator.EventAccumulator(
        str(files[0]), size_guidance={event_accumulator.SCALARS: 0}
    )
    acc.Reload()
    want = expected(db, name)
    assert len(want["eval_round/reward"]) == 2
    assert len(want["metrics/lambdas/0"]) > 0
    assert sorted(acc.Tags()["scalars"]) == sorted(want)
    for tag, points in want.items():
        got = [(e.step, e.value) for e in acc.Scalars(tag)]
        assert [s for s, _ in got] == [s for s, _ in points], tag
        # TensorBoard keeps scalars as float32.
        assert [np.float32(v) for _, v in got] == [np.float32(v) for _, v in points], tag
