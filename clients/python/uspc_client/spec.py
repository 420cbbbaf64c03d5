"""The run's `EnvSpec` from Gymnasium spaces: `env_spec_from_spaces` (re-exported by
`uspc_client.client` and `uspc_client`)."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ._proto.uspc.v1 import uspc_pb2 as pb
from .errors import UspcError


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
