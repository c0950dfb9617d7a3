"""Snapshots restore MuJoCo state bit for bit, also in contact (where MuJoCo's solver warm start
matters), and a refused snapshot changes nothing."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from gymwire import adapter
from gymwire.envs.peg_insertion import PegInsertionEnv
from gymwire.errors import InvalidArgument
from test_tasks import _descend  # the scripted descent of the task tests


def test_snapshot_in_contact_replays_bit_for_bit() -> None:
    # Record a descent aimed 3 cm off-centre, onto a hole wall, with a local env.
    local = PegInsertionEnv()
    actions: list[np.ndarray] = []
    step = local.step

    def recording(a: np.ndarray):  # noqa: ANN202 - wraps env.step
        actions.append(np.asarray(a, dtype=np.float32))
        return step(a)

    local.step = recording  # type: ignore[method-assign]
    _descend(local, {"condition": 6}, np.array([0.03, 0.0, 0.0]))
    local.close()

    # Replay it on the env as the server makes it, snapshotting with the adapter the core calls.
    served = gym.make("gymwire/PegInsertion-v0")
    env = served.unwrapped
    served.reset(options={"condition": 6})
    t = 0
    peg = env.model.geom("peg").id
    while env.data.ncon == 0 or not any(peg in (c.geom1, c.geom2) for c in env.data.contact[: env.data.ncon]):
        served.step(actions[t])
        t += 1
        assert t < len(actions) - 10, "the scripted descent never touched the hole"
    snap = adapter.get_state(served)

    def replay() -> list[bytes]:
        out = []
        for a in actions[t : t + 10]:
            obs, reward, terminated, truncated, _ = served.step(a)
            out.append(obs.tobytes() + np.float64(reward).tobytes() + bytes([terminated, truncated]))
        return out

    first = replay()
    adapter.set_state(served, snap)
    assert replay() == first, "a snapshot taken in contact did not replay bit for bit"
    before = adapter.get_state(served)
    with pytest.raises(InvalidArgument):
        adapter.set_state(served, snap[:-1])
    assert adapter.get_state(served) == before
    served.close()
