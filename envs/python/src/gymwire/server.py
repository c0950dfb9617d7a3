"""Serve any Gymnasium env over the gymwire protocol: gRPC and the framed path on the Rust core,
or as a zenoh worker.

``gymwire-serve ENV [--kwargs JSON] [--num-envs N] [--listen 127.0.0.1:PORT]`` where ENV is a
registered Gymnasium id (``Reacher-v5``, ``gymwire/Reacher3Link-v0``), ``module:EnvId`` (the
module is imported first so it can register its envs — Gymnasium 1.x has no plugin entry points),
or ``module:Class`` (a ``gymnasium.Env`` subclass, made with the kwargs).

``--num-envs N`` with N > 1 hosts every instance in a worker process of its own and steps them in
parallel, as ``AsyncVectorEnv`` does (``--vectorization-mode sync`` keeps them in this process,
one after the other; see :mod:`gymwire.workers`).

``--tls-cert``/``--tls-key`` serve TLS, ``--tls-client-ca`` requires client certificates,
``--token-file`` requires a bearer token (see :mod:`gymwire.auth`); a plaintext server on a
non-loopback address is refused unless ``--insecure``.

``--transport zenoh [--namespace NS] [--worker-id ID] [--connect EP]... [--listen EP]...`` serves
the env as a zenoh worker instead (see :mod:`gymwire.zenoh_worker`). ``--framed ENDPOINT`` also
serves the framed fast path (``tcp://``, ``tls://``, ``unix:``). Every transport answers with the
same Rust service (:mod:`gymwire.service`), the one ``gymwire serve`` runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence

from gymwire import _core, auth, zenoh_worker
from gymwire.adapter import EnvSource
from gymwire.errors import GymwireError, InvalidArgument
from gymwire.service import ServerOptions, make_service, start_workers
from gymwire.workers import WorkerPool
from gymwire.zenoh_worker import ZENOH_REFUSES_GRPC_SECURITY

__all__ = ["SERVICE_NAME", "EnvSource", "Server", "ServerOptions", "main", "serve"]

SERVICE_NAME = "gymwire.v1.EnvService"


class Server:
    """A running server: the core's gRPC server (with health and dm_env_rpc on the same port)
    and its framed listeners, in background threads. ``stop()`` it when done (or use ``with``).

    Attributes:
        port: the bound gRPC port.
        address: ``grpc://HOST:PORT`` (``grpcs://`` with TLS).
        framed: the framed endpoints, bound (port 0 replaced by the real port).
        env_id: the served env.
        workers: the worker processes hosting the instances (``vectorization_mode="async"``),
            else ``None``.
    """

    def __init__(self, core: _core.Server, service: _core.Service, workers: WorkerPool | None = None) -> None:
        self._core = core
        self.service = service
        self.workers = workers
        self.port: int = core.port
        self.address: str = core.address
        self.framed: list[str] = list(core.framed)
        self.env_id: str = service.id

    def stop(self, grace: float = 5.0) -> None:
        """Stops: the listeners close, open session streams end with ``UNAVAILABLE`` (calls in
        flight finish), waiting at most ``grace`` seconds (plus one) (idempotent)."""
        self._core.stop(grace)
        if self.workers is not None:
            self.workers.close()

    def wait(self, timeout: float | None = None) -> bool:
        """Blocks until the server stops or ``timeout`` seconds pass; whether it stopped."""
        return self._core.wait(timeout)

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop(grace=1)


def serve(
    env: str,
    listen: str = "127.0.0.1:0",
    options: ServerOptions | None = None,
    framed: Sequence[str] = (),
) -> Server:
    """Starts a server in background threads.

    Args:
        env: the env (see the module docstring).
        listen: ``HOST:PORT``; port 0 picks a free one.
        options: limits and policies, TLS material and the token; defaults to
            :class:`ServerOptions` (plaintext, no token).
        framed: framed fast-path endpoints to serve as well: ``tcp://HOST:PORT``,
            ``tls://HOST:PORT`` (with the TLS options), ``unix:PATH``.

    Raises:
        InvalidArgument: inconsistent or invalid TLS fields, an invalid token, a malformed listen
            address or framed endpoint, or a non-loopback address without TLS and without
            ``insecure``.
        NotFound: the env cannot be resolved.
        EnvFailure: a worker process could not make the env (``vectorization_mode="async"``).
        OSError: the address cannot be bound.
    """
    opts = options or ServerOptions()
    # Checked before the env is made: a probe instance of a MuJoCo env costs seconds, and a
    # refused configuration should be reported at once.
    tls = auth.server_tls_from_bytes(opts.tls_cert, opts.tls_key, opts.tls_client_ca)
    auth.check_listen(listen, tls is not None, opts.insecure)
    if opts.token is not None:
        opts = dataclasses.replace(opts, token=auth.check_token(opts.token, "the server's token"))
    source = EnvSource(env, opts.env_kwargs)
    workers = start_workers(env, opts)
    try:
        service = make_service(source, opts, workers)
        core = service.serve(listen, list(framed))
    except ValueError as e:
        if workers is not None:
            workers.close()
        raise InvalidArgument(str(e)) from None
    except BaseException:
        if workers is not None:
            workers.close()
        raise
    return Server(core, service, workers)


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="gymwire-serve", description=__doc__.split("\n\n")[0])
    p.add_argument("env", help="a Gymnasium id, module:EnvId or module:Class")
    p.add_argument("--transport", choices=("grpc", "zenoh"), default="grpc",
                   help="serve gRPC (default), or be a zenoh worker (needs the 'zenoh' extra)")
    p.add_argument("--kwargs", default="{}", help="JSON object of keyword arguments for gymnasium.make")
    p.add_argument("--num-envs", type=int, default=1,
                   help="env instances per session by default; with N > 1 they step in parallel, each in a worker "
                        "process of its own (see --vectorization-mode)")
    p.add_argument("--vectorization-mode", choices=("async", "sync"),
                   help="async: every instance in a worker process, stepped in parallel, as AsyncVectorEnv does "
                        "(default with --num-envs > 1); sync: all in this process, one after the other (default "
                        "otherwise)")
    p.add_argument("--max-num-envs", type=int, default=256, help="most instances one session may ask for")
    p.add_argument("--listen", action="append", metavar="ADDRESS",
                   help="gRPC: HOST:PORT (default 127.0.0.1:50051; port 0 picks a free one); zenoh: an endpoint to "
                        "listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--framed", action="append", metavar="ENDPOINT",
                   help="also serve the framed fast path on tcp://HOST:PORT, tls://HOST:PORT (with "
                        "--tls-cert/--tls-key) or unix:PATH (repeatable; gRPC transport only)")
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
                                    ("--insecure", args.insecure or None), ("--framed", args.framed)) if v is not None]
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
    # CPython's C-level handler writes each signal's number to this pipe at once, whatever the
    # main thread is doing, so a thread reading it sees the stop (and arms the forced exit of
    # _shutdown_watchdog) even if the main thread never gets to run the Python handler: a
    # zenoh worker once sat through 30 s after SIGTERM without running it (undiagnosed).
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w)

    def watch_signals() -> None:
        while True:
            data = os.read(r, 64)
            if not data or any(b in (signal.SIGINT, signal.SIGTERM) for b in data):
                stop.set()
                _shutdown_watchdog()
                return

    threading.Thread(target=watch_signals, name="gymwire-signal-watch", daemon=True).start()
    if stop_on_stdin_eof:
        def watch_stdin() -> None:
            # read() returns at EOF: the parent closed the pipe or died.
            while sys.stdin.buffer.read(4096):
                pass
            stop.set()
        threading.Thread(target=watch_stdin, name="gymwire-stdin-watch", daemon=True).start()
    # A timed wait comes back to the interpreter twice a second, where pending handlers run.
    while not stop.wait(0.5):
        pass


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


_WATCHDOG_LOCK = threading.Lock()
_WATCHDOG_ARMED = False


def _shutdown_watchdog(after: float = 15.0) -> None:
    """Makes sure a stopping server exits. A zenoh worker's stop has, rarely, not returned (a
    test saw it twice), and a gRPC server once outlived its 5 s grace by 30 s after a client
    vanished, both undiagnosed: past ``after`` seconds this prints every thread's stack (the
    diagnosis) and exits. A Python thread does it if it can get the GIL; faulthandler's own
    thread, which needs none, exits with status 1 five seconds later if even that could not."""
    import faulthandler

    global _WATCHDOG_ARMED
    with _WATCHDOG_LOCK:
        if _WATCHDOG_ARMED:
            return
        _WATCHDOG_ARMED = True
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
            vectorization_mode=args.vectorization_mode, action_bounds=args.action_bounds,
            max_message_bytes=args.max_message_bytes, max_sessions=args.max_sessions, env_kwargs=kwargs))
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
                         vectorization_mode=args.vectorization_mode, action_bounds=args.action_bounds,
                         max_message_bytes=args.max_message_bytes,
                         max_sessions=args.max_sessions, env_kwargs=kwargs,
                         tls_cert=tls.cert if tls else None, tls_key=tls.key if tls else None,
                         tls_client_ca=tls.client_ca if tls else None, token=token, insecure=args.insecure)
    try:
        server = serve(args.env, args.listen, opts, framed=args.framed or ())
    except InvalidArgument as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (GymwireError, OSError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    host = args.listen.rsplit(":", 1)[0]
    if tls is None and args.insecure and not auth.is_loopback(auth.listen_host(args.listen) or "localhost"):
        print(f"gymwire-serve: warning: serving plaintext on {args.listen} (--insecure): anyone who can reach it "
              f"can drive the env{' and read the token' if token else ''}", file=sys.stderr)
    # Scripts and tests read these lines to learn the port (and, from the scheme, whether to use TLS).
    scheme = "grpc" if tls is None else "grpcs"
    print(f"gymwire-serve: serving {server.env_id} on {scheme}://{host}:{server.port}", flush=True)
    for endpoint in server.framed:
        print(f"gymwire-serve: serving {server.env_id} on {endpoint}", flush=True)
    _wait_for_stop(args.stop_on_stdin_eof)
    _shutdown_watchdog()
    server.stop(grace=5)
    print("gymwire-serve: stopped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
