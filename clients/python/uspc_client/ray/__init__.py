"""Workers on a Ray cluster: `uspc-worker --ray ADDRESS --workers N` places N worker actors.

    pip install './clients/python[ray]'
    uspc-worker --ray local --workers 2 --server 127.0.0.1:50051 --run toy \\
        --env uspc_client.cost_envs:Toy1dCost-v0 --steps 20000

`--ray local` starts a Ray runtime on this machine (for tests and trying it out); any other
ADDRESS is passed to `ray.init(address=...)` (`auto`, or `HOST:6379` of a `ray start --head`).
Each actor runs an ordinary `Worker` with its own environment pool, streaming to the same run.
This process supervises them: it logs each actor's start, restart, death and end and its
acknowledged steps, and asks them to finish (flushing) on Ctrl-C / SIGTERM.

Steps: `--steps N` is the run's total, split as evenly as possible (actor i gets N // W, plus
one for the first N % W). Evaluation: actor 0 evaluates, every ceil(--eval-every / W) of its own
steps (so about every --eval-every steps of the run); the others run with evaluation off.
Seeds: actor 0 keeps `--seed` (the run's seed if it creates the run, so the others start once
it has stepped); every other actor and every later life gets `--seed + k * --num-envs` for its
environments' first resets, so no two pools replay the same episodes.

Restarts: an actor whose process dies is restarted by Ray (`--ray-max-restarts`, Ray's
`max_restarts`) and this process starts a new *life* in it. There is no exactly-once resend
yet, so a life never resumes an old one: it has a fresh worker id (`BASE-a<actor>-r<life>`),
hence fresh episode ids, and nothing is sent again: of what the dead life had logged without
seeing an ack, the server counted what it had applied (once) and the rest is lost. Nothing
counts twice. The new life collects the actor's share minus what its earlier
lives had acknowledged when last seen (polled every second), so the run gets at least its
`--steps` (a little more when the dead life had acks it had not reported yet).

A package named `ray` inside uspc_client: the real Ray is imported as `import ray as _ray`
inside functions (an absolute import, so it is never this package), and only when used.

The package: `plan` (what each actor's lives get: steps, evaluation, worker ids, seeds, the
`Worker` arguments, the `--config` text), `actor` (`WorkerActor`, the Ray actor: one life per
`run` call), `supervisor` (`ActorSlot`, `RayWorkers`: the actors' creation, lives, restarts and
deaths; `import_ray`), `cli` (`check_args`, `init_ray`, `run_cli`: `uspc-worker --ray`).
"""

from __future__ import annotations

from .actor import WorkerActor
from .cli import LOCAL_OBJECT_STORE_BYTES, check_args, init_ray, run_cli
from .plan import actor_eval_every, life_args, life_seed, life_worker_id, read_config, share
from .supervisor import RAY_INSTALL, RESTART_TIMEOUT_S, ActorSlot, RayMissing, RayWorkers, import_ray

__all__ = [
    "LOCAL_OBJECT_STORE_BYTES",
    "RAY_INSTALL",
    "RESTART_TIMEOUT_S",
    "ActorSlot",
    "RayMissing",
    "RayWorkers",
    "WorkerActor",
    "actor_eval_every",
    "check_args",
    "import_ray",
    "init_ray",
    "life_args",
    "life_seed",
    "life_worker_id",
    "read_config",
    "run_cli",
    "share",
]
