"""Side-by-side benchmark of remote stepping, in one run (docs/bench.md, "Python server").

For each env: in-process ``gymnasium.make`` stepping (the limit); per-step round trips to a
``gymwire-serve`` process from ``RemoteEnv`` and from the Rust client (``gymwire bench``);
server-side T = 100 rollouts (one per request, and eight per request on one and two
instances, for Box action spaces); batched steps of ``RemoteVectorEnv(8)`` on a plain server and on
a ``--num-envs 8`` one (worker processes, with eight rollouts on eight instances); and the peers on the
same env: RLMesh (``rlmesh.EnvServer`` / ``rlmesh.numpy.RemoteEnv``) and Gymnasium's own
``AsyncVectorEnv`` with one and eight envs (a pipe to worker processes). Every server runs in its
own process.

Usage: python benchmarks/bench_remote.py [--steps N] [--rollouts N] [--envs ID ...] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import gymwire  # noqa: E402
from gymwire import codec  # noqa: E402
from gymwire.v1 import env_pb2, rollout_pb2  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
RLMESH_SERVER = """
import sys, gymnasium as gym, gymwire, rlmesh
server = rlmesh.EnvServer(gym.make(sys.argv[1]), "tcp://127.0.0.1:0")
server.start()
print(server.address, flush=True)
server.wait()
"""


def stats(d: list[float]) -> dict[str, float]:
    """p50, p99 and mean in µs, the first tenth (warm-up) dropped."""
    a = np.sort(np.asarray(d[len(d) // 10 :])) * 1e6
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean()),
            "n": len(a)}


def time_steps(env: gym.Env, n: int, seed: int = 0) -> list[float]:
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(256)]
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(actions[i % 256])
        out.append(time.perf_counter() - t0)
        if term or trunc:
            env.reset()
    return out


def spawn(cmd: list[str]) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if not line:
        proc.kill()
        raise RuntimeError(f"{cmd[0]} printed no address")
    return proc, line.rsplit(" ", 1)[-1]


def stop(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()


def rollout_request(dx: int, du: int, low: np.ndarray, high: np.ndarray, k: int,
                    horizon: int = 100) -> rollout_pb2.RolloutRequest:
    mid = np.where(np.isfinite(low) & np.isfinite(high), (low + high) / 2, 0.0)
    f = lambda a: codec.tensor_to_pb(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    ctrl = rollout_pb2.LinearGaussianController(
        gain=f(np.zeros((horizon, du, dx))), bias=f(np.tile(mid, (horizon, 1))),
        chol=f(np.tile(0.1 * np.eye(du), (horizon, 1, 1))),
    )
    specs = [rollout_pb2.RolloutSpec(reset_seed=j, noise_seed=j) for j in range(k)]
    return rollout_pb2.RolloutRequest(controller=ctrl, rollouts=specs, horizon=horizon)


def time_vector_steps(env: gym.vector.VectorEnv, n: int, seed: int = 0) -> list[float]:
    """Per-batch step times (autoreset does the resets)."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(64)]
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        env.step(actions[i % 64])
        out.append(time.perf_counter() - t0)
    return out


def bench_async_vector(env_id: str, num_envs: int, steps: int) -> dict[str, float]:
    env = gym.vector.AsyncVectorEnv([lambda: gym.make(env_id)] * num_envs)
    try:
        return stats(time_vector_steps(env, steps))
    finally:
        env.close()


