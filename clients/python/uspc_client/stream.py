"""The transition stream behind `UspcClient.log_transitions`: the columnar buffer (`_Buffer`),
the numbered batches kept until acknowledged (`_Outgoing`), and `_Streamer`, one
`StreamTransitions` call fed by a background thread with its back-pressure and ack matching.
See `uspc_client.client` for the delivery guarantees."""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections import deque
from typing import Any, Iterator, Sequence

import grpc
import numpy as np

from ._proto.uspc.v1 import uspc_pb2 as pb
from ._proto.uspc.v1 import uspc_pb2_grpc as pb_grpc
from .errors import StreamError, WorkerIdReused
from .results import Undelivered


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
