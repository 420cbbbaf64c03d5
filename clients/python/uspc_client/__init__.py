"""Python client and environment worker of the uspc safe-RL training service.

`UspcClient` holds the calls a user embeds in their own loop (create or attach to a run, act,
score, log transitions); `uspc-worker` (uspc_client.worker) attaches Gymnasium and
Safety-Gymnasium environments with one command.
"""

from .client import ScoreResult, StreamError, Undelivered, UspcClient, UspcError, env_spec_from_spaces
from ._proto.uspc.v1 import uspc_pb2 as pb
from ._proto.uspc.v1 import uspc_pb2_grpc as pb_grpc

__version__ = "0.1.0"

__all__ = [
    "UspcClient",
    "UspcError",
    "StreamError",
    "Undelivered",
    "ScoreResult",
    "env_spec_from_spaces",
    "pb",
    "pb_grpc",
    "__version__",
]
