"""Snapshots restore MuJoCo state bit for bit, also in contact (where MuJoCo's solver warm start
matters), and a refused snapshot changes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from gymwire import codec
from gymwire.errors import InvalidArgument
from gymwire.server import EnvSource
from gymwire.session import Session
from gymwire.v1 import env_pb2, service_pb2
from test_tasks import _descend  # the scripted descent of the task tests

from gymwire.envs.peg_insertion import PegInsertionEnv


def _call(s: Session, **kind: object) -> service_pb2.SessionResponse:
    return s.handle(service_pb2.SessionRequest(id=1, **kind))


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

    s = Session(EnvSource("gymwire/PegInsertion-v0").make, 1, 0, None, "reject")
    env = s.instances[0].env.unwrapped
    _call(s, reset=env_pb2.ResetRequest(options=codec.dict_to_pb({"condition": 6})))
    t = 0
    while env.data.ncon == 0 or not any(env.model.geom("peg").id in (c.geom1, c.geom2) for c in env.data.contact[: env.data.ncon]):
        _call(s, step=env_pb2.StepRequest(action=codec.value_to_pb(actions[t])))
        t += 1
        assert t < len(actions) - 10, "the scripted descent never touched the hole"
    snap = _call(s, get_state=env_pb2.GetStateRequest()).get_state.state

    def replay() -> list[bytes]:
        return [_call(s, step=env_pb2.StepRequest(action=codec.value_to_pb(a))).step.SerializeToString()
                for a in actions[t : t + 10]]

    first = replay()
    _call(s, set_state=env_pb2.SetStateRequest(state=snap))
    assert replay() == first, "a snapshot taken in contact did not replay bit for bit"
    before = _call(s, get_state=env_pb2.GetStateRequest()).get_state.state
    with pytest.raises(InvalidArgument):
        _call(s, set_state=env_pb2.SetStateRequest(state=snap[:-1]))
    assert _call(s, get_state=env_pb2.GetStateRequest()).get_state.state == before
    s.close()
