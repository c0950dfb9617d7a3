"""RemoteVectorEnv behaves as Gymnasium's SyncVectorEnv of the same envs, in every autoreset mode."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import gymwire
from conftest import running


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_matches_sync_vector_env(mode: AutoresetMode) -> None:
    n = 3
    sync = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(n)], autoreset_mode=mode)
    with running("CartPole-v1") as address:
        remote = gymwire.RemoteVectorEnv(address, n, autoreset_mode=mode)
        o1, _ = sync.reset(seed=10)
        o2, _ = remote.reset(seed=10)
        assert np.array_equal(o1, o2) and o1.dtype == o2.dtype
        rng = np.random.default_rng(0)
        for _ in range(120):
            a = rng.integers(0, 2, size=n)
            s1, s2 = sync.step(a), remote.step(a)
            for x, y in zip(s1[:4], s2[:4]):
                assert np.array_equal(x, y)
            if mode == AutoresetMode.SAME_STEP and s1[2].any():
                i = int(np.flatnonzero(s1[2])[0])
                assert np.array_equal(s1[4]["final_obs"][i], s2[4]["final_obs"][i])
        remote.close()
    sync.close()


def test_disabled_mode_needs_masked_resets() -> None:
    with running("CartPole-v1") as address:
        env = gymwire.RemoteVectorEnv(address, 2, autoreset_mode=AutoresetMode.DISABLED)
        env.reset(seed=0)
        ended = np.zeros(2, bool)
        while not ended.any():
            _, _, term, trunc, _ = env.step(np.zeros(2, np.int64))
            ended = term | trunc
        with pytest.raises(gym.error.ResetNeeded):
            env.step(np.zeros(2, np.int64))
        env.reset(options={"reset_mask": ended})
        env.step(np.zeros(2, np.int64))
        env.close()
