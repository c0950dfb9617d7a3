"""Serve a Gymnasium env as a zenoh worker, wire-compatible with ``bridge/src/zenoh_transport/``.

A worker serving env ``ENV`` declares the liveliness token ``gymwire/<namespace>/<ENV>/<worker>``
(an env id's ``/`` written ``~``, since a key chunk cannot hold one) and answers queries on
``<that key>/<op>``:

======== ======================== ==========================
op       query payload            reply payload
======== ======================== ==========================
handshake ``HandshakeRequest``    ``HandshakeResponse``
open     ``OpenRequest``          ``OpenResponse``
call     ``CallRequest``          ``SessionResponse``
close    ``CloseSessionRequest``  ``CloseSessionResponse``
======== ======================== ==========================

Payloads are protobuf encodings of ``gymwire.v1``; a failure is a zenoh error reply whose payload
is an encoded ``gymwire.v1.Status``, with encoding ``application/protobuf``. Each query is
answered by the core's service (:func:`gymwire.service.make_service`), the gRPC server's own, so
sessions, limits and idle expiry behave exactly as over gRPC.

``eclipse-zenoh`` is an optional dependency (``pip install 'gymwire[zenoh]'``), imported only
when a worker starts, so the gRPC server runs without it.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
from concurrent import futures
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

from gymwire import _core
from gymwire.adapter import EnvSource
from gymwire.errors import GymwireError, InvalidArgument, Unavailable, from_status
from gymwire.service import ServerOptions, make_service, start_workers
from gymwire.v1 import service_pb2
from gymwire.workers import WorkerPool

#: The first chunk of every gymwire key.
KEY_ROOT = "gymwire"
#: Why a worker refuses the gRPC security settings (the Rust worker's words).
ZENOH_REFUSES_GRPC_SECURITY = (
    "--tls-*/--token-file secure the gRPC port; a zenoh worker's links are secured by zenoh's own TLS and "
    "access control (--zenoh-config)"
)

_UNKNOWN = 2  # grpc.StatusCode.UNKNOWN, what grpc sends for an exception that is not a status
_log = logging.getLogger(__name__)


def import_zenoh() -> ModuleType:
    """``zenoh``, checked to be the 1.x API this module is written against.

    Raises:
        ImportError: eclipse-zenoh is missing or not 1.x; the message says what to install.
    """
    from importlib import metadata

    hint = "install it with pip install 'gymwire[zenoh]' (or eclipse-zenoh>=1.10,<2)"
    try:
        import zenoh
    except ImportError as e:
        raise ImportError(f"the zenoh transport needs the eclipse-zenoh package ({e}); {hint}") from None
    try:
        version = metadata.version("eclipse-zenoh")
    except metadata.PackageNotFoundError:
        version = None  # a build from source; trust it
    if version is not None and not version.startswith("1."):
        raise ImportError(f"the zenoh transport needs eclipse-zenoh 1.x, found {version}; {hint}")
    return zenoh


def env_chunk(env_id: str) -> str:
    """An env id as one key chunk: ``/`` becomes ``~``."""
    return env_id.replace("/", "~")


def env_from_chunk(chunk: str) -> str:
    """The env id a key chunk stands for."""
    return chunk.replace("~", "/")


def worker_key(namespace: str, env_id: str, worker: str) -> str:
    """``gymwire/<namespace>/<env chunk>/<worker>``, checked as Rust's ``worker_key`` checks it.

    Raises:
        InvalidArgument: a part is empty or holds a wildcard (``* $ ? #``), or the namespace or
            worker id holds a ``/``.
    """
    for what, v in (("namespace", namespace), ("env id", env_id), ("worker id", worker)):
        if not v or any(c in v for c in "*$?#") or (what != "env id" and "/" in v):
            raise InvalidArgument(
                f"{what} {v!r} cannot be a zenoh key chunk: expected a non-empty name without / * $ ? #"
            )
    return f"{KEY_ROOT}/{namespace}/{env_chunk(env_id)}/{worker}"


def default_worker_id() -> str:
    """``<host name>-<pid>``, as ``gymwire serve --zenoh`` makes it (``/etc/hostname``, with the
    characters a key chunk cannot hold replaced by ``_``)."""
    try:
        with open("/etc/hostname", encoding="utf-8") as f:
            host = f.read().strip()
    except OSError:
        host = ""
    # Rust falls back to "host"; the OS's name is better where there is no /etc/hostname (macOS).
    host = host or socket.gethostname().strip() or "host"
    for c in "/*$?#":
        host = host.replace(c, "_")
    return f"{host}-{os.getpid()}"


@dataclass
class ZenohOptions:
    """How to join the zenoh network (the twin of Rust's ``ZenohOptions``).

    Attributes:
        config_file: a zenoh config file (JSON5); the other fields are applied on top of it.
        connect: endpoints to connect to, e.g. ``tcp/127.0.0.1:7447`` (a router, or a peer).
        listen: endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``.
        mode: ``peer`` (zenoh's default), ``client`` or ``router``.
    """

    config_file: str | None = None
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    mode: str | None = None

    @classmethod
    def from_env(cls) -> ZenohOptions:
        """``GYMWIRE_ZENOH_CONFIG``, ``GYMWIRE_ZENOH_CONNECT`` (comma-separated) and
        ``GYMWIRE_ZENOH_MODE``, read as the Rust tools read them."""
        def var(k: str) -> str | None:
            return (os.environ.get(k) or "").strip() or None

        connect = var("GYMWIRE_ZENOH_CONNECT")
        return cls(config_file=var("GYMWIRE_ZENOH_CONFIG"),
                   connect=[e.strip() for e in connect.split(",") if e.strip()] if connect else [],
                   mode=var("GYMWIRE_ZENOH_MODE"))

    def to_config(self, zenoh: ModuleType | None = None) -> Any:
        """The ``zenoh.Config``. With explicit endpoints and no config file, multicast scouting
        is off: the endpoints say where the network is, and scouting would join whatever else is
        on the LAN.

        Raises:
            InvalidArgument: an unknown mode, an endpoint that is not ``proto/address``, or a
                config (file or value) zenoh refuses.
        """
        zenoh = zenoh or import_zenoh()
        if self.mode is not None and self.mode not in ("peer", "client", "router"):
            raise InvalidArgument(f"zenoh mode {self.mode!r}: expected peer, client or router")
        for e in (*self.connect, *self.listen):
            if "/" not in e:
                raise InvalidArgument(f"zenoh endpoint {e!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
        try:
            c = zenoh.Config() if self.config_file is None else zenoh.Config.from_file(self.config_file)
        except Exception as e:  # noqa: BLE001 - zenoh raises its own ZError for a bad file
            raise InvalidArgument(f"zenoh config {self.config_file}: {e}") from None
        settings: list[tuple[str, str, str]] = []
        if self.mode is not None:
            settings.append(("--zenoh-mode", "mode", json.dumps(self.mode)))
        if self.connect:
            settings.append(("--connect", "connect/endpoints", json.dumps(self.connect)))
        if self.listen:
            settings.append(("--listen", "listen/endpoints", json.dumps(self.listen)))
        if self.config_file is None and (self.connect or self.listen):
            settings.append(("scouting", "scouting/multicast/enabled", "false"))
        for what, key, value in settings:
            try:
                c.insert_json5(key, value)
            except Exception as e:  # noqa: BLE001 - ZError
                raise InvalidArgument(f"{what}: zenoh refuses {key} = {value}: {e}") from None
        return c


def answer(service: _core.Service, op: str, env_id: str, payload: bytes) -> bytes:
    """Answers one query with the core's service: decodes by ``op``, calls it, encodes the reply.

    ``env_id`` (from the query's key) fills an empty ``env_id`` of a handshake or open, so a
    client may leave it out, as the Rust worker allows.

    Raises:
        GymwireError: the call failed (UNIMPLEMENTED for an unknown op, INVALID_ARGUMENT for an
            undecodable payload, RESOURCE_EXHAUSTED for one over ``max_message_bytes``).
    """
    try:
        return service.answer(op, env_id, payload)
    except _core.TransportError as e:
        code, message = e.args
        raise from_status(code, message) from None


def status_bytes(code: int, message: str) -> bytes:
    """An encoded ``gymwire.v1.Status``: the payload of an error reply."""
    return service_pb2.Status(code=code, message=message).SerializeToString()


class ZenohWorker:
    """A running worker: a liveliness token per env and one queryable, answered by ``service``.

    Queries are answered in a thread pool (a rollout blocks its thread for as long as it runs),
    never in zenoh's callback thread, so one long call does not hold up the others.

    Args:
        service: answers the calls (the core's service, as over gRPC).
        namespace: the key space's namespace.
        worker: this worker's id.
        options: how to join the network.
        max_workers: threads answering queries at once (default 72: the default session limit
            plus 8 for the calls beside them).

    Raises:
        InvalidArgument: a bad key chunk or zenoh config.
        ImportError: eclipse-zenoh is missing.
        OSError: zenoh cannot open the session (e.g. a listen endpoint is taken).
    """

    def __init__(
        self,
        service: _core.Service,
        namespace: str = "default",
        worker: str | None = None,
        options: ZenohOptions | None = None,
        max_workers: int | None = None,
    ) -> None:
        self.service = service
        # The worker processes hosting the instances (closed after the service), if any.
        self.workers: WorkerPool | None = None
        self.worker = worker or default_worker_id()
        # Checked before zenoh is imported or a session opened: a bad name is a usage error.
        self.keys = [worker_key(namespace, service.id, self.worker)]
        zenoh = import_zenoh()
        config = (options or ZenohOptions()).to_config(zenoh)
        # Error replies say they are a protobuf Status: zenoh's own errors (a query timing out)
        # are zenoh/string, and the Rust client tells the two apart by this encoding.
        self._status_encoding = zenoh.Encoding.APPLICATION_PROTOBUF
        try:
            self._session = zenoh.open(config)
        except Exception as e:  # noqa: BLE001 - ZError: a taken port, an unreachable endpoint
            raise OSError(f"cannot open a zenoh session: {e}") from None
        self._pool = futures.ThreadPoolExecutor(
            max_workers=max_workers or 72, thread_name_prefix="gymwire-zenoh"
        )
        self._inflight: set[futures.Future[None]] = set()
        self._lock = threading.Lock()
        self._stopped = False
        try:
            self._tokens = [self._session.liveliness().declare_token(k) for k in self.keys]
            self._queryable = self._session.declare_queryable(f"{KEY_ROOT}/{namespace}/*/{self.worker}/*",
                                                              self._on_query)
        except BaseException:
            self._session.close()
            self._pool.shutdown(wait=False)
            raise

    def _on_query(self, query: Any) -> None:
        # zenoh's callback thread: hand the query over and return at once.
        with self._lock:
            fut = None if self._stopped else self._pool.submit(self._answer, query)
            if fut is not None:
                self._inflight.add(fut)
        if fut is None:
            self._reply(query, None, Unavailable("the server is shutting down"))
        else:
            # Outside the lock: a future that is already done runs _done at once, in this thread.
            fut.add_done_callback(self._done)

    def _done(self, fut: futures.Future[None]) -> None:
        with self._lock:
            self._inflight.discard(fut)

    def _answer(self, query: Any) -> None:
        key = str(query.key_expr)
        chunks = key.split("/")
        # gymwire/<namespace>/<env>/<worker>/<op>
        op, env_id = chunks[-1], env_from_chunk(chunks[-3]) if len(chunks) >= 3 else ""
        payload = query.payload
        try:
            out = answer(self.service, op, env_id, payload.to_bytes() if payload is not None else b"")
        except Exception as e:  # noqa: BLE001 - every failure goes back as a status
            self._reply(query, None, e)
        else:
            self._reply(query, out, None)

    def _reply(self, query: Any, out: bytes | None, err: BaseException | None) -> None:
        try:
            if err is None:
                query.reply(query.key_expr, out)
            elif isinstance(err, GymwireError):
                query.reply_err(status_bytes(int(err.code), str(err)), encoding=self._status_encoding)
            else:
                _log.error("zenoh query %s failed", query.key_expr, exc_info=err)
                query.reply_err(status_bytes(_UNKNOWN, f"Exception calling application: {type(err).__name__}: {err}"),
                                encoding=self._status_encoding)
        except Exception as e:  # noqa: BLE001 - the querier may be gone; nothing to tell it
            _log.warning("zenoh reply to %s failed: %s", query.key_expr, e)
        finally:
            # The final reply goes out when the query is dropped; Python's finalizer may run late.
            query.drop()

    def stop(self, grace: float = 5.0) -> None:
        """Undeclares the tokens (clients stop finding the worker) and the queryable, lets calls
        in flight finish for up to ``grace`` seconds, and closes the session (idempotent)."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            inflight = list(self._inflight)
        self.service.begin_shutdown()
        for t in self._tokens:
            t.undeclare()
        self._queryable.undeclare()
        futures.wait(inflight, timeout=grace)
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._session.close()
        if self.workers is not None:
            self.workers.close()

    def __enter__(self) -> ZenohWorker:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def serve_zenoh(
    env: str,
    namespace: str = "default",
    worker: str | None = None,
    zenoh_options: ZenohOptions | None = None,
    options: ServerOptions | None = None,
) -> ZenohWorker:
    """Starts a zenoh worker serving ``env`` in background threads (the twin of
    :func:`gymwire.server.serve`): it returns once the tokens and the queryable are declared;
    ``stop()`` it when done.

    Args:
        env: the env (see :mod:`gymwire.server`).
        namespace: the key space's namespace.
        worker: the worker id; default ``<host name>-<pid>``.
        zenoh_options: how to join the network.
        options: limits and policies; the TLS and token fields must be unset (zenoh's links are
            secured by zenoh's own TLS and access control, in its config).

    Raises:
        InvalidArgument: TLS or token options, a bad key chunk, or a bad zenoh config.
        NotFound: the env cannot be resolved.
        ImportError: eclipse-zenoh is missing.
        OSError: zenoh cannot open the session.
    """
    opts = options or ServerOptions()
    if opts.tls_cert or opts.tls_key or opts.tls_client_ca or opts.token is not None:
        raise InvalidArgument(ZENOH_REFUSES_GRPC_SECURITY)
    # Names and config are checked before the env is made (a MuJoCo probe instance costs
    # seconds); the env id is known, and checked, only once the env is resolved.
    worker = worker or default_worker_id()
    worker_key(namespace, "env", worker)
    (zenoh_options or ZenohOptions()).to_config()
    source = EnvSource(env, opts.env_kwargs)
    workers = start_workers(env, opts)
    try:
        service = make_service(source, opts, workers)
        zworker = ZenohWorker(service, namespace, worker, zenoh_options, max_workers=opts.max_sessions + 8)
    except BaseException:
        if workers is not None:
            workers.close()
        raise
    zworker.workers = workers
    return zworker
