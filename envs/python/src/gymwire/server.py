"""Serve any Gymnasium env over the gymwire protocol with grpcio.

``gymwire-serve ENV [--kwargs JSON] [--num-envs N] [--listen 127.0.0.1:PORT]`` where ENV is a
registered Gymnasium id (``Reacher-v5``, ``gymwire/Reacher3Link-v0``), ``module:EnvId`` (the
module is imported first so it can register its envs — Gymnasium 1.x has no plugin entry points),
or ``module:Class`` (a ``gymnasium.Env`` subclass, made with the kwargs).

``--tls-cert``/``--tls-key`` serve TLS, ``--tls-client-ca`` requires client certificates,
``--token-file`` requires a bearer token (see :mod:`gymwire.auth`); a plaintext server on a
non-loopback address is refused unless ``--insecure``.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from typing import Any

import grpc
import gymnasium as gym
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

import gymwire
from gymwire import auth, codec
from gymwire.errors import EnvFailure, FailedPrecondition, GymwireError, InvalidArgument, NotFound, ResourceExhausted
from gymwire.session import PROTOCOL_VERSION, ServerOptions, Session, supports_state
from gymwire.v1 import env_pb2, service_pb2, service_pb2_grpc

SERVICE_NAME = "gymwire.v1.EnvService"


class EnvSource:
    """Resolves the ENV argument once and makes instances of it.

    Args:
        env: a registered id, ``module:EnvId`` or ``module:Class``.
        kwargs: passed to every ``gymnasium.make``.

    Raises:
        NotFound: the id or class does not exist; the message names close matches.
    """

    def __init__(self, env: str, kwargs: dict[str, Any] | None = None) -> None:
        self.kwargs = dict(kwargs or {})
        target: str | gym.envs.registration.EnvSpec = env
        if ":" in env:
            module_name, name = env.rsplit(":", 1)
            try:
                module = importlib.import_module(module_name)
            except ImportError as e:
                raise NotFound(f"cannot import module {module_name!r} for {env!r}: {e}") from None
            cls = getattr(module, name, None)
            if isinstance(cls, type) and issubclass(cls, gym.Env):
                # An unregistered class gets a spec of its own so gymnasium.make applies the
                # usual wrappers (order enforcing, passive checker; no time limit unless given).
                target = gym.envs.registration.EnvSpec(id=f"{module_name}:{name}", entry_point=cls)
            elif name in gym.registry:
                target = name
            else:
                raise NotFound(
                    f"{module_name!r} has no gymnasium.Env subclass {name!r} and registered no env id {name!r}"
                )
        elif env not in gym.registry:
            import difflib

            close = difflib.get_close_matches(env, list(gym.registry), n=5)
            raise NotFound(f"unknown env id {env!r}; close matches: {', '.join(close) or 'none'}")
        self.target = target
        probe = self.make(None)
        self.id: str = probe.spec.id if probe.spec is not None else env
        self.handshake_spec = env_spec_pb(probe, self.id)
        self.supports_state = supports_state(probe)
        self.render_modes = list(probe.metadata.get("render_modes", []))
        probe.close()

    def make(self, render_mode: str | None) -> gym.Env:
        """A new instance, made as ``gymnasium.make`` makes it."""
        if render_mode is not None and hasattr(self, "render_modes") and render_mode not in self.render_modes:
            raise InvalidArgument(f"render_mode {render_mode!r} is not offered; available: {self.render_modes}")
        # Only an explicit mode is passed: gymnasium.make forwards even None to the
        # constructor, and envs without rendering often take no render_mode argument.
        extra = {} if render_mode is None else {"render_mode": render_mode}
        try:
            return gym.make(self.target, **extra, **self.kwargs)
        except GymwireError:
            raise
        except Exception as e:  # noqa: BLE001 - a failing constructor becomes a status naming it
            name = self.target if isinstance(self.target, str) else self.target.id
            raise EnvFailure(f"making {name} with {self.kwargs or 'no kwargs'} failed: {type(e).__name__}: {e}") from None


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return repr(x)


def env_spec_pb(env: gym.Env, env_id: str) -> env_pb2.EnvSpec:
    """The wire spec of a made env: spaces, dt, time limit, render modes, metadata (with the
    task description of gymwire's tasks, from which a Rust agent rebuilds the true cost)."""
    u = env.unwrapped
    meta = {k: v for k, v in env.metadata.items() if k not in ("render_modes", "render_fps")}
    task = getattr(u, "task_description", None)
    if task is not None:
        meta["task"] = task() if callable(task) else task
    spec = env.spec
    out = env_pb2.EnvSpec(
        id=env_id,
        observation_space=codec.space_to_pb(env.observation_space),
        action_space=codec.space_to_pb(env.action_space),
        dt=float(getattr(u, "dt", 0.0) or 0.0),
        render_modes=list(env.metadata.get("render_modes", [])),
        render_fps=float(env.metadata.get("render_fps", 0) or 0),
        metadata_json=json.dumps(_jsonable(meta)),
        nondeterministic=bool(spec.nondeterministic) if spec is not None else False,
    )
    if spec is not None and spec.max_episode_steps is not None:
        out.max_episode_steps = int(spec.max_episode_steps)
    if spec is not None and spec.reward_threshold is not None:
        out.reward_threshold = float(spec.reward_threshold)
    return out


class EnvServicer(service_pb2_grpc.EnvServiceServicer):
    """``gymwire.v1.EnvService`` over :class:`gymwire.session.Session`."""

    def __init__(self, source: EnvSource, options: ServerOptions) -> None:
        self.source = source
        self.options = options
        self._lock = threading.Lock()
        self._open = 0
        self._unary: dict[str, tuple[Session, threading.Lock, list[float]]] = {}
        self._ids = itertools.count(1)
        self.closing = threading.Event()

    # -- shared -----------------------------------------------------------------------------

    def handshake_pb(self, env_id: str, protocol_version: int = 0) -> env_pb2.HandshakeResponse:
        if protocol_version not in (0, PROTOCOL_VERSION):
            raise FailedPrecondition(
                f"client speaks protocol version {protocol_version}, this server speaks version {PROTOCOL_VERSION}"
            )
        if env_id and env_id != self.source.id:
            raise NotFound(f"unknown env id {env_id!r}; available: {self.source.id}")
        caps = ["session", "unary", "batch", "rollout", "autoreset:next_step", "autoreset:same_step",
                "autoreset:disabled"]
        if "rgb_array" in self.source.render_modes:
            caps.append("render")
        if self.source.supports_state:
            caps.append("state")
        return env_pb2.HandshakeResponse(
            protocol_version=PROTOCOL_VERSION,
            capabilities=caps,
            spec=self.source.handshake_spec,
            num_envs=self.options.num_envs,
            max_num_envs=self.options.max_num_envs,
            action_bounds=(env_pb2.ACTION_BOUNDS_CLIP if self.options.action_bounds == "clip"
                           else env_pb2.ACTION_BOUNDS_REJECT),
            env_ids=[self.source.id],
            server=f"gymwire-python/{gymwire.__version__}",
            max_message_bytes=self.options.max_message_bytes,
        )

    def _admit(self) -> None:
        with self._lock:
            if self._open >= self.options.max_sessions:
                raise ResourceExhausted(
                    f"this server already holds {self._open} sessions, its limit; close one or retry later"
                )
            self._open += 1

    def _release(self) -> None:
        with self._lock:
            self._open -= 1

    def _open_session(self, r: env_pb2.OpenRequest) -> tuple[Session, env_pb2.OpenResponse]:
        hs = self.handshake_pb(r.env_id)
        n = r.num_envs or self.options.num_envs
        if n > self.options.max_num_envs:
            raise ResourceExhausted(
                f"asked for {n} env instances; this server allows at most {self.options.max_num_envs} per session"
            )
        session = Session(self.source.make, n, r.autoreset_mode, r.render_mode or None, self.options.action_bounds)
        hs.num_envs = n
        return session, env_pb2.OpenResponse(session_id=f"p{next(self._ids)}", handshake=hs)

    # -- rpcs -------------------------------------------------------------------------------

    def Handshake(self, request: env_pb2.HandshakeRequest, context: grpc.ServicerContext) -> env_pb2.HandshakeResponse:
        try:
            return self.handshake_pb(request.env_id, request.protocol_version)
        except GymwireError as e:
            context.abort(e.code, str(e))

    def Session(
        self, request_iterator: Iterator[service_pb2.SessionRequest], context: grpc.ServicerContext
    ) -> Iterator[service_pb2.SessionResponse]:
        try:
            self._admit()
        except GymwireError as e:
            context.abort(e.code, str(e))
        session: Session | None = None
        try:
            for req in request_iterator:
                if self.closing.is_set():
                    context.abort(grpc.StatusCode.UNAVAILABLE, "the server is shutting down")
                kind = req.WhichOneof("kind")
                try:
                    if kind == "open" and session is None:
                        session, resp = self._open_session(req.open)
                        yield service_pb2.SessionResponse(id=req.id, open=resp)
                        continue
                    if session is None:
                        raise FailedPrecondition("the session is not open; send open first")
                    yield session.handle(req)
                    if kind == "close":
                        return
                except GymwireError as e:
                    yield service_pb2.SessionResponse(id=req.id, error=service_pb2.Status(code=e.code.value[0], message=str(e)))
        finally:
            if session is not None:
                session.close()
            self._release()

    def OpenSession(self, request: env_pb2.OpenRequest, context: grpc.ServicerContext) -> env_pb2.OpenResponse:
        self._expire_idle()
        try:
            self._admit()
            try:
                session, resp = self._open_session(request)
            except BaseException:
                self._release()
                raise
        except GymwireError as e:
            context.abort(e.code, str(e))
        with self._lock:
            self._unary[resp.session_id] = (session, threading.Lock(), [time.monotonic()])
        return resp

    def Call(self, request: service_pb2.CallRequest, context: grpc.ServicerContext) -> service_pb2.SessionResponse:
        with self._lock:
            entry = self._unary.get(request.session_id)
        if entry is None:
            context.abort(
                grpc.StatusCode.NOT_FOUND,
                f"session {request.session_id!r} is not open (closed, expired after idling, or never opened)",
            )
        session, lock, last_used = entry
        kind = request.request.WhichOneof("kind")
        if kind == "open":
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "open is not allowed in Call; use OpenSession")
        try:
            with lock:
                last_used[0] = time.monotonic()
                resp = session.handle(request.request)
        except GymwireError as e:
            context.abort(e.code, str(e))
        if kind == "close":
            self._remove(request.session_id)
        return resp

    def CloseSession(self, request: service_pb2.CloseSessionRequest, context: grpc.ServicerContext) -> service_pb2.CloseSessionResponse:
        if not self._remove(request.session_id):
            context.abort(grpc.StatusCode.NOT_FOUND, f"session {request.session_id!r} is not open")
        return service_pb2.CloseSessionResponse()

    def _remove(self, sid: str) -> bool:
        with self._lock:
            entry = self._unary.pop(sid, None)
            if entry is not None:
                self._open -= 1
        if entry is not None:
            entry[0].close()
        return entry is not None

    def _expire_idle(self) -> None:
        now = time.monotonic()
        with self._lock:
            stale = [sid for sid, (_, _, t) in self._unary.items() if now - t[0] > self.options.session_idle_timeout]
        for sid in stale:
            self._remove(sid)


