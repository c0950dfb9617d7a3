"""A small env with Dict observations and a Discrete action, served as ``dict_env:DictObsEnv``."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class DictObsEnv(gym.Env):
    """A 1-D walk: observation ``{"pos": float32 [1], "steps": Discrete(21)}``; action Discrete(3)
    moves by -1, 0, +1 (times 0.1); terminates when ``|pos| > 1``."""

    metadata = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = spaces.Dict(
            [("pos", spaces.Box(-2.0, 2.0, (1,), np.float32)), ("steps", spaces.Discrete(21))]
        )
        self.action_space = spaces.Discrete(3)
        self._pos = np.zeros(1, np.float32)
        self._steps = 0

    def _obs(self) -> dict[str, Any]:
        return {"pos": self._pos.copy(), "steps": np.int64(self._steps)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._pos = self.np_random.uniform(-0.5, 0.5, size=1).astype(np.float32)
        self._steps = 0
        return self._obs(), {}

    def step(self, action: Any):
        self._pos = (self._pos + 0.1 * (int(action) - 1)).astype(np.float32)
        self._steps = min(self._steps + 1, 20)
        terminated = bool(abs(self._pos[0]) > 1.0)
        return self._obs(), float(-abs(self._pos[0])), terminated, self._steps >= 20, {}
