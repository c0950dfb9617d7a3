"""The parallel vector server: ``gymwire-serve ENV --num-envs N`` hosts each instance in a worker
process and steps them at the same time, with the seeds and results of stepping them one after
the other; workers are reused, replaced when they die, and end with the server."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import gymwire
from gymwire.errors import GymwireError, InvalidArgument
from gymwire.server import Server, ServerOptions, serve

TESTS = os.path.dirname(__file__)


@contextmanager
def serving(env: str, **options: object) -> Iterator[Server]:
    server = serve(env, "127.0.0.1:0", ServerOptions(**options))  # type: ignore[arg-type]
    try:
        yield server
    finally:
        server.stop(grace=1)


def replay(address: str, n: int, steps: int, mode: AutoresetMode, seed: int = 5) -> list[object]:
    """Everything a seeded run of ``steps`` batched steps returns."""
    env = gymwire.RemoteVectorEnv(address, num_envs=n, autoreset_mode=mode)
    try:
        out: list[object] = list(env.reset(seed=seed))
        env.action_space.seed(0)
        for _ in range(steps):
            out.extend(env.step(env.action_space.sample()))
        return out
    finally:
        env.close()


def assert_same(a: object, b: object, where: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray) and a.dtype == object:
        assert isinstance(b, np.ndarray) and b.dtype == object and a.shape == b.shape, where
        for i, (x, y) in enumerate(zip(a.ravel(), b.ravel(), strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b and type(a) is type(b), f"{where}: {a!r} != {b!r}"


@pytest.mark.parametrize("env_id,steps", [("CartPole-v1", 120), ("Reacher-v5", 60), ("nested_env:NestedEnv", 60)])
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_parallel_stepping_replays_sequential_stepping_bit_for_bit(env_id: str, steps: int,
                                                                   mode: AutoresetMode) -> None:
    with serving(env_id, num_envs=3) as par, serving(env_id, num_envs=3, vectorization_mode="sync") as seq:
        assert par.workers is not None and len(par.workers.pids) == 3
        assert seq.workers is None
        # CartPole's and the nested env's episodes end within these steps: the autoreset paths
        # run too; the nested env's infos carry Python scalars, None, lists and nested dicts.
        assert_same(replay(par.address, 3, steps, mode), replay(seq.address, 3, steps, mode))


def test_instances_step_at_the_same_time_each_in_its_own_process() -> None:
    with serving("slow_env:SlowEnv", num_envs=4, env_kwargs={"delay": 0.25}) as server:
        env = gymwire.RemoteVectorEnv(server.address, num_envs=4)
        try:
            pids = env.get_attr("pid")
            assert len(set(pids)) == 4 and os.getpid() not in pids, pids
            assert set(pids) == set(server.workers.pids)
            env.reset(seed=0)
            t0 = time.monotonic()
            for _ in range(2):
                env.step(np.zeros((4, 1), np.float32))
            per_batch = (time.monotonic() - t0) / 2
            # One after the other: 4 × 0.25 s a batch.
            assert per_batch < 0.6, f"a batch of 4 took {per_batch:.2f} s; each step sleeps 0.25 s"
        finally:
            env.close()


def test_render_modes_reach_the_workers() -> None:
    with serving("nested_env:NestedEnv", num_envs=2) as par, \
            serving("nested_env:NestedEnv", vectorization_mode="sync") as seq:
        frames = []
        for address in (par.address, seq.address):
            env = gymwire.RemoteVectorEnv(address, num_envs=2, render_mode="rgb_array")
            env.reset(seed=9)
            frames.append(env.render())
            env.close()
        assert_same(frames[0], frames[1], "frames")
        assert frames[0][0].dtype == np.uint8 and frames[0][0].ndim == 3


def test_single_env_rollouts_and_state_match_a_sync_server() -> None:
    with serving("Reacher-v5", num_envs=2) as par, serving("Reacher-v5", vectorization_mode="sync") as seq:
        a, b = gymwire.RemoteEnv(par.address), gymwire.RemoteEnv(seq.address)
        try:
            T, dx, du = 30, a.observation_space.shape[0], a.action_space.shape[0]
            K = np.full((T, du, dx), 0.01)
            k = np.full((T, du), 0.05)
            L = np.broadcast_to(np.eye(du) * 0.1, (T, du, du)).copy()
            ra = a.rollout(K, k, L, reset_seed=3, noise_seed=4)
            rb = b.rollout(K, k, L, reset_seed=3, noise_seed=4)
            assert_same(ra, rb, "rollout")
            a.reset(seed=1)
            s = a.get_state()
            first = a.step(np.full(du, 0.3, np.float32))
            a.set_state(s)
            assert_same(a.step(np.full(du, 0.3, np.float32)), first, "after set_state")
        finally:
            a.close()
            b.close()


def test_workers_are_reused_added_on_demand_and_end_with_the_server() -> None:
    with serving("CartPole-v1", num_envs=2) as server:
        assert server.workers is not None
        for _ in range(2):
            # 5 instances on a pool of 2: three more start, and a second session reuses all five.
            env = gymwire.RemoteVectorEnv(server.address, num_envs=5)
            env.reset(seed=1)
            env.step(np.ones(5, np.int64))
            env.close()
            pids = server.workers.pids
            assert len(pids) == 5, pids
        pool = server.workers
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert not os.path.exists(pool._dir)


def test_a_worker_that_dies_fails_its_session_and_is_replaced() -> None:
    with serving("faulty_env:CrashingEnv", num_envs=2) as server:
        env = gymwire.RemoteVectorEnv(server.address, num_envs=2)
        env.reset(seed=0)
        with pytest.raises(GymwireError) as e:
            env.step(np.array([0, 2]))
        assert e.value.code == gymwire.errors.StatusCode.UNAVAILABLE, e.value
        assert "worker process" in str(e.value) and ".sock" in str(e.value), e.value
        env.close()
        # The next session gets a sound worker in place of the dead one.
        env = gymwire.RemoteVectorEnv(server.address, num_envs=2)
        env.reset(seed=0)
        env.step(np.array([0, 1]))
        env.close()


def test_bad_configurations_are_refused_before_anything_starts() -> None:
    with pytest.raises(InvalidArgument, match="vectorization_mode 'threads'"):
        serve("CartPole-v1", options=ServerOptions(num_envs=2, vectorization_mode="threads"))
    with pytest.raises(InvalidArgument, match="not JSON.*vectorization_mode='sync'"):
        serve("slow_env:SlowEnv", options=ServerOptions(num_envs=2, env_kwargs={"delay": object()}))


def test_a_worker_that_cannot_start_is_an_env_failure_and_leaves_nothing_behind() -> None:
    import glob
    import tempfile

    from gymwire.errors import EnvFailure
    from gymwire.workers import WorkerPool

    dirs = lambda: set(glob.glob(os.path.join(tempfile.gettempdir(), "gymwire-workers-*")))  # noqa: E731
    before = dirs()
    with pytest.raises(EnvFailure, match=r"exited with status 1 before it served; its error is in the log above"):
        WorkerPool("no_such_module_anywhere:Env", {}, 1 << 20, size=2)
    with pytest.raises(EnvFailure, match=r"did not start serving within 0 s"):
        WorkerPool("CartPole-v1", {}, 1 << 20, size=1, start_timeout=0.01)
    assert dirs() == before, "the sockets' directories are removed"


def test_gymwire_serve_num_envs_runs_workers_and_stops_them() -> None:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([TESTS, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "gymwire.server", "slow_env:SlowEnv", "--num-envs", "3",
                             "--kwargs", '{"delay": 0.0}', "--listen", "127.0.0.1:0"],
                            stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "serving" in line, line
        address = line.split(" on ", 1)[1].strip()
        vec = gymwire.RemoteVectorEnv(address, num_envs=3)
        pids = vec.get_attr("pid")
        assert len(set(pids)) == 3 and proc.pid not in pids
        vec.close()
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0
    for pid in pids:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"worker {pid} outlived the server")
