"""``gymwire/PegInsertion-v0``: the 7-DOF peg insertion task of guided cost learning.

A PR2-like arm, gravity-compensated and driven by joint torques at 20 Hz, inserts the peg it
holds into a 0.1 m deep hole whose position varies within a 0.1 × 0.1 m square on the table.
The episode start is the arm's fixed start pose with the hole at one of 16 grid positions
(``options={"condition": k}``), at an explicit position (``options={"hole_position": xy}``), or
at a uniformly random one. ``options={"initial_state": q}`` overrides the arm's start pose. See
``docs/tasks.md`` for the full description.
"""

from __future__ import annotations

import os
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium import utils
from gymnasium.envs.mujoco import MujocoEnv
from gymnasium.spaces import Box

from gymwire.cost_spec import CostNetwork, DistanceCost, DistanceTerm
from gymwire.envs import (
    HORIZON,
    check_action_batch,
    check_obs_batch,
    condition_index,
    parse_reset_options,
    real_vector,
)

__all__ = ["PegInsertionEnv"]

_ASSET = os.path.join(os.path.dirname(__file__), "assets", "peg_insertion.xml")

# Three-quarter view of the arm, the table and the hole region.
_DEFAULT_CAMERA_CONFIG: dict[str, Any] = {
    "distance": 1.5,
    "elevation": -25.0,
    "azimuth": 210.0,
    "lookat": np.array([0.4, -0.05, 0.2]),
}

_JOINTS: tuple[str, ...] = (
    "shoulder_pan",
    "shoulder_lift",
    "upper_arm_roll",
    "elbow_flex",
    "forearm_roll",
    "wrist_flex",
    "wrist_roll",
)


def _hole_grid(centre: tuple[float, float], size: float, n: int) -> tuple[tuple[float, float], ...]:
    """The n × n grid of hole positions spanning a square of side ``size``, corners included.

    Condition ``k`` is row ``k // n`` (x index) and column ``k % n`` (y index), x and y rising.
    Values are rounded to 1e-12 m so that, e.g., 0.6 − 0.05 reads 0.55 in the handshake.
    """
    xs = np.linspace(centre[0] - size / 2, centre[0] + size / 2, n)
    ys = np.linspace(centre[1] - size / 2, centre[1] + size / 2, n)
    return tuple((round(float(x), 12), round(float(y), 12)) for x in xs for y in ys)


