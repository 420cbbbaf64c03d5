"""A tiny rendering environment for the recorder's tests (no MuJoCo, so they run on both
stacks): `video_envs:Painted-v0`, a 3-d observation, a 2-d action, cost 0.5 a step
(info["cost"]), and frames whose grey level is the step count (x 10, mod 250)."""

from __future__ import annotations

import gymnasium
import numpy as np


class Painted(gymnasium.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode=None, width=32, height=24, max_steps=1000):
        self.render_mode = render_mode
        self.width, self.height, self.max_steps = width, height, max_steps
        self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.full(3, 0.1, np.float32), 1.0, False, self.t >= self.max_steps, {"cost": 0.5}

    def render(self):
        return np.full((self.height, self.width, 3), (10 * self.t) % 250, np.uint8)


gymnasium.register("Painted-v0", entry_point=Painted)
