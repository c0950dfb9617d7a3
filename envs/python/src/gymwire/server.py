"""Serve any Gymnasium env over the gymwire protocol, with grpcio or as a zenoh worker.

``gymwire-serve ENV [--kwargs JSON] [--num-envs N] [--listen 127.0.0.1:PORT]`` where ENV is a
registered Gymnasium id (``Reacher-v5``, ``gymwire/Reacher3Link-v0``), ``module:EnvId`` (the
module is imported first so it can register its envs — Gymnasium 1.x has no plugin entry points),
or ``module:Class`` (a ``gymnasium.Env`` subclass, made with the kwargs).

``--tls-cert``/``--tls-key`` serve TLS, ``--tls-client-ca`` requires client certificates,
``--token-file`` requires a bearer token (see :mod:`gymwire.auth`); a plaintext server on a
non-loopback address is refused unless ``--insecure``.

``--transport zenoh [--namespace NS] [--worker-id ID] [--connect EP]... [--listen EP]...`` serves
the env as a zenoh worker instead (see :mod:`gymwire.zenoh_worker`). Both transports answer with
the same :class:`gymwire.service.EnvHandler`.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from gymwire import auth, zenoh_worker
from gymwire.errors import GymwireError, InvalidArgument
from gymwire.service import EnvHandler, EnvSource, env_spec_pb
from gymwire.session import ServerOptions
from gymwire.v1 import env_pb2, service_pb2, service_pb2_grpc
from gymwire.zenoh_worker import ZENOH_REFUSES_GRPC_SECURITY

__all__ = ["SERVICE_NAME", "EnvServicer", "EnvSource", "env_spec_pb", "main", "serve"]

SERVICE_NAME = "gymwire.v1.EnvService"


class EnvServicer(service_pb2_grpc.EnvServiceServicer):
    """``gymwire.v1.EnvService`` over gRPC: each RPC is :class:`gymwire.service.EnvHandler`'s call
    of the same name, its errors aborted as statuses."""

    def __init__(self, source: EnvSource, options: ServerOptions) -> None:
        self.handler = EnvHandler(source, options)
        self.source = source
        self.options = options
        self.closing = self.handler.closing

    def Handshake(self, request: env_pb2.HandshakeRequest, context: grpc.ServicerContext) -> env_pb2.HandshakeResponse:
        try:
            return self.handler.handshake(request)
        except GymwireError as e:
            context.abort(e.code, str(e))

    def Session(
        self, request_iterator: Iterator[service_pb2.SessionRequest], context: grpc.ServicerContext
    ) -> Iterator[service_pb2.SessionResponse]:
        try:
            yield from self.handler.session(request_iterator)
        except GymwireError as e:
            context.abort(e.code, str(e))

    def OpenSession(self, request: env_pb2.OpenRequest, context: grpc.ServicerContext) -> env_pb2.OpenResponse:
        try:
            return self.handler.open_session(request)
        except GymwireError as e:
            context.abort(e.code, str(e))

    def Call(self, request: service_pb2.CallRequest, context: grpc.ServicerContext) -> service_pb2.SessionResponse:
        try:
            return self.handler.call(request)
        except GymwireError as e:
            context.abort(e.code, str(e))

    def CloseSession(self, request: service_pb2.CloseSessionRequest, context: grpc.ServicerContext) -> service_pb2.CloseSessionResponse:
        try:
            return self.handler.close_session(request)
        except GymwireError as e:
            context.abort(e.code, str(e))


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
    p.add_argument("--transport", choices=("grpc", "zenoh"), default="grpc",
                   help="serve gRPC (default), or be a zenoh worker (needs the 'zenoh' extra)")
    p.add_argument("--kwargs", default="{}", help="JSON object of keyword arguments for gymnasium.make")
    p.add_argument("--num-envs", type=int, default=1, help="env instances per session by default")
    p.add_argument("--max-num-envs", type=int, default=256, help="most instances one session may ask for")
    p.add_argument("--listen", action="append", metavar="ADDRESS",
                   help="gRPC: HOST:PORT (default 127.0.0.1:50051; port 0 picks a free one); zenoh: an endpoint to "
                        "listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--action-bounds", choices=("reject", "clip"), default="reject",
                   help="what per-step calls do with out-of-bounds actions")
    p.add_argument("--max-message-bytes", type=int, default=64 << 20, help="largest message accepted")
    p.add_argument("--max-sessions", type=int, default=64, help="most sessions open at once")
    p.add_argument("--stop-on-stdin-eof", action="store_true",
                   help="stop when standard input closes: a parent that starts the server for itself (gcl's "
                        "spawn: addresses) keeps the pipe open, so the server ends with it, even after a SIGKILL")
    sec = p.add_argument_group("authentication and TLS (gRPC only)")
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
    zen = p.add_argument_group("zenoh (with --transport zenoh; flags as `gymwire serve --zenoh` takes them)")
    zen.add_argument("--namespace", help="the key space's namespace: gymwire/<namespace>/<env>/<worker> "
                                         "(default: default)")
    zen.add_argument("--worker-id", help="this worker's id (default: host name and process id)")
    zen.add_argument("--connect", action="append", metavar="ENDPOINT",
                     help="a zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; default "
                          "GYMWIRE_ZENOH_CONNECT). With endpoints and no config file, multicast scouting is off")
    zen.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", help="the same as --listen (repeatable)")
    zen.add_argument("--zenoh-config", metavar="FILE",
                     help="a zenoh config file (JSON5; default GYMWIRE_ZENOH_CONFIG); the flags apply on top of it")
    zen.add_argument("--zenoh-mode", choices=("peer", "client", "router"),
                     help="the zenoh session's mode (default GYMWIRE_ZENOH_MODE, else peer)")
    args = p.parse_args(argv)
    if args.transport == "zenoh":
        # As `gymwire serve --zenoh`: these secure or open a gRPC port, which a worker does not have.
        grpc_only = [f for f, v in (("--tls-cert", args.tls_cert), ("--tls-key", args.tls_key),
                                    ("--tls-client-ca", args.tls_client_ca), ("--token-file", args.token_file),
                                    ("--insecure", args.insecure or None)) if v is not None]
        if grpc_only:
            p.error(f"{', '.join(grpc_only)} with --transport zenoh: {ZENOH_REFUSES_GRPC_SECURITY}")
        args.listen = [*(args.listen or []), *(args.zenoh_listen or [])]
        args.namespace = "default" if args.namespace is None else args.namespace
        return args
    zenoh_only = [f for f, v in (("--namespace", args.namespace), ("--worker-id", args.worker_id),
                                 ("--connect", args.connect), ("--zenoh-listen", args.zenoh_listen),
                                 ("--zenoh-config", args.zenoh_config), ("--zenoh-mode", args.zenoh_mode))
                  if v is not None]
    if zenoh_only:
        p.error(f"{', '.join(zenoh_only)} only apply with --transport zenoh")
    if args.listen is not None and len(args.listen) > 1:
        p.error("--listen takes one HOST:PORT with the gRPC transport")
    args.listen = "127.0.0.1:50051" if args.listen is None else args.listen[0]
    # Incomplete TLS settings are usage errors (exit 2, with the usage line), not silent plaintext.
    if args.tls_cert is not None and args.tls_key is None:
        p.error("--tls-cert needs --tls-key (the private key of the certificate)")
    if args.tls_key is not None and args.tls_cert is None:
        p.error("--tls-key needs --tls-cert (the certificate chain the key belongs to)")
    if args.tls_client_ca is not None and args.tls_cert is None:
        p.error("--tls-client-ca needs --tls-cert and --tls-key: mutual TLS is TLS with the server's own "
                "certificate, plus client certificates")
    return args


def _wait_for_stop(stop_on_stdin_eof: bool) -> None:
    """Blocks until SIGINT or SIGTERM (or, with ``stop_on_stdin_eof``, the end of stdin)."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if stop_on_stdin_eof:
        def watch_stdin() -> None:
            # read() returns at EOF: the parent closed the pipe or died.
            while sys.stdin.buffer.read(4096):
                pass
            stop.set()
        threading.Thread(target=watch_stdin, name="gymwire-stdin-watch", daemon=True).start()
    stop.wait()


