"""The server side of ``gymwire.v1.EnvService``, independent of the transport.

:class:`EnvHandler` answers the service's calls (Handshake, the Session stream, OpenSession,
Call, CloseSession) over :class:`gymwire.session.Session`: admission limits, the unary sessions a
server holds between calls and their idle expiry. The transports are pure translation: the gRPC
servicer (:mod:`gymwire.server`) and the zenoh worker (:mod:`gymwire.zenoh_worker`) decode a
request, call the handler, and turn its :class:`gymwire.errors.GymwireError` into a status, so a
session behaves the same over both. :class:`EnvSource` resolves the env the handler serves.
"""

from __future__ import annotations

import importlib
import itertools
import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np

import gymwire
from gymwire import codec
from gymwire.errors import (
    EnvFailure,
    FailedPrecondition,
    GymwireError,
    InvalidArgument,
    NotFound,
    ResourceExhausted,
    Unavailable,
)
from gymwire.session import PROTOCOL_VERSION, ServerOptions, Session, supports_state
from gymwire.v1 import env_pb2, service_pb2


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


class EnvHandler:
    """The calls of ``gymwire.v1.EnvService`` for one env source, with no transport in sight.

    Every method raises :class:`gymwire.errors.GymwireError` on failure (its ``code`` is the
    status to send); anything else is a bug and the transport reports it as UNKNOWN. The handler
    is thread-safe: transports call it from a pool of threads, one call per thread, and calls on
    one unary session are serialized by that session's lock.

    Args:
        source: the env to serve.
        options: limits and policies (the transport-security fields are the transport's).
    """

    def __init__(self, source: EnvSource, options: ServerOptions) -> None:
        self.source = source
        self.options = options
        # Set when the server is stopping: open session streams end with UNAVAILABLE.
        self.closing = threading.Event()
        self._lock = threading.Lock()
        self._open = 0
        self._unary: dict[str, tuple[Session, threading.Lock, list[float]]] = {}
        self._ids = itertools.count(1)

    # -- the calls --------------------------------------------------------------------------

    def handshake(self, r: env_pb2.HandshakeRequest) -> env_pb2.HandshakeResponse:
        """``Handshake``: the protocol version, capabilities and the env's spec."""
        return self.handshake_pb(r.env_id, r.protocol_version)

    def session(self, requests: Iterator[service_pb2.SessionRequest]) -> Iterator[service_pb2.SessionResponse]:
        """``Session``: one response per request, in order; the first request must be ``open``.

        A failed request yields a response carrying its status and the stream goes on; only a
        refused admission or a server shutting down raise (and end the stream).
        """
        self._admit()
        session: Session | None = None
        try:
            for req in requests:
                if self.closing.is_set():
                    raise Unavailable("the server is shutting down")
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

    def open_session(self, r: env_pb2.OpenRequest) -> env_pb2.OpenResponse:
        """``OpenSession``: a session held by the server for ``call``; it expires after idling
        ``options.session_idle_timeout`` seconds (checked when the next session is opened)."""
        self._expire_idle()
        self._admit()
        try:
            session, resp = self._open_session(r)
        except BaseException:
            self._release()
            raise
        with self._lock:
            self._unary[resp.session_id] = (session, threading.Lock(), [time.monotonic()])
        return resp

    def call(self, r: service_pb2.CallRequest) -> service_pb2.SessionResponse:
        """``Call``: one request on a session from :meth:`open_session`; ``close`` ends it."""
        with self._lock:
            entry = self._unary.get(r.session_id)
        if entry is None:
            raise NotFound(f"session {r.session_id!r} is not open (closed, expired after idling, or never opened)")
        session, lock, last_used = entry
        kind = r.request.WhichOneof("kind")
        if kind == "open":
            raise InvalidArgument("open is not allowed in Call; use OpenSession")
        with lock:
            last_used[0] = time.monotonic()
            resp = session.handle(r.request)
        if kind == "close":
            self._remove(r.session_id)
        return resp

    def close_session(self, r: service_pb2.CloseSessionRequest) -> service_pb2.CloseSessionResponse:
        """``CloseSession``: closes a session from :meth:`open_session`."""
        if not self._remove(r.session_id):
            raise NotFound(f"session {r.session_id!r} is not open")
        return service_pb2.CloseSessionResponse()

    # -- shared -----------------------------------------------------------------------------

    def handshake_pb(self, env_id: str, protocol_version: int = 0) -> env_pb2.HandshakeResponse:
        """The handshake for ``env_id`` (empty: the served env) at ``protocol_version`` (0: any)."""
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
