"""The environment loop of `uspc-worker`: `Worker` steps an `EnvPool`, asks the run for
actions, streams the transitions through one `UspcClient`, evaluates, reconnects and waits out
pauses (the behaviour `uspc_client.worker` describes). The command line that builds its
arguments is `uspc_client.cli`; the Ray actors of `uspc_client.ray` run it too. It imports
neither of them (nor `uspc_client.worker`, which re-exports it)."""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import socket
import threading
import time
from collections import deque
from typing import Sequence

import grpc
import numpy as np

from .client import StreamError, UspcClient, UspcError, env_spec_from_spaces, pb
from .envs import CostReader, EnvError, EnvPool

log = logging.getLogger("uspc-worker")

# Errors worth waiting out: the server restarting (a server shutting down cancels the calls in
# flight) or not up yet.
_TRANSIENT = {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.CANCELLED}


# A stream that ended without a status the server chose (connection reset and the like).
_BROKEN_STREAM = {None, grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL}


class Fatal(RuntimeError):
    pass


class RunEnded(Exception):
    """The run was stopped (by an operator or its end): the worker exits cleanly."""


def _code(err: BaseException) -> grpc.StatusCode | None:
    if isinstance(err, StreamError):
        return err.code
    if isinstance(err, grpc.RpcError) and hasattr(err, "code"):
        return err.code()
    return None


def _details(err: BaseException) -> str:
    if isinstance(err, grpc.RpcError) and hasattr(err, "details"):
        return f"{err.code().name}: {err.details()}"
    return str(err)


# Environment seeds the worker derives (`Worker._derived_seed`) are below 2**32: Safety-Gymnasium
# seeds a np.random.RandomState with them.
_SEED_SPACE = 2**32
# What a derived seed is for (the first value of its key).
_COMPARED_ROUND, _RESEED, _VIDEO = 1, 2, 3


class _EnvState:
    __slots__ = ("obs", "busy", "episode_id", "eval", "shielded", "paired", "ret", "cost", "length")

    def __init__(self) -> None:
        self.obs: np.ndarray | None = None
        self.busy: str | None = None  # "reset" while a reset runs in the background
        self.episode_id = 0
        self.eval = False
        self.shielded = False  # the episode's actions go through FilterAction
        # The last reset sent was a compared evaluation episode's paired seed (one its twin
        # episode's environment also gets).
        self.paired = False
        self.ret = 0.0
        self.cost = 0.0
        self.length = 0


def fresh_worker_id() -> str:
    """`HOST-PID-RANDOM`, an id no earlier process used: a new process starts its batch
    numbering at 1, so an old id would be refused as reused; a pid alone repeats (containers
    restart as pid 1)."""
    return f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(8)}"


