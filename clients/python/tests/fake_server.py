"""A small in-process stand-in for `uspc serve` (Python grpcio), so the client's batching,
acks and error handling and the worker's loop are tested without the Rust server.

It validates batches the way the contract says (columns sized N, N * obs_dim, ...) and refuses
a bad batch with INVALID_ARGUMENT, a paused run with FAILED_PRECONDITION."""

from __future__ import annotations

import threading
from concurrent import futures

import grpc
import numpy as np

from uspc_client import pb, pb_grpc


class FakeUspc(pb_grpc.UspcServicer):
    def __init__(self, steps_budget: int = 0, token: str | None = None):
        self.lock = threading.Lock()
        self.runs: dict[str, pb.Run] = {}
        self.batches: list[pb.TransitionBatch] = []
        self.episodes: list[tuple[str, int, bool, float, list[float], int]] = []
        self._open: dict[tuple[str, int], list] = {}
        self.steps_budget = steps_budget
        self.token = token
        self.act_calls = 0
        self.explore_flags: list[bool] = []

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

    def StreamTransitions(self, request_iterator, context):
        self._auth(context)
        for b in request_iterator:
            with self.lock:
                run = self._validate(b, context)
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
                ack = pb.TransitionAck(
                    accepted=n, episodes_finished=finished, env_steps=run.env_steps, updates=run.updates, done=done
                )
            yield ack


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
