"""An env with nested Dict, uint8 image and Text spaces, in observations and actions, served as
``nested_env:NestedEnv``: every space kind the protocol carries, nested, in one env."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

CHARSET = "abcdefgh"


class NestedEnv(gym.Env):
    """A cursor on an 8×8 RGB canvas.

    Observation ``{"image": uint8 [8, 8, 3], "pose": {"xy": float32 [2], "heading": Discrete(4)},
    "note": Text(1..6 of "abcdefgh"), "flags": MultiBinary(3)}``; action ``{"move": float32 [2] in
    [-1, 1], "turn": Discrete(3, start=-1), "label": Text(0..3 of "abcdefgh")}``. Ends after 25
    steps (truncated) or when the cursor leaves the canvas (terminated).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (8, 8, 3), np.uint8),
            "pose": spaces.Dict({"xy": spaces.Box(0.0, 8.0, (2,), np.float32), "heading": spaces.Discrete(4)}),
            "note": spaces.Text(6, min_length=1, charset=CHARSET),
            "flags": spaces.MultiBinary(3),
        })
        self.action_space = spaces.Dict({
            "move": spaces.Box(-1.0, 1.0, (2,), np.float32),
            "turn": spaces.Discrete(3, start=-1),
            "label": spaces.Text(3, min_length=0, charset=CHARSET),
        })
        self._xy = np.zeros(2, np.float32)
        self._heading = 0
        self._note = "a"
        self._t = 0
        self._canvas = np.zeros((8, 8, 3), np.uint8)

    def _obs(self) -> dict[str, Any]:
        return {
            "image": self._canvas.copy(),
            "pose": {"xy": self._xy.copy(), "heading": np.int64(self._heading)},
            "note": self._note,
            "flags": np.array([self._t % 2, self._heading % 2, int(self._xy[0] > 4)], np.int8),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._xy = self.np_random.uniform(2.0, 6.0, size=2).astype(np.float32)
        self._heading = int(self.np_random.integers(4))
        self._note = "a"
        self._t = 0
        self._canvas = self.np_random.integers(0, 256, (8, 8, 3), dtype=np.uint8)
        return self._obs(), {"start": self._xy.copy()}

    def step(self, action: dict[str, Any]):
        self._t += 1
        self._xy = (self._xy + np.asarray(action["move"], np.float32)).astype(np.float32)
        self._heading = (self._heading + int(action["turn"])) % 4
        self._note = (action["label"] + self._note)[:6] or "a"
        inside = bool(np.all((self._xy >= 0.0) & (self._xy < 8.0)))
        if inside:
            x, y = (int(v) for v in self._xy)
            self._canvas[y, x] = (255, 255, 255)
        self._xy = np.clip(self._xy, 0.0, 8.0).astype(np.float32)
        reward = float(-np.abs(self._xy - 4.0).sum())
        # Every kind of info value a Python env returns, each to come back as the type it went as.
        info = {
            "t": self._t,
            "inside": inside,
            "score": reward,
            "nothing": None,
            "trail": [float(v) for v in self._xy],
            "pair": (self._heading, self._note),
            "np32": np.float32(self._t / 2),
            "big": 2**40 + self._t,
            "nested": {"flag": np.bool_(inside), "vec": self._xy.copy(), "empty": []},
        }
        return self._obs(), reward, not inside, self._t >= 25, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return np.repeat(np.repeat(self._canvas, 4, axis=0), 4, axis=1)
