"""An env whose own code fails on action 2, served as ``faulty_env:FaultyEnv``: the server must
report an env failure (not a bad request), log the traceback, and keep serving. ``CrashingEnv``
ends its process instead."""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class FaultyEnv(gym.Env):
    """Observation float32 [1]; action Discrete(3). Action 2 hits a bug: ``KeyError('gain')``."""

    metadata = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.action_space = spaces.Discrete(3)
        self._table = {"bias": 0.0}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action: Any):
        if int(action) == 2:
            self._table["gain"]  # noqa: B018 - the bug under test
        return np.zeros(1, np.float32), 0.0, False, False, {}


class CrashingEnv(FaultyEnv):
    """As :class:`FaultyEnv`, but action 2 ends the process at once (a segfaulting simulator),
    served only by worker processes."""

    def step(self, action: Any):
        if int(action) == 2:
            os._exit(3)
        return super().step(action)
