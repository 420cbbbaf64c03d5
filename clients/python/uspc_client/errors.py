"""The client's exceptions: `UspcError` (misuse, or a server reply that does not fit the run),
`StreamError` (the transition stream ended with an error status) and `WorkerIdReused` (another
worker used this worker id's sequence). `uspc_client.client` re-exports them."""

from __future__ import annotations

import grpc


class UspcError(RuntimeError):
    """A client-side error: misuse, or a server reply that does not fit the run."""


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
