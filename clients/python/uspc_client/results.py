"""What the client's calls answer: `ScoreResult` (`ScoreAction`), `FilterResult`
(`FilterAction`) and `Undelivered` (transitions logged and not acknowledged: pending, or given
up on). `uspc_client.client` re-exports them."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ._proto.uspc.v1 import uspc_pb2 as pb


@dataclasses.dataclass
class ScoreResult:
    """`ScoreAction`'s answer, every array shaped (N, K).

    `constraints[j]` is a dict with `surrogate` (str: CRITIC, UCB or SSN), `ssn` (None unless
    SSN), `ucb`, `mean`, `std`, `safe` and `threshold` (float)."""

    constraints: list[dict[str, Any]]
    safe: np.ndarray
    model_version: int

    def __getitem__(self, j: int) -> dict[str, Any]:
        return self.constraints[j]

    def __len__(self) -> int:
        return len(self.constraints)


@dataclasses.dataclass
class FilterResult:
    """`FilterAction`'s answer for N observations.

    `actions` is (N, act_dim); `certified`, `modified` and `distance` have N entries;
    `constraints[j]` is shaped as in `ScoreResult` (one column: K = 1) at the returned actions.
    "Certified" means every constraint's learned surrogate is within its threshold minus the
    margin: a statement about the networks, not a guarantee about the real system."""

    actions: np.ndarray
    certified: np.ndarray
    modified: np.ndarray
    distance: np.ndarray
    constraints: list[dict[str, Any]]
    model_version: int


def _constraint_dicts(resp_constraints: Any, shaped: Any) -> list[dict[str, Any]]:
    return [
        {
            "surrogate": pb.Surrogate.Name(c.surrogate).removeprefix("SURROGATE_"),
            "ssn": shaped(c.ssn, np.float32) if len(c.ssn) else None,
            "ucb": shaped(c.ucb, np.float32),
            "mean": shaped(c.mean, np.float32),
            "std": shaped(c.std, np.float32),
            "threshold": float(c.threshold),
            "safe": shaped(c.safe, bool),
        }
        for c in resp_constraints
    ]


@dataclasses.dataclass
class Undelivered:
    """Transitions logged and not acknowledged: cut into `batches` (numbered, sent at least once
    or waiting for their first send) or `buffered` (not cut into a batch yet). `train` of them
    are training transitions (the run's `env_steps` counts those). As `UspcClient.pending()`:
    still owed, and delivered (exactly once) by the next stream; as `UspcClient.dropped` /
    `last_dropped`: given up on, with the `reason`.

    Only batches the server refused (an error status it chose, e.g. INVALID_ARGUMENT: nothing of
    the batch was applied), `discard_pending()` / `reset_stream(drop=True)` and what `close()`
    could not deliver are given up on; a stream that broke leaves its batches pending."""

    transitions: int = 0
    train: int = 0
    batches: int = 0
    buffered: int = 0
    reason: str = ""

    def __bool__(self) -> bool:
        return self.transitions > 0

    def __str__(self) -> str:
        text = (
            f"{self.transitions} transition(s) ({self.train} training): "
            f"{self.transitions - self.buffered} sent in {self.batches} unacknowledged batch(es), "
            f"{self.buffered} never sent"
        )
        return f"{text} ({self.reason})" if self.reason else text

    def add(self, other: "Undelivered") -> None:
        self.transitions += other.transitions
        self.train += other.train
        self.batches += other.batches
        self.buffered += other.buffered
        if other.transitions:
            self.reason = other.reason
