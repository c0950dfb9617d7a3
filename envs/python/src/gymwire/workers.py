"""Worker processes for a server that steps its instances in parallel.

``gymwire-serve ENV --num-envs N`` (``vectorization_mode="async"``, the default when N > 1)
hosts every instance in a worker process of its own, as Gymnasium's ``AsyncVectorEnv`` does: a
Python env holds the GIL, so instances in one process cannot step at the same time. Each worker
is ``python -m gymwire.workers``: the same env, served by the Rust core on the framed path over a
Unix socket in a private directory. The server's core connects one instance to each idle worker
(a new one is started when none is idle) and starts every instance's step before it waits for
any, so a batch takes about as long as its slowest step. Seeds and results are those of
stepping the instances one after the other: each instance is its own env, reset with its own
seed, wherever it runs.

A worker ends when the server closes its standard input (or dies: the pipe closes with it); it
ignores SIGINT, which a terminal sends the whole process group, so that the server stops first
and the workers after it. Its standard error is the server's: an env's traceback shows in the
server's log.
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any

from gymwire.errors import EnvFailure, InvalidArgument

__all__ = ["WorkerPool", "main"]

_READY = "gymwire-worker: ready "


class WorkerPool:
    """The worker processes of one server (see the module docs).

    Args:
        env: the ENV argument, as the server resolved it.
        kwargs: the env's keyword arguments (sent to the workers as JSON).
        max_message_bytes: the server's message limit, which the workers take too.
        size: workers started at once, before the server opens (``num_envs``).
        start_timeout: seconds a worker may take to make its env and start serving.

    Attributes:
        endpoints: the first ``size`` workers' ``unix:PATH`` endpoints.

    Raises:
        InvalidArgument: ``kwargs`` that JSON cannot carry.
        EnvFailure: a worker could not make the env or start serving (see :meth:`start`).
    """

    def __init__(self, env: str, kwargs: dict[str, Any], max_message_bytes: int, size: int,
                 start_timeout: float = 120.0) -> None:
        try:
            self._kwargs = json.dumps(kwargs)
        except (TypeError, ValueError) as e:
            raise InvalidArgument(
                f"worker processes make the env from JSON keyword arguments, and these are not JSON ({e}); "
                "serve with vectorization_mode='sync' to keep the instances in this process"
            ) from None
        self._env = env
        self._max_message_bytes = max_message_bytes
        self._start_timeout = start_timeout
        self._dir = tempfile.mkdtemp(prefix="gymwire-workers-")
        self._procs: list[subprocess.Popen[bytes]] = []
        self._lock = threading.Lock()
        self._next = 0
        self._closed = False
        try:
            self.endpoints: list[str] = self.start(size)
        except BaseException:
            self.close()
            raise

    @property
    def pids(self) -> list[int]:
        """The process ids of the workers started so far."""
        with self._lock:
            return [p.pid for p in self._procs]

    def start(self, n: int) -> list[str]:
        """Starts ``n`` workers at once; returns their endpoints (``unix:PATH``) once all serve.

        Raises:
            EnvFailure: a worker exited or did not become ready in time (its own error is in the
                server's log, above); the workers started by this call are stopped.
        """
        launched: list[tuple[subprocess.Popen[bytes], str]] = []
        with self._lock:
            if self._closed:
                raise EnvFailure("the server's worker processes are shut down")
            for _ in range(n):
                path = os.path.join(self._dir, f"w{self._next}.sock")
                self._next += 1
                launched.append((self._launch(path), path))
                self._procs.append(launched[-1][0])
        try:
            return [self._ready(proc, path) for proc, path in launched]
        except BaseException:
            for proc, _ in launched:
                _end(proc, 0.0)
            raise

    def spawn(self) -> str:
        """One more worker (the core calls this when no worker is idle)."""
        return self.start(1)[0]

    def _launch(self, path: str) -> subprocess.Popen[bytes]:
        cmd = [sys.executable, "-m", "gymwire.workers", self._env, "--kwargs", self._kwargs,
               "--socket", path, "--max-message-bytes", str(self._max_message_bytes)]
        # The workers resolve ENV as this process did: the same module search path.
        environ = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=environ)

    def _ready(self, proc: subprocess.Popen[bytes], path: str) -> str:
        assert proc.stdout is not None
        deadline = time.monotonic() + self._start_timeout
        with selectors.DefaultSelector() as sel:
            sel.register(proc.stdout, selectors.EVENT_READ)
            line = b""
            while not line.endswith(b"\n"):
                left = deadline - time.monotonic()
                if left <= 0 or not sel.select(left):
                    raise EnvFailure(
                        f"a worker process for {self._env} (pid {proc.pid}) did not start serving within "
                        f"{self._start_timeout:.0f} s"
                    )
                chunk = os.read(proc.stdout.fileno(), 4096)
                if not chunk:
                    code = proc.wait()
                    raise EnvFailure(
                        f"a worker process for {self._env} exited with status {code} before it served; "
                        "its error is in the log above"
                    )
                line += chunk
        text = line.decode(errors="replace").strip()
        if not text.startswith(_READY):
            raise EnvFailure(f"a worker process for {self._env} said {text!r} instead of being ready")
        proc.stdout.close()
        return text[len(_READY):]

    def close(self, grace: float = 5.0) -> None:
        """Stops every worker: their input closes, and those still running after ``grace``
        seconds are killed (idempotent)."""
        with self._lock:
            self._closed = True
            procs, self._procs = self._procs, []
        for p in procs:
            if p.stdin is not None:
                try:
                    p.stdin.close()
                except OSError:
                    pass
        deadline = time.monotonic() + grace
        for p in procs:
            _end(p, max(0.0, deadline - time.monotonic()))
        shutil.rmtree(self._dir, ignore_errors=True)


def _end(proc: subprocess.Popen[bytes], grace: float) -> None:
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def main(argv: list[str] | None = None) -> int:
    """``python -m gymwire.workers ENV --socket PATH``: one worker (see the module docs)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    p = argparse.ArgumentParser(prog="python -m gymwire.workers", description="a gymwire server's worker process")
    p.add_argument("env")
    p.add_argument("--kwargs", default="{}")
    p.add_argument("--socket", required=True)
    p.add_argument("--max-message-bytes", type=int, default=64 << 20)
    args = p.parse_args(argv)
    from gymwire.adapter import EnvSource
    from gymwire.service import ServerOptions, make_service

    try:
        source = EnvSource(args.env, json.loads(args.kwargs))
        # One instance at a time; the server decides when a session ends, so a worker's own
        # session never expires, and the server has checked (or clipped) every action.
        opts = ServerOptions(max_num_envs=1, max_sessions=4, session_idle_timeout=10.0 * 365 * 86400,
                             max_message_bytes=args.max_message_bytes)
        server = make_service(source, opts).serve(None, [f"unix:{args.socket}"])
    except Exception as e:  # noqa: BLE001 - the server reports the exit; this says why
        print(f"gymwire-worker: error: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        return 1
    print(f"{_READY}{server.framed[0]}", flush=True)
    # The server stops reading stdout now; what the env prints goes to the server's log.
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    while sys.stdin.buffer.read(4096):
        pass
    server.stop(1.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
