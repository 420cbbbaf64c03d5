"""`uspc-worker`: attaches a Gymnasium / Safety-Gymnasium environment to a uspc run.

    uspc-worker --server 127.0.0.1:50051 --run circle --env SafetyPointCircle1-v0 --num-envs 8

Creates the run from the environment's spaces if it does not exist (else attaches to it), runs
N environments with one batched Act call per step, streams the transitions (terminated and
truncated passed through unchanged), runs deterministic evaluation episodes every
`--eval-every` steps, reconnects with exponential back-off when the server goes away (resending
what was unacknowledged: the server applies each batch once), waits
while the run is paused, stops when the server says the run is done or after `--steps`, and
exits 0 on Ctrl-C after flushing what it has.

Pacing: before stepping its environments the worker waits until the server has acknowledged
enough transitions that at most `--max-unacked` (default `--batch-size`: one batch, as the
built-in `uspc worker`) are logged and unacknowledged, so it is never more than that many
steps ahead of the run's acknowledged `env_steps` (the server reads a stream only while its
learner is within `train.max_ahead` transitions). Progress lines show that lag.

`--steps N` counts training environment steps over the whole pool (evaluation steps are not
counted): with `--num-envs 2`, N steps in total, about N / 2 per environment. The worker stops
stepping at exactly N, then waits for every ack as long as acks keep coming (`--ack-timeout`
seconds without one gives up) and says exactly what was not acknowledged, if anything, and why.

The code lives in `uspc_client.runner` (`Worker`, the environment loop) and `uspc_client.cli`
(`build_parser` and `main`, the command line); this module re-exports them, so that
`python -m uspc_client.worker` and `from uspc_client.worker import Worker, build_parser, main`
keep working. Nothing in the package imports this module.
"""

from __future__ import annotations

import sys

# Everything this module defined before the split, re-exported from where it lives now.
from .cli import _readable_file, build_parser, main  # noqa: F401
from .runner import (  # noqa: F401
    _BROKEN_STREAM,
    _COMPARED_ROUND,
    _RESEED,
    _SEED_SPACE,
    _TRANSIENT,
    Fatal,
    RunEnded,
    Worker,
    _code,
    _details,
    _EnvState,
    fresh_worker_id,
    log,
)


if __name__ == "__main__":
    sys.exit(main())