def serve(
    env: str,
    listen: str = "127.0.0.1:0",
    options: ServerOptions | None = None,
) -> tuple[grpc.Server, int, EnvServicer]:
    """Starts a server in background threads.

    Args:
        env: the env (see the module docstring).
        listen: ``HOST:PORT``; port 0 picks a free one.
        options: limits and policies, TLS material and the token; defaults to
            :class:`ServerOptions` (plaintext, no token).

    Returns:
        The grpc server, the bound port, and the servicer (for ``closing``).

    Raises:
        InvalidArgument: inconsistent or invalid TLS fields, an invalid token, a malformed listen
            address, or a non-loopback address without TLS and without ``insecure``.
        NotFound: the env cannot be resolved.
        OSError: the address cannot be bound.
    """
    opts = options or ServerOptions()
    # Checked before the env is made: a probe instance of a MuJoCo env costs seconds, and a
    # refused configuration should be reported at once.
    tls = auth.server_tls_from_bytes(opts.tls_cert, opts.tls_key, opts.tls_client_ca)
    auth.check_listen(listen, tls is not None, opts.insecure)
    interceptors = [] if opts.token is None else [auth.BearerTokenInterceptor(opts.token)]
    source = EnvSource(env, opts.env_kwargs)
    servicer = EnvServicer(source, opts)
    # A session stream holds a worker thread for its lifetime, so the pool is sized for the
    # session limit plus the unary and health calls beside them.
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=opts.max_sessions + 8, thread_name_prefix="gymwire"),
        interceptors=interceptors,
        options=[
            ("grpc.max_receive_message_length", opts.max_message_bytes),
            ("grpc.max_send_message_length", opts.max_message_bytes),
            ("grpc.keepalive_time_ms", 30_000),
            ("grpc.keepalive_timeout_ms", 10_000),
            ("grpc.http2.max_pings_without_data", 0),
            ("grpc.keepalive_permit_without_calls", 1),
        ],
    )
    service_pb2_grpc.add_EnvServiceServicer_to_server(servicer, server)
    health_servicer = health.HealthServicer()
    health_servicer.set(SERVICE_NAME, health_pb2.HealthCheckResponse.SERVING)
    health_servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    if tls is None:
        port = server.add_insecure_port(listen)
    else:
        try:
            port = server.add_secure_port(listen, tls.credentials())
        except RuntimeError as e:
            # grpc says "Failed to bind" both for a taken address and for a key that is not the
            # certificate's (the PEM blocks were checked above, the pairing cannot be without files).
            raise OSError(
                f"cannot listen on {listen} with TLS: {e} Either the address is in use or grpc rejected the "
                "certificate and key (is the key the one the certificate was issued for?)"
            ) from None
    if port == 0:
        raise OSError(f"cannot listen on {listen}")
    server.start()
    return server, port, servicer


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="gymwire-serve", description=__doc__.split("\n\n")[0])
    p.add_argument("env", help="a Gymnasium id, module:EnvId or module:Class")
    p.add_argument("--kwargs", default="{}", help="JSON object of keyword arguments for gymnasium.make")
    p.add_argument("--num-envs", type=int, default=1, help="env instances per session by default")
    p.add_argument("--max-num-envs", type=int, default=256, help="most instances one session may ask for")
    p.add_argument("--listen", default="127.0.0.1:50051", help="HOST:PORT; port 0 picks a free one")
    p.add_argument("--action-bounds", choices=("reject", "clip"), default="reject",
                   help="what per-step calls do with out-of-bounds actions")
    p.add_argument("--max-message-bytes", type=int, default=64 << 20, help="largest message accepted")
    p.add_argument("--max-sessions", type=int, default=64, help="most sessions open at once")
    p.add_argument("--stop-on-stdin-eof", action="store_true",
                   help="stop when standard input closes: a parent that starts the server for itself (gcl's "
                        "spawn: addresses) keeps the pipe open, so the server ends with it, even after a SIGKILL")
    sec = p.add_argument_group("authentication and TLS")
    sec.add_argument("--tls-cert", metavar="FILE", help="PEM certificate chain; with --tls-key, serve TLS (grpcs://)")
    sec.add_argument("--tls-key", metavar="FILE", help="PEM private key of --tls-cert")
    sec.add_argument("--tls-client-ca", metavar="FILE",
                     help="PEM CA certificate(s): also require client certificates it signed (mutual TLS)")
    sec.add_argument("--token-file", metavar="FILE",
                     help="require metadata 'authorization: Bearer <token>' on every call; the token is the "
                          "file's content, surrounding whitespace stripped (the health service stays open)")
    sec.add_argument("--insecure", action="store_true",
                     help="allow plaintext on a non-loopback address (refused by default: anyone on the network "
                          "could drive the env)")
    args = p.parse_args(argv)
    # Incomplete TLS settings are usage errors (exit 2, with the usage line), not silent plaintext.
    if args.tls_cert is not None and args.tls_key is None:
        p.error("--tls-cert needs --tls-key (the private key of the certificate)")
    if args.tls_key is not None and args.tls_cert is None:
        p.error("--tls-key needs --tls-cert (the certificate chain the key belongs to)")
    if args.tls_client_ca is not None and args.tls_cert is None:
        p.error("--tls-client-ca needs --tls-cert and --tls-key: mutual TLS is TLS with the server's own "
                "certificate, plus client certificates")
    return args


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``gymwire-serve``."""
    args = _parse_args(argv)
    try:
        kwargs = json.loads(args.kwargs)
        if not isinstance(kwargs, dict):
            raise ValueError("not an object")
    except ValueError as e:
        print(f"error: --kwargs must be a JSON object, e.g. '{{\"frame_skip\": 5}}': {e}", file=sys.stderr)
        return 2
    # Files, token and the listen rule are checked here, by file name, with the usage-error code;
    # serve() checks the same again for in-process callers.
    try:
        tls = None if args.tls_cert is None else auth.load_server_tls(args.tls_cert, args.tls_key, args.tls_client_ca)
        token = None if args.token_file is None else auth.read_token_file(args.token_file)
        auth.check_listen(args.listen, tls is not None, args.insecure)
    except InvalidArgument as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    opts = ServerOptions(num_envs=max(1, args.num_envs), max_num_envs=max(args.max_num_envs, args.num_envs),
                         action_bounds=args.action_bounds, max_message_bytes=args.max_message_bytes,
                         max_sessions=args.max_sessions, env_kwargs=kwargs,
                         tls_cert=tls.cert if tls else None, tls_key=tls.key if tls else None,
                         tls_client_ca=tls.client_ca if tls else None, token=token, insecure=args.insecure)
    try:
        server, port, servicer = serve(args.env, args.listen, opts)
    except (GymwireError, OSError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    host = args.listen.rsplit(":", 1)[0]
    if tls is None and args.insecure and not auth.is_loopback(auth.listen_host(args.listen) or "localhost"):
        print(f"gymwire-serve: warning: serving plaintext on {args.listen} (--insecure): anyone who can reach it "
              f"can drive the env{' and read the token' if token else ''}", file=sys.stderr)
    # Scripts and tests read this line to learn the port (and, from the scheme, whether to use TLS).
    scheme = "grpc" if tls is None else "grpcs"
    print(f"gymwire-serve: serving {servicer.source.id} on {scheme}://{host}:{port}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.stop_on_stdin_eof:
        def watch_stdin() -> None:
            # read() returns at EOF: the parent closed the pipe or died.
            while sys.stdin.buffer.read(4096):
                pass
            stop.set()
        threading.Thread(target=watch_stdin, name="gymwire-stdin-watch", daemon=True).start()
    stop.wait()
    servicer.closing.set()
    server.stop(grace=5).wait()
    print("gymwire-serve: stopped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
