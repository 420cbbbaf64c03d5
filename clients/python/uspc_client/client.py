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
import queue
import threading
import time
from collections import deque
from typing import Any, Iterator, Sequence

import grpc
import numpy as np

from ._proto.uspc.v1 import uspc_pb2 as pb
from ._proto.uspc.v1 import uspc_pb2_grpc as pb_grpc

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

# Big enough for a few thousand transitions of a 100-dim observation in one message.
_MAX_MESSAGE = 64 * 1024 * 1024
_CHANNEL_OPTIONS = [
    ("grpc.max_send_message_length", _MAX_MESSAGE),
    ("grpc.max_receive_message_length", _MAX_MESSAGE),
    ("grpc.keepalive_time_ms", 30_000),
    ("grpc.keepalive_timeout_ms", 10_000),
]


class UspcError(RuntimeError):
    """A client-side error: misuse, or a server reply that does not fit the run."""


def _ca_pem(tls_ca: str | os.PathLike | bytes) -> bytes:
    """The CA certificate's PEM bytes, from the bytes themselves or a file."""
    if isinstance(tls_ca, bytes):
        pem = tls_ca
        where = "tls_ca bytes"
    else:
        where = os.fspath(tls_ca)
        try:
            with open(where, "rb") as f:
                pem = f.read()
        except OSError as err:
            raise UspcError(f"reading the TLS CA {where}: {err.strerror or err}") from err
    # gRPC would only fail later, at every handshake, with a vaguer message.
    if b"-----BEGIN CERTIFICATE-----" not in pem:
        raise UspcError(f"{where}: no PEM certificate (`BEGIN CERTIFICATE`)")
    return pem


def open_channel(server: str, tls_ca: str | os.PathLike | bytes | None = None) -> grpc.Channel:
    """A channel to `server`: `https://host:port` is TLS (trusting `tls_ca`, else gRPC's default
    roots), `http://host:port` plaintext, and a bare `host:port` TLS exactly when `tls_ca` is
    given (as `uspc worker --tls-ca` takes it). A CA with `http://` is refused, not ignored: the
    token would travel in clear text."""
    scheme, sep, target = server.partition("://")
    if not sep:
        scheme, target = ("https" if tls_ca is not None else "http"), server
    target = target.rstrip("/")
    if scheme == "http" and tls_ca is None:
        return grpc.insecure_channel(target, options=_CHANNEL_OPTIONS)
    if scheme not in ("http", "https"):
        raise UspcError(f"{server}: the scheme must be http:// or https://")
    if scheme == "http":
        raise UspcError(f"{server}: a TLS CA is given, so the address must be https:// or host:port")
    roots = None if tls_ca is None else _ca_pem(tls_ca)
    creds = grpc.ssl_channel_credentials(root_certificates=roots)
    return grpc.secure_channel(target, creds, options=_CHANNEL_OPTIONS)


class StreamError(UspcError):
    """The transition stream ended with an error status; nothing of the failed batch was applied.

    `code` is the `grpc.StatusCode` (UNAVAILABLE when the server went away, FAILED_PRECONDITION
    when the run is paused, INVALID_ARGUMENT for a refused batch, ...)."""

    def __init__(self, code: grpc.StatusCode | None, details: str, unacked: int = 0, unacked_transitions: int = 0):
        name = code.name if code is not None else "UNKNOWN"
        super().__init__(
            f"transition stream failed: {name}: {details} "
            f"({unacked} batch(es), {unacked_transitions} transition(s) unacknowledged)"
        )
        self.code = code
        self.details = details
        self.unacked = unacked
        self.unacked_transitions = unacked_transitions


def _flat32(x: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=np.float32).reshape(-1))


def _space_name(space: Any) -> str:
    return type(space).__name__


