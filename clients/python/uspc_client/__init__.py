"""Python client and environment worker of the uspc safe-RL training service.

`UspcClient` holds the calls a user embeds in their own loop (create or attach to a run, act,
score, filter actions, log transitions); `Shield` wraps a Gymnasium environment so that its
actions pass the run's certified-action filter; `uspc-worker` (uspc_client.worker) attaches Gymnasium and
Safety-Gymnasium environments with one command.
"""

from .client import (
    FilterResult,
    ScoreResult,
    StreamError,
    Undelivered,
    UspcClient,
    UspcError,
    WorkerIdReused,
    env_spec_from_spaces,
)
from ._proto.uspc.v1 import uspc_pb2 as pb
from ._proto.uspc.v1 import uspc_pb2_grpc as pb_grpc

__version__ = "0.1.0"


def __getattr__(name: str):
    # Shield needs gymnasium; importing it lazily keeps the client usable without it.
    if name == "Shield":
        from .shield import Shield

        return Shield
    raise AttributeError(name)

__all__ = [
    "UspcClient",
    "UspcError",
    "StreamError",
    "Undelivered",
    "WorkerIdReused",
    "ScoreResult",
    "FilterResult",
    "Shield",
    "env_spec_from_spaces",
    "pb",
    "pb_grpc",
    "__version__",
]
