"""The command line of `uspc-worker`: `build_parser` (the flags) and `main` (the console
entry point: one `Worker`, or with `--ray` the actors of `uspc_client.ray`). `uspc_client.worker`
re-exports both, so `python -m uspc_client.worker` runs `main` as well."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from typing import Any, Sequence

from .runner import Worker
from .video import parse_size

log = logging.getLogger("uspc-worker")


def _readable_file(path: str) -> str:
    """A path argparse accepts only if it can be read: a bad --tls-ca is a usage error at start,
    not a traceback from the first connection."""
    try:
        with open(path, "rb"):
            return path
    except OSError as err:
        raise argparse.ArgumentTypeError(f"{path}: {err.strerror or err}") from err


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uspc-worker",
        description="Attach Gymnasium / Safety-Gymnasium environments to a uspc training run.",
    )
    env = os.environ.get
    p.add_argument("--server", default=env("USPC_SERVER", "127.0.0.1:50051"), help="host:port of `uspc serve --grpc`")
    p.add_argument("--run", required=True, help="run name (created if it does not exist)")
    p.add_argument("--env", required=True, help="environment id, e.g. SafetyPointCircle1-v0, or module:EnvId")
    p.add_argument("--num-envs", type=int, default=8, help="environments stepped in parallel (default 8)")
    p.add_argument("--steps", type=int, default=0,
                   help="stop after exactly this many training steps, counted over all --num-envs environments "
                        "(evaluation steps not counted; 0: until the run is done)")
    p.add_argument("--algo", default="uspc-td3lag", help="algorithm for a new run (default uspc-td3lag)")
    p.add_argument("--config", help="TOML file of hyperparameter overrides for a new run")
    p.add_argument("--preset", default="auto", choices=["auto", "paper", "small"],
                   help="defaults under --config for a new run: auto (the paper's for the task id), paper, or "
                        "small (the paper's with 64-wide networks and 16 + 16 anchors)")
    p.add_argument("--seed", type=int, default=None,
                   help="run seed, environment i's first reset seed + i, and the root of --shield-compare's "
                        "paired evaluation seeds")
    p.add_argument("--token", default=env("USPC_TOKEN"), help="bearer token (env USPC_TOKEN)")
    p.add_argument("--tls-ca", type=_readable_file, default=env("USPC_TLS_CA"),
                   help="CA certificate (PEM) of a TLS server (`uspc serve --tls-cert`); a bare host:port then "
                   "means TLS, as does an https:// --server (env USPC_TLS_CA)")
    p.add_argument("--cost-key", default="cost", help="info key of the cost for 5-tuple environments (default cost)")
    p.add_argument("--cost-limit", type=float, nargs="+", default=None, help="episode cost limit(s) (default 25)")
    p.add_argument("--num-costs", type=int, default=1, help="constraints per step (default 1)")
    p.add_argument("--episode-len", type=int, default=None, help="episode length (default: the env's time limit)")
    p.add_argument("--eval-every", type=int, default=10_000, help="training steps between evaluations (0: never)")
    p.add_argument("--eval-episodes", type=int, default=1, help="deterministic episodes per evaluation")
    p.add_argument("--worker-id", default=None, help="new for each process (default hostname-pid-random)")
    p.add_argument("--batch-size", type=int, default=256, help="transitions per streamed batch")
    p.add_argument("--flush-interval", type=float, default=1.0, help="seconds before a partial batch is sent")
    p.add_argument("--max-unacked", type=int, default=None,
                   help="most transitions logged and not yet acknowledged by the server: the worker waits before "
                        "stepping so it is never more than this many steps ahead of the run's acknowledged "
                        "env_steps (default: --batch-size, one batch, as the built-in worker)")
    p.add_argument("--ack-timeout", type=float, default=600.0,
                   help="on exit, give up on the last acks only after this many seconds without any ack "
                        "(0: wait forever; default 600); what was dropped is reported")
    p.add_argument("--flush-timeout", type=float, default=0.0,
                   help="on exit, give up on the last acks after this many seconds in all (default 0: no limit)")
    p.add_argument("--reconnect-timeout", type=float, default=300.0, help="give up after this long without the server")
    p.add_argument("--backoff-initial", type=float, default=0.5, help=argparse.SUPPRESS)
    p.add_argument("--backoff-max", type=float, default=15.0, help=argparse.SUPPRESS)
    p.add_argument("--threads", action="store_true", help="environments in threads instead of processes")
    p.add_argument("--shield", default="off", choices=["off", "eval", "train", "all"],
                   help="filter actions through the run's certified-action filter (FilterAction) in "
                        "evaluation, training or all episodes (default off)")
    p.add_argument("--shield-compare", action="store_true",
                   help="with --shield eval/all: each evaluation round runs its episodes without the shield, then "
                        "the same episodes (the same environment seeds) with it")
    p.add_argument("--record-video", type=int, default=0, metavar="N",
                   help="at each evaluation round also record N deterministic episodes on an own "
                        "render_mode=rgb_array environment and upload them as MP4 (H.264) videos "
                        "(PutEpisodeMedia); not sent as transitions (default 0: off; needs the video extra and, for "
                        "MuJoCo, headless GL: MUJOCO_GL egl or osmesa, picked by a probe)")
    p.add_argument("--record-video-steps", type=int, default=0, metavar="T",
                   help="end a recorded episode after T steps (default 0: at its end)")
    p.add_argument("--video-size", type=parse_size, default=None, metavar="WxH",
                   help="rendered frame size, e.g. 256x256 (default: the environment's)")
    p.add_argument("--video-camera", default=None, metavar="NAME",
                   help="camera of the recorded episodes (default: track, which follows the agent, for "
                        "Safety-Gymnasium; default: the environment's own)")
    p.add_argument("--log-every", type=float, default=10.0, help="seconds between progress lines")
    p.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    ray = p.add_argument_group("Ray cluster", "N worker actors on a Ray cluster (uspc_client.ray; pip install "
                                              "'./clients/python[ray]'); the other flags apply to each actor")
    ray.add_argument("--ray", metavar="ADDRESS", default=None,
                     help="Ray cluster address (auto, HOST:6379 of `ray start --head`), or local: start a Ray "
                          "runtime on this machine")
    ray.add_argument("--workers", type=int, default=None,
                     help="worker actors (default 1); --steps is split among them, actor 0 evaluates")
    ray.add_argument("--ray-num-cpus", type=float, default=1.0, help="CPUs Ray reserves per actor (default 1)")
    ray.add_argument("--ray-max-restarts", type=int, default=3,
                     help="times Ray restarts an actor whose process died (default 3; -1: no limit)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.num_envs < 1:
        print("uspc-worker: --num-envs must be at least 1", file=sys.stderr)
        return 2
    if args.record_video < 0 or args.record_video_steps < 0:
        print("uspc-worker: --record-video and --record-video-steps must be at least 0", file=sys.stderr)
        return 2
    if args.max_unacked is not None and args.max_unacked < 1:
        print("uspc-worker: --max-unacked must be at least 1", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=logging.WARNING if args.quiet else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    logging.captureWarnings(True)
    if args.ray is not None or args.workers is not None:
        from .ray import run_cli  # Ray is an optional extra: imported only for --ray

        return run_cli(args)
    worker = Worker(args)
    interrupts = 0

    def on_signal(signum: int, _frame: Any) -> None:
        nonlocal interrupts
        interrupts += 1
        if interrupts > 1:
            raise KeyboardInterrupt
        log.info("%s: finishing (flushing transitions); again to abort", signal.Signals(signum).name)
        worker.stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        return worker.run()
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
