"""RemoteVectorEnv behaves as Gymnasium's SyncVectorEnv of the same envs, in every autoreset mode."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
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
            for x, y in zip(s1[:4], s2[:4], strict=True):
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


def test_infos_match_sync_vector_env_with_every_kind_of_value() -> None:
    """Python bools/ints/floats, None, lists, tuples and nested dicts in infos batch as
    Gymnasium batches them (a Python bool into a bool array, not an object array)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from nested_env import NestedEnv

    n = 3
    sync = gym.vector.SyncVectorEnv([lambda: gym.make(gym.envs.registration.EnvSpec("nested", entry_point=NestedEnv))
                                     for _ in range(n)])
    with running("nested_env:NestedEnv") as address:
        remote = gymwire.RemoteVectorEnv(address, n)
        r1, r2 = sync.reset(seed=3), remote.reset(seed=3)
        assert data_equivalence(r1, r2, exact=True)
        sync.action_space.seed(1)
        for _ in range(30):
            a = sync.action_space.sample()
            s1, s2 = sync.step(a), remote.step(a)
            assert data_equivalence(s1, s2, exact=True), (s1[4], s2[4])
        assert s2[4]["inside"].dtype == np.bool_ and s2[4]["t"].dtype == np.int64
        remote.close()
    sync.close()


def test_call_attrs_render_seeds_and_the_vector_entry_point() -> None:
    """What a user of Gymnasium's vector envs reaches for: make_vec with the vector entry point,
    call/get_attr/set_attr on the remote envs, render, None in a list of seeds."""
    n = 2
    sync = gym.vector.SyncVectorEnv([lambda: gym.make("Reacher-v5") for _ in range(n)])
    with running("Reacher-v5") as address:
        env = gym.make_vec("gymwire/Remote-v0", num_envs=n, vectorization_mode="vector_entry_point",
                           address=address, render_mode="rgb_array")
        assert isinstance(env.unwrapped, gymwire.RemoteVectorEnv) and env.num_envs == n
        assert env.get_attr("frame_skip") == sync.get_attr("frame_skip") == (2, 2)
        env.set_attr("frame_skip", [3, 4])
        assert env.get_attr("frame_skip") == (3, 4)
        env.set_attr("frame_skip", 2)
        # A method is called with its arguments; a non-callable attribute is returned as it is.
        assert env.call("get_wrapper_attr", "frame_skip") == (2, 2)
        assert env.call("render_mode") == ("rgb_array", "rgb_array")
        with pytest.raises(AttributeError, match="no_such_attribute"):
            env.get_attr("no_such_attribute")
        with pytest.raises(gymwire.errors.InvalidArgument, match="public name"):
            env.call("__class__")
        with pytest.raises(ValueError, match="length 2"):
            env.set_attr("frame_skip", [1, 2, 3])
        obs, _ = env.reset(seed=[None, 5])
        o_sync, _ = sync.reset(seed=[None, 5])
        assert np.array_equal(obs[1], o_sync[1]), "the seeded instance is seeded as SyncVectorEnv seeds it"
        frames = env.render()
        assert isinstance(frames, tuple) and len(frames) == n
        assert all(f.shape == (480, 480, 3) and f.dtype == np.uint8 for f in frames)
        with pytest.raises(gymwire.errors.InvalidArgument, match="list of 2"):
            env.reset(seed=[1])
        env.close()
    sync.close()


def test_num_envs_and_render_mode_are_checked_at_construction() -> None:
    with running("CartPole-v1") as address:
        for bad in (0, -1, 1.5, True):
            with pytest.raises(gymwire.errors.InvalidArgument, match="num_envs must be a positive integer"):
                gymwire.RemoteVectorEnv(address, bad)  # type: ignore[arg-type]
        with pytest.raises(gymwire.errors.InvalidArgument, match="'human' cannot cross the wire"):
            gymwire.RemoteVectorEnv(address, 2, render_mode="human")
        with pytest.raises(gymwire.errors.InvalidArgument, match="depth_array.* is not offered"):
            gymwire.RemoteVectorEnv(address, 2, render_mode="depth_array")