class PegInsertionEnv(MujocoEnv, utils.EzPickle):
    """PR2-like 7-DOF arm inserting a peg into a hole at a varying position.

    State (``observation``, float64, 26 entries):

    ========  =====================  ======================================================
    slice     name                   meaning
    ========  =====================  ======================================================
    0:7       ``joint_angles``       the 7 joint angles (rad), order of :attr:`JOINTS`
    7:14      ``joint_velocities``   joint angular velocities (rad/s)
    14:17     ``tip_offset``         peg tip − hole bottom centre, x/y/z (m)
    17:20     ``top_offset``         peg point 0.1 m up the peg − point 0.1 m above the
                                     hole bottom centre, x/y/z (m)
    20:23     ``tip_velocity``       peg tip velocity (m/s)
    23:26     ``top_velocity``       velocity of the point 0.1 m up the peg (m/s)
    ========  =====================  ======================================================

    Both offsets vanish exactly when the peg is fully inserted and upright.

    Action: 7 normalised torques in ``[-1, 1]``, scaled by the actuators' gears
    (:attr:`TORQUE_LIMITS`, N·m). Gravity is compensated inside the simulation (``gravcomp`` on
    every arm body), so the torques only accelerate the arm, as on a robot whose driver adds
    gravity-compensation torques.

    Cost (:meth:`true_cost`, :attr:`COST`), on the state *reached by* a step and the action
    applied in it::

        c(x, u) = Σ_{d ∈ {x[14:17], x[17:20]}} (w·‖d‖² + v·log(‖d‖² + α)) + w_u·‖u‖²

    with :attr:`COST_W`, :attr:`COST_V`, :attr:`COST_ALPHA`, :attr:`COST_WU`. The reward of a
    step is ``−c(obs_after_step, action)``.

    ``info`` (at reset and after every step): ``distance`` (peg tip to hole bottom centre, m),
    ``inserted`` (``distance < INSERTED_DISTANCE``: the tip is in the lower part of the hole,
    which the walls only allow through the opening), and ``hole_x``/``hole_y``/``hole_z``
    (world position of the hole bottom centre, m).

    Reset options:

    * ``{"condition": k}``: hole at :attr:`CONDITIONS` ``[k]``, ``k`` in 0..15.
    * ``{"hole_position": (x, y)}``: hole at that position, inside :attr:`HOLE_REGION`.
    * ``{"initial_state": q}``: the arm starts at joint angles ``q`` (7 floats within the joint
      limits) instead of :attr:`START_POSE`; may be combined with either of the above, else
      the hole is at the centre of the region.
    * none: hole uniform in :attr:`HOLE_REGION`, drawn from ``self.np_random``.

    The arm always starts at rest. The env never terminates or truncates; ``gymnasium.make`` adds
    the 100-step TimeLimit.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["human", "rgb_array", "depth_array"],
        "render_fps": 20,
    }

    #: MuJoCo steps per control step: timestep 0.005 s × 10 = dt 0.05 s (20 Hz).
    FRAME_SKIP: ClassVar[int] = 10
    #: Joint names, in the order of the state and the action.
    JOINTS: ClassVar[tuple[str, ...]] = _JOINTS
    #: Peak joint torques (N·m) at |action| = 1: the actuators' gears.
    TORQUE_LIMITS: ClassVar[tuple[float, ...]] = (15.0, 15.0, 8.0, 8.0, 1.5, 1.5, 0.5)

    #: Centre of the square the hole moves in, x/y (m); the shoulder is at (0, 0, 0.55).
    HOLE_CENTRE: ClassVar[tuple[float, float]] = (0.6, 0.0)
    #: Side of that square (m).
    HOLE_REGION_SIZE: ClassVar[float] = 0.1
    #: z of the hole bottom centre (m): the table top is z = 0, the hole floor 0.02 m thick.
    HOLE_Z: ClassVar[float] = 0.02
    #: Hole depth (m): the second target point lies this far above the bottom centre.
    HOLE_DEPTH: ClassVar[float] = 0.1
    #: ``inserted`` holds when the peg tip is closer than this to the hole bottom centre (m).
    INSERTED_DISTANCE: ClassVar[float] = 0.02
    #: The 16 hole positions (x, y) of the named conditions: a 4 × 4 grid spanning the region.
    CONDITIONS: ClassVar[tuple[tuple[float, float], ...]] = _hole_grid((0.6, 0.0), 0.1, 4)

    #: The arm's start pose (rad): peg roughly downwards, its tip 0.2 m above the table and
    #: 0.3 m to the right of the region's centre.
    START_POSE: ClassVar[tuple[float, ...]] = (-0.5, -0.3, 0.0, 1.2, 0.0, 1.0, 0.0)

    #: Cost weights, per peg point: ``w·‖d‖² + v·log(‖d‖² + α)``; torque penalty ``w_u·‖u‖²``.
    COST_W: ClassVar[float] = 1.0
    COST_V: ClassVar[float] = 1.0
    COST_ALPHA: ClassVar[float] = 1e-5
    COST_WU: ClassVar[float] = 1e-3

    #: Observation slices: name -> (start, stop).
    STATE_LAYOUT: ClassVar[dict[str, tuple[int, int]]] = {
        "joint_angles": (0, 7),
        "joint_velocities": (7, 14),
        "tip_offset": (14, 17),
        "top_offset": (17, 20),
        "tip_velocity": (20, 23),
        "top_velocity": (23, 26),
    }
    OBS_DIM: ClassVar[int] = 26
    ACTION_DIM: ClassVar[int] = 7

    #: The true cost, as the handshake describes it: a distance term on each peg point's offset.
    COST: ClassVar[DistanceCost] = DistanceCost(
        terms=(
            DistanceTerm.on(STATE_LAYOUT, "tip_offset", w=COST_W, v=COST_V, alpha=COST_ALPHA),
            DistanceTerm.on(STATE_LAYOUT, "top_offset", w=COST_W, v=COST_V, alpha=COST_ALPHA),
        ),
        action_weight=COST_WU,
    )
    #: The learned cost's network for peg insertion (guided cost learning, App. D).
    COST_NETWORK: ClassVar[CostNetwork] = CostNetwork(hidden=(52, 52), features=100)

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
    ) -> None:
        """Builds the env.

        Args:
            render_mode: ``None``, ``"human"``, ``"rgb_array"`` or ``"depth_array"``.
            width: Width of rendered frames (pixels).
            height: Height of rendered frames (pixels).

        Raises:
            ValueError: ``render_mode`` is not one of the supported modes.
        """
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self._pending: tuple[np.ndarray, np.ndarray | None] | None = None
        utils.EzPickle.__init__(self, render_mode, width, height)
        MujocoEnv.__init__(
            self,
            _ASSET,
            self.FRAME_SKIP,
            observation_space=Box(low=-np.inf, high=np.inf, shape=(self.OBS_DIM,), dtype=np.float64),
            render_mode=render_mode,
            width=width,
            height=height,
            default_camera_config=_DEFAULT_CAMERA_CONFIG,
        )
        self._hole_body = self.model.body("hole").id
        self._tip = self.model.site("peg_tip").id
        self._top = self.model.site("peg_top").id
        self._hole_bottom = self.model.site("hole_bottom").id
        self._hole_top = self.model.site("hole_top").id
        # Limits of the 7 joints; the unlimited roll joints get ±inf, so range checks need no
        # special case.
        limited = self.model.jnt_limited.astype(bool)
        self._qlow = np.where(limited, self.model.jnt_range[:, 0], -np.inf)
        self._qhigh = np.where(limited, self.model.jnt_range[:, 1], np.inf)
        # Buffers for the two peg points' translational Jacobians (3 × nv).
        self._jac_tip = np.zeros((3, self.model.nv))
        self._jac_top = np.zeros((3, self.model.nv))

    # ----------------------------------------------------------------- task description

    @property
    def hole_region(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The square the hole moves in: ``((x_min, x_max), (y_min, y_max))`` (m)."""
        half = self.HOLE_REGION_SIZE / 2
        cx, cy = self.HOLE_CENTRE
        # Rounded like CONDITIONS, so the grid's corners are exactly the region's.
        return (round(cx - half, 12), round(cx + half, 12)), (round(cy - half, 12), round(cy + half, 12))

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper joint limits (rad), new arrays; ±inf for the unlimited roll joints."""
        return self._qlow.copy(), self._qhigh.copy()

    @property
    def hole_position(self) -> np.ndarray:
        """World position of the hole bottom centre (m), a new array."""
        return self.data.site_xpos[self._hole_bottom].copy()

    @property
    def task_description(self) -> dict[str, Any]:
        """JSON-serializable description of the task, for the handshake metadata.

        Holds everything a remote agent needs to rebuild the true cost from observations and
        actions: the state layout, the cost's form and weights, the conditions and the metrics.
        """
        (x_lo, x_hi), (y_lo, y_hi) = self.hole_region
        return {
            "name": "PegInsertion",
            "env_id": "gymwire/PegInsertion-v0",
            "dt": float(self.dt),
            "horizon": HORIZON,
            "state_dim": self.OBS_DIM,
            "action_dim": self.ACTION_DIM,
            "state_layout": [
                {"name": name, "start": start, "stop": stop}
                for name, (start, stop) in self.STATE_LAYOUT.items()
            ],
            "joints": list(self.JOINTS),
            "joint_limits": {
                name: [float(lo), float(hi)]
                for name, lo, hi in zip(self.JOINTS, self._qlow, self._qhigh, strict=True)
                if np.isfinite(lo)
            },
            "continuous_joints": [
                name for name, lo in zip(self.JOINTS, self._qlow, strict=True) if not np.isfinite(lo)
            ],
            "action": {
                "range": [-1.0, 1.0],
                "torque_limits": [float(g) for g in self.TORQUE_LIMITS],
                "meaning": "normalised joint torques: torque = clip(action, -1, 1) * torque_limit",
                "gravity": "compensated by the simulator (MuJoCo gravcomp on every arm body)",
            },
            "cost": self.COST.to_metadata(),
            "cost_evaluated_on": "observation after the step and the action applied in it",
            "cost_network": self.COST_NETWORK.to_metadata(),
            "conditions": {
                "kind": "hole_position_xy",
                "count": len(self.CONDITIONS),
                "values": [list(c) for c in self.CONDITIONS],
                "grid": "4 x 4; condition k has x index k // 4 and y index k % 4",
                "hole_z": self.HOLE_Z,
                "arm_start": [float(q) for q in self.START_POSE],
                "velocity": "zero",
            },
            "hole_region": {"x": [x_lo, x_hi], "y": [y_lo, y_hi], "z": self.HOLE_Z},
            "hole": self._geometry(),
            "random_start": {"hole_position": "uniform in hole_region", "arm": "arm_start, at rest"},
            "metrics": [
                {"name": "distance", "unit": "m", "meaning": "peg tip distance to the hole bottom centre"},
                {
                    "name": "inserted",
                    "unit": "bool",
                    "meaning": f"distance < {self.INSERTED_DISTANCE} m: the tip is inside the hole",
                },
            ],
        }

    # ------------------------------------------------------------------------ the cost

    def true_cost(self, obs: np.ndarray, action: np.ndarray) -> float | np.ndarray:
        """The task's true cost, summed over the two peg points, plus the torque penalty.

        Vectorised over leading axes: ``obs`` of shape ``(..., 26)`` and ``action`` of shape
        ``(..., 7)`` broadcast against each other.

        Args:
            obs: State(s) in the layout of :attr:`STATE_LAYOUT`; the offsets are its
                ``tip_offset`` and ``top_offset``.
            action: Normalised action(s) ``u``, as passed to :meth:`step`.

        Returns:
            A Python float for a single state and action, else an array of the broadcast
            leading shape.

        Raises:
            ValueError: Wrong trailing dimensions, shapes that do not broadcast, or a non-finite
                action.
        """
        x = check_obs_batch(obs, self.OBS_DIM)
        u = check_action_batch(action, self.ACTION_DIM)
        try:
            cost = self.COST.evaluate(x, u)
        except ValueError as e:
            raise ValueError(f"obs shape {x.shape} and action shape {u.shape} do not broadcast") from e
        if np.ndim(cost) == 0:
            return float(cost)
        return cost

    # ------------------------------------------------------------------------ gym API

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Applies the normalised torques for one control step (0.05 s).

        Args:
            action: 7 floats; MuJoCo clamps them to ``[-1, 1]`` before scaling by the gears.

        Returns:
            ``(obs, reward, False, False, info)`` with ``reward = −true_cost(obs, action)``.

        Raises:
            ValueError: The action is not 7 finite numbers.
        """
        u = np.asarray(action)
        if u.shape != (self.ACTION_DIM,):
            raise ValueError(f"action must have shape ({self.ACTION_DIM},), got shape {u.shape}")
        u = check_action_batch(u, self.ACTION_DIM)
        self.do_simulation(u, self.frame_skip)
        # mj_step leaves positions, Jacobians and contacts computed at the start of its last
        # substep; recompute them for the state reached, so the observation is a function of
        # (qpos, qvel) alone. It changes no state: the trajectory is the same either way.
        mujoco.mj_forward(self.model, self.data)
        obs = self._get_obs()
        reward = -self.true_cost(obs, u)
        if self.render_mode == "human":
            self.render()
        return obs, float(reward), False, False, self._info(obs)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Resets the arm and moves the hole (see the class docstring).

        Options are validated before anything changes, so a bad reset leaves the env as it was.

        Args:
            seed: Seeds ``self.np_random``, as in Gymnasium.
            options: ``None``/``{}`` or a dict with ``condition`` or ``hole_position`` (not both),
                and optionally ``initial_state``.

        Returns:
            ``(obs, info)``.

        Raises:
            ValueError: Unknown option, ``condition`` and ``hole_position`` together, a condition
                out of 0..15, a hole position outside the region, or an initial state that is
                not 7 finite angles within the joint limits.
        """
        self._pending = self._start_from_options(options)
        return super().reset(seed=seed, options=options)

    def reset_model(self) -> np.ndarray:
        """Moves the hole and sets the arm to the start chosen in :meth:`reset`."""
        pending = self._pending
        self._pending = None
        qpos, hole_xy = pending if pending is not None else (np.array(self.START_POSE), None)
        if hole_xy is None:
            (x_lo, x_hi), (y_lo, y_hi) = self.hole_region
            hole_xy = np.array(
                [self.np_random.uniform(x_lo, x_hi), self.np_random.uniform(y_lo, y_hi)]
            )
        # The hole is a static body: its pose is model data. set_state's mj_forward then
        # recomputes every world position, the hole's sites included.
        self.model.body_pos[self._hole_body] = (hole_xy[0], hole_xy[1], self.HOLE_Z)
        self.set_state(qpos, np.zeros(self.model.nv))
        return self._get_obs()

    def _get_reset_info(self) -> dict[str, Any]:
        return self._info(self._get_obs())

    def metrics(self) -> dict[str, Any]:
        """The task metrics of the current simulator state: what ``info`` carries.

        Useful after :meth:`set_state`, which sets a state without stepping.
        """
        return self._info(self._get_obs())

    # ------------------------------------------------------------------------ internals

    def _start_from_options(
        self, options: dict[str, Any] | None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Validates the reset options: the arm's start and the hole's x/y (None: random)."""
        opts = parse_reset_options(options, ("condition", "hole_position", "initial_state"))
        if "condition" in opts and "hole_position" in opts:
            raise ValueError("give either options['condition'] or options['hole_position'], not both")
        hole_xy: np.ndarray | None = None
        if "condition" in opts:
            k = condition_index(opts["condition"], len(self.CONDITIONS))
            hole_xy = np.array(self.CONDITIONS[k], dtype=np.float64)
        elif "hole_position" in opts:
            hole_xy = real_vector("options['hole_position'] (hole x, y in m)", opts["hole_position"], 2)
            (x_lo, x_hi), (y_lo, y_hi) = self.hole_region
            if not (x_lo <= hole_xy[0] <= x_hi and y_lo <= hole_xy[1] <= y_hi):
                raise ValueError(
                    f"options['hole_position'] = {hole_xy.tolist()} is outside the hole region "
                    f"x in [{x_lo}, {x_hi}], y in [{y_lo}, {y_hi}] (m)"
                )
        if "initial_state" in opts:
            qpos = real_vector(
                f"options['initial_state'] (angles in rad of {', '.join(self.JOINTS)})",
                opts["initial_state"],
                self.ACTION_DIM,
            )
            bad = [
                f"{name} = {q} not in [{lo}, {hi}]"
                for name, q, lo, hi in zip(self.JOINTS, qpos, self._qlow, self._qhigh, strict=True)
                if not lo <= q <= hi
            ]
            if bad:
                raise ValueError(f"options['initial_state'] is outside the joint limits: {'; '.join(bad)}")
            if hole_xy is None:
                hole_xy = np.array(self.HOLE_CENTRE, dtype=np.float64)
        else:
            qpos = np.array(self.START_POSE, dtype=np.float64)
        return qpos, hole_xy

    def _geometry(self) -> dict[str, float]:
        """Hole and peg dimensions (m), read from the model so they cannot drift from the XML."""
        wall = self.model.geom("wall_px")
        peg = self.model.geom("peg")
        radius, half_segment = float(peg.size[0]), float(peg.size[1])
        geometry = {
            "depth": float(self.model.site("hole_top").pos[2]),
            "inner_width": 2.0 * float(wall.pos[0] - wall.size[0]),
            "peg_radius": radius,
            "peg_length": 2.0 * (half_segment + radius),
        }
        return {k: round(v, 12) for k, v in geometry.items()}

    def _get_obs(self) -> np.ndarray:
        mujoco.mj_jacSite(self.model, self.data, self._jac_tip, None, self._tip)
        mujoco.mj_jacSite(self.model, self.data, self._jac_top, None, self._top)
        xpos = self.data.site_xpos
        return np.concatenate(
            [
                self.data.qpos,
                self.data.qvel,
                xpos[self._tip] - xpos[self._hole_bottom],
                xpos[self._top] - xpos[self._hole_top],
                self._jac_tip @ self.data.qvel,
                self._jac_top @ self.data.qvel,
            ]
        ).astype(np.float64)

    def _info(self, obs: np.ndarray) -> dict[str, Any]:
        distance = float(np.linalg.norm(obs[slice(*self.STATE_LAYOUT["tip_offset"])]))
        hole = self.data.site_xpos[self._hole_bottom]
        return {
            "distance": distance,
            "inserted": distance < self.INSERTED_DISTANCE,
            "hole_x": float(hole[0]),
            "hole_y": float(hole[1]),
            "hole_z": float(hole[2]),
        }