def env_spec_from_spaces(
    obs_space: Any,
    act_space: Any,
    num_costs: int = 1,
    cost_limits: Sequence[float] | float = 25.0,
    episode_len: int = 1000,
    name: str = "",
) -> pb.EnvSpec:
    """Builds the run's `EnvSpec` from Gymnasium spaces.

    Only `Box` spaces are supported (observations of any shape are flattened; actions must be a
    finite box with low < high). A scalar `cost_limits` applies to every constraint."""
    for what, space in (("observation", obs_space), ("action", act_space)):
        if _space_name(space) != "Box" or not hasattr(space, "low") or not hasattr(space, "shape"):
            raise UspcError(
                f"uspc supports Box {what} spaces only, got {space!r}; flatten or wrap the "
                f"environment (e.g. gymnasium.wrappers.FlattenObservation) first"
            )
    obs_dim = int(np.prod(obs_space.shape, dtype=np.int64))
    if obs_dim <= 0:
        raise UspcError(f"observation space {obs_space!r} is empty")
    low = np.asarray(act_space.low, dtype=np.float64).reshape(-1)
    high = np.asarray(act_space.high, dtype=np.float64).reshape(-1)
    if low.size == 0:
        raise UspcError(f"action space {act_space!r} is empty")
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise UspcError(f"action space {act_space!r} must be bounded (finite low and high)")
    if not np.all(low < high):
        raise UspcError(f"action space {act_space!r} needs low < high in every dimension")
    if num_costs < 1:
        raise UspcError("num_costs must be at least 1")
    if np.isscalar(cost_limits):
        limits = [float(cost_limits)] * num_costs  # type: ignore[arg-type]
    else:
        limits = [float(c) for c in cost_limits]  # type: ignore[union-attr]
    if len(limits) != num_costs:
        raise UspcError(f"{len(limits)} cost limits given for {num_costs} constraint(s)")
    if episode_len is None or int(episode_len) < 1:
        raise UspcError("episode_len must be a positive integer (the environment's time limit)")
    return pb.EnvSpec(
        name=name,
        obs_dim=obs_dim,
        act_low=low.astype(np.float32).tolist(),
        act_high=high.astype(np.float32).tolist(),
        num_costs=int(num_costs),
        cost_limits=limits,
        episode_len=int(episode_len),
    )


@dataclasses.dataclass
class ScoreResult:
    """`ScoreAction`'s answer, every array shaped (N, K).

    `constraints[j]` is a dict with `surrogate` (str: CRITIC, UCB or SSN), `ssn` (None unless
    SSN), `ucb`, `mean`, `std`, `safe` and `threshold` (float)."""

    constraints: list[dict[str, Any]]
    safe: np.ndarray
    model_version: int

    def __getitem__(self, j: int) -> dict[str, Any]:
        return self.constraints[j]

    def __len__(self) -> int:
        return len(self.constraints)


@dataclasses.dataclass
class FilterResult:
    """`FilterAction`'s answer for N observations.

    `actions` is (N, act_dim); `certified`, `modified` and `distance` have N entries;
    `constraints[j]` is shaped as in `ScoreResult` (one column: K = 1) at the returned actions.
    "Certified" means every constraint's learned surrogate is within its threshold minus the
    margin: a statement about the networks, not a guarantee about the real system."""

    actions: np.ndarray
    certified: np.ndarray
    modified: np.ndarray
    distance: np.ndarray
    constraints: list[dict[str, Any]]
    model_version: int


_PREFER = {"closest": 1, "safest": 2}


def _constraint_dicts(resp_constraints: Any, shaped: Any) -> list[dict[str, Any]]:
    return [
        {
            "surrogate": pb.Surrogate.Name(c.surrogate).removeprefix("SURROGATE_"),
            "ssn": shaped(c.ssn, np.float32) if len(c.ssn) else None,
            "ucb": shaped(c.ucb, np.float32),
            "mean": shaped(c.mean, np.float32),
            "std": shaped(c.std, np.float32),
            "threshold": float(c.threshold),
            "safe": shaped(c.safe, bool),
        }
        for c in resp_constraints
    ]


