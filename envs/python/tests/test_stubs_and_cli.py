"""The committed stubs are what grpcio-tools makes of the schema, and ``gymwire-serve`` works as a
user runs it: one command, the port printed, a clean stop on SIGTERM, clear errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import gymwire
from gymwire import _codegen

PACKAGE = Path(gymwire.__file__).parent


def test_committed_stubs_are_current(tmp_path: Path) -> None:
    written = _codegen.generate(tmp_path)
    assert written, "protoc wrote nothing"
    for new in written:
        committed = PACKAGE / "v1" / new.name
        assert committed.exists(), f"{new.name} is generated but not committed; run python -m gymwire._codegen"
        assert committed.read_bytes() == new.read_bytes(), f"{new.name} is stale; run python -m gymwire._codegen"
    extra = {p.name for p in (PACKAGE / "v1").glob("*_pb2*")} - {p.name for p in written}
    assert not extra, f"stale stubs with no schema file: {extra}"


def _serve(*args: str) -> tuple[subprocess.Popen[str], str]:
    exe = Path(sys.executable).with_name("gymwire-serve")
    proc = subprocess.Popen([str(exe), *args, "--listen", "127.0.0.1:0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "MUJOCO_GL": "egl"})
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.kill()
        raise AssertionError(f"gymwire-serve printed nothing; stderr: {proc.stderr.read() if proc.stderr else ''}")
    return proc, line.strip().rsplit(" ", 1)[-1]


def test_serve_a_class_from_a_module_with_kwargs_and_stop_on_sigterm() -> None:
    tests_dir = str(Path(__file__).parent)
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [tests_dir, os.environ.get("PYTHONPATH")]))
    proc, address = _serve("dict_env:DictObsEnv")
    try:
        assert address.startswith("grpc://127.0.0.1:")
        env = gymwire.RemoteEnv(address)
        obs, _ = env.reset(seed=0)
        assert set(obs) == {"pos", "steps"}
        env.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_stop_on_stdin_eof_ends_the_server_with_its_parent() -> None:
    # What gcl's spawn: addresses rely on: the parent holds the pipe, and when it goes (however it
    # dies) the server stops cleanly instead of lingering.
    exe = Path(sys.executable).with_name("gymwire-serve")
    proc = subprocess.Popen([str(exe), "CartPole-v1", "--listen", "127.0.0.1:0", "--stop-on-stdin-eof"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdin is not None
        assert "grpc://127.0.0.1:" in proc.stdout.readline()
        time.sleep(0.2)
        assert proc.poll() is None, "the server must keep serving while the pipe is open"
        proc.stdin.close()
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_serve_with_kwargs() -> None:
    proc, address = _serve("Reacher-v5", "--kwargs", '{"frame_skip": 4}')
    try:
        env = gymwire.RemoteEnv(address)
        assert env.remote_spec["dt"] == pytest.approx(0.04)
        env.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["NoSuchEnv-v9"], "unknown env id 'NoSuchEnv-v9'"),
        (["no_such_module:Env"], "cannot import module 'no_such_module'"),
        (["CartPole-v1", "--kwargs", "[1]"], "--kwargs must be a JSON object"),
    ],
)
def test_bad_arguments_are_clear_errors(args: list[str], message: str) -> None:
    exe = Path(sys.executable).with_name("gymwire-serve")
    t0 = time.monotonic()
    r = subprocess.run([str(exe), *args, "--listen", "127.0.0.1:0"], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert message in r.stderr, r.stderr
    assert time.monotonic() - t0 < 60


def test_kwargs_the_env_rejects_are_a_clear_error() -> None:
    exe = Path(sys.executable).with_name("gymwire-serve")
    r = subprocess.run([str(exe), "CartPole-v1", "--kwargs", '{"no_such_arg": 1}', "--listen", "127.0.0.1:0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert "making CartPole-v1 with {'no_such_arg': 1} failed" in r.stderr, r.stderr


def test_serve_the_framed_path_beside_grpc_with_the_same_episodes(tmp_path: Path) -> None:
    """``gymwire-serve --framed``: a Python env on the core's framed fast path (tcp:// and
    unix:), one service behind every port, so the episodes are the gRPC port's."""
    sock = tmp_path / "env.sock"
    proc, grpc_address = _serve("Reacher-v5", "--framed", "tcp://127.0.0.1:0", "--framed", f"unix:{sock}")
    try:
        assert proc.stdout is not None
        addresses = [grpc_address] + [proc.stdout.readline().strip().rsplit(" ", 1)[-1] for _ in range(2)]
        assert [a.split(":")[0] for a in addresses] == ["grpc", "tcp", "unix"], addresses
        runs = []
        for address in addresses:
            env = gymwire.RemoteEnv(address)
            obs, _ = env.reset(seed=4)
            runs.append([obs.tobytes()] + [env.step(np.array([0.3, -0.2], np.float32))[0].tobytes() for _ in range(5)])
            env.close()
        assert runs[1] == runs[0] and runs[2] == runs[0]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_framed_with_zenoh_is_a_usage_error() -> None:
    exe = Path(sys.executable).with_name("gymwire-serve")
    out = subprocess.run([str(exe), "Pendulum-v1", "--transport", "zenoh", "--framed", "tcp://127.0.0.1:0"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--framed with --transport zenoh" in out.stderr, out.stderr


def test_the_package_runs_without_grpcio() -> None:
    """grpcio is a test dependency only: serving, stepping, the zenoh worker's module and the
    errors work with it unimportable."""
    code = (
        "import sys; sys.modules['grpc'] = None\n"
        "import gymwire, gymwire.server, gymwire.zenoh_worker\n"
        "from gymwire.server import serve\n"
        "with serve('CartPole-v1') as s:\n"
        "    env = gymwire.RemoteEnv(s.address)\n"
        "    env.reset(seed=0)\n"
        "    assert env.step(1)[1] == 1.0\n"
        "    try:\n"
        "        env.step(5)\n"
        "    except gymwire.errors.InvalidArgument as e:\n"
        "        assert e.code == gymwire.errors.StatusCode.INVALID_ARGUMENT\n"
        "    else:\n"
        "        raise AssertionError('action 5 of Discrete(2) was accepted')\n"
        "    env.close()\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_bad_framed_endpoints_are_clear_errors(tmp_path: Path) -> None:
    from gymwire.errors import InvalidArgument
    from gymwire.server import serve

    with pytest.raises(InvalidArgument, match="udp://127.0.0.1:1"):
        serve("CartPole-v1", framed=["udp://127.0.0.1:1"])
    # The second endpoint cannot be bound: serve fails and the first one is not left listening.
    with pytest.raises(OSError, match="nowhere"):
        serve("CartPole-v1", framed=[f"unix:{tmp_path / 'ok.sock'}", f"unix:{tmp_path / 'nowhere' / 'x.sock'}"])
    assert not (tmp_path / "ok.sock").exists() or _refuses(tmp_path / "ok.sock")


def _refuses(path: Path) -> bool:
    import socket

    s = socket.socket(socket.AF_UNIX)
    try:
        s.connect(str(path))
    except OSError:
        return True
    finally:
        s.close()
    return False
