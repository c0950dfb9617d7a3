"""``gymwire/Reacher3Link-v0``: the 3-link reaching task of guided cost learning.

A planar arm of three 0.1 m links, driven by joint torques at 20 Hz, moves its fingertip to a
fixed target at ``(0.2, 0.1)`` m. The episode start is one of 12 named joint configurations
(``options={"condition": k}``), an explicit one (``options={"initial_state": q}``), or a random
one drawn from the env's seeded generator. See ``docs/tasks.md`` for the full description.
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

__all__ = ["Reacher3LinkEnv"]

_ASSET = os.path.join(os.path.dirname(__file__), "assets", "reacher3link.xml")

# Top-down view of the whole workspace (reach 0.3 m).
_DEFAULT_CAMERA_CONFIG: dict[str, Any] = {
    "distance": 0.9,
    "elevation": -90.0,
    "azimuth": 90.0,
    "lookat": np.array([0.0, 0.0, 0.0]),
}


class Reacher3LinkEnv(MujocoEnv, utils.EzPickle):
    """Planar 3-link arm reaching a fixed target with its fingertip.

    State (``observation``, float64, 10 entries):

    ========  =====================  =================================================
    slice     name                   meaning
    ========  =====================  =================================================
    0:3       ``joint_angles``       joint0..joint2 angles (rad); joint0 is unlimited
    3:6       ``joint_velocities``   joint angular velocities (rad/s)
    6:8       ``ee_offset``          fingertip − target, x/y (m)
    8:10      ``ee_velocity``        fingertip velocity, x/y (m/s)
    ========  =====================  =================================================

    Action: 3 normalised torques in ``[-1, 1]``, scaled by the actuators' gears
    (:attr:`TORQUE_LIMITS`, N·m). MuJoCo clamps commands outside ``[-1, 1]``.

    Cost (:meth:`true_cost`, :attr:`COST`), on the state *reached by* a step and the action
    applied in it::

        c(x, u) = w·‖d‖² + v·log(‖d‖² + α) + w_u·‖u‖²,   d = x[6:8] (ee_offset)

    with :attr:`COST_W`, :attr:`COST_V`, :attr:`COST_ALPHA`, :attr:`COST_WU`. The reward of a
    step is ``−c(obs_after_step, action)``. ``info["distance"]`` is ``‖d‖`` in metres, at reset
    and after every step.

    Reset options (at most one of them):

    * ``{"condition": k}``: start at rest in :attr:`CONDITIONS` ``[k]``, ``k`` in 0..11.
    * ``{"initial_state": q}``: start at rest at joint angles ``q`` (3 floats, joint1 and joint2
      within their limits ±2.6 rad).
    * none: joint0 uniform in ``[-π, π)``, joint1 and joint2 uniform in ``[-1.5, 1.5]``, at rest,
      drawn from ``self.np_random`` (so ``reset(seed=s)`` is reproducible).

    The env never terminates or truncates; ``gymnasium.make`` adds the 100-step TimeLimit.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["human", "rgb_array", "depth_array"],
        "render_fps": 20,
    }

    #: MuJoCo steps per control step: timestep 0.005 s × 10 = dt 0.05 s (20 Hz).
    FRAME_SKIP: ClassVar[int] = 10
    #: Fixed target of the fingertip, x/y (m), the world site ``target``.
    TARGET: ClassVar[tuple[float, float]] = (0.2, 0.1)
    #: Peak joint torques (N·m) at |action| = 1: the actuators' gears.
    TORQUE_LIMITS: ClassVar[tuple[float, float, float]] = (0.3, 0.2, 0.1)
    #: Limits of joint1 and joint2 (rad); joint0 is unlimited.
    JOINT_LIMIT: ClassVar[float] = 2.6
    #: Half-width of the random start's range for joint1 and joint2 (rad).
    RANDOM_BEND: ClassVar[float] = 1.5

    #: Cost weights: ``w·‖d‖² + v·log(‖d‖² + α) + w_u·‖u‖²``.
    COST_W: ClassVar[float] = 1.0
    COST_V: ClassVar[float] = 1.0
    COST_ALPHA: ClassVar[float] = 1e-5
    COST_WU: ClassVar[float] = 1e-3

    #: The 12 named initial joint configurations (rad), at rest. Base angles are spread round
    #: the circle every 30°; the bends vary so that the fingertip starts 0.18–0.46 m from the
    #: target, on every side of it.
    CONDITIONS: ClassVar[tuple[tuple[float, float, float], ...]] = (
        (-2.88, 0.6, 0.9),
        (-2.36, -0.6, -0.9),
        (-1.83, 1.2, -0.6),
        (-1.31, -1.2, 0.6),
        (-0.79, -0.9, -0.9),
        (-0.26, -0.9, -0.9),
        (0.26, -1.5, 1.0),
        (0.79, 1.0, 0.4),
        (1.31, 0.4, -1.2),
        (1.83, -0.4, 1.2),
        (2.36, 1.0, 0.4),
        (2.88, -1.0, -0.4),
    )

    #: Observation slices: name -> (start, stop).
    STATE_LAYOUT: ClassVar[dict[str, tuple[int, int]]] = {
        "joint_angles": (0, 3),
        "joint_velocities": (3, 6),
        "ee_offset": (6, 8),
        "ee_velocity": (8, 10),
    }
    OBS_DIM: ClassVar[int] = 10
    ACTION_DIM: ClassVar[int] = 3

    #: The true cost, as the handshake describes it: one distance term on ``ee_offset``.
    COST: ClassVar[DistanceCost] = DistanceCost(
        terms=(DistanceTerm.on(STATE_LAYOUT, "ee_offset", w=COST_W, v=COST_V, alpha=COST_ALPHA),),
        action_weight=COST_WU,
    )
    #: The learned cost's network for reaching (guided cost learning, App. D).
    COST_NETWORK: ClassVar[CostNetwork] = CostNetwork(hidden=(24, 24), features=100)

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
        self._pending_qpos: np.ndarray | None = None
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
        self._fingertip = self.model.site("fingertip").id
        self._target = np.array(self.model.site("target").pos[:2], dtype=np.float64)
        # Buffer for the fingertip's translational Jacobian (3 × nv).
        self._jacp = np.zeros((3, self.model.nv))

    # ----------------------------------------------------------------- task description

    @property
    def task_description(self) -> dict[str, Any]:
        """JSON-serializable description of the task, for the handshake metadata.

        Holds everything a remote agent needs to rebuild the true cost from observations and
        actions: the state layout, the cost's form and weights, the conditions and the metrics.
        """
        return {
            "name": "Reacher3Link",
            "env_id": "gymwire/Reacher3Link-v0",
            "dt": float(self.dt),
            "horizon": HORIZON,
            "state_dim": self.OBS_DIM,
            "action_dim": self.ACTION_DIM,
            "state_layout": [
                {"name": name, "start": start, "stop": stop}
                for name, (start, stop) in self.STATE_LAYOUT.items()
            ],
            "action": {
                "range": [-1.0, 1.0],
                "torque_limits": [float(g) for g in self.TORQUE_LIMITS],
                "meaning": "normalised joint torques: torque = clip(action, -1, 1) * torque_limit",
            },
            "target": [float(t) for t in self._target],
            "cost": self.COST.to_metadata(),
            "cost_evaluated_on": "observation after the step and the action applied in it",
            "cost_network": self.COST_NETWORK.to_metadata(),
            "conditions": {
                "kind": "initial_joint_angles",
                "count": len(self.CONDITIONS),
                "values": [list(map(float, c)) for c in self.CONDITIONS],
                "velocity": "zero",
            },
            "random_start": {
                "joint0": [-float(np.pi), float(np.pi)],
                "joint1": [-self.RANDOM_BEND, self.RANDOM_BEND],
                "joint2": [-self.RANDOM_BEND, self.RANDOM_BEND],
                "velocity": "zero",
            },
            "metrics": [
                {"name": "distance", "unit": "m", "meaning": "fingertip distance to the target"}
            ],
        }

    # ------------------------------------------------------------------------ the cost

    def true_cost(self, obs: np.ndarray, action: np.ndarray) -> float | np.ndarray:
        """The task's true cost ``w·‖d‖² + v·log(‖d‖² + α) + w_u·‖u‖²``.

        Vectorised over leading axes: ``obs`` of shape ``(..., 10)`` and ``action`` of shape
        ``(..., 3)`` broadcast against each other.

        Args:
            obs: State(s) in the layout of :attr:`STATE_LAYOUT`; ``d`` is its ``ee_offset``.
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
            action: 3 floats; MuJoCo clamps them to ``[-1, 1]`` before scaling by the gears.

        Returns:
            ``(obs, reward, False, False, info)`` with ``reward = −true_cost(obs, action)`` and
            ``info = {"distance": float}``.

        Raises:
            ValueError: The action is not 3 finite numbers.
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
        """Resets to a named, explicit or random start (see the class docstring).

        Options are validated before anything changes, so a bad reset leaves the env as it was.

        Args:
            seed: Seeds ``self.np_random``, as in Gymnasium.
            options: ``None``/``{}``, ``{"condition": k}`` or ``{"initial_state": q}``.

        Returns:
            ``(obs, info)``.

        Raises:
            ValueError: Unknown option, both options at once, a condition out of 0..11, or an
                initial state that is not 3 finite angles within the joint limits.
        """
        self._pending_qpos = self._start_from_options(options)
        return super().reset(seed=seed, options=options)

    def reset_model(self) -> np.ndarray:
        """Sets the start chosen in :meth:`reset` (drawing a random one if none was chosen)."""
        qpos = self._pending_qpos
        self._pending_qpos = None
        if qpos is None:
            qpos = np.array(
                [
                    self.np_random.uniform(-np.pi, np.pi),
                    *self.np_random.uniform(-self.RANDOM_BEND, self.RANDOM_BEND, size=2),
                ]
            )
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

    def _start_from_options(self, options: dict[str, Any] | None) -> np.ndarray | None:
        """Validates the reset options and returns the start's joint angles (None: random)."""
        opts = parse_reset_options(options, ("condition", "initial_state"))
        if "condition" in opts and "initial_state" in opts:
            raise ValueError("give either options['condition'] or options['initial_state'], not both")
        if "condition" in opts:
            k = condition_index(opts["condition"], len(self.CONDITIONS))
            return np.array(self.CONDITIONS[k], dtype=np.float64)
        if "initial_state" in opts:
            q = real_vector("options['initial_state'] (joint0..joint2 angles in rad)", opts["initial_state"], 3)
            if np.any(np.abs(q[1:]) > self.JOINT_LIMIT):
                raise ValueError(
                    f"options['initial_state'] = {q.tolist()}: joint1 and joint2 must lie within "
                    f"[-{self.JOINT_LIMIT}, {self.JOINT_LIMIT}] rad"
                )
            return q
        return None

    def _get_obs(self) -> np.ndarray:
        ee = self.data.site_xpos[self._fingertip]
        mujoco.mj_jacSite(self.model, self.data, self._jacp, None, self._fingertip)
        ee_vel = self._jacp @ self.data.qvel
        return np.concatenate(
            [self.data.qpos, self.data.qvel, ee[:2] - self._target, ee_vel[:2]]
        ).astype(np.float64)

    def _info(self, obs: np.ndarray) -> dict[str, Any]:
        return {"distance": float(np.linalg.norm(obs[slice(*self.STATE_LAYOUT["ee_offset"])]))}
