"""The env adapter: what the core needs from a Python Gymnasium env.

:class:`EnvSource` resolves ``gymwire-serve``'s ENV argument and makes instances as
``gymnasium.make`` makes them; :func:`describe` is the part of the handshake's spec the core
cannot read from the spaces; :func:`get_state` and :func:`set_state` snapshot a MuJoCo env.
The sessions, validation, batching and rollouts are the Rust core's (``gymwire._core``), the
same as ``gymwire serve``'s, which calls into these.
"""

from __future__ import annotations

import importlib
import json
import struct
from typing import Any

import gymnasium as gym
import numpy as np

from gymwire import _core
from gymwire.errors import EnvFailure, GymwireError, InvalidArgument, NotFound, Unimplemented

_MAGIC = b"GWS1"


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
        try:
            self.id: str = probe.spec.id if probe.spec is not None else env
            self.render_modes = list(probe.metadata.get("render_modes", []))
            try:
                # The core reads the spaces from the probe, the rest of the spec from describe().
                self.factory = _core.EnvFactory(self.make, probe, describe(probe, self.id))
            except ValueError as e:
                raise InvalidArgument(f"{self.id} cannot be served: {e}") from None
        finally:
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
            raise EnvFailure(
                f"making {name} with {self.kwargs or 'no kwargs'} failed: {type(e).__name__}: {e}"
            ) from None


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


def describe(env: gym.Env, env_id: str) -> dict[str, Any]:
    """What the handshake says of a made env besides its spaces: dt, time limit, render modes,
    metadata (with the task description of gymwire's tasks, from which a Rust agent rebuilds
    the true cost), and whether state snapshots work."""
    u = env.unwrapped
    meta = {k: v for k, v in env.metadata.items() if k not in ("render_modes", "render_fps")}
    task = getattr(u, "task_description", None)
    if task is not None:
        meta["task"] = task() if callable(task) else task
    spec = env.spec
    return {
        "id": env_id,
        "dt": float(getattr(u, "dt", 0.0) or 0.0),
        "max_episode_steps": None if spec is None or spec.max_episode_steps is None else int(spec.max_episode_steps),
        "render_modes": [str(m) for m in env.metadata.get("render_modes", [])],
        "render_fps": float(env.metadata.get("render_fps", 0) or 0),
        "metadata_json": json.dumps(_jsonable(meta)),
        "reward_threshold": None if spec is None or spec.reward_threshold is None else float(spec.reward_threshold),
        "nondeterministic": bool(spec.nondeterministic) if spec is not None else False,
        "supports_state": supports_state(env),
    }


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


def get_state(env: gym.Env) -> bytes:
    """The full state of a MuJoCo env: qpos, qvel, act, the solver warm start, time, body positions (tasks move bodies
    such as a hole between episodes), the env's RNG and the TimeLimit's step count (the core's
    wrappers add their own counters and the episode flag). Layout: ``GWS1``, a u32 header
    length, a JSON header, raw float64 arrays."""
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
    }
    h = json.dumps(header).encode()
    body = b"".join(np.ascontiguousarray(v, dtype="<f8").tobytes() for v in arrays.values())
    return _MAGIC + struct.pack("<I", len(h)) + h + body


def set_state(env: gym.Env, state: bytes) -> None:
    """Restores :func:`get_state`; everything is checked before anything is written."""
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
