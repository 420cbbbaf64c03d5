"""A cost wrapper for plain Gymnasium environments, and a ready-made constrained Pendulum.

    uspc-worker --env uspc_client.cost_envs:PendulumCost-v1 ...

`CostInfo(env, cost_fn)` puts `cost_fn(obs, action, reward, info)` into `info["cost"]` at each
step, the form the worker reads from 5-tuple environments (`--cost-key`).
`PendulumCost-v1` is Gymnasium's Pendulum-v1 (200 steps) with cost 1 on every step whose
angular velocity exceeds 2 rad/s: a speed limit the swing-up has to trade against.
`Toy1dCost-v0` is the server's built-in `toy-1d` task in Gymnasium form (same dynamics, its
own random stream): a one-step episode with context s ~ U(-1, 1), reward a, cost 1 if
a > 0.5 s; its cost limit is 0.1 (pass `--cost-limit 0.1`). It lets one experiment run through
the Python worker and the built-in one alike.
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium
import numpy as np

__all__ = ["CostInfo", "pendulum_speed_cost", "make_pendulum_cost", "Toy1d"]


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


class Toy1d(gymnasium.Env):
    """`toy-1d` (crates/uspc-core/src/env/toy1d.rs): one step, reward a, cost 1 if a > 0.5 s."""

    def __init__(self) -> None:
        self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._s = 0.0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._s = float(self.np_random.uniform(-1.0, 1.0))
        return np.array([self._s], dtype=np.float32), {}

    def step(self, action: Any):
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        cost = float(a > 0.5 * self._s)
        return np.array([self._s], dtype=np.float32), a, True, False, {"cost": cost}


if "Toy1dCost-v0" not in gymnasium.registry:
    gymnasium.register(id="Toy1dCost-v0", entry_point="uspc_client.cost_envs:Toy1d", max_episode_steps=1)

if "PendulumCost-v1" not in gymnasium.registry:
    gymnasium.register(
        id="PendulumCost-v1",
        entry_point="uspc_client.cost_envs:make_pendulum_cost",
        max_episode_steps=200,
    )