class _Buffer:
    """Columnar transition buffer of one worker."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.episode_id: list[int] = []
        self.obs: list[np.ndarray] = []
        self.action: list[np.ndarray] = []
        self.reward: list[np.ndarray] = []
        self.costs: list[np.ndarray] = []
        self.next_obs: list[np.ndarray] = []
        self.terminated: list[bool] = []
        self.truncated: list[bool] = []
        self.eval: list[bool] = []
        # Per transition: whether a shield (FilterAction) chose the action, whether it changed
        # the policy's action, and how far it moved it.
        self.shielded: list[bool] = []
        self.shield_modified: list[bool] = []
        self.shield_distance: list[float] = []
        # Per transition: the model version that chose its action, if known.
        self.version: list[int | None] = []
        self.started: float | None = None

    def __len__(self) -> int:
        return len(self.episode_id)

    def to_batches(self, run: str, worker_id: str, batch_size: int) -> list[pb.TransitionBatch]:
        """The buffer as batches of at most `batch_size` transitions."""
        n = len(self)
        cols = {
            "obs": np.concatenate(self.obs),
            "action": np.concatenate(self.action),
            "reward": np.concatenate(self.reward),
            "costs": np.concatenate(self.costs),
            "next_obs": np.concatenate(self.next_obs),
        }
        per = {k: v.size // n for k, v in cols.items()}
        out = []
        for lo in range(0, n, batch_size):
            hi = min(n, lo + batch_size)
            ev = self.eval[lo:hi]
            sh = self.shielded[lo:hi]
            shield = (
                {
                    "shielded": sh,
                    "shield_modified": self.shield_modified[lo:hi],
                    "shield_distance": self.shield_distance[lo:hi],
                }
                if any(sh)
                else {}
            )
            versions = [v for v, e in zip(self.version[lo:hi], ev) if v is not None and not e]
            out.append(
                pb.TransitionBatch(
                    run=run,
                    worker_id=worker_id,
                    episode_id=self.episode_id[lo:hi],
                    terminated=self.terminated[lo:hi],
                    truncated=self.truncated[lo:hi],
                    eval=ev if any(ev) else [],
                    # The oldest policy of the batch's training actions: the server's lag metric.
                    model_version=min(versions) if versions else None,
                    **shield,
                    **{k: v[lo * per[k] : hi * per[k]].tolist() for k, v in cols.items()},
                )
            )
        return out


_END = object()


def _train_rows(batch: pb.TransitionBatch) -> int:
    """Training (non-evaluation) transitions in a batch: what the run's env_steps counts."""
    n = len(batch.episode_id)
    return n - sum(1 for e in batch.eval if e) if len(batch.eval) else n


# Stream failures the server did not choose (the connection or the server went away): the
# unacknowledged batches are resent on the next stream. Any other status is the server refusing
# the batch it was reading (the first unacknowledged one): that batch is dropped, not resent.
_RESENDABLE = {
    None,
    grpc.StatusCode.UNAVAILABLE,
    grpc.StatusCode.CANCELLED,
    grpc.StatusCode.DEADLINE_EXCEEDED,
    grpc.StatusCode.UNKNOWN,
    grpc.StatusCode.INTERNAL,
}


class WorkerIdReused(StreamError):
    """The server acknowledged a batch sent for the first time as a duplicate: another worker
    (an earlier process) used this worker id's sequence. Nothing more from this client can be
    delivered; make a new client with a fresh `worker_id`."""

    def __init__(self, worker_id: str, seq: int, unacked: int = 0, unacked_transitions: int = 0):
        super().__init__(
            grpc.StatusCode.ALREADY_EXISTS,
            f"the server had applied seq {seq} of worker {worker_id!r} before this client sent it: the worker id "
            f"was used by another worker (or an earlier process); pick a fresh worker id",
            unacked,
            unacked_transitions,
        )
        self.worker_id = worker_id
        self.seq = seq


@dataclasses.dataclass
class _Outgoing:
    """One numbered batch, kept by the client from the moment it is cut until it is acked (or
    given up on), so that it can be resent on a new stream."""

    batch: pb.TransitionBatch
    transitions: int
    train: int
    sends: int = 0  # streams it was queued on

    @classmethod
    def of(cls, batch: pb.TransitionBatch) -> "_Outgoing":
        return cls(batch, len(batch.episode_id), _train_rows(batch))


@dataclasses.dataclass
class Undelivered:
    """Transitions logged and not acknowledged: cut into `batches` (numbered, sent at least once
    or waiting for their first send) or `buffered` (not cut into a batch yet). `train` of them
    are training transitions (the run's `env_steps` counts those). As `UspcClient.pending()`:
    still owed, and delivered (exactly once) by the next stream; as `UspcClient.dropped` /
    `last_dropped`: given up on, with the `reason`.

    Only batches the server refused (an error status it chose, e.g. INVALID_ARGUMENT: nothing of
    the batch was applied), `discard_pending()` / `reset_stream(drop=True)` and what `close()`
    could not deliver are given up on; a stream that broke leaves its batches pending."""

    transitions: int = 0
    train: int = 0
    batches: int = 0
    buffered: int = 0
    reason: str = ""

    def __bool__(self) -> bool:
        return self.transitions > 0

    def __str__(self) -> str:
        text = (
            f"{self.transitions} transition(s) ({self.train} training): "
            f"{self.transitions - self.buffered} sent in {self.batches} unacknowledged batch(es), "
            f"{self.buffered} never sent"
        )
        return f"{text} ({self.reason})" if self.reason else text

    def add(self, other: "Undelivered") -> None:
        self.transitions += other.transitions
        self.train += other.train
        self.batches += other.batches
        self.buffered += other.buffered
        if other.transitions:
            self.reason = other.reason


