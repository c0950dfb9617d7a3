"""The committed stubs are what grpcio-tools makes of the schema, and ``gymwire-serve`` works as a
user runs it: one command, the port printed, a clean stop on SIGTERM, clear errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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
