"""The client library: the calls a user embeds in their own environment loop.

    client = UspcClient("127.0.0.1:50051")
    client.create_run("my-run", "uspc-td3lag", env_spec_from_spaces(env.observation_space,
                      env.action_space, num_costs=1, cost_limits=[25.0], episode_len=500))
    actions, version = client.act(obs_batch, explore=True)
    client.log_transitions(episode_id, obs, actions, reward, costs, next_obs, terminated, truncated)
    client.close()

Arrays are cast to float32 and flattened row-major, as the API wants. Transitions are buffered
into columnar `TransitionBatch`es and streamed by one background thread over the
bidirectional `StreamTransitions` call; its acks are consumed there, and an error the server
ended the stream with is raised by the next `log_transitions`, `flush` or `close`. At most
`max_unacked` transitions are logged and not yet acknowledged (see `UspcClient`).

Delivery is exactly once: every batch carries a `seq` (1, 2, 3, ... per client) and is kept
until acknowledged. After a broken stream (server restart, connection loss) `reset_stream()`
(or `reconnect()`) makes the next stream resend the unacknowledged batches first, with their
seqs; the server acknowledges those it had applied as duplicates without applying them again.
One client is one worker id's sequence: a new process needs a fresh `worker_id`.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections import deque
from typing import Any, Iterator

import grpc
import numpy as np

from ._proto.uspc.v1 import uspc_pb2 as pb
from ._proto.uspc.v1 import uspc_pb2_grpc as pb_grpc
from .channel import open_channel
from .errors import StreamError, UspcError, WorkerIdReused
from .media import media_chunks
from .results import FilterResult, ScoreResult, Undelivered, _constraint_dicts
from .spec import env_spec_from_spaces
from .stream import _RESENDABLE, _Buffer, _Outgoing, _Streamer, _undelivered

# Defined here before the split and used by this module no more: re-exported, so that importing
# them from `uspc_client.client` keeps working.
from .channel import _CHANNEL_OPTIONS, _MAX_MESSAGE, _ca_pem  # noqa: F401
from .spec import _space_name  # noqa: F401
from .stream import _END, _train_rows  # noqa: F401

__all__ = [
    "UspcClient",
    "UspcError",
    "StreamError",
    "Undelivered",
    "WorkerIdReused",
    "ScoreResult",
    "env_spec_from_spaces",
    "pb",
]


def _flat32(x: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=np.float32).reshape(-1))


_PREFER = {"closest": 1, "safest": 2}


class UspcClient:
    """A connection to a uspc server, bound to one run once `create_run` or `attach` was called.

    `server` is `host:port`, `http://host:port` or `https://host:port`; `token` adds
    `authorization: Bearer <token>` to every call. `tls_ca` (a PEM file's path, or its bytes)
    is the CA that signed the server's TLS certificate (`uspc serve --tls-cert`): with it a bare
    `host:port` is TLS too; `https://` without it trusts gRPC's default roots.
    `batch_size` transitions (or `flush_interval` seconds of them) make one streamed batch.

    Back-pressure is counted in transitions the server has not acknowledged, not in buffered
    batches (gRPC and HTTP/2 would otherwise carry thousands of transitions past the server's
    pacing): `max_unacked` (default `batch_size`: one batch unacked, the pacing of the built-in
    `uspc worker`) bounds the transitions logged and not yet acknowledged, buffered here or sent.
    `log_transitions` waits for acks while sent-and-unacked + buffered + the new transitions
    would exceed it; `wait_room(n)` before stepping makes the bound exact. The server acks a
    batch once applied, and reads the next one only while its learner is within
    `train.max_ahead` transitions, so an environment loop stays within `max_unacked` transitions
    of the run's acknowledged `env_steps`. `max_in_flight` (default None: no cap) can also cap
    the unacked batches.
    """

    def __init__(
        self,
        server: str,
        token: str | None = None,
        *,
        tls_ca: str | os.PathLike | bytes | None = None,
        worker_id: str | None = None,
        batch_size: int = 256,
        flush_interval: float = 1.0,
        max_unacked: int | None = None,
        max_in_flight: int | None = None,
        timeout: float = 30.0,
    ):
        if batch_size < 1:
            raise UspcError("batch_size must be at least 1")
        if max_unacked is None:
            max_unacked = batch_size
        if int(max_unacked) < 1:
            raise UspcError("max_unacked must be at least 1")
        if max_in_flight is not None and int(max_in_flight) < 1:
            raise UspcError("max_in_flight must be at least 1")
        self.server = server
        self.timeout = timeout
        self.batch_size = int(batch_size)
        self.flush_interval = float(flush_interval)
        self.max_unacked = int(max_unacked)
        self.max_in_flight = None if max_in_flight is None else int(max_in_flight)
        if worker_id is None:
            import os
            import socket

            worker_id = f"{socket.gethostname()}-{os.getpid()}"
        self.worker_id = worker_id
        self._metadata: tuple[tuple[str, str], ...] = (
            (("authorization", f"Bearer {token}"),) if token else ()
        )
        self._tls_ca = tls_ca
        self._channel = open_channel(server, tls_ca)
        self.stub = pb_grpc.UspcStub(self._channel)
        self.run: pb.Run | None = None
        self._buffer = _Buffer()
        self._streamer: _Streamer | None = None
        self._lock = threading.RLock()
        self._closed = False
        self.batches_sent = 0
        # Totals over every stream this client opened.
        self.transitions_logged = 0
        self.train_logged = 0
        self._acked_base = 0
        self._acked_train_base = 0
        self._last_ack_base: pb.TransitionAck | None = None
        # Given up on (stream failures, reset_stream, close): the total, and the latest event.
        self.dropped = Undelivered()
        self.last_dropped = Undelivered()
        self._done_seen = False
        # Exactly-once delivery: the last seq given to a batch, the batches cut and not on the
        # current stream (waiting for their first send or a resend, oldest first), and the
        # error after which nothing can be delivered (WorkerIdReused).
        self._seq = 0
        # Numbered batches were given up on since the last one sent (see _mark_after_given_up).
        self._gave_up = False
        self._queue: deque[_Outgoing] = deque()
        self._fatal: StreamError | None = None
        self._duplicates_base = 0
        self.batches_resent = 0

    # ----- runs -------------------------------------------------------------------------------

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Waits until the channel connects (raises grpc.FutureTimeoutError otherwise)."""
        grpc.channel_ready_future(self._channel).result(timeout=timeout)

    def _bind(self, run: pb.Run) -> pb.Run:
        self.run = run
        return run

    def create_run(
        self,
        name: str,
        algorithm: str,
        env_spec: pb.EnvSpec,
        config_toml: str = "",
        seed: int | None = None,
        get_if_exists: bool = True,
        preset: str = "",
    ) -> pb.Run:
        """Creates the run (or, with `get_if_exists`, attaches to the existing one) and binds
        this client to it. `preset` picks the defaults under `config_toml`: "" or "auto" (the
        paper's for a task id), "paper" or "small" (the paper's with 64-wide networks)."""
        req = pb.CreateRunRequest(
            name=name,
            algorithm=algorithm,
            env=env_spec,
            config_toml=config_toml,
            get_if_exists=get_if_exists,
            preset=preset,
        )
        if seed is not None:
            req.seed = int(seed)
        return self._bind(self.stub.CreateRun(req, metadata=self._metadata, timeout=self.timeout))

    def get_run(self, name: str | None = None) -> pb.Run:
        """The run's current state (this client's run when `name` is None)."""
        return self.stub.GetRun(pb.RunRef(run=self._run_name(name)), metadata=self._metadata, timeout=self.timeout)

    def attach(self, name: str) -> pb.Run:
        """Binds this client to an existing run."""
        return self._bind(self.get_run(name))

    def list_runs(self) -> list[pb.Run]:
        return list(self.stub.ListRuns(pb.ListRunsRequest(), metadata=self._metadata, timeout=self.timeout).runs)

    def pause_run(self, name: str | None = None) -> pb.Run:
        return self.stub.PauseRun(pb.RunRef(run=self._run_name(name)), metadata=self._metadata, timeout=self.timeout)

    def resume_run(self, name: str | None = None) -> pb.Run:
        return self.stub.ResumeRun(pb.RunRef(run=self._run_name(name)), metadata=self._metadata, timeout=self.timeout)

    def stop_run(self, name: str | None = None) -> pb.Run:
        return self.stub.StopRun(pb.RunRef(run=self._run_name(name)), metadata=self._metadata, timeout=self.timeout)

    def checkpoint(self, name: str | None = None) -> pb.CheckpointInfo:
        return self.stub.Checkpoint(pb.RunRef(run=self._run_name(name)), metadata=self._metadata, timeout=self.timeout)

    def watch(self, name: str | None = None, interval_ms: int = 1000) -> Iterator[pb.Progress]:
        return self.stub.WatchRun(
            pb.WatchRunRequest(run=self._run_name(name), interval_ms=interval_ms), metadata=self._metadata
        )

    def _run_name(self, name: str | None) -> str:
        if name is not None:
            return name
        if self.run is None:
            raise UspcError("no run: call create_run() or attach() first")
        return self.run.name

    @property
    def obs_dim(self) -> int:
        return int(self._env().obs_dim)

    @property
    def act_dim(self) -> int:
        return len(self._env().act_low)

    @property
    def num_costs(self) -> int:
        return int(self._env().num_costs)

    def _env(self) -> pb.EnvSpec:
        if self.run is None:
            raise UspcError("no run: call create_run() or attach() first")
        return self.run.env

    # ----- queries ----------------------------------------------------------------------------

    def _obs_matrix(self, obs: Any) -> tuple[np.ndarray, bool]:
        arr = np.asarray(obs, dtype=np.float32)
        d = self.obs_dim
        if arr.size == d and (arr.ndim <= 1 or arr.shape == (d,)):
            return arr.reshape(1, d), True
        if arr.size % d != 0:
            raise UspcError(f"observations of shape {arr.shape} do not split into rows of obs_dim={d}")
        return arr.reshape(-1, d), False

    def act(self, obs_batch: Any, explore: bool = True) -> tuple[np.ndarray, int]:
        """Actions for N observations: returns (actions (N, act_dim) float32, model_version).
        A single observation (shape (obs_dim,)) gives a single action (shape (act_dim,))."""
        obs, single = self._obs_matrix(obs_batch)
        resp = self.stub.Act(
            pb.ActRequest(run=self._run_name(None), obs=obs.reshape(-1).tolist(), explore=bool(explore)),
            metadata=self._metadata,
            timeout=self.timeout,
        )
        actions = np.asarray(resp.actions, dtype=np.float32)
        n, a = obs.shape[0], self.act_dim
        if actions.size != n * a:
            raise UspcError(f"server returned {actions.size} action values for {n} x {a}")
        actions = actions.reshape(n, a)
        return (actions[0] if single else actions), int(resp.model_version)

    def put_episode_media(self, header: pb.MediaHeader, data: bytes, timeout: float | None = None) -> pb.MediaInfo:
        """Uploads one evaluation episode's video (PutEpisodeMedia): `header` (its `size` is set
        to len(data), an empty `content_type` to video/mp4), then `data` in chunks of at most
        1 MiB. A re-sent upload (same run, worker, round and episode) returns the stored one
        with `duplicate` set. `timeout` defaults to 30 s + 10 s per MiB."""
        if timeout is None:
            timeout = self.timeout + 10.0 * len(data) / (1 << 20)
        return self.stub.PutEpisodeMedia(media_chunks(header, data), metadata=self._metadata, timeout=timeout)

    def score(self, obs: Any, actions: Any) -> ScoreResult:
        """Scores K candidate actions per observation with the run's safety surrogate.

        `obs` is (N, obs_dim); `actions` is (N, K, act_dim), or (N, act_dim) for K = 1."""
        o, _ = self._obs_matrix(obs)
        n, a = o.shape[0], self.act_dim
        acts = np.asarray(actions, dtype=np.float32)
        if acts.size % (n * a) != 0 or acts.size == 0:
            raise UspcError(f"actions of shape {acts.shape} do not fit {n} observations x K x act_dim={a}")
        k = acts.size // (n * a)
        resp = self.stub.ScoreAction(
            pb.ScoreRequest(
                run=self._run_name(None),
                obs=o.reshape(-1).tolist(),
                actions=acts.reshape(-1).tolist(),
                actions_per_obs=k,
            ),
            metadata=self._metadata,
            timeout=self.timeout,
        )

        def shaped(values: Any, dtype: Any) -> np.ndarray:
            arr = np.asarray(values, dtype=dtype)
            return arr.reshape(n, k) if arr.size == n * k else arr

        constraints = _constraint_dicts(resp.constraints, shaped)
        return ScoreResult(constraints, shaped(resp.safe, bool), int(resp.model_version))

    def filter(
        self,
        obs: Any,
        actions: Any,
        margin: float = 0.0,
        candidates: int = 0,
        gradient_steps: int | None = None,
        prefer: str = "closest",
    ) -> FilterResult:
        """The certified-action filter: one proposed action per observation.

        `obs` is (N, obs_dim) and `actions` (N, act_dim), or one observation and one action.
        Each proposal comes back unchanged if the run's learned surrogate certifies it, else
        the nearest (`prefer="closest"`) or lowest-surrogate (`"safest"`) certified action the
        server's search finds, else the least unsafe candidate with `certified` False.
        `candidates` (0: the server's 16) and `gradient_steps` (None: 4) set the search budget."""
        o, single = self._obs_matrix(obs)
        n, a = o.shape[0], self.act_dim
        acts = np.asarray(actions, dtype=np.float32)
        if acts.size != n * a:
            raise UspcError(f"actions of shape {acts.shape} do not give one action per observation ({n} x {a})")
        if prefer not in _PREFER:
            raise UspcError(f"prefer must be one of {sorted(_PREFER)}, got {prefer!r}")
        resp = self.stub.FilterAction(
            pb.FilterRequest(
                run=self._run_name(None),
                obs=o.reshape(-1).tolist(),
                actions=acts.reshape(-1).tolist(),
                margin=float(margin),
                candidates=int(candidates),
                gradient_steps=gradient_steps,
                prefer=_PREFER[prefer],
            ),
            metadata=self._metadata,
            timeout=self.timeout,
        )
        out = np.asarray(resp.actions, dtype=np.float32)
        if out.size != n * a or len(resp.certified) != n:
            raise UspcError(f"server returned {out.size} action values for {n} x {a}")

        def shaped(values: Any, dtype: Any) -> np.ndarray:
            arr = np.asarray(values, dtype=dtype)
            return arr[0] if single and arr.size == 1 else arr

        return FilterResult(
            actions=out.reshape(a) if single else out.reshape(n, a),
            certified=shaped(resp.certified, bool),
            modified=shaped(resp.modified, bool),
            distance=shaped(resp.distance, np.float32),
            constraints=_constraint_dicts(resp.constraints, shaped),
            model_version=int(resp.model_version),
        )

    # ----- transitions ------------------------------------------------------------------------

    def log_transitions(
        self,
        episode_id: Any,
        obs: Any,
        action: Any,
        reward: Any,
        costs: Any,
        next_obs: Any,
        terminated: Any,
        truncated: Any,
        eval: Any = False,  # noqa: A002 - the API's name
        model_version: int | None = None,
        shield: Any = None,
    ) -> None:
        """Buffers N transitions (N = len(episode_id); a scalar episode_id means one).

        `model_version` is the `act` version that chose their actions, if known: the server
        reports how stale the data's policy was (the policy lag) from it.

        `shield`, if a shield chose the actions, is (shielded, modified, distance): N flags,
        N flags and N distances (what `FilterAction` did to each action; unshielded rows have
        shielded False). The server sums them per episode as its interventions.

        `obs`/`next_obs` hold N * obs_dim values, `action` N * act_dim, `costs` N * num_costs;
        `reward`, `terminated`, `truncated` and `eval` N values (or a scalar for all). A full
        buffer is handed to the streaming thread; an error the stream ended with is raised here."""
        if self._closed:
            raise UspcError("client is closed")
        ids = np.atleast_1d(np.asarray(episode_id, dtype=np.uint64)).reshape(-1)
        n = ids.size
        d, a, c = self.obs_dim, self.act_dim, self.num_costs
        cols = {
            "obs": (_flat32(obs), n * d),
            "action": (_flat32(action), n * a),
            "next_obs": (_flat32(next_obs), n * d),
            "costs": (_flat32(costs), n * c),
            "reward": (_flat32(reward), n),
        }
        for key, (arr, want) in cols.items():
            if arr.size != want:
                raise UspcError(f"{key}: {arr.size} values for {n} transition(s), expected {want}")

        def flags(x: Any, key: str) -> list[bool]:
            f = np.atleast_1d(np.asarray(x, dtype=bool)).reshape(-1)
            if f.size == 1 and n != 1:
                f = np.repeat(f, n)
            if f.size != n:
                raise UspcError(f"{key}: {f.size} flags for {n} transition(s)")
            return f.tolist()

        term, trunc, ev = flags(terminated, "terminated"), flags(truncated, "truncated"), flags(eval, "eval")
        if shield is None:
            sh, sm, sd = [False] * n, [False] * n, [0.0] * n
        else:
            sh, sm = flags(shield[0], "shielded"), flags(shield[1], "shield modified")
            sd = np.atleast_1d(np.asarray(shield[2], dtype=np.float32)).reshape(-1).tolist()
            if len(sd) != n:
                raise UspcError(f"shield distance: {len(sd)} values for {n} transition(s)")
        with self._lock:
            self._check_stream()
            self._wait_room(n, None, partial=False)
            buf = self._buffer
            if buf.started is None:
                buf.started = time.monotonic()
            buf.episode_id.extend(int(i) for i in ids)
            buf.obs.append(cols["obs"][0])
            buf.action.append(cols["action"][0])
            buf.next_obs.append(cols["next_obs"][0])
            buf.costs.append(cols["costs"][0])
            buf.reward.append(cols["reward"][0])
            buf.terminated.extend(term)
            buf.truncated.extend(trunc)
            buf.eval.extend(ev)
            buf.shielded.extend(sh)
            buf.shield_modified.extend(sm)
            buf.shield_distance.extend(sd)
            buf.version.extend([None if model_version is None else int(model_version)] * n)
            self.transitions_logged += n
            self.train_logged += n - sum(ev)
            if (
                len(buf) >= min(self.batch_size, self.max_unacked)
                or time.monotonic() - buf.started >= self.flush_interval
            ):
                self._send_buffer()

    def wait_room(self, n: int = 1, timeout: float | None = None) -> bool:
        """Blocks until `n` more transitions fit in `max_unacked` transitions logged and not
        acknowledged (buffered + sent and unacked); when only the buffer is in the way, it is
        sent now as a partial batch. Returns False when `timeout` passes first; raises the
        stream's error. (n > max_unacked fits once nothing is owed.)

        An environment loop calls it *before* stepping n environments: then it is never more
        than `max_unacked` transitions ahead of the server's acks (`uspc-worker` does this).
        `log_transitions` alone only waits while something is unacknowledged, so it may run up
        to n - 1 transitions past the limit."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._lock:
            self._check_stream()
            return self._wait_room(int(n), deadline, partial=True)

    def _wait_room(self, n: int, deadline: float | None, partial: bool) -> bool:
        # Under self._lock. With `partial`, a buffer that alone leaves no room goes out now (a
        # partial batch) and its ack is waited for; without, nothing waits while nothing is
        # unacknowledged (the buffer then grows past the limit by at most this call, and the
        # batches are cut exactly as without back-pressure). Batches waiting for a resend count
        # as unacknowledged: they go out (on a new stream) before anything waits on them.
        while True:
            s = self._streamer
            on_stream = 0 if s is None or (s.finished and s.error is None) else s.unacked_transitions
            queued = sum(o.transitions for o in self._queue)
            unacked, buffered = on_stream + queued, len(self._buffer)
            if unacked + buffered + n <= self.max_unacked or (unacked == 0 and (buffered == 0 or not partial)):
                return True
            if queued or unacked == 0:
                self._send_buffer()
                continue
            assert s is not None
            limit = self.max_unacked
            if not s.wait_for(lambda: s.unacked_transitions == 0 or s.unacked_transitions + buffered + n <= limit,
                              deadline):
                return False

    def _check_stream(self) -> None:
        if self._fatal is not None:
            raise self._fatal
        if self._streamer is not None:
            self._streamer.check()

    def _cut_buffer(self) -> None:
        # Under self._lock: the buffer becomes numbered batches at the end of the send queue.
        if len(self._buffer) == 0:
            return
        for batch in self._buffer.to_batches(self._run_name(None), self.worker_id, self.batch_size):
            self._seq += 1
            batch.seq = self._seq
            self._queue.append(_Outgoing.of(batch))
            self._mark_after_given_up()
        self._buffer.clear()

    def _send_buffer(self) -> None:
        """Cuts the buffer into batches and sends everything queued, oldest first (resends of a
        failed stream's batches before new ones), opening a stream if there is none."""
        self._cut_buffer()
        while self._queue:
            if self._streamer is None or self._streamer.finished:
                self._retire_streamer()
                if self._fatal is not None:
                    raise self._fatal
                self._streamer = _Streamer(
                    self.stub, self._metadata, self.max_unacked, self.max_in_flight, self.worker_id
                )
                continue  # retiring may have put batches back in front
            item = self._queue[0]
            self._streamer.send(item)  # on the stream's error the batch stays queued
            self._queue.popleft()
            if item.sends == 1:
                self.batches_sent += 1
            else:
                self.batches_resent += 1

    def _retire_streamer(self) -> None:
        """Forgets the current stream (ended, failed or cancelled), keeping its totals. Its
        unacknowledged batches go back to the front of the queue, to be resent with their seqs
        on the next stream (the server skips those it had applied): except the batch the server
        refused with a status it chose (it never applies), and everything after WorkerIdReused."""
        s = self._streamer
        if s is None:
            return
        self._streamer = None
        with s._cond:
            self._acked_base += s.acked_transitions
            self._acked_train_base += s.acked_train
            self._duplicates_base += s.duplicates
            if s.last_ack is not None:
                self._last_ack_base = s.last_ack
            self._done_seen = self._done_seen or s.done
            err = s.error
        unacked = s.unacked()
        if isinstance(err, WorkerIdReused):
            self._fatal = err
        elif err is not None and err.code not in _RESENDABLE and unacked:
            self._record_dropped(_undelivered(unacked[:1], f"refused by the server: {err}"))
            unacked = unacked[1:]
            self._gave_up = True
        self._queue.extendleft(reversed(unacked))
        self._mark_after_given_up()
        if self._fatal is not None:
            self.last_dropped = self._discard(str(self._fatal))

    def _mark_after_given_up(self) -> None:
        # Under self._lock: the next batch sent after seqs this client gave up on says so, or
        # the server refuses the gap (the seqs it skips are spent).
        if self._gave_up and self._queue:
            self._queue[0].batch.after_given_up = True
            self._gave_up = False

    def _record_dropped(self, lost: Undelivered) -> None:
        self.dropped.add(lost)
        self.last_dropped = lost

    def _owed(self, reason: str) -> Undelivered:
        # Under self._lock: logged and not acknowledged (on the stream, queued, buffered).
        s = self._streamer
        owed = _undelivered((s.unacked() if s is not None else []) + list(self._queue), reason)
        n = len(self._buffer)
        owed.add(Undelivered(n, sum(1 for e in self._buffer.eval if not e), 0, n, reason))
        owed.reason = reason
        return owed

    def _discard(self, reason: str) -> Undelivered:
        # Under self._lock, with no stream: gives up on the queued and buffered transitions.
        lost = self._owed(reason)
        self._gave_up = self._gave_up or lost.batches > 0
        self._queue.clear()
        self._buffer.clear()
        if lost:
            self.dropped.add(lost)
        return lost

    def _dropped_since(self, before: Undelivered, reason: str) -> Undelivered:
        d = self.dropped
        return Undelivered(d.transitions - before.transitions, d.train - before.train, d.batches - before.batches,
                           d.buffered - before.buffered, reason if d.transitions > before.transitions else "")

    @property
    def buffered(self) -> int:
        """Transitions buffered and not yet cut into a batch."""
        return len(self._buffer)

    @property
    def unacked_transitions(self) -> int:
        """Transitions sent on the current stream and not yet acknowledged."""
        s = self._streamer
        return 0 if s is None else s.unacked_transitions

    @property
    def acked_transitions(self) -> int:
        """Transitions the server acknowledged, over every stream of this client."""
        s = self._streamer
        return self._acked_base + (0 if s is None else s.acked_transitions)

    @property
    def acked_train(self) -> int:
        """Training (non-evaluation) transitions the server acknowledged."""
        s = self._streamer
        return self._acked_train_base + (0 if s is None else s.acked_train)

    @property
    def duplicates(self) -> int:
        """Resent batches the server acknowledged as applied already (not applied again)."""
        s = self._streamer
        return self._duplicates_base + (0 if s is None else s.duplicates)

    def pending(self, reason: str = "") -> Undelivered:
        """What is logged and not acknowledged now: sent and unacked, waiting for a resend after
        a failed stream, or still buffered. The next stream delivers it (exactly once)."""
        with self._lock:
            return self._owed(reason)

    @property
    def waiting_for_acks(self) -> bool:
        """A caller is blocked on the server's acks right now (back-pressure)."""
        s = self._streamer
        return s is not None and s.waiting

    @property
    def done(self) -> bool:
        """The server acknowledged a batch with done=true (the run reached its step budget)."""
        return self._done_seen or (self._streamer is not None and self._streamer.done)

    @property
    def last_ack(self) -> pb.TransitionAck | None:
        """The latest ack on any of this client's streams."""
        s = self._streamer
        if s is not None and s.last_ack is not None:
            return s.last_ack
        return self._last_ack_base

    def flush(self, timeout: float | None = 60.0, stall_timeout: float | None = None) -> bool:
        """Sends what is buffered or waiting for a resend and waits until every batch sent is
        acknowledged. Returns False when `timeout` passes (None: no limit) or, with
        `stall_timeout`, when no ack arrives for that many seconds while some are owed; raises
        the stream's error (after which `reset_stream()` lets the next call resend)."""
        with self._lock:
            self._check_stream()
            self._send_buffer()
            streamer = self._streamer
        if streamer is None:
            return True
        return streamer.wait_acked(timeout, stall_timeout)

    def reset_stream(self, reason: str = "", drop: bool = False) -> int:
        """Ends the current stream (after its error, or to start afresh), so the next
        `log_transitions` / `flush` opens a new one, which first resends the batches left
        unacknowledged, with their seqs (the server skips those it had applied). A batch the
        server refused (an error status it chose) is dropped, not resent. With `drop`, every
        pending transition is given up on as well (`discard_pending`). Returns the number of
        transitions dropped by this call (`last_dropped` says more; `dropped` is the total)."""
        with self._lock:
            s = self._streamer
            if not reason:
                failed = s is not None and s.error is not None
                reason = str(s.error) if failed else ("discarded" if drop else "stream reset")
            before = dataclasses.replace(self.dropped)
            if s is not None:
                s.cancel()
            self._retire_streamer()
            if drop:
                self._discard(reason)
            self.last_dropped = self._dropped_since(before, reason)
            return self.last_dropped.transitions

    def discard_pending(self, reason: str = "") -> Undelivered:
        """Gives up on everything logged and not acknowledged (ending the current stream): it is
        added to `dropped` and never resent. Returns it (also as `last_dropped`)."""
        self.reset_stream(reason, drop=True)
        return self.last_dropped

    def reconnect(self, server: str | None = None) -> None:
        """Replaces the channel (to `server`, default the same address), e.g. after the server
        restarted, keeping the run, the batch numbering and every pending batch for resend."""
        with self._lock:
            if self._closed:
                raise UspcError("client is closed")
            if self._streamer is not None:
                self._streamer.cancel()
            self._retire_streamer()
            self._channel.close()
            self.server = server or self.server
            self._channel = open_channel(self.server, self._tls_ca)
            self.stub = pb_grpc.UspcStub(self._channel)

    def _close_flush(self, timeout: float | None, stall_timeout: float | None) -> str:
        # Flushes for close(); a stream that broke gets one more stream (resending what it left
        # unacknowledged). Returns why something could not be delivered ("" when all was).
        deadline = None if timeout is None else time.monotonic() + timeout
        for attempt in range(2):
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                if self.flush(remaining, stall_timeout):
                    return ""
                return f"not acknowledged within the close time-out ({timeout} s)"
            except StreamError as err:
                if attempt or isinstance(err, WorkerIdReused) or err.code not in _RESENDABLE:
                    return str(err)
                self.reset_stream()
        return ""

    def close(self, timeout: float | None = 30.0, stall_timeout: float | None = None) -> None:
        """Flushes (resending, once, after a broken stream), ends the stream and closes the
        channel. Idempotent. What could not be delivered (stream error, time-out) is given up on:
        added to `dropped` (and `last_dropped`)."""
        if self._closed:
            return
        before = dataclasses.replace(self.dropped)
        reason = ""
        try:
            reason = self._close_flush(timeout, stall_timeout)
        finally:
            self._closed = True
            with self._lock:
                s = self._streamer
                if s is not None:
                    if s.error is None:
                        s.end(timeout)
                    else:
                        s.cancel()
                    if not reason and s.error is not None:
                        reason = str(s.error)
                self._retire_streamer()
                reason = reason or "closed"
                self._discard(reason)
                self.last_dropped = self._dropped_since(before, reason)
            self._channel.close()

    def __enter__(self) -> "UspcClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
