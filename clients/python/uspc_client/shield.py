"""`Shield`: a Gymnasium action wrapper that filters every action through a uspc run's
certified-action filter (`FilterAction`) before the wrapped environment sees it.

    env = Shield(gymnasium.make("SafetyPointCircle1-v0"), client)   # client attached to a run
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(policy(obs))
    info["shield"]   # {"certified", "modified", "distance", "proposed"}

An action the run's learned safe set certifies passes unchanged; otherwise the server returns
the nearest certified action it finds (or, failing that, the least unsafe candidate, with
`certified` False). "Certified" is a statement about the learned networks at one model
version, not a guarantee about the real system. The wrapper counts its interventions per
episode (`episode_steps`, `episode_modified`, `episode_distance`).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from .client import FilterResult, UspcClient


class Shield(gymnasium.ActionWrapper):
    """Filters actions through `client.filter` (the client must be attached to a run)."""

    def __init__(
        self,
        env: gymnasium.Env,
        client: UspcClient,
        margin: float = 0.0,
        candidates: int = 0,
        gradient_steps: int | None = None,
        prefer: str = "closest",
    ):
        super().__init__(env)
        self.client = client
        self.options = {"margin": margin, "candidates": candidates, "gradient_steps": gradient_steps, "prefer": prefer}
        self._obs: Any = None
        self.last: FilterResult | None = None
        self._reset_counts()

    def _reset_counts(self) -> None:
        self.episode_steps = 0
        self.episode_modified = 0
        self.episode_distance = 0.0

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        self._reset_counts()
        return obs, info

    def action(self, action: Any) -> np.ndarray:
        if self._obs is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        proposed = np.asarray(action, dtype=np.float32)
        result = self.client.filter(np.asarray(self._obs, dtype=np.float32), proposed, **self.options)
        self.last = result
        self.episode_steps += 1
        self.episode_modified += int(bool(result.modified))
        self.episode_distance += float(result.distance)
        return result.actions.reshape(proposed.shape)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        proposed = np.asarray(action, dtype=np.float32)
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._obs = obs
        last = self.last
        assert last is not None
        info = dict(info)
        info["shield"] = {
            "certified": bool(last.certified),
            "modified": bool(last.modified),
            "distance": float(last.distance),
            "proposed": proposed,
        }
        return obs, reward, terminated, truncated, info
