"""The server side of one session, independent of the transport.

A session owns ``num_envs`` instances of one Gymnasium env and answers the protocol's requests
with its semantics: every request is validated before any env is touched (so a bad request
changes nothing), Gymnasium's vector autoreset modes, and server-side linear-Gaussian rollouts
in NumPy. It mirrors ``bridge/src/session.rs``; the conformance suite (``gymwire check``) holds
both to the same behaviour.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from gymwire import codec
from gymwire.errors import EnvFailure, FailedPrecondition, InvalidArgument, ResetNeeded, Unimplemented
from gymwire.v1 import env_pb2, rollout_pb2, service_pb2, tensor_pb2

PROTOCOL_VERSION = 1


@dataclass
class Instance:
    """One env instance and what the session knows about its episode."""

    env: gym.Env
    started: bool = False
    ended: bool = False
    last_obs: Any = None


@dataclass
class ServerOptions:
    """How a server behaves (the Python twin of Rust's ``ServerConfig``)."""

    num_envs: int = 1
    max_num_envs: int = 256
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


def _flags(inst: Instance, terminated: bool, truncated: bool) -> None:
    inst.ended = bool(terminated or truncated)


class Session:
    """One open session: ``num_envs`` instances made by ``make(render_mode)``.

    Args:
        make: builds one instance (``gymnasium.make`` with the server's env and kwargs).
        num_envs: number of instances.
        autoreset_mode: a ``gymwire.v1.AutoresetMode`` value.
        render_mode: passed to ``make``; ``None`` for no rendering.
        action_bounds: ``"reject"`` or ``"clip"``.
    """

    def __init__(
        self,
        make: Callable[[str | None], gym.Env],
        num_envs: int,
        autoreset_mode: int,
        render_mode: str | None,
        action_bounds: str,
    ) -> None:
        if autoreset_mode not in env_pb2.AutoresetMode.values():
            raise InvalidArgument(f"autoreset_mode {autoreset_mode} is not a valid AutoresetMode")
        self.instances = [Instance(make(render_mode)) for _ in range(num_envs)]
        env = self.instances[0].env
        self.observation_space: spaces.Space = env.observation_space
        self.action_space: spaces.Space = env.action_space
        self.autoreset = autoreset_mode or env_pb2.AUTORESET_MODE_NEXT_STEP
        self.action_bounds = action_bounds
        self.render_mode = render_mode

    # -- dispatch ---------------------------------------------------------------------------

    def handle(self, req: service_pb2.SessionRequest) -> service_pb2.SessionResponse:
        """Answers one request; raises a :class:`gymwire.errors.GymwireError` on failure."""
        kind = req.WhichOneof("kind")
        if kind is None:
            raise InvalidArgument("session request has no call set")
        if kind == "open":
            raise FailedPrecondition("the session is already open")
        handler = getattr(self, f"_{kind}")
        resp = service_pb2.SessionResponse(id=req.id)
        # CopyFrom into the oneof field rather than a constructor keyword: same copy, but it
        # keeps the response's construction in one place for every kind.
        getattr(resp, kind).CopyFrom(handler(getattr(req, kind)))
        return resp

    def close(self) -> None:
        """Closes every instance (idempotent)."""
        for inst in self.instances:
            try:
                inst.env.close()
            except Exception:  # noqa: BLE001 - closing must not fail the caller
                pass

    def _instance(self, index: int) -> Instance:
        if index >= len(self.instances):
            raise InvalidArgument(
                f"instance index {index} is out of range; this session has {len(self.instances)} instance(s)"
            )
        return self.instances[index]

    # -- per instance -----------------------------------------------------------------------

    def _reset(self, r: env_pb2.ResetRequest) -> env_pb2.ResetResponse:
        options = codec.dict_from_pb(r.options)
        inst = self._instance(r.index)
        obs, info = _env_call(inst.env.reset, seed=r.seed if r.HasField("seed") else None, options=options or None)
        inst.started, inst.ended, inst.last_obs = True, False, obs
        return env_pb2.ResetResponse(observation=codec.value_to_pb(obs), info=codec.dict_to_pb(info))

    def _check_action(self, action: Any) -> tuple[Any, bool]:
        try:
            codec.check_exact(self.action_space, action)
            return action, False
        except codec.OutOfBounds as e:
            if self.action_bounds == "clip":
                return codec.clip(self.action_space, action), True
            raise InvalidArgument(
                f"invalid action: {e}; the action space is {self.action_space} and this server rejects "
                "out-of-bounds actions"
            ) from None
        except InvalidArgument as e:
            raise InvalidArgument(f"invalid action: {e}; the action space is {self.action_space}") from None

    def _step(self, r: env_pb2.StepRequest) -> env_pb2.StepResponse:
        inst = self._instance(r.index)
        if not inst.started:
            raise ResetNeeded(f"reset needed: instance {r.index} has not been reset; call reset before step")
        if inst.ended:
            raise ResetNeeded(
                f"reset needed: the episode of instance {r.index} has ended (terminated or truncated); "
                "call reset before stepping again"
            )
        if not r.HasField("action"):
            raise InvalidArgument("step action is missing")
        action, clipped = self._check_action(codec.from_wire(self.action_space, r.action))
        obs, reward, terminated, truncated, info = _env_call(inst.env.step, action)
        _flags(inst, terminated, truncated)
        inst.last_obs = obs
        if clipped:
            info = {**info, "gymwire.clipped": True}
        out = env_pb2.StepResponse(reward=float(reward), terminated=bool(terminated), truncated=bool(truncated))
        codec.fill_value(out.observation, obs)
        codec.fill_dict(out.info, info)
        return out

    def _render(self, r: env_pb2.RenderRequest) -> env_pb2.RenderResponse:
        inst = self._instance(r.index)
        if self.render_mode is None:
            raise FailedPrecondition('render needs a render_mode (e.g. "rgb_array") when the session is opened')
        if not inst.started:
            raise ResetNeeded("reset needed: call reset before render")
        frame = _env_call(inst.env.render)
        if not isinstance(frame, np.ndarray):
            raise Unimplemented(f"render_mode {self.render_mode!r} returns {type(frame).__name__}, not an array")
        return env_pb2.RenderResponse(frame=codec.tensor_to_pb(frame))

    def _get_state(self, r: env_pb2.GetStateRequest) -> env_pb2.GetStateResponse:
        inst = self._instance(r.index)
        if not inst.started:
            raise ResetNeeded("reset needed: call reset before get_state")
        return env_pb2.GetStateResponse(state=mujoco_snapshot(inst))

    def _set_state(self, r: env_pb2.SetStateRequest) -> env_pb2.SetStateResponse:
        inst = self._instance(r.index)
        restore_mujoco_snapshot(inst, r.state)
        inst.last_obs = None
        return env_pb2.SetStateResponse()

    def _close(self, _r: env_pb2.CloseRequest) -> env_pb2.CloseResponse:
        self.close()
        return env_pb2.CloseResponse()

    # -- batched ----------------------------------------------------------------------------

    def _batched_obs(self) -> tensor_pb2.Value:
        obs = [i.last_obs for i in self.instances]
        return codec.value_to_pb(_concatenate(self.observation_space, obs))

    def _reset_batch(self, r: env_pb2.ResetBatchRequest) -> env_pb2.ResetBatchResponse:
        n = len(self.instances)
        options = codec.dict_from_pb(r.options)
        if r.seeds and len(r.seeds) != n:
            raise InvalidArgument(f"{len(r.seeds)} seeds given for {n} instances; give one per instance or none")
        if r.reset_mask and len(r.reset_mask) != n:
            raise InvalidArgument(f"reset_mask has {len(r.reset_mask)} entries for {n} instances")
        mask = list(r.reset_mask) or [True] * n
        for i, inst in enumerate(self.instances):
            if not mask[i] and inst.last_obs is None:
                raise FailedPrecondition(f"instance {i} has no observation yet (never reset); include it in reset_mask")
        infos = []
        for i, inst in enumerate(self.instances):
            if not mask[i]:
                infos.append(tensor_pb2.Dict())
                continue
            seed = r.seeds[i] if r.seeds else (r.seed + i if r.HasField("seed") else None)
            obs, info = _env_call(inst.env.reset, seed=seed, options=options or None)
            inst.started, inst.ended, inst.last_obs = True, False, obs
            infos.append(codec.dict_to_pb(info))
        return env_pb2.ResetBatchResponse(observations=self._batched_obs(), infos=infos)

    def _step_batch(self, r: env_pb2.StepBatchRequest) -> env_pb2.StepBatchResponse:
        n = len(self.instances)
        if not r.HasField("actions"):
            raise InvalidArgument("step_batch actions are missing")
        actions = _iterate(self.action_space, codec.from_wire(gym.vector.utils.batch_space(self.action_space, n), r.actions), n)
        for i, inst in enumerate(self.instances):
            if not inst.started:
                raise ResetNeeded(f"reset needed: instance {i} has not been reset; call reset_batch first")
            if inst.ended and self.autoreset == env_pb2.AUTORESET_MODE_DISABLED:
                raise ResetNeeded(
                    f"reset needed: instance {i} has ended and autoreset is disabled; reset it with reset_batch(reset_mask)"
                )
        checked = []
        for i, a in enumerate(actions):
            try:
                checked.append(self._check_action(a))
            except InvalidArgument as e:
                raise InvalidArgument(f"instance {i}: {str(e).removeprefix('invalid action: ')}") from None
        out = env_pb2.StepBatchResponse()
        for inst, (action, clipped) in zip(self.instances, checked):
            if self.autoreset == env_pb2.AUTORESET_MODE_NEXT_STEP and inst.ended:
                obs, info = _env_call(inst.env.reset)
                reward, term, trunc = 0.0, False, False
            else:
                obs, reward, term, trunc, info = _env_call(inst.env.step, action)
                if self.autoreset == env_pb2.AUTORESET_MODE_SAME_STEP and (term or trunc):
                    final_obs, final_info = obs, info
                    obs, info = _env_call(inst.env.reset)
                    info = {**info, "final_obs": final_obs, "final_info": final_info}
            if clipped:
                info = {**info, "gymwire.clipped": True}
            inst.ended = bool(term or trunc) and self.autoreset != env_pb2.AUTORESET_MODE_SAME_STEP
            inst.last_obs = obs
            out.rewards.append(float(reward))
            out.terminated.append(bool(term))
            out.truncated.append(bool(trunc))
            out.infos.append(codec.dict_to_pb(info))
        out.observations.CopyFrom(self._batched_obs())
        return out

    # -- rollouts ---------------------------------------------------------------------------

    def _rollout(self, r: rollout_pb2.RolloutRequest) -> rollout_pb2.RolloutResponse:
        if not r.rollouts:
            raise InvalidArgument("rollout request has no rollouts; send at least one RolloutSpec")
        box = self.action_space
        if not isinstance(box, spaces.Box):
            raise Unimplemented(f"rollouts need a Box action space; this env's is {box}")
        dx, du, horizon = spaces.flatdim(self.observation_space), int(np.prod(box.shape)), int(r.horizon)
        default = _controller(r.controller, dx) if r.HasField("controller") else None
        jobs = []
        for j, spec in enumerate(r.rollouts):
            try:
                ctrl = _controller(spec.controller, dx) if spec.HasField("controller") else default
                if ctrl is None:
                    raise InvalidArgument("it has no controller and the request has no default controller")
                _check_compatible(ctrl, dx, du, horizon)
                noise = _noise(spec, horizon, du)
                options = codec.dict_from_pb(spec.reset_options)
            except InvalidArgument as e:
                raise InvalidArgument(f"rollout {j}: {e}") from None
            seed = spec.reset_seed if spec.HasField("reset_seed") else None
            jobs.append((j, ctrl, noise, seed, options))
        n = len(self.instances)
        per_instance = [[job for job in jobs if job[0] % n == i] for i in range(n)]

        def run(i: int) -> list[tuple[int, rollout_pb2.Trajectory]]:
            inst = self.instances[i]
            out = []
            for j, ctrl, noise, seed, options in per_instance[i]:
                traj = rollout(inst.env, self.observation_space, box, ctrl, noise, seed, options, horizon)
                traj.index = i
                inst.started, inst.last_obs = True, None
                inst.ended = traj.terminated or traj.truncated
                out.append((j, traj))
            return out

        busy = [i for i in range(n) if per_instance[i]]
        if len(busy) == 1:
            results = run(busy[0])
        else:
            # MuJoCo releases the GIL while it steps, so instances overlap on several cores.
            with ThreadPoolExecutor(max_workers=len(busy)) as pool:
                results = [t for part in pool.map(run, busy) for t in part]
        results.sort(key=lambda jt: jt[0])
        return rollout_pb2.RolloutResponse(trajectories=[t for _, t in results])


# ---------------------------------------------------------------------------------------------
# Helpers


def _env_call(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Calls into the env; a failure of the env itself becomes :class:`EnvFailure` (INTERNAL),
    a ``ValueError`` about the request (e.g. a bad reset option) INVALID_ARGUMENT."""
    try:
        return fn(*args, **kwargs)
    except (InvalidArgument, FailedPrecondition):
        raise
    except gym.error.ResetNeeded as e:
        raise ResetNeeded(f"reset needed: {e}") from None
    except (ValueError, KeyError, TypeError) as e:
        raise InvalidArgument(f"the env refused the request: {type(e).__name__}: {e}") from None
    except Exception as e:  # noqa: BLE001 - any env failure must become a status, not a crash
        raise EnvFailure(f"the env failed: {type(e).__name__}: {e}") from None


def _concatenate(space: spaces.Space, values: list[Any]) -> Any:
    out = gym.vector.utils.create_empty_array(space, n=len(values))
    return gym.vector.utils.concatenate(space, values, out)


def _iterate(space: spaces.Space, batched: Any, n: int) -> list[Any]:
    """Splits a batched value into ``n`` values, keeping dtypes; errors name the mismatch."""
    if isinstance(space, spaces.Dict):
        if not isinstance(batched, dict) or set(batched) != set(space.spaces):
            raise InvalidArgument(f"batched actions must be a Dict with keys {list(space.spaces)}")
        parts = {k: _iterate(s, batched[k], n) for k, s in space.spaces.items()}
        return [{k: parts[k][i] for k in space.spaces} for i in range(n)]
    if isinstance(space, spaces.Tuple):
        if not isinstance(batched, tuple) or len(batched) != len(space.spaces):
            raise InvalidArgument(f"batched actions must be a Tuple of {len(space.spaces)}")
        parts = [_iterate(s, b, n) for s, b in zip(space.spaces, batched)]
        return [tuple(p[i] for p in parts) for i in range(n)]
    if isinstance(space, spaces.Text):
        if not isinstance(batched, tuple) or len(batched) != n:
            raise InvalidArgument(f"batched Text actions must be a Tuple of {n} strings")
        return list(batched)
    if not isinstance(batched, np.ndarray) or batched.ndim == 0 or batched.shape[0] != n:
        shape = getattr(batched, "shape", None)
        raise InvalidArgument(f"batched actions have shape {shape}; expected a leading dimension of {n} (one row per instance)")
    rows = list(batched)
    if isinstance(space, spaces.Discrete):
        return [np.asarray(r, dtype=batched.dtype)[()] for r in rows]
    return [np.asarray(r) for r in rows]


def _f64(t: tensor_pb2.Tensor, what: str, shape: tuple[int, ...]) -> np.ndarray:
    a = codec.tensor_from_pb(t)
    if a.dtype != np.float64 or a.shape != shape:
        raise InvalidArgument(f"{what} must be float64 of shape {list(shape)}, got {a.dtype} of shape {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise InvalidArgument(f"{what} has non-finite entries; expected finite")
    return a


@dataclass
class Controller:
    """A time-varying linear-Gaussian controller ``u_t = K_t x_t + k_t + L_t eps_t``.

    Shapes: ``K`` [T, dU, dX], ``k`` [T, dU], ``L`` [T, dU, dU] lower-triangular.
    """

    K: np.ndarray
    k: np.ndarray
    L: np.ndarray


def _controller(c: rollout_pb2.LinearGaussianController, dx: int) -> Controller:
    bias = codec.tensor_from_pb(c.bias)
    if bias.ndim != 2 or bias.dtype != np.float64:
        raise InvalidArgument(f"controller bias k must be float64 of shape [T, dU], got {bias.dtype} {list(bias.shape)}")
    t, du = bias.shape
    K = _f64(c.gain, "controller gain K", (t, du, dx))
    L = _f64(c.chol, "controller chol L", (t, du, du))
    if not np.all(np.isfinite(bias)):
        raise InvalidArgument("controller bias k has non-finite entries; expected finite")
    upper = np.triu(L, k=1)
    if np.any(upper != 0):
        ti, r, col = (int(v[0]) for v in np.nonzero(upper))
        raise InvalidArgument(
            f"controller chol L[{ti}] has {L[ti, r, col]} above the diagonal at ({r}, {col}); "
            "expected a lower-triangular Cholesky factor"
        )
    return Controller(K, bias, L)


def _check_compatible(c: Controller, dx: int, du: int, horizon: int) -> None:
    t, cdu, cdx = c.K.shape
    if cdu != du or cdx != dx:
        raise InvalidArgument(f"controller is for dX = {cdx}, dU = {cdu}; this env has dX = {dx} and dU = {du}")
    if not 1 <= horizon <= t:
        raise InvalidArgument(f"rollout horizon {horizon} must be in 1..={t} (the controller's T)")


def _noise(spec: rollout_pb2.RolloutSpec, horizon: int, du: int) -> np.ndarray:
    which = spec.WhichOneof("noise")
    if which is None:
        return np.zeros((horizon, du))
    if which == "noise_seed":
        # NumPy's PCG64 here (the Rust server uses ChaCha8): the reply carries the noise used.
        return np.random.default_rng(spec.noise_seed).standard_normal((horizon, du))
    return _f64(spec.noise_values, "rollout noise", (horizon, du))


def rollout(
    env: gym.Env,
    obs_space: spaces.Space,
    box: spaces.Box,
    c: Controller,
    eps: np.ndarray,
    seed: int | None,
    options: dict[str, Any],
    horizon: int,
) -> rollout_pb2.Trajectory:
    """Runs one rollout: reset, then up to ``horizon`` steps of the controller, clipped to the
    Box and cast to its dtype; stops early when the episode ends."""
    dx, du = c.K.shape[2], c.K.shape[1]
    states = np.empty((horizon + 1, dx))
    rewards: list[float] = []
    # The open-loop part k_t + L_t eps_t does not depend on the state: computed for all t at once,
    # the loop is left with one matrix-vector product per step. Its sums are in a different
    # order than K x + k + L eps evaluated at once, which is why clients compare commanded
    # actions with a tolerance.
    commanded = c.k[:horizon] + np.einsum("tij,tj->ti", c.L[:horizon], eps)
    applied = np.empty((horizon, du))
    low, high = box.low.reshape(-1).astype(np.float64), box.high.reshape(-1).astype(np.float64)
    # A flat Box observation is copied straight into the state row; anything else is flattened.
    flat_box = isinstance(obs_space, spaces.Box) and obs_space.shape == (dx,)
    shape, dtype = box.shape, box.dtype
    obs, reset_info = _env_call(env.reset, seed=seed, options=options or None)
    states[0] = obs if flat_box else spaces.flatten(obs_space, obs)
    terminated = truncated = False
    info: dict[str, Any] = {}
    n = 0
    for t in range(horizon):
        u = commanded[t]
        u += c.K[t] @ states[t]
        # A fresh array each step: an env may keep the action it was given.
        a = np.minimum(np.maximum(u, low), high).astype(dtype).reshape(shape)
        applied[t] = a.reshape(-1)
        obs, reward, terminated, truncated, info = _env_call(env.step, a)
        states[t + 1] = obs if flat_box else spaces.flatten(obs_space, obs)
        rewards.append(float(reward))
        n = t + 1
        if terminated or truncated:
            break

    def mat(a: np.ndarray) -> tensor_pb2.Tensor:
        return codec.tensor_to_pb(np.ascontiguousarray(a, dtype=np.float64))

    return rollout_pb2.Trajectory(
        length=n,
        states=mat(states[: n + 1]),
        commanded_actions=mat(commanded[:n]),
        applied_actions=mat(applied[:n]),
        rewards=rewards,
        terminated=bool(terminated),
        truncated=bool(truncated),
        noise=mat(eps[:n]),
        reset_info=codec.dict_to_pb(reset_info),
        final_info=codec.dict_to_pb(info),
    )


# ---------------------------------------------------------------------------------------------
# State snapshots (MuJoCo envs)

_MAGIC = b"GWS1"


def _time_limit(env: gym.Env) -> gym.wrappers.TimeLimit | None:
    e: Any = env
    while e is not None:
        if isinstance(e, gym.wrappers.TimeLimit):
            return e
        e = getattr(e, "env", None)
    return None


def supports_state(env: gym.Env) -> bool:
    """Whether snapshots work: the env is a MuJoCo env (has ``model`` and ``data``)."""
    u = env.unwrapped
    return hasattr(u, "model") and hasattr(u, "data") and hasattr(u.data, "qpos")


def mujoco_snapshot(inst: Instance) -> bytes:
    """The full state of a MuJoCo env: qpos, qvel, act, the solver warm start, time, body positions (tasks move bodies
    such as a hole between episodes), the env's RNG, the TimeLimit's step count and the episode
    flag. Layout: ``GWS1``, a u32 header length, a JSON header, raw float64 arrays."""
    env = inst.env
    if not supports_state(env):
        raise Unimplemented(f"get_state needs a MuJoCo env; {type(env.unwrapped).__name__} is not one")
    u = env.unwrapped
    # qacc_warmstart seeds MuJoCo's constraint solver: without it a restored state in contact
    # replays only to round-off, not bit for bit.
    arrays = {"qpos": u.data.qpos, "qvel": u.data.qvel, "act": u.data.act, "qacc_warmstart": u.data.qacc_warmstart,
              "time": np.array([u.data.time]), "body_pos": u.model.body_pos.reshape(-1)}
    tl = _time_limit(env)
    header = {
        "arrays": [[k, int(v.size)] for k, v in arrays.items()],
        "rng": u.np_random.bit_generator.state,
        "elapsed_steps": None if tl is None else int(tl._elapsed_steps or 0),
        "ended": inst.ended,
    }
    h = json.dumps(header).encode()
    body = b"".join(np.ascontiguousarray(v, dtype="<f8").tobytes() for v in arrays.values())
    return _MAGIC + struct.pack("<I", len(h)) + h + body


def restore_mujoco_snapshot(inst: Instance, state: bytes) -> None:
    """Restores :func:`mujoco_snapshot`; everything is checked before anything is written."""
    env = inst.env
    if not supports_state(env):
        raise Unimplemented(f"set_state needs a MuJoCo env; {type(env.unwrapped).__name__} is not one")
    bad = "state snapshot is malformed ({}); pass back exactly what get_state returned"
    if len(state) < 8 or state[:4] != _MAGIC:
        raise InvalidArgument(bad.format("no GWS1 header"))
    (hlen,) = struct.unpack("<I", state[4:8])
    try:
        header = json.loads(state[8 : 8 + hlen])
        names = [(str(k), int(n)) for k, n in header["arrays"]]
        rng_state = header["rng"]
    except (ValueError, KeyError, TypeError):
        raise InvalidArgument(bad.format("header")) from None
    u = env.unwrapped
    want = {"qpos": u.data.qpos.size, "qvel": u.data.qvel.size, "act": u.data.act.size,
            "qacc_warmstart": u.data.qacc_warmstart.size, "time": 1, "body_pos": u.model.body_pos.size}
    if dict(names) != want or len(names) != len(want):
        raise InvalidArgument(bad.format(f"arrays {names}, this env needs {sorted(want.items())}"))
    body = state[8 + hlen :]
    if len(body) != 8 * sum(want.values()):
        raise InvalidArgument(bad.format(f"{len(body)} data bytes, expected {8 * sum(want.values())}"))
    flat = np.frombuffer(body, dtype="<f8")
    if not np.all(np.isfinite(flat)):
        raise InvalidArgument(bad.format("non-finite values"))
    rng = np.random.default_rng()
    try:
        rng.bit_generator.state = rng_state
    except (ValueError, TypeError, KeyError):
        raise InvalidArgument(bad.format("RNG state")) from None
    off, vals = 0, {}
    for k, n in names:
        vals[k] = flat[off : off + n]
        off += n
    u.model.body_pos[:] = vals["body_pos"].reshape(u.model.body_pos.shape)
    u.data.qpos[:], u.data.qvel[:], u.data.act[:] = vals["qpos"], vals["qvel"], vals["act"]
    u.data.time = float(vals["time"][0])
    import mujoco  # only MuJoCo envs get here

    mujoco.mj_forward(u.model, u.data)
    # After mj_forward, which overwrites the warm start with its own solution.
    u.data.qacc_warmstart[:] = vals["qacc_warmstart"]
    u.np_random = rng
    tl = _time_limit(env)
    if tl is not None and header.get("elapsed_steps") is not None:
        tl._elapsed_steps = int(header["elapsed_steps"])
    inst.started, inst.ended = True, bool(header.get("ended", False))
