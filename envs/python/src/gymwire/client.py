"""Clients: :class:`RemoteEnv`, a ``gymnasium.Env`` whose physics runs in a gymwire server, and
:class:`RemoteVectorEnv`, a ``gymnasium.vector.VectorEnv`` over the batched protocol.

Both talk over one bidirectional session stream, carried by the Rust client
(``gymwire._core``). Seeding follows Gymnasium: ``reset(seed=s)``
seeds the local ``np_random`` (as ``check_env`` requires) and the remote env alike.

``grpcs://HOST:PORT`` addresses use TLS; the CA, a client certificate for mutual TLS and a bearer
token come from keyword arguments or the ``GYMWIRE_*`` environment variables (see
:func:`gymwire.auth.resolve_client_auth`).
"""

from __future__ import annotations

import dataclasses
import json
import threading
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from gymwire import _core, auth, codec
from gymwire.errors import GymwireError, InvalidArgument, NotFound, Unavailable, from_status
from gymwire.v1 import env_pb2, rollout_pb2, service_pb2

_OVER_THE_WIRE_RENDER_MODES = ("rgb_array", "depth_array")


# Addresses the Rust tools take that a Python client cannot dial itself.
_OTHER_ADDRESSES = ("zenoh:", "local:", "spawn:", "dmenv://")


