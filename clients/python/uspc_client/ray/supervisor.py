"""The supervisor of `uspc-worker --ray`: `RayWorkers` places the actors, starts, restarts and
ends their lives and says how they went (`ActorSlot`: what it knows of one actor).

The real Ray is imported inside functions (`import_ray`: `import ray as _ray`, an absolute
import, so it is never the package `uspc_client.ray`), and only when used."""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from ..runner import fresh_worker_id
from .actor import WorkerActor
from .plan import life_args, life_worker_id, read_config, share

log = logging.getLogger("uspc-worker.ray")

RAY_INSTALL = "pip install './clients/python[ray]'  (or: pip install ray==2.61.0)"
# How long a lost actor may take to come back (Ray restarting it, maybe waiting for a node).
RESTART_TIMEOUT_S = 300.0


class RayMissing(RuntimeError):
    """Ray is not importable: it is an optional extra of uspc-client."""


def import_ray() -> Any:
    """The real `ray` package (never this module: imports are absolute), or RayMissing."""
    try:
        import ray as _ray
    except ImportError as exc:
        raise RayMissing(f"--ray needs Ray: {RAY_INSTALL} ({exc})") from exc
    return _ray


# ----- the supervisor -----------------------------------------------------------------------


@dataclass
class ActorSlot:
    """What the supervisor knows of one actor."""

    index: int
    share: int
    handle: Any = None
    state: str = "pending"  # pending, running, probing, finished, failed, dead, skipped
    life: int = -1
    restarts: int = 0
    ref: Any = None  # the current life's run (or result) call
    probe: Any = None
    probe_since: float = 0.0  # lost at
    probe_at: float = 0.0  # next ping
    status_ref: Any = None
    status_at: float = 0.0  # last status call
    status: dict[str, Any] | None = None  # the current life's latest status
    announced: bool = False  # the current life's first status was logged
    acked_earlier: int = 0  # acknowledged by lives that ended (as last seen for dead ones)
    lost_lives: int = 0
    # One record per ended life: life, worker_id, how ("ended" with rc, or "lost"), steps and
    # acked (exact for an ended life, as last reported for a lost one).
    history: list[dict[str, Any]] = field(default_factory=list)
    rc: int | None = None
    error: str = ""

    @property
    def ended(self) -> bool:
        return self.state in ("finished", "failed", "dead", "skipped")

    @property
    def acked(self) -> int:
        """Acknowledged training steps over all lives, as far as the supervisor saw."""
        live = self.status["acked"] if self.status and self.state in ("running", "probing") else 0
        return self.acked_earlier + live


