"""MuJoCo tasks of the guided cost learning paper, as Gymnasium environments.

Two tasks (documented in ``docs/tasks.md``):

* ``gymwire/Reacher3Link-v0``: a planar 3-link arm reaching a fixed target
  (:class:`gymwire.envs.reacher3link.Reacher3LinkEnv`).
* ``gymwire/PegInsertion-v0``: a PR2-like 7-DOF arm inserting a peg into a hole whose position
  varies (:class:`gymwire.envs.peg_insertion.PegInsertionEnv`).

:func:`register_envs` registers both with Gymnasium. Registration goes through entry-point
strings, so importing this package does not import MuJoCo; only making an env does.

The module also holds the few pure-NumPy helpers both tasks share: the paper's distance cost and
the validation of ``reset`` options.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium
import numpy as np

__all__ = [
    "ENV_IDS",
    "HORIZON",
    "check_action_batch",
    "check_obs_batch",
    "condition_index",
    "l2_log_cost",
    "parse_reset_options",
    "real_vector",
    "register_envs",
]

#: Steps per episode: the paper's T = 100 at 20 Hz (5 s), enforced by Gymnasium's TimeLimit.
HORIZON: int = 100

#: Registered id -> entry point.
ENV_IDS: dict[str, str] = {
    "gymwire/Reacher3Link-v0": "gymwire.envs.reacher3link:Reacher3LinkEnv",
    "gymwire/PegInsertion-v0": "gymwire.envs.peg_insertion:PegInsertionEnv",
}


def register_envs() -> None:
    """Registers the gymwire MuJoCo tasks with Gymnasium.

    Idempotent: an id that is already in ``gymnasium.registry`` is left as it is, so calling this
    twice (or after another package registered the same id) neither warns nor re-registers.
    Both tasks get ``max_episode_steps=100``, so ``gymnasium.make`` truncates at step 100; the
    envs themselves never terminate or truncate.
    """
    for env_id, entry_point in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(id=env_id, entry_point=entry_point, max_episode_steps=HORIZON)


def l2_log_cost(
    offsets: np.ndarray, w: float, v: float, alpha: float
) -> np.ndarray:
    """The paper's distance cost ``w·‖d‖² + v·log(‖d‖² + α)`` of offsets ``d``.

    The quadratic term pulls from far away; the log term sharpens the minimum so that the last
    centimetres still matter (Levine et al. 2015, used by guided cost learning).

    Args:
        offsets: Offsets ``d``, shape ``(..., k)``; the norm is over the last axis.
        w: Weight of the squared distance.
        v: Weight of the log term.
        alpha: Offset inside the log, > 0, which bounds the cost below at ``v·log(α)``.

    Returns:
        The cost, shape ``offsets.shape[:-1]``.
    """
    sq = np.sum(np.square(offsets), axis=-1)
    return w * sq + v * np.log(sq + alpha)


def real_vector(name: str, value: Any, length: int) -> np.ndarray:
    """Converts a reset option or argument to a finite float64 vector of a given length.

    Args:
        name: What the value is, for the error message.
        value: Anything ``np.asarray`` accepts (list, tuple, array, NumPy scalars).
        length: The required number of elements.

    Returns:
        A new float64 array of shape ``(length,)``.

    Raises:
        ValueError: The value is not numeric, not one-dimensional of that length, or not finite.
    """
    try:
        arr = np.asarray(value)
    except Exception as e:  # ragged nested sequences raise here
        raise ValueError(f"{name} must be a sequence of {length} real numbers, got {value!r}") from e
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise ValueError(
            f"{name} must be a sequence of {length} real numbers, got {value!r} (dtype {arr.dtype})"
        )
    if arr.shape != (length,):
        raise ValueError(f"{name} must have shape ({length},), got shape {arr.shape}")
    out = arr.astype(np.float64)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be finite, got {out.tolist()}")
    return out


def condition_index(value: Any, count: int) -> int:
    """Validates a ``condition`` reset option.

    Args:
        value: The option's value: a Python or NumPy integer (a 0-d integer array is accepted, as
            the wire decodes scalars that way).
        count: The number of named conditions.

    Returns:
        The index as a Python int in ``[0, count)``.

    Raises:
        ValueError: The value is not an integer, or out of range.
    """
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(
            f"options['condition'] must be an integer in [0, {count - 1}], got {value!r} "
            f"of type {type(value).__name__}"
        )
    k = int(value)
    if not 0 <= k < count:
        raise ValueError(f"options['condition'] = {k} is out of range; valid conditions are 0 to {count - 1}")
    return k


def parse_reset_options(options: Mapping[str, Any] | None, allowed: Sequence[str]) -> dict[str, Any]:
    """Checks that ``reset`` options are a mapping with only known keys.

    ``None`` and ``{}`` both mean "no options" (Gymnasium's env checker passes ``{}``).

    Args:
        options: The ``options`` argument of ``reset``.
        allowed: The keys the env understands.

    Returns:
        A plain dict of the options (empty when none were given).

    Raises:
        ValueError: ``options`` is not a mapping, or has a key the env does not understand.
    """
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
    unknown = sorted(str(k) for k in options if k not in allowed)
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; this env accepts {sorted(allowed)}")
    return dict(options)


def check_obs_batch(obs: Any, dim: int) -> np.ndarray:
    """Validates states passed to ``true_cost``.

    Args:
        obs: Observations, shape ``(..., dim)``.
        dim: The state dimension.

    Returns:
        ``obs`` as a float64 array.

    Raises:
        ValueError: The last axis is not ``dim`` long.
    """
    arr = np.asarray(obs, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != dim:
        raise ValueError(f"obs must have shape (..., {dim}), got shape {arr.shape}")
    return arr


def check_action_batch(action: Any, dim: int) -> np.ndarray:
    """Validates actions passed to ``true_cost`` or ``step``.

    Args:
        action: Actions, shape ``(..., dim)``.
        dim: The action dimension.

    Returns:
        ``action`` as a float64 array.

    Raises:
        ValueError: The last axis is not ``dim`` long, or an entry is NaN or infinite.
    """
    arr = np.asarray(action, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != dim:
        raise ValueError(f"action must have shape (..., {dim}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"action must be finite, got {arr.tolist()}")
    return arr