class _Stream:
    """One session stream, carried by the Rust client (``gymwire._core``): requests are
    serialized here, sent and answered in Rust with the GIL released, and parsed back here.

    Args:
        address: ``grpc://HOST:PORT``, ``HOST:PORT`` or ``grpcs://HOST:PORT`` (TLS); or a Rust
            server's framed fast path, ``tcp://HOST:PORT``, ``tls://HOST:PORT``, ``unix:PATH``.
        max_message_bytes: the largest message sent or received.
        tls_ca, tls_cert, tls_key, token, tls_server_name: see :class:`RemoteEnv`.
        timeout: seconds each call may take before it fails with ``DeadlineExceeded``.
    """

    def __init__(
        self,
        address: str,
        max_message_bytes: int = 64 << 20,
        *,
        tls_ca: auth.PathLike | None = None,
        tls_cert: auth.PathLike | None = None,
        tls_key: auth.PathLike | None = None,
        token: str | None = None,
        tls_server_name: str | None = None,
        timeout: float = 60.0,
    ) -> None:
        self.address = address
        security = {"tls_ca": tls_ca, "tls_cert": tls_cert, "tls_key": tls_key, "token": token,
                    "tls_server_name": tls_server_name}
        if isinstance(timeout, bool) or not (isinstance(timeout, (int, float)) and 0 < timeout < float("inf")):
            raise InvalidArgument(f"timeout must be a positive number of seconds, got {timeout!r}")
        if isinstance(address, str) and address.startswith(_OTHER_ADDRESSES):
            raise InvalidArgument(
                f"{address!r}: the Python client connects to grpc://, grpcs://, tcp://, tls:// and unix: addresses; "
                "offer a zenoh worker (or any other address) over gRPC with `gymwire bridge --from ADDRESS "
                "--listen 127.0.0.1:0` and connect to the grpc:// address it prints"
            )
        if address.startswith("unix:"):
            # A Unix socket has no TLS; only the token applies (resolved as for a plaintext address).
            self.auth = auth.resolve_client_auth("grpc://localhost:0", **security)
            target = address
        elif address.startswith(("tcp://", "tls://")):
            # The framed path takes the same TLS material as grpcs:// for tls://.
            scheme = "grpcs://" if address.startswith("tls://") else "grpc://"
            self.auth = auth.resolve_client_auth(scheme + address.split("://", 1)[1], **security)
            target = address
        else:
            self.auth = auth.resolve_client_auth(address, **security)
            target = f"{'grpcs' if self.auth.tls else 'grpc'}://{self.auth.target}"
        self._next_id = 1
        self._lock = threading.Lock()
        self.closed = False
        try:
            self._core = _core.Stream(target, max_message_bytes=max_message_bytes, ca=self.auth.ca,
                                      cert=self.auth.cert, key=self.auth.key, server_name=self.auth.server_name,
                                      token=self.auth.token, timeout=float(timeout))
        except _core.TransportError as e:
            self.closed = True
            raise self._transport_error(*e.args) from None

    def _transport_error(self, code: int, details: str) -> GymwireError:
        """The exception for a failed stream, with a hint where the transport's text hides a
        TLS mismatch."""
        lowered = details.lower()
        target = self.auth.target
        if code == 14 and self._next_id <= 2:
            if not self.auth.tls and any(w in lowered for w in ("connection reset", "connection closed",
                                                                "broken pipe", "frame with invalid size",
                                                                "http2 error")):
                # A TLS server drops a plaintext client's connection without a word.
                details += f" (if the server serves TLS, connect to grpcs://{target})"
            elif self.auth.tls and ("corrupt message" in lowered or "invalidcontenttype" in lowered):
                # What a plaintext HTTP/2 server's reply to a TLS ClientHello looks like.
                details += (f" (the server does not answer with TLS; if it is a plaintext server, connect to "
                            f"grpc://{target})")
            elif self.auth.tls and any(w in lowered for w in ("certificaterequired", "certificate required",
                                                              "unknownca", "unknown ca", "badcertificate",
                                                              "bad certificate", "broken pipe",
                                                              "connection reset", "connection error")):
                # A mutual-TLS server ends the handshake when the client's certificate is missing
                # or not signed by its CA; the client may see only the closed connection.
                details += (
                    " (the server refused the TLS handshake: if it requires client certificates, pass "
                    "tls_cert/tls_key (or set GYMWIRE_TLS_CERT/GYMWIRE_TLS_KEY) for a certificate signed by the "
                    "CA it trusts)"
                )
            elif self.auth.tls and any(w in lowered for w in ("certificate", "tls", "handshake", "issuer")):
                details += (
                    " (the TLS handshake failed: check that tls_ca / GYMWIRE_TLS_CA is the CA that signed the "
                    "server's certificate, that the certificate names the host dialled or tls_server_name, and, "
                    "if the server requires client certificates, tls_cert/tls_key)"
                )
        return from_status(code, details)

    def call(self, **kind: Any) -> Any:
        """Sends one request and returns the reply's payload; an error reply raises."""
        return self.send(service_pb2.SessionRequest(**kind))

    def send(self, req: service_pb2.SessionRequest) -> Any:
        """Sends a prepared request (the Rust stream numbers it) and returns the reply's payload."""
        with self._lock:
            if self.closed:
                raise Unavailable("the session is closed")
            self._next_id += 1  # the calls made: the first one's failure gets the TLS hints
            try:
                data = self._core.send(req.SerializeToString())
            except _core.TransportError as e:
                self.closed = True
                raise self._transport_error(*e.args) from None
        resp = service_pb2.SessionResponse.FromString(data)
        which = resp.WhichOneof("kind")
        if which == "error":
            raise from_status(resp.error.code, resp.error.message)
        return getattr(resp, which)

    def typed(self, method: str, *args: Any) -> Any:
        """A call the Rust stream converts itself (``step``, ``step_batch``): the request is built
        and the reply decoded in Rust, as a local env's values; an error reply raises."""
        with self._lock:
            if self.closed:
                raise Unavailable("the session is closed")
            self._next_id += 1
            try:
                return getattr(self._core, method)(*args)
            except _core.RemoteError as e:
                raise from_status(*e.args) from None
            except _core.TransportError as e:
                self.closed = True
                raise self._transport_error(*e.args) from None

    def close(self) -> None:
        if not self.closed:
            try:
                self.call(close=env_pb2.CloseRequest())
            except GymwireError:
                pass
            self.closed = True
        if hasattr(self, "_core"):
            self._core.close()