def _main_zenoh(args: argparse.Namespace, opts: ServerOptions) -> int:
    """``gymwire-serve ENV --transport zenoh``: a worker until SIGINT/SIGTERM."""
    # Where a flag is not given, GYMWIRE_ZENOH_* as the Rust tools read them.
    env = zenoh_worker.ZenohOptions.from_env()
    zopts = zenoh_worker.ZenohOptions(config_file=args.zenoh_config or env.config_file,
                                      connect=args.connect or env.connect, listen=args.listen,
                                      mode=args.zenoh_mode or env.mode)
    try:
        worker = zenoh_worker.serve_zenoh(args.env, args.namespace, args.worker_id, zopts, opts)
    except InvalidArgument as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (GymwireError, OSError, RuntimeError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    # Scripts and tests read these lines to learn the keys; the form is `gymwire serve --zenoh`'s.
    for k in worker.keys:
        print(f"gymwire: serving on zenoh:{k}", flush=True)
    _wait_for_stop(args.stop_on_stdin_eof)
    _shutdown_watchdog()
    worker.stop(grace=5)
    print("gymwire-serve: stopped", file=sys.stderr)
    return 0


def _shutdown_watchdog(after: float = 15.0) -> None:
    """Makes sure a stopping server exits. A zenoh worker's stop has, rarely, not returned (a
    test saw it twice), and a gRPC server once outlived its 5 s grace by 30 s after a client
    vanished, both undiagnosed: past ``after`` seconds this prints every thread's stack (the
    diagnosis) and exits. A Python thread does it if it can get the GIL; faulthandler's own
    thread, which needs none, exits with status 1 five seconds later if even that could not."""
    import faulthandler
    import os

    faulthandler.dump_traceback_later(after + 5.0, exit=True)

    def watch() -> None:
        time.sleep(after)
        print(f"gymwire-serve: the server did not stop within {after:.0f} s; its threads:", file=sys.stderr)
        faulthandler.dump_traceback(all_threads=True)
        print("gymwire-serve: stopped (forced)", file=sys.stderr, flush=True)
        os._exit(0)

    threading.Thread(target=watch, name="gymwire-shutdown-watchdog", daemon=True).start()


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
    if args.transport == "zenoh":
        return _main_zenoh(args, ServerOptions(
            num_envs=max(1, args.num_envs), max_num_envs=max(args.max_num_envs, args.num_envs),
            action_bounds=args.action_bounds, max_message_bytes=args.max_message_bytes,
            max_sessions=args.max_sessions, env_kwargs=kwargs))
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
    _wait_for_stop(args.stop_on_stdin_eof)
    _shutdown_watchdog()
    servicer.closing.set()
    server.stop(grace=5).wait()
    print("gymwire-serve: stopped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
