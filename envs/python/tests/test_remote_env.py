"""RemoteEnv is a real gymnasium.Env: check_env passes with no warning the local env does not
also give; results are bit-identical to the local env; bad input is refused with the right
exception and changes nothing."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gymwire
from gymwire import errors

sys.path.insert(0, str(Path(__file__).parent))  # for dict_env

from conftest import running  # noqa: E402

ENVS = ["Reacher-v5", "Pusher-v5", "InvertedPendulum-v5", "HalfCheetah-v5", "CartPole-v1", "Pendulum-v1",
        "FrozenLake-v1", "Blackjack-v1", "dict_env:DictObsEnv", "nested_env:NestedEnv",
        "gymwire/Reacher3Link-v0", "gymwire/PegInsertion-v0"]


def _make_local(env: str) -> gym.Env:
    if ":" in env:
        import importlib

        module, name = env.split(":")
        return getattr(importlib.import_module(module), name)()
    return gym.make(env)


def _warnings_of(fn) -> set[str]:
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        fn()
    return {str(x.message) for x in w}


@pytest.mark.parametrize("env_id", ENVS)
def test_check_env_gives_no_warning_the_local_env_does_not(env_id: str) -> None:
    local = _make_local(env_id)
    # The local env's "human" render mode needs a display, which a headless machine lacks; the
    # remote env offers only the modes that cross the wire, so its render checks all run.
    local_warnings = _warnings_of(lambda: check_env(local.unwrapped, skip_render_check=True))
    local.close()
    with running(env_id) as address:
        remote = gymwire.RemoteEnv(address)
        remote_warnings = _warnings_of(lambda: check_env(remote))
        remote.close()
    assert remote_warnings <= local_warnings, remote_warnings - local_warnings


@pytest.mark.parametrize("env_id", ["Reacher-v5", "HalfCheetah-v5", "CartPole-v1", "Pendulum-v1", "FrozenLake-v1",
                                    "Blackjack-v1", "dict_env:DictObsEnv", "nested_env:NestedEnv"])
def test_remote_equals_local_bit_for_bit(env_id: str) -> None:
    local = _make_local(env_id)
    with running(env_id) as address:
        remote = gymwire.RemoteEnv(address)
        (o1, i1), (o2, i2) = local.reset(seed=7), remote.reset(seed=7)
        # Observations and infos come back as they went: dtypes, and Python scalars, lists,
        # tuples and None as themselves (data_equivalence compares types too).
        assert gym.utils.env_checker.data_equivalence(o1, o2, exact=True)
        assert gym.utils.env_checker.data_equivalence(i1, i2, exact=True), (i1, i2)
        local.action_space.seed(3)
        for _ in range(30):
            a = local.action_space.sample()
            r1, r2 = local.step(a), remote.step(a)
            assert gym.utils.env_checker.data_equivalence(r1[0], r2[0], exact=True)
            assert gym.utils.env_checker.data_equivalence(r1[4], r2[4], exact=True), (r1[4], r2[4])
            # Same values; RemoteEnv returns Python float and bools whatever the env returned.
            assert float(r1[1]) == r2[1] and (bool(r1[2]), bool(r1[3])) == r2[2:4]
            assert type(r2[1]) is float and type(r2[2]) is bool and type(r2[3]) is bool
            if r1[2] or r1[3]:
                break
        remote.close()
    local.close()


def test_dtypes_are_kept_and_actions_converted() -> None:
    with running("Reacher-v5") as address:
        env = gymwire.RemoteEnv(address)
        obs, _ = env.reset(seed=0)
        assert obs.dtype == np.float64 and env.action_space.dtype == np.float32
        # A float64 list is converted to the float32 Box before it is sent.
        obs, *_ = env.step([0.1, -0.1])
        assert obs.dtype == np.float64
        env.close()


def test_step_before_reset_and_after_the_end_raise_reset_needed() -> None:
    with running("CartPole-v1") as address:
        env = gymwire.RemoteEnv(address)
        with pytest.raises(gym.error.ResetNeeded):
            env.step(0)
        env.reset(seed=0)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(0)
            done = term or trunc
        with pytest.raises(errors.ResetNeeded, match="episode of instance 0 has ended"):
            env.step(0)
        env.close()


def test_unknown_env_id_is_not_found_naming_the_served_id() -> None:
    with running("CartPole-v1") as address:
        with pytest.raises(errors.NotFound, match="available: CartPole-v1"):
            gymwire.RemoteEnv(address, env_id="Nope-v0")


def test_bad_actions_are_refused_and_change_nothing() -> None:
    from gymwire import codec
    from gymwire.v1 import env_pb2

    with running("Reacher-v5") as address:
        env = gymwire.RemoteEnv(address)
        clean = gymwire.RemoteEnv(address)
        env.reset(seed=4)
        clean.reset(seed=4)
        bad = [
            np.zeros(2, np.float64),  # float64 into a float32 Box
            np.zeros(3, np.float32),  # wrong shape
            np.array([np.nan, 0], np.float32),
            np.array([5.0, 0], np.float32),  # out of bounds under the reject policy
        ]
        for a in bad:
            with pytest.raises(errors.InvalidArgument):
                env._stream.call(step=env_pb2.StepRequest(index=0, action=codec.value_to_pb(a)))
        a = np.array([0.3, -0.2], np.float32)
        assert gym.utils.env_checker.data_equivalence(env.step(a)[:4], clean.step(a)[:4], exact=True)
        env.close()
        clean.close()


def test_an_exception_in_env_code_is_an_env_failure(capfd: pytest.CaptureFixture[str]) -> None:
    with running("faulty_env:FaultyEnv") as address:
        env = gymwire.RemoteEnv(address)
        env.reset(seed=0)
        with pytest.raises(errors.EnvFailure, match=r"step raised KeyError: 'gain'") as e:
            env.step(2)
        assert e.value.code == errors.EnvFailure.code, "an env's own bug is not the client's bad request"
        # The server logged the traceback, and the session goes on.
        assert "self._table[\"gain\"]" in capfd.readouterr().err
        assert env.step(1)[1] == 0.0
        env.close()


def test_clip_policy_clips_and_flags() -> None:
    with running("Reacher-v5", action_bounds="clip") as address:
        env = gymwire.RemoteEnv(address)
        env.reset(seed=1)
        *_, info = env.step(np.array([5.0, 0.0], np.float32))
        assert info["gymwire.clipped"]
        env.close()


def test_server_side_rollout_equals_hand_stepping() -> None:
    with running("Reacher-v5") as address:
        env = gymwire.RemoteEnv(address)
        T, du, dx = 50, 2, 10
        rng = np.random.default_rng(0)
        K = rng.normal(scale=0.05, size=(T, du, dx))
        k = np.zeros((T, du))
        L = np.tile(np.eye(du) * 0.5, (T, 1, 1))
        r = env.rollout(K, k, L, reset_seed=11, noise_seed=5)
        again = env.rollout(K, k, L, reset_seed=11, noise_seed=5)
        assert np.array_equal(r["states"], again["states"]), "deterministic given the seeds"
        u = np.einsum("tij,tj->ti", K, r["states"][:-1]) + k + np.einsum("tij,tj->ti", L, r["noise"])
        np.testing.assert_allclose(r["commanded_actions"], u, rtol=1e-12, atol=1e-12)
        assert np.array_equal(r["applied_actions"], np.clip(u, -1, 1).astype(np.float32).astype(np.float64))
        obs, _ = env.reset(seed=11)
        assert np.array_equal(obs, r["states"][0])
        for t, a in enumerate(r["applied_actions"]):
            obs, rew, *_ = env.step(a.astype(np.float32))
            assert np.array_equal(obs, r["states"][t + 1]) and rew == r["rewards"][t]
        env.close()


def test_rollouts_spread_over_instances_equal_rollouts_on_one() -> None:
    """Eight rollouts in one request on two instances of a Python env (run one instance after
    the other: the GIL makes threads no faster) give the trajectories one instance gives."""
    from gymwire import codec
    from gymwire.client import _Stream
    from gymwire.v1 import env_pb2, rollout_pb2

    T, du, dx = 50, 2, 10
    f = lambda a: codec.tensor_to_pb(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    ctrl = rollout_pb2.LinearGaussianController(gain=f(np.zeros((T, du, dx))), bias=f(np.zeros((T, du))),
                                                chol=f(np.tile(0.3 * np.eye(du), (T, 1, 1))))
    req = rollout_pb2.RolloutRequest(controller=ctrl, horizon=T,
                                     rollouts=[rollout_pb2.RolloutSpec(reset_seed=j, noise_seed=j) for j in range(8)])
    with running("Reacher-v5") as address:
        runs = []
        for n in (1, 2):
            stream = _Stream(address)
            stream.call(open=env_pb2.OpenRequest(num_envs=n))
            reply = stream.call(rollout=req)
            runs.append(reply.trajectories)
            assert [t.index for t in reply.trajectories] == [j % n for j in range(8)]
            stream.close()
        for one, two in zip(*runs, strict=True):
            assert one.states == two.states and list(one.rewards) == list(two.rewards)


def test_snapshots_restore_exactly() -> None:
    with running("Reacher-v5") as address:
        env = gymwire.RemoteEnv(address)
        env.reset(seed=2)
        env.step(np.array([0.1, 0.1], np.float32))
        snap = env.get_state()
        a = np.array([0.5, -0.5], np.float32)
        first = env.step(a)
        env.set_state(snap)
        assert gym.utils.env_checker.data_equivalence(first[:4], env.step(a)[:4], exact=True)
        with pytest.raises(errors.InvalidArgument, match="snapshot is (corrupt|malformed)"):
            env.set_state(snap[:-8])
        env.close()


def test_render_over_the_wire() -> None:
    with running("Reacher-v5") as address:
        env = gymwire.RemoteEnv(address, render_mode="rgb_array")
        env.reset(seed=0)
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
        assert env.metadata["render_modes"] == ["rgb_array", "depth_array"]
        env.close()


def test_make_through_the_registry() -> None:
    with running("CartPole-v1") as address:
        env = gym.make("gymwire/Remote-v0", address=address)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        env.close()


def test_a_stopped_server_is_a_deadline_not_a_hang() -> None:
    """A server that stops answering (SIGSTOP) fails the call after the client's timeout."""
    import os
    import signal
    import subprocess
    import sys
    import time

    exe = os.path.join(os.path.dirname(sys.executable), "gymwire-serve")
    proc = subprocess.Popen([exe, "CartPole-v1", "--listen", "127.0.0.1:0"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        address = proc.stdout.readline().split()[-1]
        # Generous enough for a loaded machine's open and reset, short enough to tell from a hang.
        env = gymwire.RemoteEnv(address, timeout=5.0)
        env.reset(seed=0)
        os.kill(proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(errors.DeadlineExceeded, match="no reply within"):
            env.step(0)
        assert time.monotonic() - t0 < 20
        os.kill(proc.pid, signal.SIGCONT)
        with pytest.raises(errors.Unavailable, match="closed"):
            env.step(0)  # the failed stream is not reused
        env.close()
    finally:
        # SIGKILL, not SIGTERM: in full test runs a server stopped and continued this way has
        # twice not answered SIGTERM within 30 s (not diagnosed; this test is about the client).
        proc.kill()
        proc.wait(timeout=30)


def test_constructor_arguments_are_checked_before_anything_is_opened() -> None:
    import pickle

    with running("CartPole-v1") as address:
        with pytest.raises(errors.InvalidArgument, match="'human' cannot cross the wire"):
            gymwire.RemoteEnv(address, render_mode="human")
        with pytest.raises(errors.InvalidArgument, match="depth_array.* is not offered"):
            gymwire.RemoteEnv(address, render_mode="depth_array")
        for bad in (0, -1, 1.5, True):
            with pytest.raises(errors.InvalidArgument, match="num_envs must be a positive integer"):
                gymwire.RemoteVectorEnv(address, bad)  # type: ignore[arg-type]
        for bad in (0, -1.0, float("inf"), True, "5"):
            with pytest.raises(errors.InvalidArgument, match="timeout must be a positive number"):
                gymwire.RemoteEnv(address, timeout=bad)  # type: ignore[arg-type]
        env = gymwire.RemoteEnv(address)
        with pytest.raises(TypeError, match="cannot be pickled"):
            pickle.dumps(env)
        env.close()
    for other in ("zenoh:gymwire/**", "local:PointMass-v0", "dmenv://127.0.0.1:1"):
        with pytest.raises(errors.InvalidArgument, match="gymwire bridge --from ADDRESS"):
            gymwire.RemoteEnv(other)


@pytest.mark.parametrize("vectorization_mode", ["sync", "async"])
def test_seeds_of_any_size_reset_as_the_local_env_resets(vectorization_mode: str) -> None:
    big = [2**64 - 1, 2**64, 2**64 + 12345, 3**200]
    with running("CartPole-v1", vectorization_mode=vectorization_mode) as address:
        env, local = gymwire.RemoteEnv(address), gym.make("CartPole-v1")
        for seed in big:
            remote_obs, _ = env.reset(seed=seed)
            local_obs, _ = local.reset(seed=seed)
            np.testing.assert_array_equal(remote_obs, local_obs, err_msg=f"seed {seed}")
            # The local RNG is seeded as Gymnasium seeds it (check_env's rule).
            fresh, _ = gym.utils.seeding.np_random(seed)
            assert env.np_random.bit_generator.state == fresh.bit_generator.state
        before = env.np_random.bit_generator.state
        for bad in (-1, 1.5, True):
            with pytest.raises(errors.InvalidArgument, match="seed must be a non-negative int"):
                env.reset(seed=bad)  # type: ignore[arg-type]
        assert env.np_random.bit_generator.state == before, "a refused reset changes nothing"
        env.close()
        # Vector seeds: seed + i across 2**64, and lists mixing sizes and None.
        vec = gymwire.RemoteVectorEnv(address, num_envs=3)
        sync = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")] * 3)
        for seed in (2**64 - 2, [2**70, None, 5]):
            a, _ = vec.reset(seed=seed)
            b, _ = sync.reset(seed=seed)
            if isinstance(seed, list):
                a, b = np.delete(a, 1, axis=0), np.delete(b, 1, axis=0)  # the unseeded instance
            np.testing.assert_array_equal(a, b, err_msg=f"seed {seed}")
        vec.close()


def test_spec_carries_the_served_limits_without_a_second_time_limit() -> None:
    with running("Reacher-v5") as address:
        env = gymwire.RemoteEnv(address)
        assert (env.spec.id, env.spec.max_episode_steps, env.spec.reward_threshold) == ("Reacher-v5", 50, -3.75)
        # TimeAwareObservation reads the limit from the spec (it failed without one).
        timed = gym.wrappers.TimeAwareObservation(env)
        obs, _ = timed.reset(seed=0)
        assert obs[-1] == 0.0
        obs, *_ = timed.step(np.zeros(2, np.float32))
        assert obs[-1] == 1.0 and obs.shape == (11,)

        def wrappers(e: gym.Env) -> list[type]:
            out = []
            while isinstance(e, gym.Wrapper):
                out.append(type(e))
                e = e.env
            return out

        # spec.make() and the registry open new sessions; the time limit stays the server's alone.
        for made in (env.spec.make(), gym.make("gymwire/Remote-v0", address=address)):
            assert gym.wrappers.TimeLimit not in wrappers(made), wrappers(made)
            assert made.spec.max_episode_steps == 50 and made.spec.id == "Reacher-v5"
            made.reset(seed=1)
            steps = 0
            while True:
                steps += 1
                *_, term, trunc, _ = made.step(np.zeros(2, np.float32))
                if term or trunc:
                    break
            assert (steps, trunc) == (50, True)
            made.close()
        env.close()


def test_actions_are_checked_as_the_local_env_checks_them() -> None:
    with running("CartPole-v1") as address:
        env = gymwire.RemoteEnv(address)
        env.reset(seed=0)
        local = gym.make("CartPole-v1")
        local.reset(seed=0)
        for bad in (1.7, 1.0, np.float64(1.0), [1], "1"):
            with pytest.raises(AssertionError):
                local.step(bad)
            with pytest.raises(errors.InvalidArgument, match=r"Discrete\(2\)"):
                env.step(bad)
        # What the local env takes, the remote one takes.
        for good in (1, np.int64(0), np.array(1), True):
            local.step(good)
            env.step(good)
        env.close()
        local.close()
    with running("Reacher-v5") as address:
        env = gymwire.RemoteEnv(address)
        env.reset(seed=0)
        with pytest.raises(errors.InvalidArgument, match=r"above high = 1.*--action-bounds clip"):
            env.step([3.0, 0.0])
        with pytest.raises(errors.InvalidArgument, match=r"shape \(3,\), expected \(2,\)"):
            env.step([0.0, 0.0, 0.0])
        env.close()
    with running("nested_env:NestedEnv") as address:
        env = gymwire.RemoteEnv(address)
        env.reset(seed=0)
        good = {"move": [0.1, 0.2], "turn": 1, "label": "ab"}
        cases = [
            ({**good, "extra": 1}, r"unexpected key\(s\) \['extra'\]"),
            ({"move": [0.1, 0.2], "turn": 1}, r"missing key\(s\) \['label'\]"),
            (([0.1, 0.2], 1, "ab"), r"got a tuple, expected a dict with keys \['label', 'move', 'turn'\]"),
            ({**good, "turn": 0.5}, r"action\['turn'\]: 0.5 is not an integer"),
            ({**good, "label": 7}, r"action\['label'\]: got a int, expected a str"),
            ({**good, "label": "xyz"}, r"character 'x' is not in the charset"),  # the server's check
        ]
        for action, message in cases:
            with pytest.raises(errors.InvalidArgument, match=message) as e:
                env.step(action)
            assert "the action space is " in str(e.value), "the refusal names the (sub)space"
        env.step(good)
        env.close()