def _wire_seed(seed: Any) -> tuple[int | None, bytes]:
    """A seed as the wire carries it: ``(n, b"")`` below 2**64 (``uint64``), ``(None, bytes)``
    from 2**64 on (``wide_seed``, unsigned little-endian), as Gymnasium takes any non-negative
    int. Checked here, before anything changes."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise InvalidArgument(f"seed must be a non-negative int, got {seed!r}")
    n = int(seed)
    if n < 1 << 64:
        return n, b""
    return None, n.to_bytes((n.bit_length() + 7) // 8, "little")


def _check_render_mode(render_mode: str | None) -> None:
    if render_mode is not None and render_mode not in _OVER_THE_WIRE_RENDER_MODES:
        raise InvalidArgument(
            f"render_mode {render_mode!r} cannot cross the wire; a remote env renders "
            f"{' or '.join(repr(m) for m in _OVER_THE_WIRE_RENDER_MODES)} frames (display them yourself)"
        )


class _RemoteSpec(gym.envs.registration.EnvSpec):
    """A RemoteEnv's spec: its time limit is the server's, so making it adds none."""

    def make(self, **kwargs: Any) -> gym.Env:
        kwargs.setdefault("max_episode_steps", -1)  # -1: gymnasium.make adds no TimeLimit
        return gym.make(self, **kwargs)


class RemoteEnv(gym.Env):
    """A Gymnasium env served by a gymwire server (``gymwire-serve`` or ``gymwire serve``).

    Args:
        address: ``grpc://HOST:PORT`` or ``HOST:PORT`` (plaintext), ``grpcs://HOST:PORT`` (TLS).
        env_id: the env on a multi-env server; empty for its default.
        render_mode: ``"rgb_array"`` or ``"depth_array"`` if the remote env offers it.
        tls_ca: PEM file of the CA that signed the server's certificate; needed for ``grpcs://``
            (default: ``GYMWIRE_TLS_CA``).
        tls_cert, tls_key: PEM client certificate and its key, for servers that require client
            certificates (default: ``GYMWIRE_TLS_CERT``, ``GYMWIRE_TLS_KEY``).
        token: the bearer token sent as ``authorization: Bearer <token>`` on every call
            (default: ``GYMWIRE_TOKEN``, else the content of the file ``GYMWIRE_TOKEN_FILE``).
        tls_server_name: the name to verify the server's certificate against when it differs
            from the address's host (default: ``GYMWIRE_TLS_SERVER_NAME``).
        timeout: seconds each call may take (a rollout is one call) before it raises
            ``gymwire.errors.DeadlineExceeded``; a stopped server is noticed after this long.

    A RemoteEnv cannot be pickled (it holds a live session): ``env.spec.make()`` opens another.

    Attributes:
        remote_spec: the server's description of the env (id, max_episode_steps, dt, metadata).
        handshake: the raw handshake reply.

    Raises:
        gymwire.errors.InvalidArgument: a bad address or TLS/token setting (e.g. ``grpcs://``
            without a CA, a certificate without its key, an unreadable file).
        gymwire.errors.Unauthenticated: the server requires a token and got none or a wrong one.
        gymwire.errors.GymwireError: the server refused (e.g. ``NotFound`` for an unknown env id).
    """

    # What can cross the wire; each instance narrows it to what its remote env offers.
    # gymnasium.make checks a render_mode against this class attribute before construction.
    metadata = {"render_modes": list(_OVER_THE_WIRE_RENDER_MODES)}

    def __init__(
        self,
        address: str,
        env_id: str = "",
        render_mode: str | None = None,
        *,
        tls_ca: auth.PathLike | None = None,
        tls_cert: auth.PathLike | None = None,
        tls_key: auth.PathLike | None = None,
        token: str | None = None,
        tls_server_name: str | None = None,
        timeout: float = 60.0,
    ) -> None:
        _check_render_mode(render_mode)
        security = {"tls_ca": tls_ca, "tls_cert": tls_cert, "tls_key": tls_key, "token": token,
                    "tls_server_name": tls_server_name}
        self._stream = _Stream(address, **security, timeout=timeout)
        try:
            # A mode the env does not offer is refused by the server at open.
            opened = self._stream.call(
                open=env_pb2.OpenRequest(env_id=env_id, num_envs=1, render_mode=render_mode or ""))
        except BaseException:
            self._stream.close()
            raise
        hs = opened.handshake
        self.handshake = hs
        spec = hs.spec
        self.observation_space = codec.space_from_pb(spec.observation_space)
        self.action_space = codec.space_from_pb(spec.action_space)
        self._stream._core.set_observation_space(self.observation_space)
        self.remote_spec = {
            "id": spec.id,
            "max_episode_steps": spec.max_episode_steps if spec.HasField("max_episode_steps") else None,
            "dt": spec.dt,
            "metadata": json.loads(spec.metadata_json or "{}"),
            "capabilities": list(hs.capabilities),
        }
        self.metadata = {
            **self.remote_spec["metadata"],
            "render_modes": [m for m in spec.render_modes if m in _OVER_THE_WIRE_RENDER_MODES],
            "render_fps": spec.render_fps or None,
        }
        self.render_mode = render_mode
        # What the spec says of the served env, whoever sets the spec (gymnasium.make replaces it).
        self._served = {
            "id": spec.id,
            "max_episode_steps": self.remote_spec["max_episode_steps"],
            "reward_threshold": spec.reward_threshold if spec.HasField("reward_threshold") else None,
        }
        # A spec of our own: check_env and copies (spec.make) open new sessions to the same env.
        self.spec = gym.envs.registration.EnvSpec(
            id="gymwire/Remote-v0",
            entry_point="gymwire.client:RemoteEnv",
            kwargs={"address": address, "env_id": spec.id, **_spec_security(security)},
            nondeterministic=spec.nondeterministic,
            disable_env_checker=True,
        )
        self._closed = False

    @property  # type: ignore[override]
    def spec(self) -> gym.envs.registration.EnvSpec | None:
        """The spec, with the served env's id, ``max_episode_steps`` and ``reward_threshold``
        (so ``TimeAwareObservation`` and the like see the server's time limit). The server
        applies that limit: ``spec.make()`` opens another session without a second
        ``TimeLimit``."""
        base = self._spec
        if base is None:
            return None
        fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base) if f.init}
        return _RemoteSpec(**{**fields, **self._served})

    @spec.setter
    def spec(self, value: gym.envs.registration.EnvSpec | None) -> None:
        self._spec = value

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """``env.reset``: seeds the local RNG and the remote env, returns (obs, info)."""
        # The request is checked before anything changes, the local RNG included.
        req = env_pb2.ResetRequest(index=0, options=codec.dict_to_pb(options or {}))
        if seed is not None:
            narrow, wide = _wire_seed(seed)
            if wide:
                req.wide_seed = wide
            else:
                req.seed = narrow
        super().reset(seed=seed)
        r = self._stream.call(reset=req)
        return codec.from_wire(self.observation_space, r.observation), codec.dict_from_pb(r.info)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """``env.step``: the action is checked as a local env of the action space checks it and
        converted to the space's dtype before it is sent (:func:`gymwire.codec.to_action`)."""
        return self._stream.typed("step", 0, codec.to_action(self.action_space, action))

    def render(self) -> np.ndarray | None:
        """The remote frame, or ``None`` without a render mode (as Gymnasium envs do)."""
        if self.render_mode is None:
            gym.logger.warn("RemoteEnv.render() called without a render_mode; pass render_mode at construction")
            return None
        return codec.tensor_from_pb(self._stream.call(render=env_pb2.RenderRequest(index=0)).frame)

    def get_state(self) -> bytes:
        """An opaque snapshot of the remote env (MuJoCo envs)."""
        return self._stream.call(get_state=env_pb2.GetStateRequest(index=0)).state

    def set_state(self, state: bytes) -> None:
        """Restores a snapshot from :meth:`get_state`."""
        self._stream.call(set_state=env_pb2.SetStateRequest(index=0, state=state))

    def rollout(
        self,
        K: np.ndarray,
        k: np.ndarray,
        L: np.ndarray,
        *,
        horizon: int | None = None,
        reset_seed: int | None = None,
        reset_options: dict[str, Any] | None = None,
        noise: np.ndarray | None = None,
        noise_seed: int | None = None,
    ) -> dict[str, Any]:
        """Runs ``u_t = K_t x_t + k_t + L_t eps_t`` on the server next to the physics.

        Args:
            K: gains, [T, dU, dX]. k: biases, [T, dU]. L: lower-triangular Cholesky factors,
                [T, dU, dU].
            horizon: steps (default T).
            reset_seed, reset_options: for the episode's reset.
            noise: explicit eps, [T, dU]; or ``noise_seed`` to let the server draw it; neither
                runs the mean.

        Returns:
            ``states`` [n+1, dX], ``commanded_actions``, ``applied_actions`` and ``noise`` [n, dU],
            ``rewards`` [n], ``terminated``, ``truncated``, ``reset_info``, ``final_info``.
        """
        f = lambda a: codec.tensor_to_pb(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
        ctrl = rollout_pb2.LinearGaussianController(gain=f(K), bias=f(k), chol=f(L))
        spec = rollout_pb2.RolloutSpec(reset_options=codec.dict_to_pb(reset_options or {}))
        if reset_seed is not None:
            spec.reset_seed = int(reset_seed)
        if noise is not None:
            spec.noise_values.CopyFrom(f(noise))
        elif noise_seed is not None:
            spec.noise_seed = int(noise_seed)
        req = rollout_pb2.RolloutRequest(controller=ctrl, rollouts=[spec], horizon=int(horizon or np.shape(k)[0]))
        t = self._stream.call(rollout=req).trajectories[0]
        return {
            "states": codec.tensor_from_pb(t.states),
            "commanded_actions": codec.tensor_from_pb(t.commanded_actions),
            "applied_actions": codec.tensor_from_pb(t.applied_actions),
            "noise": codec.tensor_from_pb(t.noise),
            "rewards": np.asarray(t.rewards, dtype=np.float64),
            "terminated": t.terminated,
            "truncated": t.truncated,
            "reset_info": codec.dict_from_pb(t.reset_info),
            "final_info": codec.dict_from_pb(t.final_info),
        }

    def close(self) -> None:
        """Closes the remote session (idempotent)."""
        if not getattr(self, "_closed", True):
            self._closed = True
            self._stream.close()

    def __reduce__(self) -> Any:
        raise TypeError(
            "a RemoteEnv holds a live session and cannot be pickled; pass its spec instead "
            "(env.spec.make() opens a new session to the same env) or the address"
        )


def _spec_security(security: dict[str, Any]) -> dict[str, Any]:
    """The explicitly given security arguments for a spec's kwargs (those from the environment
    are read again by the copy), the token with a repr that does not print it."""
    out = {k: v for k, v in security.items() if v is not None}
    if "token" in out:
        out["token"] = auth.Secret(out["token"])
    return out


_AUTORESET = {
    AutoresetMode.NEXT_STEP: env_pb2.AUTORESET_MODE_NEXT_STEP,
    AutoresetMode.SAME_STEP: env_pb2.AUTORESET_MODE_SAME_STEP,
    AutoresetMode.DISABLED: env_pb2.AUTORESET_MODE_DISABLED,
}


class RemoteVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` instances on a gymwire server, stepped with one message per batch.

    Args:
        address: ``grpc://HOST:PORT`` or ``HOST:PORT`` (plaintext), ``grpcs://HOST:PORT`` (TLS).
        num_envs: instances.
        env_id: the env on a multi-env server; empty for its default.
        autoreset_mode: Gymnasium's autoreset mode, applied by the server.
        render_mode: ``"rgb_array"`` or ``"depth_array"`` if the remote env offers it;
            ``render()`` returns one frame per instance.
        tls_ca, tls_cert, tls_key, token, tls_server_name, timeout: as for :class:`RemoteEnv`,
            with the same ``GYMWIRE_*`` environment defaults.

    ``call``, ``get_attr`` and ``set_attr`` reach the remote envs' Python attributes (public names
    only), as Gymnasium's vector envs reach their envs'. ``gymnasium.make_vec("gymwire/Remote-v0",
    num_envs, vectorization_mode="vector_entry_point", address=...)`` makes one.
    """

    def __init__(
        self,
        address: str,
        num_envs: int,
        env_id: str = "",
        autoreset_mode: AutoresetMode = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        *,
        tls_ca: auth.PathLike | None = None,
        tls_cert: auth.PathLike | None = None,
        tls_key: auth.PathLike | None = None,
        token: str | None = None,
        tls_server_name: str | None = None,
        timeout: float = 60.0,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise InvalidArgument(f"num_envs must be a positive integer, got {num_envs!r}")
        num_envs = int(num_envs)
        _check_render_mode(render_mode)
        self._stream = _Stream(address, tls_ca=tls_ca, tls_cert=tls_cert, tls_key=tls_key, token=token,
                               tls_server_name=tls_server_name, timeout=timeout)
        try:
            opened = self._stream.call(open=env_pb2.OpenRequest(env_id=env_id, num_envs=num_envs,
                                                                autoreset_mode=_AUTORESET[autoreset_mode],
                                                                render_mode=render_mode or ""))
        except BaseException:
            self._stream.close()
            raise
        spec = opened.handshake.spec
        self.num_envs = num_envs
        self.single_observation_space = codec.space_from_pb(spec.observation_space)
        self.single_action_space = codec.space_from_pb(spec.action_space)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self._stream._core.set_observation_space(self.observation_space)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.metadata = {
            **json.loads(spec.metadata_json or "{}"),
            "autoreset_mode": autoreset_mode,
            "render_modes": [m for m in spec.render_modes if m in _OVER_THE_WIRE_RENDER_MODES],
            "render_fps": spec.render_fps or None,
        }
        self.render_mode = render_mode
        self._closed = False

    def _infos(self, infos: list[Any]) -> dict[str, Any]:
        """Gymnasium's vector infos from one info per instance (dicts, or wire dicts)."""
        out: dict[str, Any] = {}
        for i, d in enumerate(infos):
            info = d if isinstance(d, dict) else codec.dict_from_pb(d)
            if info:
                out = self._add_info(out, info, i)
        return out

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """``VectorEnv.reset``; ``options["reset_mask"]`` resets only the masked instances."""
        opts = dict(options or {})
        mask = opts.pop("reset_mask", None)
        req = env_pb2.ResetBatchRequest(options=codec.dict_to_pb(opts))
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            narrow, wide = _wire_seed(seed)
            if wide:
                req.wide_seed = wide
            else:
                req.seed = narrow
        elif seed is not None:
            if not isinstance(seed, (list, tuple)) or len(seed) != self.num_envs or not all(
                s is None or (isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0) for s in seed
            ):
                raise InvalidArgument(
                    f"seed must be a non-negative int or a list of {self.num_envs} non-negative ints or None, "
                    f"got {seed!r}"
                )
            # A None entry resets that instance without a seed, as SyncVectorEnv does.
            wire = [(0, b"") if s is None else _wire_seed(s) for s in seed]
            req.seeds.extend(n or 0 for n, _ in wire)
            if any(w for _, w in wire):
                req.wide_seeds.extend(w for _, w in wire)
            if any(s is None for s in seed):
                req.unseeded.extend(s is None for s in seed)
        if mask is not None:
            req.reset_mask.extend(bool(m) for m in np.asarray(mask).reshape(-1))
        # Checked above before anything changes, the local RNG included.
        super().reset(seed=int(seed) if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) else None)
        r = self._stream.call(reset_batch=req)
        return codec.from_wire(self.observation_space, r.observations), self._infos(r.infos)

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """``VectorEnv.step`` with batched actions."""
        obs, rewards, terminated, truncated, infos = self._stream.typed(
            "step_batch", codec.to_action(self.action_space, actions))
        return obs, rewards, terminated, truncated, self._infos(infos)

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One frame per instance (as ``SyncVectorEnv.render``), or ``None`` without a render mode."""
        if self.render_mode is None:
            gym.logger.warn("RemoteVectorEnv.render() called without a render_mode; pass render_mode at construction")
            return None
        return tuple(codec.tensor_from_pb(self._stream.call(render=env_pb2.RenderRequest(index=i)).frame)
                     for i in range(self.num_envs))

    def _attr(self, index: int, op: int, name: str, args: tuple[Any, ...] = (), kwargs: dict[str, Any] | None = None,
              value: Any = None) -> Any:
        if not isinstance(name, str):
            raise TypeError(f"attribute name must be a str, got {type(name).__name__}")
        req = env_pb2.EnvAttrRequest(index=index, name=name, op=op)
        if op == env_pb2.ATTR_OP_CALL:
            for a in args:
                codec.fill_value(req.args.items.add(), a)
            req.args.SetInParent()
            codec.fill_dict(req.kwargs, kwargs or {})
        if op == env_pb2.ATTR_OP_SET:
            codec.fill_value(req.value, value)
        try:
            r = self._stream.call(attr=req)
        except NotFound as e:
            # Gymnasium's vector envs raise AttributeError for a missing attribute.
            raise AttributeError(str(e)) from None
        return codec.value_from_pb(r.value)

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """``VectorEnv.call``: each instance's ``name(*args, **kwargs)`` (or the attribute, if it is
        not callable), in instance order."""
        return tuple(self._attr(i, env_pb2.ATTR_OP_CALL, name, args, kwargs) for i in range(self.num_envs))

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """``VectorEnv.get_attr``, which Gymnasium's vector envs answer as ``call(name)``."""
        return self.call(name)

    def set_attr(self, name: str, values: list[Any] | tuple[Any, ...] | Any) -> None:
        """``VectorEnv.set_attr``: one value per instance, or one value for all."""
        if not isinstance(values, (list, tuple)):
            values = [values] * self.num_envs
        if len(values) != self.num_envs:
            raise ValueError(f"values must be a list or tuple of length {self.num_envs} (one per instance), "
                             f"got length {len(values)}")
        for i, v in enumerate(values):
            self._attr(i, env_pb2.ATTR_OP_SET, name, value=v)

    def close_extras(self, **kwargs: Any) -> None:
        """Closes the remote session."""
        if not self._closed:
            self._closed = True
            self._stream.close()