def _undelivered(items: Sequence[_Outgoing], reason: str) -> Undelivered:
    # A batch cut and never queued on a stream counts as never sent.
    unsent = sum(o.transitions for o in items if o.sends == 0)
    sent_batches = sum(1 for o in items if o.sends)
    return Undelivered(sum(o.transitions for o in items), sum(o.train for o in items), sent_batches, unsent, reason)


class _Streamer:
    """One `StreamTransitions` call fed by a background thread.

    Back-pressure is counted in transitions the server has not acknowledged, whatever gRPC and
    HTTP/2 buffer in between: `send` blocks while the transitions sent but not yet acked plus
    the new batch would exceed `max_unacked` (a batch larger than that goes alone, once
    everything before it is acked), or while `max_in_flight` (if set) batches are unacked. The
    outbox itself is unbounded: what can be in it is bounded by the unacked count.

    Acks come in the order the batches were sent and are matched to them by `seq`; what is
    unacknowledged when the stream ends is handed back to the client (`unacked()`) for resend."""

    def __init__(
        self,
        stub: pb_grpc.UspcStub,
        metadata: Sequence[tuple[str, str]],
        max_unacked: int,
        max_in_flight: int | None,
        worker_id: str = "",
    ):
        self._outbox: queue.Queue[Any] = queue.Queue()
        self._cond = threading.Condition()
        self.max_unacked = max_unacked
        self.max_in_flight = max_in_flight
        self.worker_id = worker_id
        # The batches sent and not yet acked, in order.
        self._pending: deque[_Outgoing] = deque()
        self.sent = 0  # batches
        self.acked = 0  # batches
        self.duplicates = 0  # acked as resends the server had applied already
        self.unacked_transitions = 0
        self.unacked_train = 0
        self.acked_transitions = 0
        self.acked_train = 0
        self.accepted = 0
        self.last_ack: pb.TransitionAck | None = None
        self.last_progress = time.monotonic()  # when the stream opened or last acked a batch
        self.waiting = False  # a producer is blocked in send() / wait_for() on the server's acks
        self.done = False
        self.error: StreamError | None = None
        self.finished = False
        self._call = stub.StreamTransitions(self._requests(), metadata=metadata)
        self._thread = threading.Thread(target=self._read_acks, name="uspc-stream", daemon=True)
        self._thread.start()

    def _requests(self) -> Iterator[pb.TransitionBatch]:
        while True:
            item = self._outbox.get()
            if item is _END:
                return
            yield item

    def _fail(self, code: grpc.StatusCode | None, details: str) -> None:
        # Under self._cond.
        self.error = StreamError(code, details, self.sent - self.acked, self.unacked_transitions)

    def _ack_error(self, ack: pb.TransitionAck) -> StreamError | None:
        # Under self._cond: why `ack` does not acknowledge the oldest unacked batch, if it does not.
        if not self._pending:
            return StreamError(grpc.StatusCode.INTERNAL, f"server acknowledged seq {ack.seq}, which was not sent",
                               self.sent - self.acked, self.unacked_transitions)
        head = self._pending[0]
        if ack.seq != head.batch.seq:
            return StreamError(grpc.StatusCode.INTERNAL,
                               f"server acknowledged seq {ack.seq}, expected seq {head.batch.seq}",
                               self.sent - self.acked, self.unacked_transitions)
        if ack.duplicate and head.sends == 1:
            return WorkerIdReused(self.worker_id, head.batch.seq, self.sent - self.acked, self.unacked_transitions)
        return None

    def _on_ack(self, ack: pb.TransitionAck) -> bool:
        # Under self._cond. Returns False (and fails the stream) for an ack that does not fit.
        err = self._ack_error(ack)
        if err is not None:
            self.error = err
            return False
        head = self._pending.popleft()
        self.acked += 1
        self.duplicates += int(ack.duplicate)
        self.unacked_transitions -= head.transitions
        self.unacked_train -= head.train
        self.acked_transitions += head.transitions
        self.acked_train += head.train
        self.accepted += ack.accepted
        self.last_ack = ack
        self.last_progress = time.monotonic()
        self.done = self.done or ack.done
        return True

    def _read_acks(self) -> None:
        try:
            for ack in self._call:
                with self._cond:
                    ok = self._on_ack(ack)
                    self._cond.notify_all()
                if not ok:
                    self._call.cancel()
                    break
        except grpc.RpcError as err:
            code = err.code() if hasattr(err, "code") else None
            details = err.details() if hasattr(err, "details") else str(err)
            with self._cond:
                if self.error is None and (code != grpc.StatusCode.CANCELLED or not self.finished):
                    self._fail(code, details or "")
        except Exception as err:  # noqa: BLE001 - surfaced to the caller
            with self._cond:
                self._fail(None, repr(err))
        finally:
            with self._cond:
                if self.error is None and self.acked < self.sent and not self.finished:
                    self._fail(grpc.StatusCode.UNAVAILABLE, "stream ended before every batch was acknowledged")
                self.finished = True
                self._cond.notify_all()
            # Unblock gRPC's thread reading requests.
            self._drain()
            self._outbox.put_nowait(_END)

    def _drain(self) -> None:
        try:
            while True:
                self._outbox.get_nowait()
        except queue.Empty:
            pass

    def check(self) -> None:
        with self._cond:
            if self.error is not None:
                raise self.error

    def unacked(self) -> list[_Outgoing]:
        """The batches sent and not acknowledged, oldest first (for a stream that ended)."""
        with self._cond:
            return list(self._pending)

    def _room(self, n: int) -> bool:
        # Under self._cond.
        if not self._pending:
            return True
        if self.max_in_flight is not None and len(self._pending) >= self.max_in_flight:
            return False
        return self.unacked_transitions + n <= self.max_unacked

    def _raise_if_unusable(self) -> None:
        # Under self._cond.
        if self.error is not None:
            raise self.error
        if self.finished:
            raise StreamError(
                grpc.StatusCode.UNAVAILABLE, "stream is closed", self.sent - self.acked, self.unacked_transitions
            )

    def send(self, item: _Outgoing) -> None:
        """Queues the batch once the unacked transitions leave room for it (blocks until then)."""
        with self._cond:
            while True:
                self._raise_if_unusable()
                if self._room(item.transitions):
                    break
                self.waiting = True
                try:
                    self._cond.wait(timeout=1.0)
                finally:
                    self.waiting = False
            item.sends += 1
            self._pending.append(item)
            self.sent += 1
            self.unacked_transitions += item.transitions
            self.unacked_train += item.train
            self._outbox.put_nowait(item.batch)

    def wait_for(self, pred: Any, deadline: float | None) -> bool:
        """Waits until `pred()` (evaluated under the lock) holds; False at `deadline`. Raises
        the stream's error."""
        with self._cond:
            while not pred():
                self._raise_if_unusable()
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self.waiting = True
                try:
                    self._cond.wait(timeout=1.0 if remaining is None else min(remaining, 1.0))
                finally:
                    self.waiting = False
            return True

    def wait_acked(self, timeout: float | None, stall_timeout: float | None = None) -> bool:
        """Waits until every batch sent is acked. False when `timeout` passes, or when no ack
        arrives for `stall_timeout` seconds (None: no limit); raises the stream's error."""
        start = time.monotonic()
        deadline = None if timeout is None else start + timeout
        with self._cond:
            while self.acked < self.sent and self.error is None and not self.finished:
                now = time.monotonic()
                limits = []
                if deadline is not None:
                    limits.append(deadline - now)
                if stall_timeout is not None:
                    limits.append(max(self.last_progress, start) + stall_timeout - now)
                remaining = min(limits) if limits else 1.0
                if limits and remaining <= 0:
                    return False
                self.waiting = True
                try:
                    self._cond.wait(timeout=min(remaining, 1.0))
                finally:
                    self.waiting = False
            if self.error is not None:
                raise self.error
            return self.acked >= self.sent

    def end(self, timeout: float | None) -> None:
        self._outbox.put_nowait(_END)
        self._thread.join(timeout=timeout)
        if self._thread.is_alive():
            self.cancel()

    def cancel(self) -> None:
        with self._cond:
            self.finished = True
            self._cond.notify_all()
        self._call.cancel()
        self._drain()
        self._thread.join(timeout=5.0)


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
