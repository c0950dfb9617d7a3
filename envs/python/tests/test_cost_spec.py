"""Tests of :mod:`gymwire.cost_spec`: the typed cost description the tasks publish.

The shapes mirror ``gymwire_proto::CostSpec`` (``proto/src/cost_spec.rs``), whose Rust tests
check the same field names; ``agent/tests/policy_step.rs`` parses a served reacher's metadata
with it.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json
from typing import Any

import numpy as np
import pytest

from gymwire.cost_spec import (
    COST_KEY,
    COST_NETWORK_KEY,
    CostNetwork,
    DistanceCost,
    DistanceTerm,
    Nav2dCost,
    QuadraticCost,
    from_metadata,
)
from gymwire.envs.peg_insertion import PegInsertionEnv
from gymwire.envs.reacher3link import Reacher3LinkEnv

TASKS = [Reacher3LinkEnv, PegInsertionEnv]


def _wire(x: Any) -> Any:
    """What the other side of the handshake reads: strict JSON text, parsed again."""
    return json.loads(json.dumps(x, allow_nan=False))


EXAMPLES = [
    QuadraticCost(target=(0.0, 0.5, 0.0, 0.0), state_weights=(1.0, 1.0, 0.0, 0.0), action_weight=0.01),
    Nav2dCost(goal=(1.0, 0.0), obstacle=(0.0, 0.0), radius=0.4, w_goal=1.0, w_obstacle=200.0, action_weight=0.01),
    DistanceCost(
        terms=(
            DistanceTerm(start=0, stop=2, w=1.0, v=1.0, alpha=1e-5, name="tip_offset"),
            DistanceTerm(start=2, stop=4, w=0.5, v=0.0, alpha=1.0),
        ),
        action_weight=1e-3,
    ),
]


@pytest.mark.parametrize("spec", EXAMPLES, ids=lambda s: s.TYPE)
def test_every_form_round_trips(spec: Any) -> None:
    meta = _wire(spec.to_metadata())
    assert meta["type"] == spec.TYPE
    assert meta["action_weight"] == spec.action_weight
    assert from_metadata(meta) == spec


def test_the_wire_shape_is_the_rust_one() -> None:
    # The field names and tags gymwire_proto::CostSpec reads, spelled out.
    assert set(EXAMPLES[0].to_metadata()) == {"type", "target", "state_weights", "action_weight"}
    assert set(EXAMPLES[1].to_metadata()) == {
        "type", "goal", "obstacle", "radius", "w_goal", "w_obstacle", "action_weight"
    }
    distance = EXAMPLES[2].to_metadata()
    assert set(distance) == {"type", "terms", "action_weight"}
    assert distance["terms"][0] == {"name": "tip_offset", "start": 0, "stop": 2, "w": 1.0, "v": 1.0, "alpha": 1e-5}
    assert "name" not in distance["terms"][1]
    assert CostNetwork(hidden=(40, 40), features=20).to_metadata() == {"hidden": [40, 40], "features": 20}


@pytest.mark.parametrize(
    ("meta", "match"),
    [
        ({"terms": [], "action_weight": 0.0}, r'untagged \{"terms": …\}'),
        ({"action_weight": 0.0}, 'no "type"'),
        ({"type": "cubic"}, "unknown cost type 'cubic'"),
        ({"type": "quadratic", "target": [0.0], "state_weights": [1.0]}, r"missing field\(s\) \['action_weight'\]"),
        (
            {"type": "nav2d", "goal": [1, 0], "obstacle": [0, 0], "radius": 0.4, "w_goal": 1, "w_obstacle": 1,
             "w_action": 0.01},
            r"unknown field\(s\) \['w_action'\]",
        ),
        ({"type": "nav2d", "goal": [1, 0, 0], "obstacle": [0, 0], "radius": 0.4, "w_goal": 1, "w_obstacle": 1,
          "action_weight": 0.01}, "expected 2 numbers"),
        ({"type": "distance", "terms": [], "action_weight": 0.0}, "no terms"),
        (
            {"type": "distance", "terms": [{"start": 2, "stop": 2, "w": 1, "v": 1, "alpha": 1}], "action_weight": 0},
            r"x\[2:2\]",
        ),
        (
            {"type": "distance", "terms": [{"start": 0, "stop": 2, "w": 1, "v": 1, "alpha": 0}], "action_weight": 0},
            "'alpha' is 0.0; expected a finite number > 0",
        ),
        ({"type": "distance", "terms": [], "action_weight": 0.0, "form": "…"}, r"unknown field\(s\) \['form'\]"),
    ],
)
def test_bad_descriptions_say_what_is_wrong(meta: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        from_metadata(meta)


def test_terms_take_their_slice_from_the_state_layout() -> None:
    layout = {"q": (0, 3), "ee_offset": (3, 5)}
    term = DistanceTerm.on(layout, "ee_offset", w=1.0, v=2.0, alpha=0.5)
    assert (term.start, term.stop, term.name) == (3, 5, "ee_offset")
    with pytest.raises(KeyError, match=r"no slice 'tip'; it has \['ee_offset', 'q'\]"):
        DistanceTerm.on(layout, "tip", w=1.0, v=1.0, alpha=1.0)
    with pytest.raises(ValueError, match="every size ≥ 1"):
        CostNetwork(hidden=(0,), features=3)


@pytest.mark.parametrize("cls", TASKS, ids=lambda c: c.__name__)
def test_the_task_description_parses_back_into_the_task_cost(cls: type) -> None:
    env = cls()
    desc = _wire(env.task_description)
    spec = from_metadata(desc[COST_KEY])
    assert spec == env.COST and isinstance(spec, DistanceCost)
    assert desc[COST_KEY]["type"] == "distance"
    # Every term names a slice of the layout and lies exactly on it.
    layout = {e["name"]: (e["start"], e["stop"]) for e in desc["state_layout"]}
    assert [(t.start, t.stop) for t in spec.terms] == [layout[t.name] for t in spec.terms]
    assert [(t.w, t.v, t.alpha) for t in spec.terms] == [(env.COST_W, env.COST_V, env.COST_ALPHA)] * len(spec.terms)
    assert spec.action_weight == env.COST_WU
    assert CostNetwork.from_metadata(desc[COST_NETWORK_KEY]) == env.COST_NETWORK
    env.close()


@pytest.mark.parametrize("cls", TASKS, ids=lambda c: c.__name__)
def test_the_parsed_cost_is_minus_the_reward_exactly(cls: type) -> None:
    env = cls()
    spec = from_metadata(_wire(env.task_description)[COST_KEY])
    env.reset(seed=7)
    env.action_space.seed(7)
    observations, actions, rewards = [], [], []
    for _ in range(6):
        action = env.action_space.sample()
        obs, reward, *_ = env.step(action)
        assert float(spec.evaluate(obs, action.astype(np.float64))) == -reward
        observations.append(obs)
        actions.append(action.astype(np.float64))
        rewards.append(reward)
    batch = spec.evaluate(np.stack(observations), np.stack(actions))
    np.testing.assert_array_equal(batch, -np.array(rewards))
    env.close()
