"""The Ray actor of `uspc-worker --ray`: `WorkerActor`, one `Worker` per life.

The supervisor makes it an actor with `ray.remote(...)(WorkerActor)`; Ray's actor processes
import it from here (`uspc_client.ray.actor`). No Ray import here."""

from __future__ import annotations

import argparse
import logging
import os
import socket
import tempfile
from typing import Any

from ..runner import Worker


# ----- the actor ----------------------------------------------------------------------------


def _setup_actor_logging(index: int, quiet: bool) -> None:
    """Ray forwards an actor's stderr to the driver; the actor index tells the lines apart."""
    logging.basicConfig(
        level=logging.WARNING if quiet else logging.INFO,
        format=f"%(asctime)s %(name)s[a{index}] %(levelname)s %(message)s",
        force=True,
    )
    logging.captureWarnings(True)


class WorkerActor:
    """One Ray actor. Each `run` call is a life: a fresh `Worker` over its own environment
    pool. `status`, `ping` and `stop` answer from a second thread while a life runs (the
    actor has two threads, and `run` calls go one at a time through the "run" group)."""

    def __init__(self, index: int, quiet: bool = False):
        _setup_actor_logging(index, quiet)
        self.index = index
        self.pid = os.getpid()
        self.host = socket.gethostname()
        self._worker: Worker | None = None
        self._life: int | None = None
        self._results: dict[int, dict[str, Any]] = {}
        self._stopping = False

    def __repr__(self) -> str:
        # Ray prefixes the actor's forwarded log lines with this.
        return f"uspc-actor-{self.index}"

    def ping(self) -> dict[str, Any]:
        """Which process this is and the lives it has run: a supervisor that lost contact tells
        a restarted actor (a new process, none of its lives) from one that was only unreachable."""
        lives = sorted(self._results)
        if self._life is not None and self._life not in self._results:
            lives.append(self._life)
        return {"pid": self.pid, "host": self.host, "lives": lives}

    def run(self, args: argparse.Namespace, life: int, config_text: str = "") -> dict[str, Any]:
        """Runs one life to its end (its steps, the run's end, or `stop`) and says how it went."""
        if config_text:
            args.config = self._write_config(config_text, life)
        worker = Worker(args)
        self._worker, self._life = worker, life
        if self._stopping:
            worker.stop.set()
        try:
            rc = worker.run()
        except Exception:  # noqa: BLE001 - reported to the supervisor as a failed life
            logging.getLogger("uspc-worker").exception("worker %s failed", args.worker_id)
            rc = 1
        finally:
            if config_text:
                os.unlink(args.config)
        result = self._report(worker, life)
        result["rc"] = rc
        result["done_by_server"] = worker.done_by_server
        self._results[life] = result
        return result

    def result(self, life: int) -> dict[str, Any] | None:
        """A life's result, once it ended (queued behind it in the "run" group): for a supervisor
        whose `run` call was cut off while the actor itself lived on."""
        return self._results.get(life)

    def status(self) -> dict[str, Any] | None:
        """The current life's counts (None before the first life)."""
        if self._worker is None or self._life is None:
            return None
        return self._report(self._worker, self._life)

    def stop(self) -> None:
        """Asks the current (and any later) life to finish: stop stepping, flush, return."""
        self._stopping = True
        if self._worker is not None:
            self._worker.stop.set()

    def _report(self, worker: Worker, life: int) -> dict[str, Any]:
        client = worker.client
        ack = client.last_ack if client is not None else None
        return {
            "life": life,
            "worker_id": worker.worker_id,
            "pid": self.pid,
            "host": self.host,
            "steps": worker.steps,
            "eval_steps": worker.eval_steps,
            "episodes": worker.episodes,
            "eval_episodes": worker.eval_episodes_done,
            "acked": worker.acked_train,
            "dropped": worker.dropped_train,
            "reconnects": worker.reconnects,
            "run_env_steps": int(ack.env_steps) if ack is not None else None,
        }

    def _write_config(self, text: str, life: int) -> str:
        fd, path = tempfile.mkstemp(prefix=f"uspc-a{self.index}-r{life}-", suffix=".toml")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        return path
