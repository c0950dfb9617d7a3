"""The server side: a Python env served by the Rust core's service.

:func:`make_service` puts an :class:`gymwire.adapter.EnvSource` behind ``gymwire._core.Service``,
the same service ``gymwire serve`` runs for its native envs: sessions, admission limits, idle
expiry, validation, batching, autoreset and server-side rollouts are the core's, so a Python env
behaves exactly as a Rust one over every transport. The transports are the core's too (gRPC and
the framed path, :mod:`gymwire.server`), except zenoh, whose worker (:mod:`gymwire.zenoh_worker`)
is eclipse-zenoh in Python answering each query with :meth:`Service.answer`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from gymwire import _core
from gymwire.adapter import EnvSource
from gymwire.errors import InvalidArgument
from gymwire.workers import WorkerPool

__all__ = ["ServerOptions", "make_service", "start_workers"]


@dataclass
class ServerOptions:
    """How a server behaves (the Python face of Rust's ``ServerConfig``)."""

    num_envs: int = 1
    max_num_envs: int = 256
    # "async": every instance in a worker process of its own, stepped in parallel
    # (gymwire.workers); "sync": all in this process, one after the other. None: "async" when
    # num_envs > 1, else "sync" (Gymnasium's make_vec names the modes so).
    vectorization_mode: str | None = None
    action_bounds: str = "reject"  # or "clip"
    max_message_bytes: int = 64 << 20
    max_sessions: int = 64
    session_idle_timeout: float = 600.0
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    # Transport security (see gymwire.auth). PEM bytes: with tls_cert and tls_key the server
    # speaks TLS; tls_client_ca also requires client certificates that CA signed (mutual TLS).
    tls_cert: bytes | None = None
    tls_key: bytes | None = field(default=None, repr=False)
    tls_client_ca: bytes | None = None
    # When set, every EnvService call needs metadata "authorization: Bearer <token>".
    token: str | None = field(default=None, repr=False)
    # Allows plaintext on a non-loopback address, which is otherwise refused.
    insecure: bool = False


def vectorization_mode(options: ServerOptions) -> str:
    """``options.vectorization_mode`` resolved (see :class:`ServerOptions`).

    Raises:
        InvalidArgument: a mode other than ``"async"`` and ``"sync"``.
    """
    mode = options.vectorization_mode
    if mode is None:
        return "async" if options.num_envs > 1 else "sync"
    if mode not in ("async", "sync"):
        raise InvalidArgument(f"vectorization_mode {mode!r}: expected 'async' (worker processes) or 'sync'")
    return mode


def start_workers(env: str, options: ServerOptions) -> WorkerPool | None:
    """The worker processes of an ``async`` server, ``num_envs`` of them started (``None`` for
    a ``sync`` one); the caller closes the pool after the server.

    Raises:
        InvalidArgument: a bad mode, or env kwargs JSON cannot carry.
        EnvFailure: a worker could not make the env or start serving.
    """
    if vectorization_mode(options) == "sync":
        return None
    return WorkerPool(env, options.env_kwargs, options.max_message_bytes, options.num_envs)


def make_service(source: EnvSource, options: ServerOptions, workers: WorkerPool | None = None) -> _core.Service:
    """The core's service for ``source`` with ``options``; its instances live in ``workers``
    when given (:func:`start_workers`), else in this process.

    Raises:
        InvalidArgument: an option the core refuses (an unknown ``action_bounds``, a negative
            timeout, an incomplete TLS pair, a malformed token).
    """
    if options.num_envs < 1 or options.max_num_envs < options.num_envs:
        raise InvalidArgument(
            f"num_envs = {options.num_envs}, max_num_envs = {options.max_num_envs}: "
            "expected 1 <= num_envs <= max_num_envs"
        )
    factory = source.factory
    if workers is not None:
        factory = factory.with_workers(workers.spawn, workers.endpoints, options.max_message_bytes)
    try:
        return _core.Service(
            factory,
            num_envs=options.num_envs,
            max_num_envs=options.max_num_envs,
            action_bounds=options.action_bounds,
            max_message_bytes=options.max_message_bytes,
            max_sessions=options.max_sessions,
            session_idle_timeout=options.session_idle_timeout,
            tls_cert=options.tls_cert,
            tls_key=options.tls_key,
            tls_client_ca=options.tls_client_ca,
            token=options.token,
            insecure=options.insecure,
        )
    except (ValueError, OverflowError, TypeError) as e:
        raise InvalidArgument(str(e)) from None
