"""The plan of `uspc-worker --ray`: what each actor's lives get (their part of `--steps`,
evaluation, worker ids, seeds, the `Worker` arguments, the `--config` text). No Ray here."""

from __future__ import annotations

import argparse
import math


# ----- the plan: what each actor's lives get ------------------------------------------------


def share(total_steps: int, workers: int, index: int) -> int:
    """Actor `index`'s part of `--steps` (0: no limit, the run's own budget decides)."""
    if total_steps <= 0:
        return 0
    return total_steps // workers + (1 if index < total_steps % workers else 0)


def actor_eval_every(eval_every: int, workers: int, index: int) -> int:
    """Only actor 0 evaluates; it makes about 1 / W of the run's steps, so it evaluates every
    ceil(eval_every / W) of its own to keep the run's evaluation rounds where one worker had them."""
    if index != 0 or eval_every <= 0:
        return 0
    return max(1, math.ceil(eval_every / workers))


def life_worker_id(base: str, index: int, life: int) -> str:
    """A fresh id per life: episode ids restart with each `Worker`, so a reused id would collide
    with the dead life's episodes (the server keeps the first and counts the repeat nowhere)."""
    return f"{base}-a{index}-r{life}"


def life_seed(seed: int | None, index: int, life: int, workers: int, num_envs: int, keep: bool) -> int | None:
    """Environment seeds: actor 0's first life (or any life before the run exists, `keep`)
    keeps `--seed`, the run's seed if it creates the run; every other life gets its own block."""
    if seed is None or (index == 0 and (life == 0 or keep)):
        return seed
    return seed + (index + life * workers) * num_envs


def life_args(
    args: argparse.Namespace, *, index: int, life: int, workers: int, steps: int, base_id: str, keep_seed: bool
) -> argparse.Namespace:
    """The `Worker` arguments of one life: the CLI's, with this life's id, steps, evaluation
    and seed. `--config` travels as text (`config_text`): the actor may be on another machine."""
    a = argparse.Namespace(**vars(args))
    a.worker_id = life_worker_id(base_id, index, life)
    a.steps = steps
    a.eval_every = actor_eval_every(args.eval_every, workers, index)
    a.seed = life_seed(args.seed, index, life, workers, args.num_envs, keep_seed)
    a.ray = None
    return a


def read_config(path: str | None) -> str:
    """The `--config` file's text, read here once (the actors get the text, not the path)."""
    if not path:
        return ""
    with open(path, encoding="utf-8") as f:
        return f.read()
