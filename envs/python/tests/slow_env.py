"""An env whose step takes ``delay`` seconds, served as ``slow_env:SlowEnv``: a stand-in for a
rollout or a robot's trial, to see that a server answers other calls while one blocks."""

from __future__ import annotations

import os
import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class SlowEnv(gym.Env):
    """Observation: the step count as float32 [1]; action: Box [-1, 1] float32 [1]; reward 0."""

    metadata = {"render_modes": []}

    def __init__(self, delay: float = 1.0) -> None:
        self.delay = delay
        # Which process hosts the instance (a parallel server's workers each host one).
        self.pid = os.getpid()
        self.observation_space = spaces.Box(0.0, np.inf, (1,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._steps = 0
        return np.zeros(1, np.float32), {}

    def step(self, action: Any):
        time.sleep(self.delay)
        self._steps += 1
        return np.array([self._steps], np.float32), 0.0, False, False, {}
