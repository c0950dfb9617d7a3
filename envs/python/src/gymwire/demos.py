"""Demonstration files written by ``gcl demos`` (and read by guided cost learning).

The format is safetensors (an 8-byte little-endian header length, a JSON header, raw
little-endian tensors), so ``safetensors.numpy.load_file`` reads it too; :func:`load` needs
nothing but NumPy and checks what the Rust reader checks. The tensors and metadata are listed
in ``docs/demos.md``.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "gymwire-demos"
VERSION = 1
_DTYPES = {"F64": np.dtype("<f8"), "I64": np.dtype("<i8")}


@dataclass
class Demos:
    """Demonstrations of one task.

    Attributes:
        env_id: The env they were recorded on.
        conditions: The env's condition number of each controller, ``[C]``.
        task: The env's metadata (task description, with the cost).
        states: ``[N, T+1, dX]`` flattened observations.
        actions: ``[N, T, dU]`` actions as applied (clipped to the action Box).
        commanded_actions: ``[N, T, dU]`` actions as the controller commanded them.
        rewards: ``[N, T]``.
        noise: ``[N, T, dU]`` the standard-normal noise the controller used.
        condition: ``[N]`` index into ``conditions`` of each trajectory.
        controller_gain: ``[C, T, dU, dX]``; ``controller_bias`` ``[C, T, dU]``;
            ``controller_chol`` ``[C, T, dU, dU]`` (lower Cholesky factor of the covariance).
    """

    env_id: str
    conditions: list[int]
    task: dict[str, Any]
    states: np.ndarray
    actions: np.ndarray
    commanded_actions: np.ndarray
    rewards: np.ndarray
    noise: np.ndarray
    condition: np.ndarray
    controller_gain: np.ndarray
    controller_bias: np.ndarray
    controller_chol: np.ndarray
    created_by: str

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[1])


def load(path: str | Path) -> Demos:
    """Reads and validates a demos file; raises ``ValueError`` naming what is wrong."""
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) < 8:
        raise ValueError(f"{path}: {len(raw)} bytes is too short for a safetensors file; the file is truncated")
    (hlen,) = struct.unpack("<Q", raw[:8])
    if hlen > len(raw) - 8:
        raise ValueError(f"{path}: header of {hlen} bytes does not fit; the file is truncated or not safetensors")
    try:
        header = json.loads(raw[8 : 8 + hlen])
    except ValueError as e:
        raise ValueError(f"{path}: header is not JSON ({e}); expected a safetensors header") from None
    meta = header.pop("__metadata__", None)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file (format {None if meta is None else meta.get('format')!r})")
    if meta.get("version") != str(VERSION):
        raise ValueError(f"{path}: version {meta.get('version')!r} is not supported; expected {VERSION}")
    data = memoryview(raw)[8 + hlen :]
    t, dx, du = (int(meta[k]) for k in ("horizon", "dx", "du"))
    conditions = json.loads(meta["conditions"])

    def tensor(name: str, dtype: str, shape: tuple[int, ...] | None) -> np.ndarray:
        entry = header.get(name)
        if entry is None:
            raise ValueError(f"{path}: tensor {name!r} is missing")
        if entry["dtype"] != dtype:
            raise ValueError(f"{path}: tensor {name!r} has dtype {entry['dtype']}; expected {dtype}")
        begin, end = entry["data_offsets"]
        if end > len(data):
            raise ValueError(f"{path}: tensor {name!r} ends past the data; the file is truncated")
        arr = np.frombuffer(data[begin:end], dtype=_DTYPES[dtype]).reshape(entry["shape"])
        if shape is not None and arr.shape != shape:
            raise ValueError(f"{path}: tensor {name!r} has shape {arr.shape}; the metadata implies {shape}")
        return arr

    condition = tensor("condition", "I64", None)
    n, c = condition.shape[0], len(conditions)
    demos = Demos(
        env_id=meta["env_id"],
        conditions=conditions,
        task=json.loads(meta["task"]),
        states=tensor("states", "F64", (n, t + 1, dx)),
        actions=tensor("actions", "F64", (n, t, du)),
        commanded_actions=tensor("commanded_actions", "F64", (n, t, du)),
        rewards=tensor("rewards", "F64", (n, t)),
        noise=tensor("noise", "F64", (n, t, du)),
        condition=condition,
        controller_gain=tensor("controller_gain", "F64", (c, t, du, dx)),
        controller_bias=tensor("controller_bias", "F64", (c, t, du)),
        controller_chol=tensor("controller_chol", "F64", (c, t, du, du)),
        created_by=meta.get("created_by", ""),
    )
    if n and (condition.min() < 0 or condition.max() >= c):
        raise ValueError(f"{path}: condition indices must be in 0..{c}")
    return demos