def bench_env(env_id: str, steps: int, rollouts: int) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    local = gym.make(env_id)
    rows["in-process step"] = stats(time_steps(local, steps * 4))
    is_box = isinstance(local.action_space, gym.spaces.Box)
    # The throughput baseline for T = 100 rollouts: whole in-process episodes, reset included,
    # the same work a rollout does next to the physics.
    local.action_space.seed(0)
    acts = [local.action_space.sample() for _ in range(100)]
    d, n_steps = [], 0
    for e in range(max(rollouts // 2, 10)):
        t0 = time.perf_counter()
        local.reset(seed=e)
        for i, a in enumerate(acts):  # noqa: B007 - i counts the steps run, read after the loop
            _, _, term, trunc, _ = local.step(a)
            if term or trunc:
                break
        d.append(time.perf_counter() - t0)
        n_steps = i + 1  # episodes are as long as the time limit allows, at most 100
    ep = stats(d)
    ep["steps_per_s"] = n_steps / (ep["p50"] * 1e-6)
    rows[f"in-process episode, reset + {n_steps} steps"] = ep
    if is_box:
        box = local.action_space
        dx, du = gym.spaces.flatdim(local.observation_space), int(np.prod(box.shape))
        low, high = box.low.reshape(-1).astype(float), box.high.reshape(-1).astype(float)
    local.close()
    rows["Gymnasium AsyncVectorEnv(1) step (peer)"] = bench_async_vector(env_id, 1, steps)
    rows["Gymnasium AsyncVectorEnv(8) batch step (peer)"] = bench_async_vector(env_id, 8, steps // 2)

    sock = Path(tempfile.mkdtemp()) / "env.sock"
    proc, address = spawn([str(Path(sys.executable).with_name("gymwire-serve")), env_id, "--listen", "127.0.0.1:0",
                           "--framed", "tcp://127.0.0.1:0", "--framed", f"unix:{sock}"])
    try:
        assert proc.stdout is not None
        framed = [proc.stdout.readline().strip().rsplit(" ", 1)[-1] for _ in range(2)]
        remote = gymwire.RemoteEnv(address)
        rows["gymwire RemoteEnv step (Python client)"] = stats(time_steps(remote, steps))
        for endpoint in framed:
            f = gymwire.RemoteEnv(endpoint)
            rows[f"gymwire RemoteEnv step, framed {endpoint.split(':')[0]}://"] = stats(time_steps(f, steps))
            f.close()
        vec = gymwire.RemoteVectorEnv(address, num_envs=8)
        rows["gymwire RemoteVectorEnv(8) batch step"] = stats(time_vector_steps(vec, steps // 2))
        vec.close()
        for k, n in ([(1, 1), (8, 1), (8, 2)] if is_box else []):
            remote_k = gymwire.RemoteEnv(address) if n == 1 else None
            stream = (remote_k or remote)._stream
            if n > 1:
                # A session of n instances for the parallel case.
                from gymwire.client import _Stream

                stream = _Stream(address)
                stream.call(open=env_pb2.OpenRequest(num_envs=n))
            req = rollout_request(dx, du, low, high, k)
            d = []
            for _ in range(max(rollouts // k, 10)):
                t0 = time.perf_counter()
                reply = stream.call(rollout=req)
                d.append(time.perf_counter() - t0)
            s = stats(d)
            # Steps actually run (an env's time limit may end rollouts before T).
            s["steps_per_s"] = sum(t.length for t in reply.trajectories) / (s["p50"] * 1e-6)
            rows[f"server-side rollouts, T = 100, {k} per request on {n} instance(s)"] = s
            if n > 1:
                stream.close()
            elif remote_k is not None:
                remote_k.close()
        remote.close()
        gw = REPO / "target" / "release" / "gymwire"
        if gw.exists():
            out = subprocess.run([str(gw), "bench", address, "--steps", str(steps), "--rollouts", str(rollouts),
                                  "--batch", "1", "--json"], capture_output=True, text=True, timeout=600)
            j = json.loads(out.stdout.strip().splitlines()[-1])
            for r in j["rows"]:
                if r["name"] in ("gRPC session stream step", "server-side rollout, T = 100", "gRPC unary step"):
                    rows[f"Rust client: {r['name']}"] = {"p50": r["p50_us"], "p99": r["p99_us"], "mean": r["mean_us"],
                                                         "n": r["n"]}
    finally:
        stop(proc)

    # The parallel vector server: each instance in a worker process, as AsyncVectorEnv's are.
    proc, address = spawn([str(Path(sys.executable).with_name("gymwire-serve")), env_id, "--listen", "127.0.0.1:0",
                           "--num-envs", "8"])
    try:
        vec = gymwire.RemoteVectorEnv(address, num_envs=8)
        rows["gymwire RemoteVectorEnv(8) batch step, --num-envs 8 (worker processes)"] = stats(
            time_vector_steps(vec, steps // 2))
        vec.close()
        if is_box:
            from gymwire.client import _Stream

            stream = _Stream(address)
            stream.call(open=env_pb2.OpenRequest(num_envs=8))
            req = rollout_request(dx, du, low, high, 8)
            d = []
            for _ in range(max(rollouts // 8, 10)):
                t0 = time.perf_counter()
                reply = stream.call(rollout=req)
                d.append(time.perf_counter() - t0)
            s = stats(d)
            s["steps_per_s"] = sum(t.length for t in reply.trajectories) / (s["p50"] * 1e-6)
            rows["server-side rollouts, T = 100, 8 per request on 8 instances (worker processes)"] = s
            stream.close()
    finally:
        stop(proc)

    try:
        import rlmesh.numpy  # noqa: F401

        proc, address = spawn([sys.executable, "-c", RLMESH_SERVER, env_id])
        try:
            import rlmesh.numpy as rn

            env = rn.RemoteEnv(address)
            rows["RLMesh RemoteEnv step (peer)"] = stats(time_steps(env, steps))
            env.close()
        finally:
            stop(proc)
    except Exception as e:  # noqa: BLE001 - a peer that fails to run is reported, not fatal
        rows["RLMesh RemoteEnv step (peer)"] = {"error": f"{type(e).__name__}: {e}"}
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--rollouts", type=int, default=100)
    p.add_argument("--envs", nargs="+",
                   default=["CartPole-v1", "Reacher-v5", "gymwire/Reacher3Link-v0", "gymwire/PegInsertion-v0"])
    p.add_argument("--json", type=Path)
    a = p.parse_args()
    machine = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
               f"Python {platform.python_version()}")
    results = {}
    for env_id in a.envs:
        rows = bench_env(env_id, a.steps, a.rollouts)
        results[env_id] = rows
        inproc = rows["in-process step"]
        episode = next(v for k, v in rows.items() if k.startswith("in-process episode"))
        print(f"\n### {env_id}\n\n| measurement | p50 µs | p99 µs | mean µs | vs in-process |\n"
              "|---|---:|---:|---:|---:|")
        for name, s in rows.items():
            if "error" in s:
                print(f"| {name} | failed: {s['error']} | | | |")
                continue
            extra = (f"{s['steps_per_s'] / episode['steps_per_s']:.2f}× throughput" if "steps_per_s" in s
                     else f"{s['p50'] / inproc['p50']:.1f}× p50")
            print(f"| {name} | {s['p50']:.1f} | {s['p99']:.1f} | {s['mean']:.1f} | {extra} |")
        rl = rows.get("RLMesh RemoteEnv step (peer)", {})
        gw = rows["gymwire RemoteEnv step (Python client)"]
        av1 = rows["Gymnasium AsyncVectorEnv(1) step (peer)"]
        print(f"\nRemoteEnv step p50 overhead over in-process = {gw['p50'] - inproc['p50']:.0f} µs (target ≤ 120); "
              f"AsyncVectorEnv(1) p50 / RemoteEnv p50 = {av1['p50'] / gw['p50']:.2f} (target > 1)")
        if "p50" in rl:
            print(f"RemoteEnv step p50 is {rl['p50'] / gw['p50']:.1f}× faster than RLMesh's (target ≥ 10×)")
        av8 = rows["Gymnasium AsyncVectorEnv(8) batch step (peer)"]
        rv8 = rows["gymwire RemoteVectorEnv(8) batch step, --num-envs 8 (worker processes)"]
        print(f"AsyncVectorEnv(8) batch p50 / RemoteVectorEnv(8) batch p50 (--num-envs 8) = "
              f"{av8['p50'] / rv8['p50']:.2f} (target > 1)")
        one = rows.get("server-side rollouts, T = 100, 1 per request on 1 instance(s)")
        if one is not None:
            print(f"server-side rollout throughput = {one['steps_per_s'] / episode['steps_per_s']:.2f}× in-process "
                  f"episodes (target ≥ 0.95×); {one['steps_per_s'] / (1e6 / inproc['mean']):.2f}× bare env.step")
    print(f"\nmachine: {machine}")
    if a.json:
        a.json.write_text(json.dumps({"machine": machine, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
