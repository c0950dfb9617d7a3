"""Fixtures: gymwire servers started in-process on a free loopback port."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from gymwire.server import ServerOptions, serve  # noqa: E402


@contextmanager
def running(env: str, **options: object) -> Iterator[str]:
    """Serves ``env`` on 127.0.0.1 with a free port; yields ``grpc://127.0.0.1:PORT``."""
    server = serve(env, "127.0.0.1:0", ServerOptions(**options))  # type: ignore[arg-type]
    try:
        yield f"grpc://127.0.0.1:{server.port}"
    finally:
        server.stop(grace=1)


@pytest.fixture
def server() -> Callable[..., object]:
    """``with server("Reacher-v5") as address: ...``"""
    return running
