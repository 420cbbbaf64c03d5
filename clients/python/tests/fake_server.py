"""A small in-process stand-in for `uspc serve` (Python grpcio), so the client's batching,
acks and error handling and the worker's loop are tested without the Rust server.

It validates batches the way the contract says (columns sized N, N * obs_dim, ...) and refuses
a bad batch with INVALID_ARGUMENT, a paused run with FAILED_PRECONDITION.

With `gate_acks=True` it reads every stream eagerly (as if transport windows were unbounded),
counts what it received and has not acknowledged (`unacked_transitions`, and the most ever,
`max_unacked_seen`), and acknowledges only as `ack_credits` allows (None: at once; n: n more
batches, then hold; `release`, `hold`, `ack_freely`) and `ack_until` (hold once that many
transitions are acked); `fail_streams` ends every stream with
an error (`heal` ends that), `fail_after_apply` ends one after applying a batch, before its ack.
Tests wait on `cond` (`wait_until`), never on time.

Like the real server it keeps each worker's last applied `seq` (`last_seq`; a test may preset
it) and acknowledges a batch whose seq it had applied as a duplicate without applying it;
`seqs_received` lists every batch's (worker_id, seq) as it was processed, resends included."""

from __future__ import annotations

import threading
from collections import deque
from concurrent import futures

import grpc
import numpy as np

from uspc_client import pb, pb_grpc


