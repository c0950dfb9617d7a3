"""The typed description of a task's true cost, as the handshake carries it.

The Python mirror of ``gymwire_proto::CostSpec`` (``proto/src/cost_spec.rs``): one dataclass per
form, each with ``to_metadata()`` (the tagged JSON object an env puts under ``"cost"`` in its
task description) and :func:`from_metadata` to read one back. The reward of every task is
``−c(x, u)``.

* :class:`QuadraticCost` ``{"type": "quadratic", "target", "state_weights", "action_weight"}``:
  ``c = Σ_i s_i (x_i − x*_i)² + w_u ‖u‖²``;
* :class:`Nav2dCost` ``{"type": "nav2d", "goal", "obstacle", "radius", "w_goal", "w_obstacle",
  "action_weight"}``: ``c = w_goal ‖p − g‖² + w_obstacle max(0, R − ‖p − o‖)² + w_u ‖u‖²``,
  ``p = x[0:2]``;
* :class:`DistanceCost` ``{"type": "distance", "terms": [{"name", "start", "stop", "w", "v",
  "alpha"}, …], "action_weight"}``: ``c = Σ_terms (w ‖d‖² + v log(‖d‖² + α)) + w_u ‖u‖²``,
  ``d = x[start:stop]``. Build its terms with :meth:`DistanceTerm.on`, which takes the slice from
  the task's state layout by name, so no offset is written twice.

:class:`CostNetwork` is the size of the learned cost's network that suits a task, published
beside the cost under ``"cost_network"`` so that an agent need not guess it from the env id.

Parsing is strict, as on the Rust side: the ``"type"`` tag is required and unknown fields are
errors. ``docs/tasks.md`` describes the shapes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from gymwire.envs import l2_log_cost

__all__ = [
    "COST_KEY",
    "COST_NETWORK_KEY",
    "CostNetwork",
    "CostSpec",
    "DistanceCost",
    "DistanceTerm",
    "Nav2dCost",
    "QuadraticCost",
    "from_metadata",
]

#: The key of the cost in a task description.
COST_KEY = "cost"
#: The key of the network hint in a task description.
COST_NETWORK_KEY = "cost_network"


def _weight(what: str, w: float, *, positive: bool = False) -> float:
    w = float(w)
    if not math.isfinite(w) or w < 0 or (positive and w == 0):
        bound = "> 0" if positive else "≥ 0"
        raise ValueError(f"cost field {what!r} is {w}; expected a finite number {bound}")
    return w


def _pair(what: str, value: Any) -> tuple[float, float]:
    pair = tuple(float(v) for v in value)
    if len(pair) != 2:
        raise ValueError(f"cost field {what!r} is {list(value)!r}; expected 2 numbers")
    return pair[0], pair[1]


def _fields(kind: str, data: Mapping[str, Any], required: Sequence[str], optional: Sequence[str] = ()) -> None:
    missing = [k for k in required if k not in data]
    unknown = sorted(str(k) for k in data if k not in required and k not in optional)
    if missing or unknown:
        problems = [f"missing field(s) {missing}"] if missing else []
        problems += [f"unknown field(s) {unknown}"] if unknown else []
        raise ValueError(
            f"the {kind} description {dict(data)!r} has {'; '.join(problems)}; "
            f"expected the fields {list(required) + list(optional)}"
        )


@dataclass(frozen=True)
class DistanceTerm:
    """One term ``w ‖d‖² + v log(‖d‖² + α)`` of a :class:`DistanceCost`, ``d = x[start:stop]``."""

    start: int
    stop: int
    w: float
    v: float
    alpha: float
    #: The state layout's name of the slice, where the task has a layout.
    name: str | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.start < self.stop:
            raise ValueError(f"a distance term slices x[{self.start}:{self.stop}]; expected 0 ≤ start < stop")
        _weight("w", self.w)
        _weight("v", self.v)
        _weight("alpha", self.alpha, positive=True)

    @classmethod
    def on(
        cls, layout: Mapping[str, tuple[int, int]], name: str, *, w: float, v: float, alpha: float
    ) -> DistanceTerm:
        """The term on the slice ``layout[name]`` of a task's ``STATE_LAYOUT``.

        Raises:
            KeyError: ``name`` is not in the layout (the message lists the names that are).
        """
        if name not in layout:
            raise KeyError(f"the state layout has no slice {name!r}; it has {sorted(layout)}")
        start, stop = layout[name]
        return cls(start=start, stop=stop, w=w, v=v, alpha=alpha, name=name)

    def to_metadata(self) -> dict[str, Any]:
        """The JSON object of the term (``name`` only where there is one)."""
        out: dict[str, Any] = {} if self.name is None else {"name": self.name}
        out.update(start=self.start, stop=self.stop, w=self.w, v=self.v, alpha=self.alpha)
        return out

    @classmethod
    def from_metadata(cls, data: Mapping[str, Any]) -> DistanceTerm:
        """Reads a term back; strict about its fields."""
        _fields("distance term", data, ("start", "stop", "w", "v", "alpha"), ("name",))
        return cls(
            start=int(data["start"]),
            stop=int(data["stop"]),
            w=float(data["w"]),
            v=float(data["v"]),
            alpha=float(data["alpha"]),
            name=data.get("name"),
        )

    def evaluate(self, obs: np.ndarray) -> np.ndarray:
        """``w ‖d‖² + v log(‖d‖² + α)`` of states ``obs`` ``(..., dX)``, shape ``obs.shape[:-1]``."""
        return l2_log_cost(obs[..., self.start : self.stop], self.w, self.v, self.alpha)


@dataclass(frozen=True)
class QuadraticCost:
    """``c = Σ_i s_i (x_i − x*_i)² + w_u ‖u‖²``."""

    TYPE: ClassVar[str] = "quadratic"
    target: tuple[float, ...]
    state_weights: tuple[float, ...]
    action_weight: float

    def __post_init__(self) -> None:
        if len(self.target) != len(self.state_weights):
            raise ValueError(
                f"a quadratic cost has {len(self.target)} targets and {len(self.state_weights)} state weights; "
                "expected one of each per state entry"
            )
        for i, s in enumerate(self.state_weights):
            _weight(f"state_weights[{i}]", s)
        _weight("action_weight", self.action_weight)

    def to_metadata(self) -> dict[str, Any]:
        """The tagged JSON object, for the task description's ``"cost"``."""
        return {
            "type": self.TYPE,
            "target": [float(t) for t in self.target],
            "state_weights": [float(s) for s in self.state_weights],
            "action_weight": float(self.action_weight),
        }


