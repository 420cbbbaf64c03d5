"""A cost wrapper for plain Gymnasium environments, and a ready-made constrained Pendulum.

    uspc-worker --env uspc_client.cost_envs:PendulumCost-v1 ...

`CostInfo(env, cost_fn)` puts `cost_fn(obs, action, reward, info)` into `info["cost"]` at each
step, the form the worker reads from 5-tuple environments (`--cost-key`).
`PendulumCost-v1` is Gymnasium's Pendulum-v1 (200 steps) with cost 1 on every step whose
angular velocity exceeds 2 rad/s: a speed limit the swing-up has to trade against.
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium
import numpy as np

__all__ = ["CostInfo", "pendulum_speed_cost", "make_pendulum_cost"]


class CostInfo(gymnasium.Wrapper):
    def __init__(self, env: Any, cost_fn: Callable[[Any, Any, float, dict], float], key: str = "cost"):
        super().__init__(env)
        self._cost_fn = cost_fn
        self._key = key

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info[self._key] = float(self._cost_fn(obs, action, float(reward), info))
        return obs, reward, terminated, truncated, info


def pendulum_speed_cost(obs: Any, _action: Any, _reward: float, _info: dict, limit: float = 2.0) -> float:
    return float(abs(float(np.asarray(obs)[2])) > limit)


def make_pendulum_cost(**kwargs: Any) -> Any:
    from gymnasium.envs.classic_control.pendulum import PendulumEnv

    return CostInfo(PendulumEnv(**kwargs), pendulum_speed_cost)


if "PendulumCost-v1" not in gymnasium.registry:
    gymnasium.register(
        id="PendulumCost-v1",
        entry_point="uspc_client.cost_envs:make_pendulum_cost",
        max_episode_steps=200,
    )