class FakeUspc(pb_grpc.UspcServicer):
    def __init__(self, steps_budget: int = 0, token: str | None = None, gate_acks: bool = False):
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)
        self.gate_acks = gate_acks
        self.ack_credits: int | None = None
        self.ack_until: int | None = None  # hold once this many transitions are acked
        self.fail_with: tuple[grpc.StatusCode, str] | None = None
        # Once: the next batch a gated stream applies ends it with this error instead of its ack
        # (applied, never acknowledged: what a crash between the commit and the ack looks like).
        self.fail_after_apply: tuple[grpc.StatusCode, str] | None = None
        self.received_batches = 0
        self.received_transitions = 0
        self.acked_batches = 0
        self.acked_transitions = 0
        self.unacked_transitions = 0
        self.max_unacked_seen = 0
        self.runs: dict[str, pb.Run] = {}
        self.batches: list[pb.TransitionBatch] = []  # applied
        self.last_seq: dict[str, int] = {}
        self.seqs_received: list[tuple[str, int]] = []
        self.duplicate_acks = 0
        self.episodes: list[tuple[str, int, bool, float, list[float], int]] = []
        self._open: dict[tuple[str, int], list] = {}
        self.steps_budget = steps_budget
        self.token = token
        self.act_calls = 0
        self.explore_flags: list[bool] = []
        # PutEpisodeMedia: what was stored, keyed (run, worker, round_env_step, episode), as
        # (header, data, chunk sizes); every call's key (resends included); `media_fail`: codes
        # to end the next calls with, after reading the whole upload (a lost answer).
        self.media: dict[tuple[str, str, int, int], tuple[pb.MediaHeader, bytes, list[int]]] = {}
        self.media_calls: list[tuple[str, str, int, int]] = []
        self.media_fail: list[grpc.StatusCode] = []

    def _auth(self, context) -> None:
        if self.token is None:
            return
        md = dict(context.invocation_metadata())
        if md.get("authorization") != f"Bearer {self.token}":
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "bad token")

    def CreateRun(self, request, context):
        self._auth(context)
        with self.lock:
            if request.name in self.runs:
                if request.get_if_exists:
                    return self.runs[request.name]
                context.abort(grpc.StatusCode.ALREADY_EXISTS, f"run {request.name} exists")
            run = pb.Run(
                id=len(self.runs) + 1,
                name=request.name,
                algorithm=request.algorithm,
                env=request.env,
                config_toml=request.config_toml,
                seed=request.seed if request.HasField("seed") else 0,
                status=pb.RUN_STATUS_RUNNING,
                loaded=True,
            )
            self.runs[request.name] = run
            return run

    def _run(self, name, context) -> pb.Run:
        run = self.runs.get(name)
        if run is None:
            context.abort(grpc.StatusCode.NOT_FOUND, f"no run {name}")
        return run

    def GetRun(self, request, context):
        self._auth(context)
        with self.lock:
            return self._run(request.run, context)

    def PauseRun(self, request, context):
        with self.lock:
            run = self._run(request.run, context)
            run.status = pb.RUN_STATUS_PAUSED
            return run

    def ResumeRun(self, request, context):
        with self.lock:
            run = self._run(request.run, context)
            run.status = pb.RUN_STATUS_RUNNING
            return run

    def Act(self, request, context):
        self._auth(context)
        with self.lock:
            run = self._run(request.run, context)
            self.act_calls += 1
            self.explore_flags.append(request.explore)
            self.cond.notify_all()
        d = run.env.obs_dim
        if len(request.obs) % d != 0 or not request.obs:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "obs not a multiple of obs_dim")
        n = len(request.obs) // d
        low = np.asarray(run.env.act_low)
        high = np.asarray(run.env.act_high)
        rng = np.random.default_rng(self.act_calls)
        if request.explore:
            acts = rng.uniform(low, high, size=(n, low.size))
        else:
            acts = np.tile((low + high) / 2, (n, 1))
        return pb.ActResponse(actions=acts.astype(np.float32).reshape(-1).tolist(), model_version=run.updates)

    def PutEpisodeMedia(self, request_iterator, context):
        """Checked as the contract says: the header first, video/mp4, 1 MiB chunks at most,
        their total the declared size; a re-sent upload is a duplicate."""
        self._auth(context)
        header, parts = None, []
        for msg in request_iterator:
            part = msg.WhichOneof("part")
            if header is None:
                if part != "header":
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT, "the first message must be the header")
                header = msg.header
                continue
            if part != "data":
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, "a second header")
            if not 1 <= len(msg.data) <= 1 << 20:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"a chunk of {len(msg.data)} bytes")
            parts.append(msg.data)
        if header is None:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "no header")
        data = b"".join(parts)
        if header.content_type != "video/mp4":
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"content_type {header.content_type!r}")
        if not 1 <= header.size <= 64 << 20 or len(data) != header.size:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"size {header.size}, got {len(data)} bytes")
        with self.lock:
            self._run(header.run, context)
            key = (header.run, header.worker_id, header.round_env_step, header.episode)
            self.media_calls.append(key)
            duplicate = key in self.media
            if not duplicate:
                self.media[key] = (header, data, [len(p) for p in parts])
            mid = list(self.media).index(key) + 1
            fail = self.media_fail.pop(0) if self.media_fail else None
            self.cond.notify_all()
        if fail is not None:
            context.abort(fail, "injected failure (the upload was stored)")
        return pb.MediaInfo(id=mid, bytes=len(data), duplicate=duplicate)

    def ScoreAction(self, request, context):
        run = self._run(request.run, context)
        k = request.actions_per_obs or 1
        n = len(request.obs) // run.env.obs_dim
        a = len(run.env.act_low)
        if len(request.actions) != n * k * a:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "actions size")
        acts = np.asarray(request.actions, dtype=np.float32).reshape(n * k, a)
        value = np.abs(acts).sum(axis=1)
        constraints = []
        for _ in range(run.env.num_costs):
            constraints.append(
                pb.ConstraintScores(
                    surrogate=pb.SURROGATE_SSN,
                    ssn=value.tolist(),
                    ucb=value.tolist(),
                    mean=value.tolist(),
                    std=np.zeros_like(value).tolist(),
                    threshold=1.0,
                    safe=(value <= 1.0).tolist(),
                )
            )
        return pb.ScoreResponse(constraints=constraints, safe=(value <= 1.0).tolist(), model_version=7)

    def _validate(self, b: pb.TransitionBatch, context) -> pb.Run:
        run = self._run(b.run, context)
        if run.status in (pb.RUN_STATUS_PAUSED, pb.RUN_STATUS_STOPPED):
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "run is not running")
        n = len(b.episode_id)
        d, a, c = run.env.obs_dim, len(run.env.act_low), run.env.num_costs
        want = {
            "obs": n * d, "next_obs": n * d, "action": n * a, "costs": n * c,
            "reward": n, "terminated": n, "truncated": n,
        }
        for key, size in want.items():
            if len(getattr(b, key)) != size:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"{key}: {len(getattr(b, key))} != {size}")
        if len(b.eval) not in (0, n):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "eval size")
        acts = np.asarray(b.action).reshape(n, a)
        if np.any(acts < np.asarray(run.env.act_low) - 1e-6) or np.any(acts > np.asarray(run.env.act_high) + 1e-6):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "action outside the box")
        return run

    # ----- ack gate (tests drive it) --------------------------------------------------------

    def hold(self) -> None:
        with self.cond:
            self.ack_credits = 0
            self.ack_until = None
            self.cond.notify_all()

    def release(self, batches: int = 1) -> None:
        with self.cond:
            self.ack_credits = (self.ack_credits or 0) + batches
            self.cond.notify_all()

    def ack_freely(self) -> None:
        with self.cond:
            self.ack_credits = None
            self.cond.notify_all()

    def fail_streams(self, code: grpc.StatusCode, details: str) -> None:
        with self.cond:
            self.fail_with = (code, details)
            self.cond.notify_all()

    def heal(self) -> None:
        """New streams work again after `fail_streams`."""
        with self.cond:
            self.fail_with = None
            self.cond.notify_all()

    def wait_until(self, pred, timeout: float = 60.0, what: str = "") -> None:
        """Waits (on the condition every count change notifies) until pred() holds."""
        with self.cond:
            if not self.cond.wait_for(pred, timeout=timeout):
                raise AssertionError(
                    f"fake server: timed out after {timeout} s waiting for {what or pred}; "
                    f"received {self.received_transitions} in {self.received_batches} batches, "
                    f"acked {self.acked_transitions} in {self.acked_batches}"
                )

    # ----- transitions ----------------------------------------------------------------------

    def _apply(self, b: pb.TransitionBatch, context) -> pb.TransitionAck:
        # Under self.lock.
        self.seqs_received.append((b.worker_id, b.seq))
        if b.seq == 0:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "seq must be at least 1")
        run = self._validate(b, context)
        if b.seq <= self.last_seq.get(b.worker_id, 0):
            self.duplicate_acks += 1
            return pb.TransitionAck(env_steps=run.env_steps, updates=run.updates, duplicate=True, seq=b.seq)
        self.last_seq[b.worker_id] = b.seq
        n = len(b.episode_id)
        c = run.env.num_costs
        costs = np.asarray(b.costs).reshape(n, c) if n else np.zeros((0, c))
        finished = 0
        for j in range(n):
            key = (b.worker_id, b.episode_id[j])
            ev = bool(b.eval[j]) if len(b.eval) else False
            ep = self._open.setdefault(key, [0.0, np.zeros(c), 0, ev])
            ep[0] += b.reward[j]
            ep[1] = ep[1] + costs[j]
            ep[2] += 1
            if not ev:
                run.env_steps += 1
            if b.terminated[j] or b.truncated[j]:
                finished += 1
                self.episodes.append((b.worker_id, b.episode_id[j], ev, ep[0], ep[1].tolist(), ep[2]))
                del self._open[key]
                if ev:
                    run.eval_episodes += 1
                else:
                    run.episodes += 1
        run.updates = run.env_steps // 2
        self.batches.append(b)
        done = bool(self.steps_budget) and run.env_steps >= self.steps_budget
        return pb.TransitionAck(
            accepted=n, episodes_finished=finished, env_steps=run.env_steps, updates=run.updates, done=done,
            seq=b.seq,
        )

    def StreamTransitions(self, request_iterator, context):
        self._auth(context)
        if self.gate_acks:
            yield from self._gated_stream(request_iterator, context)
            return
        for b in request_iterator:
            with self.lock:
                ack = self._apply(b, context)
            yield ack

    def _gated_stream(self, request_iterator, context):
        pending: deque[pb.TransitionBatch] = deque()
        ended = threading.Event()

        def reader() -> None:
            try:
                for b in request_iterator:
                    with self.cond:
                        n = len(b.episode_id)
                        self.received_batches += 1
                        self.received_transitions += n
                        self.unacked_transitions += n
                        self.max_unacked_seen = max(self.max_unacked_seen, self.unacked_transitions)
                        pending.append(b)
                        self.cond.notify_all()
            except Exception:  # noqa: BLE001 - the call ended
                pass
            finally:
                with self.cond:
                    ended.set()
                    self.cond.notify_all()

        threading.Thread(target=reader, name="fake-stream-reader", daemon=True).start()
        try:
            while True:
                with self.cond:
                    while True:
                        if self.fail_with is not None:
                            context.abort(*self.fail_with)
                        if (
                            pending
                            and (self.ack_credits is None or self.ack_credits > 0)
                            and (self.ack_until is None or self.acked_transitions < self.ack_until)
                        ):
                            break
                        if (ended.is_set() and not pending) or not context.is_active():
                            return
                        self.cond.wait(0.05)  # also notices a cancelled call
                    b = pending.popleft()
                    if self.ack_credits is not None:
                        self.ack_credits -= 1
                    n = len(b.episode_id)
                    self.unacked_transitions -= n
                    ack = self._apply(b, context)
                    if self.fail_after_apply is not None:
                        crash, self.fail_after_apply = self.fail_after_apply, None
                        self.cond.notify_all()
                        context.abort(*crash)
                    self.acked_batches += 1
                    self.acked_transitions += n
                    self.cond.notify_all()
                yield ack
        finally:
            with self.cond:
                self.unacked_transitions -= sum(len(b.episode_id) for b in pending)
                pending.clear()
                self.cond.notify_all()


class FakeServer:
    def __init__(self, port: int = 0, **kwargs):
        self.servicer = FakeUspc(**kwargs)
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=16))
        pb_grpc.add_UspcServicer_to_server(self.servicer, self.server)
        self.port = self.server.add_insecure_port(f"127.0.0.1:{port}")
        self.address = f"127.0.0.1:{self.port}"
        self.server.start()

    def stop(self) -> None:
        self.server.stop(grace=None).wait()

    def __enter__(self) -> "FakeServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