@dataclass(frozen=True)
class Nav2dCost:
    """``c = w_goal ‖p − g‖² + w_obstacle max(0, R − ‖p − o‖)² + w_u ‖u‖²``, ``p = x[0:2]``."""

    TYPE: ClassVar[str] = "nav2d"
    goal: tuple[float, float]
    obstacle: tuple[float, float]
    radius: float
    w_goal: float
    w_obstacle: float
    action_weight: float

    def __post_init__(self) -> None:
        if len(self.goal) != 2 or len(self.obstacle) != 2:
            raise ValueError(f"a nav2d cost needs a 2D goal and obstacle, got {self.goal} and {self.obstacle}")
        for what in ("radius", "w_goal", "w_obstacle", "action_weight"):
            _weight(what, getattr(self, what))

    def to_metadata(self) -> dict[str, Any]:
        """The tagged JSON object, for the task description's ``"cost"``."""
        return {
            "type": self.TYPE,
            "goal": [float(g) for g in self.goal],
            "obstacle": [float(o) for o in self.obstacle],
            "radius": float(self.radius),
            "w_goal": float(self.w_goal),
            "w_obstacle": float(self.w_obstacle),
            "action_weight": float(self.action_weight),
        }


@dataclass(frozen=True)
class DistanceCost:
    """``c = Σ_terms (w ‖x[start:stop]‖² + v log(‖x[start:stop]‖² + α)) + w_u ‖u‖²``."""

    TYPE: ClassVar[str] = "distance"
    terms: tuple[DistanceTerm, ...]
    action_weight: float

    def __post_init__(self) -> None:
        if not self.terms:
            raise ValueError("a distance cost has no terms; expected at least one")
        _weight("action_weight", self.action_weight)

    def to_metadata(self) -> dict[str, Any]:
        """The tagged JSON object, for the task description's ``"cost"``."""
        return {
            "type": self.TYPE,
            "terms": [t.to_metadata() for t in self.terms],
            "action_weight": float(self.action_weight),
        }

    def evaluate(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The cost of states ``obs`` ``(..., dX)`` and actions ``action`` ``(..., dU)``.

        The terms are summed in order, then the action term added: the order of operations the
        tasks' rewards have always used, so rewards are unchanged to the last bit.

        Raises:
            ValueError: The shapes do not broadcast.
        """
        total = self.terms[0].evaluate(obs)
        for term in self.terms[1:]:
            total = total + term.evaluate(obs)
        return total + self.action_weight * np.sum(np.square(action), axis=-1)


#: A task's true cost, one of the three forms.
CostSpec = QuadraticCost | Nav2dCost | DistanceCost


@dataclass(frozen=True)
class CostNetwork:
    """The learned cost's network that suits a task: ReLU layers ``hidden``, then ``features``."""

    hidden: tuple[int, ...]
    features: int

    def __post_init__(self) -> None:
        if self.features < 1 or any(h < 1 for h in self.hidden):
            raise ValueError(
                f"the cost network hint has hidden = {list(self.hidden)}, features = {self.features}; "
                "expected every size ≥ 1"
            )

    def to_metadata(self) -> dict[str, Any]:
        """The JSON object, for the task description's ``"cost_network"``."""
        return {"hidden": [int(h) for h in self.hidden], "features": int(self.features)}

    @classmethod
    def from_metadata(cls, data: Mapping[str, Any]) -> CostNetwork:
        """Reads the hint back; strict about its fields."""
        _fields("cost network", data, ("hidden", "features"))
        return cls(hidden=tuple(int(h) for h in data["hidden"]), features=int(data["features"]))


def from_metadata(data: Mapping[str, Any]) -> CostSpec:
    """Reads a cost description (the task description's ``"cost"``) back into its dataclass.

    Raises:
        ValueError: No ``"type"`` (the untagged ``{"terms": …}`` shape of before included), an
            unknown type, missing or unknown fields, or values the dataclass refuses.
    """
    kind = data.get("type")
    if kind is None:
        legacy = ' (an untagged {"terms": …} cost is the shape before the typed description)' if "terms" in data else ""
        raise ValueError(f'the cost description has no "type"{legacy}; expected "quadratic", "nav2d" or "distance"')
    body = {k: v for k, v in data.items() if k != "type"}
    if kind == QuadraticCost.TYPE:
        _fields("quadratic cost", body, ("target", "state_weights", "action_weight"))
        return QuadraticCost(
            target=tuple(float(t) for t in body["target"]),
            state_weights=tuple(float(s) for s in body["state_weights"]),
            action_weight=float(body["action_weight"]),
        )
    if kind == Nav2dCost.TYPE:
        _fields("nav2d cost", body, ("goal", "obstacle", "radius", "w_goal", "w_obstacle", "action_weight"))
        return Nav2dCost(
            goal=_pair("goal", body["goal"]),
            obstacle=_pair("obstacle", body["obstacle"]),
            radius=float(body["radius"]),
            w_goal=float(body["w_goal"]),
            w_obstacle=float(body["w_obstacle"]),
            action_weight=float(body["action_weight"]),
        )
    if kind == DistanceCost.TYPE:
        _fields("distance cost", body, ("terms", "action_weight"))
        return DistanceCost(
            terms=tuple(DistanceTerm.from_metadata(t) for t in body["terms"]),
            action_weight=float(body["action_weight"]),
        )
    raise ValueError(f'unknown cost type {kind!r}; expected "quadratic", "nav2d" or "distance"')