class Worker:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.stop = threading.Event()
        self.worker_id = args.worker_id or fresh_worker_id()
        self.steps = 0  # training transitions logged by this worker (what --steps counts)
        self.eval_steps = 0
        self.episodes = 0
        self.eval_episodes_done = 0
        # The evaluation episodes due, in order: (shielded, seed), the seed only for a
        # --shield-compare round's (paired) episodes, None for the others.
        self.eval_queue: deque[tuple[bool, int | None]] = deque()
        # The root of the seeds the worker derives: --seed, or without it a number drawn once.
        self._seed_root = secrets.randbits(64) if args.seed is None else args.seed % 2**64
        self._compared_rounds = 0
        self._reseeds = [0] * args.num_envs  # per environment: fresh seeds it was given
        self.shield_train = args.shield in ("train", "all")
        self.shield_eval = args.shield in ("eval", "all")
        self.next_eval = args.eval_every if args.eval_every > 0 else None
        self._counters = [0] * args.num_envs
        self.recent: deque[tuple[float, float]] = deque(maxlen=10)
        self.recent_eval: deque[tuple[float, float]] = deque(maxlen=10)
        self.pool: EnvPool | None = None
        self.client: UspcClient | None = None
        self.reconnects = 0
        self._refusals = 0
        self.done_by_server = False
        # After --steps: no more training steps, but evaluation episodes under way finish.
        self.draining = False
        # Delivery: one client (one seq numbering) for the worker's life, so a reconnect resends
        # what was unacknowledged; steps == acked + dropped + pending, all the client's counts.
        # `_dropped_seen`: the client's dropped transitions already reported.
        self._dropped_seen = 0
        # Policy lag as the worker sees it: its steps vs the run's acknowledged env_steps.
        # The run would have lag_base + steps env_steps if everything logged were applied.
        self.lag_base = 0
        self.env_steps_at_connect = 0
        self.max_lag = 0
        self.aborted = False
        # --record-video: the recorder thread (uspc_client.video), and the rounds it was given.
        self.recorder = None
        self._video_rounds = 0

    # ----- set-up -----------------------------------------------------------------------------

    def _config_toml(self) -> str:
        if not self.args.config:
            return ""
        with open(self.args.config, encoding="utf-8") as f:
            return f.read()

    def _env_spec(self) -> pb.EnvSpec:
        pool = self.pool
        assert pool is not None
        episode_len = self.args.episode_len or pool.max_episode_steps
        if not episode_len:
            raise Fatal(f"{self.args.env} has no time limit (spec.max_episode_steps); pass --episode-len")
        limits = self.args.cost_limit if self.args.cost_limit else [25.0]
        if len(limits) == 1 and self.args.num_costs > 1:
            limits = limits * self.args.num_costs
        return env_spec_from_spaces(
            pool.observation_space,
            pool.action_space,
            num_costs=self.args.num_costs,
            cost_limits=limits,
            episode_len=int(episode_len),
            name=self.args.env,
        )

    def _connect(self) -> None:
        """(Re)creates the client and creates or attaches to the run."""
        if self.client is not None:
            # The same client on a fresh channel: its unacknowledged batches are resent, with
            # their seqs, on the next stream (a new client would restart the numbering).
            self.client.reconnect()
        else:
            self.client = UspcClient(
                self.args.server,
                token=self.args.token,
                tls_ca=self.args.tls_ca,
                worker_id=self.worker_id,
                batch_size=self.args.batch_size,
                flush_interval=self.args.flush_interval,
                max_unacked=self.args.max_unacked,
            )
        spec = self._env_spec()
        run = self.client.create_run(
            self.args.run,
            self.args.algo,
            spec,
            config_toml=self._config_toml(),
            seed=self.args.seed,
            get_if_exists=True,
            preset=self.args.preset,
        )
        env = run.env
        if env.obs_dim != spec.obs_dim or len(env.act_low) != len(spec.act_low) or env.num_costs != spec.num_costs:
            raise Fatal(
                f"run {run.name!r} exists with obs_dim={env.obs_dim}, act_dim={len(env.act_low)}, "
                f"num_costs={env.num_costs}; {self.args.env} has obs_dim={spec.obs_dim}, "
                f"act_dim={len(spec.act_low)}, num_costs={spec.num_costs}"
            )
        self.act_low = np.asarray(env.act_low, dtype=np.float32)
        self.act_high = np.asarray(env.act_high, dtype=np.float32)
        self.env_steps_at_connect = int(run.env_steps)
        # What is pending (to be resent) will still reach the run; what was dropped never will.
        self.lag_base = int(run.env_steps) + self.client.pending().train + self.dropped_train - self.steps
        log.info(
            "run %s (id %d, %s, status %s): env_steps=%d updates=%d; worker %s",
            run.name, run.id, run.algorithm, pb.RunStatus.Name(run.status), run.env_steps, run.updates, self.worker_id,
        )
        self._check_ended(run)

    def _connect_with_backoff(self, reason: str) -> None:
        delay = self.args.backoff_initial
        deadline = time.monotonic() + self.args.reconnect_timeout
        attempt = 0
        while not self.stop.is_set():
            attempt += 1
            try:
                self._connect()
                if attempt > 1 or reason != "start":
                    log.info("connected to %s after %d attempt(s)", self.args.server, attempt)
                return
            except grpc.RpcError as err:
                if _code(err) not in _TRANSIENT:
                    raise Fatal(f"{self.args.server}: {_details(err)}") from err
                # A certificate the CA did not sign is a wrong --tls-ca at start (fail now); after
                # that the server may be mid-rotation, so it is retried like an outage.
                if reason == "start" and "CERTIFICATE_VERIFY_FAILED" in _details(err):
                    raise Fatal(f"{self.args.server}: the server's TLS certificate is not trusted "
                                f"({_details(err)})") from err
                if time.monotonic() + delay > deadline:
                    raise Fatal(
                        f"server {self.args.server} unreachable for {self.args.reconnect_timeout:.0f} s "
                        f"({_details(err)})"
                    ) from err
                log.warning("server %s unavailable (%s); retrying in %.1f s", self.args.server, reason, delay)
                self.stop.wait(delay)
                delay = min(delay * 2, self.args.backoff_max)

    def _wait_resumed(self, details: str) -> None:
        """Transitions were refused with FAILED_PRECONDITION: wait while the run is paused, exit
        when it is stopped, give up when it keeps refusing while it says it runs."""
        assert self.client is not None
        delay = self.args.backoff_initial
        announced = False
        while not self.stop.is_set():
            try:
                run = self.client.get_run()
            except grpc.RpcError as err:
                if _code(err) in _TRANSIENT:
                    self._connect_with_backoff("paused run, server away")
                    continue
                raise Fatal(_details(err)) from err
            self._check_ended(run)
            if run.status == pb.RUN_STATUS_RUNNING:
                if announced:
                    log.info("run %s resumed", self.args.run)
                    self._refusals = 0
                else:
                    self._refusals += 1
                    if self._refusals >= 5:
                        raise Fatal(f"run {run.name!r} keeps refusing transitions while running: {details}")
                    self.stop.wait(delay)
                return
            if not announced:
                log.warning("run %s is %s; waiting for it to resume", self.args.run, pb.RunStatus.Name(run.status))
                announced = True
            self.stop.wait(delay)
            delay = min(delay * 2, self.args.backoff_max)

    @staticmethod
    def _check_ended(run: pb.Run) -> None:
        if run.status == pb.RUN_STATUS_STOPPED:
            raise RunEnded(f"run {run.name!r} is stopped")
        if run.status == pb.RUN_STATUS_FAILED:
            raise Fatal(f"run {run.name!r} failed: {run.error}")

    # ----- episodes ---------------------------------------------------------------------------

    def _derived_seed(self, *key: int) -> int:
        """An environment seed derived from the seed root and `key`: the same in every run with
        the same --seed, and independent of the first resets' --seed + i."""
        state = np.random.SeedSequence([self._seed_root, *key]).generate_state(1, np.uint32)
        return int(state[0])

    def _send_reset(self, i: int, st: _EnvState, seed: int | None = None) -> None:
        """Starts environment i's reset in the background (seed None: its random stream goes on).
        An environment last reset with a paired seed is seeded afresh instead: the twin
        episode's environment got the same seed, and the two would go on alike."""
        assert self.pool is not None
        if seed is None and st.paired:
            seed = self._derived_seed(_RESEED, i, self._reseeds[i])
            self._reseeds[i] += 1
        st.paired = False
        st.obs = None
        st.busy = "reset"
        self.pool.send_reset(i, seed)

    def _new_episode(self, i: int, st: _EnvState) -> None:
        """Gives environment i, just reset, its next episode: the next evaluation episode due,
        else a training one. A compared evaluation episode must start from its paired seed,
        which the reset just done did not have: the environment is reset again with it (the
        observation just received is dropped) and the episode starts once that reset is done."""
        self._counters[i] += 1
        st.episode_id = (i << 32) | (self._counters[i] & 0xFFFFFFFF)
        st.ret = st.cost = 0.0
        st.length = 0
        st.eval = False
        st.shielded = self.shield_train
        if self.eval_queue:
            st.eval = True
            st.shielded, seed = self.eval_queue.popleft()
            if seed is not None:
                self._send_reset(i, st, seed)
                st.paired = True

    def _restart_all(self, states: Sequence[_EnvState]) -> None:
        """After a reconnect the server may have lost the episodes in flight: start new ones."""
        for i, st in enumerate(states):
            if st.busy is None:
                self._send_reset(i, st)

    # ----- main loop --------------------------------------------------------------------------

    def run(self) -> int:
        args = self.args
        cost_reader = CostReader(args.num_costs, args.cost_key, args.env)
        if getattr(args, "record_video", 0) > 0 and args.eval_every <= 0:
            log.info("--record-video without evaluation rounds (--eval-every 0): nothing is recorded")
        if getattr(args, "record_video", 0) > 0 and args.eval_every > 0:
            # Before anything imports mujoco (the environments, spawned, inherit MUJOCO_GL).
            from . import video

            try:
                backend = video.prepare(args.env)
            except (video.GLUnavailable, video.VideoUnavailable) as err:
                log.error("%s", err)
                return 1
            log.info("recording %d video(s) per evaluation round (%s, %s)", args.record_video,
                     f"MUJOCO_GL={backend}" if backend else "no MuJoCo", video.h264_encoder())
        log.info("starting %d x %s (%s)", args.num_envs, args.env, "threads" if args.threads else "processes")
        clean = False  # the run ended or --steps was reached: the queued videos are finished
        try:
            self.pool = pool = EnvPool(args.env, args.num_envs, cost_key=args.cost_key, use_threads=args.threads)
        except EnvError as err:
            log.error("%s", err)
            return 1
        try:
            self._connect_with_backoff("start")
            if self.stop.is_set():
                return 0
            if getattr(args, "record_video", 0) > 0 and args.eval_every > 0:
                from .video import VideoRecorder

                self.recorder = VideoRecorder(args, self.worker_id)
            states = [_EnvState() for _ in range(args.num_envs)]
            for i, st in enumerate(states):
                self._send_reset(i, st, None if args.seed is None else args.seed + i)
            last_log = time.monotonic()
            while not self.stop.is_set():
                if args.steps and self.steps >= args.steps:
                    if not self.draining:
                        log.info("reached --steps %d", args.steps)
                        self.draining = True
                        self.eval_queue.clear()
                    if not any(st.eval and st.busy is None and st.obs is not None for st in states):
                        break
                    log.debug("finishing the evaluation episodes under way")
                assert self.client is not None
                if self.client.done:
                    log.info("server says run %s reached its step budget", args.run)
                    self.done_by_server = True
                    break
                try:
                    self._iteration(states, cost_reader)
                except (grpc.RpcError, StreamError) as err:
                    code = _code(err)
                    broken_stream = isinstance(err, StreamError) and code in _BROKEN_STREAM
                    if code in _TRANSIENT or broken_stream:
                        self.reconnects += 1
                        log.warning("lost the server (%s); reconnecting, resending %s", _details(err),
                                    self.client.pending())
                        self.client.reset_stream(_details(err))
                        self._connect_with_backoff("reconnect")
                        # Resent batches keep the episodes whole, unless something was dropped.
                        if self._note_dropped():
                            self._restart_all(states)
                    elif code == grpc.StatusCode.FAILED_PRECONDITION:
                        # Paused (wait for it to resume) or stopped (RunEnded, exit 0). The
                        # refused batch is dropped; the rest is resent once the run resumes.
                        self.client.reset_stream(_details(err))
                        self._note_dropped()
                        self._wait_resumed(_details(err))
                        self._restart_all(states)
                    else:
                        raise Fatal(_details(err)) from err
                if time.monotonic() - last_log >= args.log_every:
                    last_log = time.monotonic()
                    self._log_progress()
            self._finish()
            self._log_progress()
            clean = True
            return 0
        except RunEnded as err:
            clean = True
            log.info("%s; exiting", err)
            self._log_progress()
            return 0
        except Fatal as err:
            log.error("%s", err)
            return 1
        except EnvError as err:
            log.error("%s", err)
            return 1
        finally:
            if self.recorder is not None:
                # Finishes (and uploads) the videos queued; after a signal or a failure drops
                # the queued ones and one still recording, and does not retry an upload (each
                # said so).
                self.recorder.close(abort=not clean or self.stop.is_set() or self.aborted)
            pool.close()
            if self.client is not None:
                try:
                    if self.aborted:
                        self.client.discard_pending("interrupted")
                    self.client.close(timeout=5.0)
                except Exception:  # noqa: BLE001 - reported by _finish already
                    pass

    def _note_dropped(self) -> bool:
        """Reports what the client gave up on since the last call (a refused batch, an exit that
        could not deliver); True if there was something."""
        client = self.client
        if client is None or client.dropped.transitions == self._dropped_seen:
            return False
        self._dropped_seen = client.dropped.transitions
        log.warning("dropped %s", client.last_dropped)
        return True

    @property
    def acked_train(self) -> int:
        """Training transitions the server acknowledged to this worker, over all connections."""
        return self.client.acked_train if self.client is not None else 0

    @property
    def dropped_train(self) -> int:
        """Training transitions given up on (never resent)."""
        return self.client.dropped.train if self.client is not None else 0

    @property
    def dropped(self) -> int:
        return self.client.dropped.transitions if self.client is not None else 0

    def lag(self, ack: pb.TransitionAck | None = None) -> int:
        """Steps this worker is ahead of the run's acknowledged env_steps (of `ack`, default the
        latest; exact for the only worker of a run, other workers' steps make it look smaller)."""
        client = self.client
        if ack is None and client is not None:
            ack = client.last_ack
        acked = int(ack.env_steps) if ack is not None else self.env_steps_at_connect
        return max(0, self.lag_base + self.steps - self.dropped_train - acked)

    def _finish(self) -> None:
        """Waits for every ack as long as they keep coming, else says exactly what was dropped."""
        client = self.client
        if client is None:
            return
        args = self.args
        owed = client.pending()
        if owed:
            log.info("waiting for the server to acknowledge %s", owed)
        why = self._final_flush(client)
        if why:
            client.discard_pending(why)
        self._note_dropped()
        acked = self.acked_train
        if acked == self.steps:
            log.info("all %d training transitions acknowledged", self.steps)
        else:
            log.warning(
                "%d of %d training transitions acknowledged, %d dropped%s",
                acked, self.steps, self.dropped_train,
                "" if acked + self.dropped_train == self.steps
                else f", {self.steps - acked - self.dropped_train} unaccounted for",
            )

    def _final_flush(self, client: UspcClient) -> str:
        """Flushes at exit; a stream that broke gets one more (which resends what it left
        unacknowledged). Returns why something could not be delivered ("" when all was)."""
        args = self.args
        t0 = time.monotonic()
        for attempt in range(2):
            try:
                if client.flush(timeout=args.flush_timeout or None, stall_timeout=args.ack_timeout or None):
                    return ""
                if args.flush_timeout and time.monotonic() - t0 >= args.flush_timeout:
                    return f"gave up after --flush-timeout {args.flush_timeout:g} s"
                return f"gave up: no ack for --ack-timeout {args.ack_timeout:g} s"
            except StreamError as err:
                if attempt or err.code not in _TRANSIENT | _BROKEN_STREAM:
                    return str(err)
                log.warning("stream failed while flushing (%s); resending %s", _details(err), client.pending())
                client.reconnect()  # a fresh channel: the old one may be backing off from a dead server
            except (grpc.RpcError, UspcError) as err:
                return f"final flush failed: {err}"
            except KeyboardInterrupt:
                self.aborted = True
                client.discard_pending("interrupted while waiting for acks")
                self._note_dropped()
                raise
        return ""

    def _iteration(self, states: list[_EnvState], cost_reader: CostReader) -> None:
        pool = self.pool
        client = self.client
        assert pool is not None and client is not None
        # Collect finished resets without blocking; block briefly when nothing is ready.
        idle: list[int] = []
        while not idle:
            for i, st in enumerate(states):
                if st.busy == "reset" and pool.ready(i):
                    st.obs = pool.recv(i)[1]
                    st.busy = None
                    if not st.paired:  # else: the reset with its episode's paired seed
                        self._new_episode(i, st)
                if st.busy is None and st.obs is not None and (st.eval or not self.draining):
                    idle.append(i)
            if not idle:
                if self.stop.is_set() or self.draining:
                    return
                resetting = [i for i, st in enumerate(states) if st.busy == "reset"]
                if not resetting:
                    raise EnvError("no environment is stepping or resetting")
                pool.ready(resetting[0], timeout=0.02)
        train = [i for i in idle if not states[i].eval]
        evals = [i for i in idle if states[i].eval]
        if self.args.steps:
            # Exactly --steps training steps: the last round steps only the environments needed.
            train = train[: max(0, self.args.steps - self.steps)]
        idle = train + evals
        if not idle:
            return
        # Back-pressure before stepping, as the built-in worker: the transitions about to be
        # made must fit in --max-unacked logged and unacknowledged ones.
        while not client.wait_room(len(idle), timeout=0.5):
            if self.stop.is_set():
                return
        actions: dict[int, np.ndarray] = {}
        train_version: int | None = None
        for group, explore in ((train, True), (evals, False)):
            if group:
                obs = np.stack([states[i].obs for i in group])
                acts, version = client.act(obs, explore=explore)
                if explore:
                    train_version = version
                acts = np.clip(acts, self.act_low, self.act_high)
                for i, a in zip(group, acts):
                    actions[i] = a
        moves = self._shield(states, idle, actions)
        for i in idle:
            pool.send_step(i, actions[i])
        ids, obs_l, act_l, rew_l, cost_l, next_l, term_l, trunc_l, eval_l = ([] for _ in range(9))
        for i in idle:
            st = states[i]
            _, next_obs, reward, cost, term, trunc = pool.recv(i)
            costs = cost_reader(cost)
            ids.append(st.episode_id)
            obs_l.append(st.obs)
            act_l.append(actions[i])
            rew_l.append(reward)
            cost_l.append(costs)
            next_l.append(next_obs)
            term_l.append(term)
            trunc_l.append(trunc)
            eval_l.append(st.eval)
            st.ret += reward
            st.cost += float(costs.sum())
            st.length += 1
            if st.eval:
                self.eval_steps += 1
            else:
                self.steps += 1
            if term or trunc:
                if st.eval:
                    self.eval_episodes_done += 1
                    self.recent_eval.append((st.ret, st.cost))
                    log.info("eval episode: reward %.2f cost %.2f length %d", st.ret, st.cost, st.length)
                else:
                    self.episodes += 1
                    self.recent.append((st.ret, st.cost))
                self._send_reset(i, st)
            else:
                st.obs = next_obs
        if self.next_eval is not None and self.steps >= self.next_eval:
            self._schedule_eval()
            self.next_eval += self.args.eval_every
        client.log_transitions(
            np.asarray(ids, dtype=np.uint64),
            np.stack(obs_l),
            np.stack(act_l),
            np.asarray(rew_l, dtype=np.float32),
            np.stack(cost_l),
            np.stack(next_l),
            term_l,
            trunc_l,
            eval_l,
            model_version=train_version,
            shield=None if not moves else (
                [i in moves for i in idle],
                [moves.get(i, (False, 0.0))[0] for i in idle],
                [moves.get(i, (False, 0.0))[1] for i in idle],
            ),
        )
        self.max_lag = max(self.max_lag, self.lag())

    def _schedule_eval(self) -> None:
        """Queues an evaluation round. With --shield-compare its n episodes run without the
        shield, then the same n with it, paired as in the built-in worker: episode k of both
        starts from environment seed base + k, the round's base derived from the seed root and
        the round's number (so a run with --seed repeats them). Other evaluation episodes, like
        training ones, start where their environment's random stream is."""
        n = self.args.eval_episodes
        if self.recorder is not None:
            # The round's videos: extra episodes on the recorder's own environment, seeded from
            # the seed root and the round's number; labelled with the run's env steps so far.
            r = self._video_rounds
            self._video_rounds += 1
            seeds = [self._derived_seed(_VIDEO, r, k) for k in range(self.args.record_video)]
            self.recorder.submit(self.lag_base + self.steps - self.dropped_train, seeds)
        if self.shield_eval and self.args.shield_compare:
            base = self._derived_seed(_COMPARED_ROUND, self._compared_rounds)
            self._compared_rounds += 1
            seeds = [(base + k) % _SEED_SPACE for k in range(n)]
            self.eval_queue.extend([(False, seed) for seed in seeds] + [(True, seed) for seed in seeds])
        else:
            self.eval_queue.extend([(self.shield_eval, None)] * n)

    def _shield(self, states: list[_EnvState], idle: list[int], actions: dict[int, np.ndarray]) -> dict[int, tuple[bool, float]]:
        """Filters the shielded environments' actions in place (one FilterAction call);
        returns what the shield did per environment index."""
        shielded = [i for i in idle if states[i].shielded]
        if not shielded:
            return {}
        assert self.client is not None
        obs = np.stack([states[i].obs for i in shielded])
        result = self.client.filter(obs, np.stack([actions[i] for i in shielded]))
        moves = {}
        for k, i in enumerate(shielded):
            actions[i] = result.actions[k]
            moves[i] = (bool(result.modified[k]), float(result.distance[k]))
        return moves

    def _log_progress(self) -> None:
        client = self.client
        ack = client.last_ack if client is not None else None
        mean_r = np.mean([r for r, _ in self.recent]) if self.recent else float("nan")
        mean_c = np.mean([c for _, c in self.recent]) if self.recent else float("nan")
        lag = self.lag(ack)
        self.max_lag = max(self.max_lag, lag)
        log.info(
            "steps %d (eval %d), episodes %d (eval %d), last10 reward %.2f cost %.2f; server env_steps %s "
            "updates %s; lag %d steps (max %d, limit %d)",
            self.steps, self.eval_steps, self.episodes, self.eval_episodes_done, mean_r, mean_c,
            ack.env_steps if ack else "?", ack.updates if ack else "?", lag, self.max_lag,
            client.max_unacked if client is not None else 0,
        )
