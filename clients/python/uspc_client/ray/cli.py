"""The command line of `uspc-worker --ray ADDRESS --workers N`: the flags' checks, Ray's start
(or connection) and the supervised run (`run_cli`, called by `uspc_client.cli.main`)."""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
from typing import Any

from .plan import read_config
from .supervisor import RayMissing, RayWorkers, import_ray

log = logging.getLogger("uspc-worker.ray")

# Local runtimes stay small: this is for tests and for trying it out on one machine.
LOCAL_OBJECT_STORE_BYTES = 96 * 1024 * 1024


# ----- the command line ---------------------------------------------------------------------


def check_args(args: argparse.Namespace) -> str | None:
    """What is wrong with the Ray flags, if anything."""
    if args.ray is None:
        return "--workers needs --ray ADDRESS (local, auto, or HOST:PORT of the Ray head)"
    if not args.ray:
        return "--ray needs an address (local, auto, or HOST:PORT of the Ray head)"
    if args.workers is not None and args.workers < 1:
        return "--workers must be at least 1"
    if args.ray_num_cpus < 0:
        return "--ray-num-cpus must not be negative"
    return None


def init_ray(address: str, workers: int, num_cpus: float) -> Any:
    """Connects to the Ray cluster at `address`, or starts a small local runtime for `local`."""
    # Ray folds similar lines of different actors into "[repeated Nx]": keep every actor's own.
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    ray = import_ray()
    if address == "local":
        cpus = max(os.cpu_count() or 1, math.ceil(workers * num_cpus))
        log.info("starting a local Ray runtime (%d CPUs)", cpus)
        # address="local": a new runtime even where another one (or RAY_ADDRESS) is around.
        ray.init(address="local", num_cpus=cpus, include_dashboard=False,
                 object_store_memory=LOCAL_OBJECT_STORE_BYTES)
    else:
        log.info("connecting to the Ray cluster at %s", address)
        ray.init(address=address)
    return ray


def run_cli(args: argparse.Namespace) -> int:
    """`uspc-worker --ray ADDRESS --workers N ...`: the actors, supervised until they end.
    Ctrl-C / SIGTERM asks them to finish (flushing); a second one kills them."""
    problem = check_args(args)
    if problem:
        print(f"uspc-worker: {problem}", file=sys.stderr)
        return 2
    workers = args.workers or 1
    try:
        read_config(args.config)  # before starting Ray: a missing file is the quickest error
    except OSError as err:
        log.error("--config: %s", err)
        return 2
    try:
        ray = init_ray(args.ray, workers, args.ray_num_cpus)
    except RayMissing as err:
        log.error("%s", err)
        return 2
    except (ConnectionError, RuntimeError, ValueError) as err:
        log.error("Ray at %s: %s", args.ray, err)
        return 1
    try:
        try:
            sup = RayWorkers(args, workers=workers, num_cpus=args.ray_num_cpus, max_restarts=args.ray_max_restarts)
        except OSError as err:
            log.error("--config: %s", err)
            return 2
        signals = 0

        def on_signal(signum: int, _frame: Any) -> None:
            nonlocal signals
            signals += 1
            if signals > 1:
                raise KeyboardInterrupt
            log.info("%s: asking the actors to finish (flushing); again to abort", signal.Signals(signum).name)
            sup.stop()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        try:
            return sup.run()
        except KeyboardInterrupt:
            sup.kill()
            return 130
    finally:
        ray.shutdown()