class RayWorkers:
    """N worker actors on a Ray runtime (already `ray.init`-ed) and their supervision.

        workers = RayWorkers(args, workers=2, num_cpus=1.0, max_restarts=3)
        rc = workers.run()          # start(), then supervise until every actor ended

    `args` is `uspc-worker`'s parsed command line (`build_parser().parse_args(...)`). `stop()`
    (any thread) asks every actor to finish; `handle(i)` is actor i's Ray handle."""

    def __init__(
        self,
        args: argparse.Namespace,
        *,
        workers: int,
        num_cpus: float = 1.0,
        max_restarts: int = 3,
        poll_interval: float = 1.0,
        restart_timeout: float = RESTART_TIMEOUT_S,
    ):
        if workers < 1:
            raise ValueError("workers must be at least 1")
        if args.steps and args.steps < workers:
            log.warning("--steps %d is less than --workers %d: starting %d actors", args.steps, workers, args.steps)
            workers = args.steps
        self._ray = import_ray()
        self.args = args
        self.workers = workers
        self.num_cpus = float(num_cpus)
        self.max_restarts = int(max_restarts)
        self.poll_interval = poll_interval
        self.restart_timeout = restart_timeout
        self.base_id = args.worker_id or fresh_worker_id()
        self.config_text = read_config(args.config)
        self.slots = [ActorSlot(i, share(args.steps, workers, i)) for i in range(workers)]
        self.run_known = False  # some life has stepped: the run exists
        self.run_env_steps: int | None = None  # the latest acknowledged env_steps any actor saw
        self._stop_asked = False
        self._stop_sent = False
        self._refs: dict[Any, tuple[str, ActorSlot]] = {}
        self._last_log = 0.0

    # ----- public -----------------------------------------------------------------------------

    def start(self) -> None:
        """Creates the actors (Ray places them) and starts actor 0's first life."""
        ray = self._ray
        cls = ray.remote(concurrency_groups={"run": 1})(WorkerActor)
        for slot in self.slots:
            slot.handle = cls.options(
                num_cpus=self.num_cpus,
                max_restarts=self.max_restarts,
                max_task_retries=0,  # a life is never re-run as is: the supervisor starts a new one
                max_concurrency=2,
                scheduling_strategy="SPREAD",
            ).remote(slot.index, bool(self.args.quiet))
        log.info(
            "%d actor(s), %s CPU(s) each, max %s restart(s); run %s on %s; steps %s",
            self.workers, f"{self.num_cpus:g}", "unlimited" if self.max_restarts < 0 else self.max_restarts,
            self.args.run, self.args.server,
            ", ".join(str(s.share) for s in self.slots) if self.args.steps else "until the run is done",
        )
        self._launch_pending()

    def run(self, timeout: float | None = None) -> int:
        """start(), then wait()."""
        self.start()
        return self.wait(timeout)

    def wait(self, timeout: float | None = None) -> int:
        """Supervises until every actor ended: 0 when every life that ran last ended well, 1
        when an actor failed or died for good. `timeout` (seconds) raises TimeoutError."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not all(s.ended for s in self.slots):
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"Ray workers still running after {timeout} s: {self.describe()}")
            self._step()
        self._log_progress()
        return self._summary()

    def stop(self) -> None:
        """Asks every actor to finish (stop stepping, flush, end); pending ones never start."""
        self._stop_asked = True

    def kill(self) -> None:
        """Kills every actor at once, without restarts (the second Ctrl-C)."""
        for slot in self.slots:
            if slot.handle is not None:
                try:
                    self._ray.kill(slot.handle, no_restart=True)
                except Exception:  # noqa: BLE001 - already gone
                    pass

    def handle(self, index: int) -> Any:
        return self.slots[index].handle

    def describe(self) -> str:
        return "; ".join(
            f"actor {s.index} {s.state} life {s.life} restarts {s.restarts} acked {s.acked}" for s in self.slots
        )

    # ----- the loop ---------------------------------------------------------------------------

    def _step(self) -> None:
        ray = self._ray
        if self._stop_asked and not self._stop_sent:
            self._send_stop()
        self._launch_pending()
        self._poll_statuses()
        refs = list(self._refs)
        if refs:
            ready, _ = ray.wait(refs, num_returns=1, timeout=self.poll_interval)
            if ready:
                ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
            for ref in ready:
                kind, slot = self._refs.pop(ref)
                getattr(self, f"_on_{kind}")(slot, ref)
        else:
            time.sleep(0.05)  # nothing in flight: only delayed probes are due
        self._check_probes()
        if time.monotonic() - self._last_log >= self.args.log_every:
            self._log_progress()

    def _launch_pending(self) -> None:
        """Actor 0 first: with a seed, the others wait until it has stepped, so the run (if it
        is new) gets `--seed`, not another actor's seed block."""
        first = self.slots[0]
        for slot in self.slots:
            if slot.state != "pending":
                continue
            if self._stop_asked:
                self._end(slot, "skipped", "not started: asked to stop")
                continue
            if slot.index > 0 and not self.run_known and self.args.seed is not None:
                if first.state == "finished":
                    self._end(slot, "skipped", "not started: actor 0 ended before the run got a step")
                elif first.ended:
                    self._end(slot, "skipped", "not started: actor 0 failed before the run got a step")
                continue
            self._new_life(slot)

    def _new_life(self, slot: ActorSlot) -> None:
        steps = slot.share - slot.acked_earlier if slot.share else 0
        if slot.share and steps <= 0:
            self._end(slot, "finished", f"its lives acknowledged its share of {slot.share} steps")
            return
        slot.life += 1
        args = life_args(
            self.args, index=slot.index, life=slot.life, workers=self.workers, steps=steps,
            base_id=self.base_id, keep_seed=not self.run_known,
        )
        args.config = None
        slot.ref = slot.handle.run.options(concurrency_group="run").remote(args, slot.life, self.config_text)
        self._refs[slot.ref] = ("run", slot)
        slot.state, slot.status, slot.announced = "running", None, False
        log.info(
            "actor %d: %s life %d as worker %s (%s steps%s)",
            slot.index, "starting" if slot.life == 0 else "restarting:", slot.life, args.worker_id,
            steps or "unlimited", f", eval every {args.eval_every}" if args.eval_every else ", eval off",
        )

    def _poll_statuses(self) -> None:
        now = time.monotonic()
        for slot in self.slots:
            if slot.state == "running" and slot.status_ref is None and now - slot.status_at >= self.poll_interval:
                slot.status_at = now
                slot.status_ref = slot.handle.status.remote()
                self._refs[slot.status_ref] = ("status", slot)

    def _send_stop(self) -> None:
        self._stop_sent = True
        log.info("asking %d actor(s) to finish", sum(1 for s in self.slots if not s.ended))
        for slot in self.slots:
            if slot.handle is not None and not slot.ended:
                slot.handle.stop.remote()

    # ----- answers ----------------------------------------------------------------------------

    def _on_status(self, slot: ActorSlot, ref: Any) -> None:
        slot.status_ref = None
        try:
            st = self._ray.get(ref)
        except self._ray.exceptions.RayError:
            return  # the life's own call says what happened
        if st is None or st["life"] != slot.life or slot.state != "running":
            return
        slot.status = st
        self._saw(st)
        if not slot.announced:
            slot.announced = True
            log.info("actor %d: worker %s running (pid %d on %s)", slot.index, st["worker_id"], st["pid"], st["host"])

    def _on_run(self, slot: ActorSlot, ref: Any) -> None:
        ray = self._ray
        slot.ref = None
        try:
            result = ray.get(ref)
        except ray.exceptions.RayActorError as err:
            # Died, restarting or unreachable: the probe tells which (ActorDiedError: for good).
            self._lost(slot, err)
            return
        except ray.exceptions.RayError as err:
            self._account_lost_life(slot)
            self._end(slot, "failed", f"life {slot.life}: {_first_line(err)}")
            return
        if result is None:
            # `result` of a life this process does not have: treat as a restart we missed.
            self._restarted(slot, {"pid": -1, "host": "?", "lives": []})
            return
        slot.status = None
        self._saw(result)
        slot.acked_earlier += result["acked"]
        slot.history.append({"life": result["life"], "worker_id": result["worker_id"], "how": "ended",
                             "rc": result["rc"], "steps": result["steps"], "acked": result["acked"]})
        slot.rc = result["rc"]
        how = "run done (server)" if result["done_by_server"] else f"rc {result['rc']}"
        self._end(
            slot, "finished" if result["rc"] == 0 else "failed",
            f"worker {result['worker_id']} ended ({how}): {result['steps']} steps, {result['acked']} acked, "
            f"{result['dropped']} dropped, {result['episodes']} episodes (eval {result['eval_episodes']})",
        )

    def _on_probe(self, slot: ActorSlot, ref: Any) -> None:
        ray = self._ray
        slot.probe = None
        try:
            info = ray.get(ref)
        except ray.exceptions.ActorDiedError as err:
            self._died(slot, err)
            return
        except ray.exceptions.RayActorError:
            self._probe(slot, delay=0.2)  # still coming back
            return
        except ray.exceptions.RayError as err:
            self._account_lost_life(slot)
            self._end(slot, "failed", f"unreachable: {_first_line(err)}")
            return
        if slot.life in info["lives"]:
            # The same process: only the call was cut off. Its life goes on; collect its result.
            log.warning("actor %d: reachable again (pid %d); worker life %d carries on",
                        slot.index, info["pid"], slot.life)
            slot.state = "running"
            slot.ref = slot.handle.result.options(concurrency_group="run").remote(slot.life)
            self._refs[slot.ref] = ("run", slot)
            return
        self._restarted(slot, info)

    def _saw(self, report: dict[str, Any]) -> None:
        if report["steps"] > 0 or report["eval_steps"] > 0:
            self.run_known = True
        if report["run_env_steps"] is not None:
            self.run_env_steps = max(self.run_env_steps or 0, report["run_env_steps"])

    # ----- deaths and restarts ----------------------------------------------------------------

    def _lost(self, slot: ActorSlot, err: BaseException) -> None:
        log.warning("actor %d: lost during life %d (%s); waiting for Ray to restart it", slot.index, slot.life,
                    _first_line(err))
        slot.state = "probing"
        slot.probe_since = time.monotonic()
        self._probe(slot)

    def _probe(self, slot: ActorSlot, delay: float = 0.0) -> None:
        """Pings the actor now, or after `delay` (a restarting actor refuses calls for a while)."""
        slot.probe_at = time.monotonic() + delay
        if delay <= 0:
            self._send_probe(slot)

    def _send_probe(self, slot: ActorSlot) -> None:
        slot.probe = slot.handle.ping.remote()
        self._refs[slot.probe] = ("probe", slot)

    def _check_probes(self) -> None:
        for slot in self.slots:
            if slot.state != "probing":
                continue
            if slot.probe is None and time.monotonic() >= slot.probe_at:
                self._send_probe(slot)
            if time.monotonic() - slot.probe_since > self.restart_timeout:
                if slot.probe is not None:
                    self._refs.pop(slot.probe, None)
                    slot.probe = None
                self._account_lost_life(slot)
                self._end(slot, "dead", f"not back {self.restart_timeout:g} s after it was lost")

    def _restarted(self, slot: ActorSlot, info: dict[str, Any]) -> None:
        slot.restarts += 1
        dead = self._account_lost_life(slot)
        limit = "unlimited" if self.max_restarts < 0 else str(self.max_restarts)
        log.warning(
            "actor %d: restarted by Ray (restart %d of %s; pid %d on %s); life %d had %s; what it logged "
            "without an ack is lost, not resent",
            slot.index, slot.restarts, limit, info["pid"], info["host"], slot.life, dead,
        )
        if self._stop_asked:
            self._end(slot, "finished", "not restarting its worker: asked to stop")
            return
        self._new_life(slot)

    def _died(self, slot: ActorSlot, err: BaseException) -> None:
        dead = self._account_lost_life(slot)
        self._end(slot, "dead", f"died for good after {slot.restarts} restart(s), life {slot.life} had {dead} "
                               f"({_first_line(err)})")

    def _account_lost_life(self, slot: ActorSlot) -> str:
        """Counts what a lost life had acknowledged when last seen; says what it had."""
        st = slot.status if slot.status and slot.status["life"] == slot.life else None
        slot.status = None
        slot.lost_lives += 1
        slot.history.append({"life": slot.life, "worker_id": life_worker_id(self.base_id, slot.index, slot.life),
                             "how": "lost", "rc": None, "steps": st["steps"] if st else 0,
                             "acked": st["acked"] if st else 0})
        if st is None:
            return "not reported yet"
        slot.acked_earlier += st["acked"]
        return f"{st['steps']} steps, {st['acked']} acked at its last report"

    def _end(self, slot: ActorSlot, state: str, why: str) -> None:
        slot.state = state
        slot.error = "" if state in ("finished", "skipped") else why
        level = logging.INFO if state in ("finished", "skipped") else logging.ERROR
        log.log(level, "actor %d %s: %s", slot.index, state, why)

    # ----- reports ----------------------------------------------------------------------------

    def _log_progress(self) -> None:
        self._last_log = time.monotonic()
        for slot in self.slots:
            st = slot.status
            if st is None:
                continue
            log.info(
                "actor %d (%s, life %d): steps %d (eval %d), acked %d, episodes %d (eval %d)%s",
                slot.index, st["worker_id"], st["life"], st["steps"], st["eval_steps"], st["acked"], st["episodes"],
                st["eval_episodes"], f"; earlier lives acked {slot.acked_earlier}" if slot.acked_earlier else "",
            )
        log.info(
            "actors: %s acked %d training steps in all; run env_steps %s",
            ", ".join(f"{s.index} {s.state}" for s in self.slots), sum(s.acked for s in self.slots),
            "?" if self.run_env_steps is None else self.run_env_steps,
        )

    def _summary(self) -> int:
        bad = [s for s in self.slots if s.state in ("failed", "dead")]
        if self.slots[0].state == "failed" and any(s.state == "skipped" for s in self.slots):
            bad += [s for s in self.slots if s.state == "skipped"]
        restarts = sum(s.restarts for s in self.slots)
        log.log(
            logging.ERROR if bad else logging.INFO,
            "all %d actor(s) ended: %d acked training steps, %d restart(s), %d life/lives lost%s",
            len(self.slots), sum(s.acked_earlier for s in self.slots), restarts, sum(s.lost_lives for s in self.slots),
            "; failed: " + ", ".join(f"actor {s.index} ({s.state})" for s in bad) if bad else "",
        )
        return 1 if bad else 0


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"

