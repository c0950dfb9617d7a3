"""gymwire.demos reads the safetensors demos files `gcl demos` writes (the Rust side is tested
against this reader in agent/tests/policy_step.rs); here: layout checks and error messages."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from gymwire.demos import FORMAT, load


def write(path, tensors: dict[str, np.ndarray], meta: dict[str, str]) -> None:
    header: dict = {"__metadata__": meta}
    offset, blobs = 0, []
    for name, arr in tensors.items():
        dtype = {np.dtype("<f8"): "F64", np.dtype("<i8"): "I64"}[arr.dtype]
        blob = np.ascontiguousarray(arr).tobytes()
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [offset, offset + len(blob)]}
        offset += len(blob)
        blobs.append(blob)
    head = json.dumps(header).encode()
    head += b" " * (-len(head) % 8)
    path.write_bytes(struct.pack("<Q", len(head)) + head + b"".join(blobs))


def demos_file(path, n=3, t=4, dx=2, du=1, c=2, **meta_overrides):
    rng = np.random.default_rng(0)
    tensors = {
        "states": rng.normal(size=(n, t + 1, dx)),
        "actions": rng.normal(size=(n, t, du)),
        "commanded_actions": rng.normal(size=(n, t, du)),
        "rewards": rng.normal(size=(n, t)),
        "noise": rng.normal(size=(n, t, du)),
        "condition": np.array([0, 1, 1][:n], dtype="<i8"),
        "controller_gain": rng.normal(size=(c, t, du, dx)),
        "controller_bias": rng.normal(size=(c, t, du)),
        "controller_chol": np.tile(np.eye(du), (c, t, 1, 1)),
    }
    meta = {
        "format": FORMAT, "version": "1", "env_id": "PointMass-v0", "horizon": str(t), "dx": str(dx),
        "du": str(du), "conditions": json.dumps(list(range(c))), "task": json.dumps({"cost": {"type": "quadratic"}}),
        "created_by": "test",
    }
    meta.update(meta_overrides)
    write(path, tensors, meta)
    return tensors


def test_load_returns_the_arrays_with_their_shapes(tmp_path):
    p = tmp_path / "d.safetensors"
    tensors = demos_file(p)
    d = load(p)
    assert d.env_id == "PointMass-v0" and d.conditions == [0, 1] and d.horizon == 4
    np.testing.assert_array_equal(d.states, tensors["states"])
    np.testing.assert_array_equal(d.condition, [0, 1, 1])
    assert d.controller_gain.shape == (2, 4, 1, 2)
    assert d.task["cost"]["type"] == "quadratic"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"format": "something-else"}, "not a gymwire-demos file"),
        ({"version": "2"}, "version '2' is not supported"),
        ({"horizon": "5"}, "the metadata implies"),
        ({"conditions": json.dumps([0])}, "the metadata implies"),
    ],
)
def test_foreign_or_inconsistent_files_are_refused(tmp_path, overrides, message):
    p = tmp_path / "d.safetensors"
    demos_file(p, **overrides)
    with pytest.raises(ValueError, match=message):
        load(p)


def test_truncated_files_say_so(tmp_path):
    p = tmp_path / "d.safetensors"
    demos_file(p)
    raw = p.read_bytes()
    for cut in (3, 12, len(raw) - 8):
        p.write_bytes(raw[:cut])
        with pytest.raises(ValueError, match="truncated"):
            load(p)
