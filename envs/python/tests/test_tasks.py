"""Tests of the MuJoCo tasks ``gymwire/Reacher3Link-v0`` and ``gymwire/PegInsertion-v0``.

Run headless: rendering uses EGL (set below unless the caller chose a backend).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

from gymwire.envs import ENV_IDS, HORIZON, register_envs
from gymwire.envs.peg_insertion import PegInsertionEnv
from gymwire.envs.reacher3link import Reacher3LinkEnv

register_envs()

REACHER = "gymwire/Reacher3Link-v0"
PEG = "gymwire/PegInsertion-v0"
CLASSES: dict[str, type[gym.Env]] = {REACHER: Reacher3LinkEnv, PEG: PegInsertionEnv}
DIMS: dict[str, tuple[int, int]] = {REACHER: (10, 3), PEG: (26, 7)}

# check_env advises against unbounded Box observation spaces. The tasks' observation space is
# Box(-inf, inf) by specification, like Gymnasium's own MuJoCo envs and the native gymwire envs,
# so exactly these two advisories are tolerated; any other warning fails the test.
_UNBOUNDED_BOX_ADVICE = (
    "A Box observation space minimum value is -infinity",
    "A Box observation space maximum value is infinity",
)


@contextmanager
def no_unexpected_warnings() -> Iterator[None]:
    """Fails the test if the block emits any warning other than the unbounded-Box advice."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    unexpected = [
        f"{w.category.__name__}: {w.message}"
        for w in caught
        if not any(advice in str(w.message) for advice in _UNBOUNDED_BOX_ADVICE)
    ]
    assert not unexpected, f"unexpected warnings: {unexpected}"


# --------------------------------------------------------------------------- registration


def test_register_envs_is_idempotent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_envs()
        register_envs()
    for env_id, entry_point in ENV_IDS.items():
        spec = gym.spec(env_id)
        assert spec.entry_point == entry_point
        assert spec.max_episode_steps == HORIZON == 100


# ------------------------------------------------------------------------------ check_env


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_check_env_unwrapped(env_id: str) -> None:
    env = CLASSES[env_id]()
    with no_unexpected_warnings():
        # Without a spec check_env cannot re-make the env in each render mode and says so;
        # the render modes are checked through gymnasium.make below.
        check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_check_env_through_make(env_id: str) -> None:
    env = gym.make(env_id)
    raw = env.unwrapped
    # "human" opens a window, impossible headless (GLFW aborts the process); check_env's
    # render check re-makes the env in every mode listed in the instance's metadata, so the
    # instance lists the off-screen modes only. The class keeps "human".
    assert "human" in type(raw).metadata["render_modes"]
    raw.metadata = {**raw.metadata, "render_modes": ["rgb_array", "depth_array"]}
    with no_unexpected_warnings():
        check_env(raw)
    env.close()


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_metadata(env_id: str) -> None:
    meta = CLASSES[env_id].metadata
    assert meta["render_modes"] == ["human", "rgb_array", "depth_array"]
    assert meta["render_fps"] == 20


# ------------------------------------------------------------------------ spaces and time


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_spaces_and_dtypes(env_id: str) -> None:
    dx, du = DIMS[env_id]
    env = gym.make(env_id)
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (dx,), np.float64)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (du,), np.float32)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float64 and obs.shape == (dx,)
    assert isinstance(info["distance"], float)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs.dtype == np.float64 and obs.shape == (dx,)
    assert isinstance(reward, float)
    assert terminated is False and truncated is False
    assert isinstance(info["distance"], float)
    if env_id == PEG:
        assert isinstance(info["inserted"], bool)
        assert all(isinstance(info[k], float) for k in ("hole_x", "hole_y", "hole_z"))
    env.close()


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_dt_and_truncation_at_100_steps(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.unwrapped.dt == 0.05
    env.reset(seed=1)
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    for t in range(1, 101):
        _, _, terminated, truncated, _ = env.step(action)
        assert terminated is False
        assert truncated is (t == 100), f"truncated={truncated} at step {t}"
    env.close()


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_bad_actions_raise(env_id: str) -> None:
    env = CLASSES[env_id]()
    env.reset(seed=0)
    du = DIMS[env_id][1]
    with pytest.raises(ValueError, match=rf"shape \({du},\)"):
        env.step(np.zeros(du + 1))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(du, np.nan))
    env.close()


# ---------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_seeded_runs_are_bitwise_identical(env_id: str) -> None:
    du = DIMS[env_id][1]
    actions = np.random.default_rng(3).uniform(-1, 1, size=(25, du)).astype(np.float32)

    def run(seed: int) -> list[bytes]:
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed)
        out = [obs.tobytes()]
        for a in actions:
            obs, *_ = env.step(a)
            out.append(obs.tobytes())
        env.close()
        return out

    assert run(11) == run(11)
    assert run(11)[0] != run(12)[0]


# ------------------------------------------------------------------------- reset options


def test_reacher_conditions_select_documented_starts() -> None:
    env = Reacher3LinkEnv()
    assert len(env.CONDITIONS) == 12
    for k, q in enumerate(env.CONDITIONS):
        obs, info = env.reset(options={"condition": k})
        np.testing.assert_array_equal(obs[0:3], q)
        np.testing.assert_array_equal(obs[3:6], 0.0)
        assert info["distance"] > 0.1
    # NumPy integers (what the wire decodes) select the same start.
    obs_np, _ = env.reset(options={"condition": np.int64(4)})
    np.testing.assert_array_equal(obs_np[0:3], env.CONDITIONS[4])
    q = np.array([0.3, -0.4, 1.1])
    obs, _ = env.reset(options={"initial_state": q})
    np.testing.assert_array_equal(obs[0:3], q)
    env.close()


def test_peg_conditions_select_documented_holes() -> None:
    env = PegInsertionEnv()
    assert len(env.CONDITIONS) == 16
    for k, (x, y) in enumerate(env.CONDITIONS):
        obs, info = env.reset(options={"condition": k})
        assert (info["hole_x"], info["hole_y"], info["hole_z"]) == pytest.approx((x, y, env.HOLE_Z), abs=1e-12)
        np.testing.assert_array_equal(obs[0:7], env.START_POSE)
        np.testing.assert_array_equal(obs[7:14], 0.0)
    q = np.array([-0.4, -0.2, 0.1, 1.0, 0.2, 0.8, -0.3])
    obs, info = env.reset(options={"condition": 5, "initial_state": q})
    np.testing.assert_array_equal(obs[0:7], q)
    assert (info["hole_x"], info["hole_y"]) == pytest.approx(env.CONDITIONS[5], abs=1e-12)
    obs, info = env.reset(options={"hole_position": [0.58, 0.01]})
    assert (info["hole_x"], info["hole_y"]) == pytest.approx((0.58, 0.01), abs=1e-12)
    for corner in (env.CONDITIONS[0], env.CONDITIONS[15]):  # the region is closed
        _, info = env.reset(options={"hole_position": np.array(corner)})
        assert (info["hole_x"], info["hole_y"]) == pytest.approx(corner, abs=1e-12)
    env.close()


def test_random_starts_come_from_the_seed() -> None:
    reacher = Reacher3LinkEnv()
    a, _ = reacher.reset(seed=5)
    b, _ = reacher.reset(seed=5)
    c, _ = reacher.reset(seed=6)
    assert a.tobytes() == b.tobytes() != c.tobytes()
    assert np.all(np.abs(a[1:3]) <= reacher.RANDOM_BEND)

    peg = PegInsertionEnv()
    (x_lo, x_hi), (y_lo, y_hi) = peg.hole_region
    holes = set()
    for seed in range(20):
        _, info = peg.reset(seed=seed)
        assert x_lo <= info["hole_x"] <= x_hi and y_lo <= info["hole_y"] <= y_hi
        holes.add((info["hole_x"], info["hole_y"]))
    assert len(holes) == 20
    _, i1 = peg.reset(seed=9)
    _, i2 = peg.reset(seed=9)
    assert i1 == i2
    reacher.close()
    peg.close()


BAD_OPTIONS: list[tuple[str, dict[str, Any], str]] = [
    (REACHER, {"condition": 12}, r"out of range; valid conditions are 0 to 11"),
    (REACHER, {"condition": -1}, r"valid conditions are 0 to 11"),
    (REACHER, {"condition": 1.0}, r"must be an integer in \[0, 11\]"),
    (REACHER, {"condition": True}, r"must be an integer"),
    (REACHER, {"initial_state": [0.0, 0.0]}, r"shape \(3,\)"),
    (REACHER, {"initial_state": [0.0, 0.0, np.nan]}, r"finite"),
    (REACHER, {"initial_state": ["a", "b", "c"]}, r"real numbers"),
    (REACHER, {"initial_state": [0.0, 3.0, 0.0]}, r"within \[-2.6, 2.6\]"),
    (REACHER, {"condition": 0, "initial_state": [0.0, 0.0, 0.0]}, r"not both"),
    (REACHER, {"target": [0.1, 0.1]}, r"unknown reset option"),
    (PEG, {"condition": 16}, r"valid conditions are 0 to 15"),
    (PEG, {"initial_state": np.zeros(6)}, r"shape \(7,\)"),
    (PEG, {"initial_state": [0.0, 2.0, 0.0, 1.0, 0.0, 0.5, 0.0]}, r"shoulder_lift = 2.0 not in"),
    (PEG, {"hole_position": [0.8, 0.0]}, r"outside the hole region"),
    (PEG, {"hole_position": [0.6]}, r"shape \(2,\)"),
    (PEG, {"condition": 1, "hole_position": [0.6, 0.0]}, r"not both"),
    (PEG, {"hole": 3}, r"unknown reset option"),
]


@pytest.mark.parametrize(("env_id", "options", "match"), BAD_OPTIONS)
def test_bad_options_raise_and_change_nothing(env_id: str, options: dict[str, Any], match: str) -> None:
    env = CLASSES[env_id]()
    before, _ = env.reset(seed=0, options={"condition": 3})
    rng_state = env.np_random.bit_generator.state
    with pytest.raises(ValueError, match=match):
        env.reset(seed=99, options=options)
    # The failed reset neither reseeded nor moved anything.
    assert env.np_random.bit_generator.state == rng_state
    assert env._get_obs().tobytes() == before.tobytes()
    env.close()


def test_options_must_be_a_dict() -> None:
    env = Reacher3LinkEnv()
    with pytest.raises(ValueError, match="options must be a dict"):
        env.reset(options=[("condition", 0)])  # type: ignore[arg-type]
    env.close()


# --------------------------------------------------------------- task description and cost


def _cost_from_description(desc: dict[str, Any], obs: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Rebuilds the true cost from the task description alone, as a remote agent would."""
    cost = desc["cost"]
    assert cost["type"] == "distance"
    total = cost["action_weight"] * np.sum(np.square(action), axis=-1)
    for term in cost["terms"]:
        sq = np.sum(np.square(obs[..., term["start"] : term["stop"]]), axis=-1)
        total = total + term["w"] * sq + term["v"] * np.log(sq + term["alpha"])
    return total


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_task_description(env_id: str) -> None:
    env = CLASSES[env_id]()
    dx, du = DIMS[env_id]
    desc = env.task_description
    # Strict JSON (no NaN/Infinity), as the handshake's metadata_json must be.
    assert json.loads(json.dumps(desc, allow_nan=False)) == desc
    assert desc["state_dim"] == dx and desc["action_dim"] == du
    assert desc["dt"] == 0.05 and desc["horizon"] == 100
    # The layout's slices tile [0, dX) exactly, in order, and match the class's table.
    stop = 0
    for entry in desc["state_layout"]:
        assert entry["start"] == stop < entry["stop"]
        stop = entry["stop"]
    assert stop == dx
    assert {e["name"]: (e["start"], e["stop"]) for e in desc["state_layout"]} == env.STATE_LAYOUT
    assert desc["conditions"]["count"] == len(desc["conditions"]["values"]) == len(env.CONDITIONS)
    assert all(isinstance(v, float) for c in desc["conditions"]["values"] for v in c)
    assert "distance" in [m["name"] for m in desc["metrics"]]
    assert len(desc["action"]["torque_limits"]) == du
    np.testing.assert_allclose(desc["action"]["torque_limits"], env.model.actuator_gear[:, 0])
    # The class's constants agree with the MJCF they describe.
    if isinstance(env, Reacher3LinkEnv):
        assert desc["target"] == list(env.TARGET)
        np.testing.assert_array_equal(env.model.jnt_range[1:], [[-env.JOINT_LIMIT, env.JOINT_LIMIT]] * 2)
    else:
        assert desc["hole"] == {"depth": env.HOLE_DEPTH, "inner_width": 0.04, "peg_radius": 0.01, "peg_length": 0.12}
        assert env.model.body("hole").pos[2] == env.HOLE_Z
    assert env.model.opt.timestep * env.FRAME_SKIP == env.dt
    env.close()


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_true_cost_is_minus_reward(env_id: str) -> None:
    env = CLASSES[env_id]()
    env.reset(seed=4)
    env.action_space.seed(4)
    observations, actions, rewards = [], [], []
    for _ in range(5):
        action = env.action_space.sample()
        obs, reward, *_ = env.step(action)
        assert reward == -env.true_cost(obs, action)
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
    obs_b, act_b = np.stack(observations), np.stack(actions)
    batch = env.true_cost(obs_b, act_b)
    assert batch.shape == (5,)
    np.testing.assert_allclose(batch, -np.array(rewards), rtol=1e-12, atol=1e-12)
    rebuilt = _cost_from_description(env.task_description, obs_b, act_b.astype(np.float64))
    np.testing.assert_allclose(rebuilt, batch, rtol=1e-12)
    with pytest.raises(ValueError, match=rf"\(\.\.\., {DIMS[env_id][0]}\)"):
        env.true_cost(obs_b[:, :-1], act_b)
    with pytest.raises(ValueError, match="do not broadcast"):
        env.true_cost(obs_b, act_b[:3])
    env.close()


# ------------------------------------------------------------------------------ rendering


@pytest.mark.parametrize("env_id", [REACHER, PEG])
def test_render_rgb_and_depth(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (48, 64, 3)
    assert frame.std() > 0, "the frame is blank"
    env.close()
    env = gym.make(env_id, render_mode="depth_array", width=64, height=48)
    env.reset(seed=0)
    depth = env.render()
    assert depth.shape == (48, 64) and np.issubdtype(depth.dtype, np.floating)
    env_render_passive_checker(env.unwrapped)
    env.close()


def test_unknown_render_mode_raises() -> None:
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        Reacher3LinkEnv(render_mode="ascii")


# ------------------------------------------------------------------ Reacher3Link reachability


def _reacher_ik(env: Reacher3LinkEnv, q_start: np.ndarray) -> np.ndarray:
    """Joint angles putting the fingertip on the target, nearest to ``q_start``.

    Closed form: for each orientation φ of the last link, the wrist must be 0.1 m short of the
    target along φ, which leaves a 2-link problem with two elbow branches.
    """
    link = 0.1
    target = np.array(env.TARGET)
    best: tuple[float, np.ndarray] | None = None
    for phi in np.linspace(-np.pi, np.pi, 360, endpoint=False):
        wrist = target - link * np.array([np.cos(phi), np.sin(phi)])
        c = (wrist @ wrist - 2 * link**2) / (2 * link**2)
        if abs(c) > 1:
            continue
        for sign in (1.0, -1.0):
            q1 = sign * np.arccos(c)
            q0 = np.arctan2(wrist[1], wrist[0]) - np.arctan2(np.sin(q1), 1 + np.cos(q1))
            q2 = (phi - q0 - q1 + np.pi) % (2 * np.pi) - np.pi
            q0 = q_start[0] + (q0 - q_start[0] + np.pi) % (2 * np.pi) - np.pi  # nearest turn
            q = np.array([q0, q1, q2])
            if np.any(np.abs(q[1:]) > env.JOINT_LIMIT - 0.1):
                continue
            gap = float(np.sum((q - q_start) ** 2))
            if best is None or gap < best[0]:
                best = (gap, q)
    assert best is not None, "the target is out of reach"
    return best[1]


def _reach(env: Reacher3LinkEnv, options: dict[str, Any]) -> tuple[float, float]:
    """Runs a joint-space PD controller to the IK solution.

    Returns:
        The final distance to the target (m) and the episode's total true cost.
    """
    obs, _ = env.reset(options=options)
    q_goal = _reacher_ik(env, obs[0:3])
    kp, kd = 2.0, np.array([0.3, 0.2, 0.1])
    info: dict[str, Any] = {}
    total = 0.0
    for _ in range(HORIZON):
        action = np.clip(kp * (q_goal - obs[0:3]) - kd * obs[3:6], -1.0, 1.0)
        obs, reward, _, _, info = env.step(action)
        total -= reward
    return info["distance"], total


def _idle_cost(env: Reacher3LinkEnv, options: dict[str, Any]) -> float:
    """Total true cost of an episode with zero torques."""
    env.reset(options=options)
    return -sum(env.step(np.zeros(3))[1] for _ in range(HORIZON))


def test_reacher_reaches_target_from_every_condition() -> None:
    env = Reacher3LinkEnv()
    runs = [_reach(env, {"condition": k}) for k in range(len(env.CONDITIONS))]
    finals = [d for d, _ in runs]
    assert max(finals) < 0.02, f"final distances {np.round(finals, 4).tolist()}"
    # The true cost ranks reaching far above staying put: its torque penalty is no obstacle.
    for k, (_, cost) in enumerate(runs):
        assert cost < _idle_cost(env, {"condition": k}) - 500.0
    rng = np.random.default_rng(0)
    starts = rng.uniform([-np.pi, -1.5, -1.5], [np.pi, 1.5, 1.5], size=(8, 3))
    finals = [_reach(env, {"initial_state": q})[0] for q in starts]
    assert max(finals) < 0.02, f"final distances from random starts {np.round(finals, 4).tolist()}"
    env.close()


# ------------------------------------------------------------------------- PegInsertion


def _peg_ik(
    env: PegInsertionEnv, q_start: np.ndarray, tip_goal: np.ndarray, top_goal: np.ndarray, iters: int = 100
) -> np.ndarray:
    """Damped least-squares IK putting the peg's tip and top point on two goals.

    Works on its own MjData, so the env's state is untouched.
    """
    model = env.model
    data = mujoco.MjData(model)
    tip, top = model.site("peg_tip").id, model.site("peg_top").id
    jac_tip, jac_top = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    q = q_start.copy()
    for _ in range(iters):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        err = np.concatenate([tip_goal - data.site_xpos[tip], top_goal - data.site_xpos[top]])
        mujoco.mj_jacSite(model, data, jac_tip, None, tip)
        mujoco.mj_jacSite(model, data, jac_top, None, top)
        jac = np.vstack([jac_tip, jac_top])
        q = np.clip(q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err), *env.joint_limits)
    assert np.linalg.norm(err) < 1e-6, f"IK did not converge: residual {np.linalg.norm(err)}"
    return q


def test_peg_conditions_form_a_4x4_grid_over_the_region() -> None:
    env = PegInsertionEnv()
    holes = np.array(env.CONDITIONS)
    assert len({tuple(h) for h in holes}) == 16
    for axis in (0, 1):
        values = np.unique(np.round(holes[:, axis], 12))
        assert len(values) == 4
        assert values[-1] - values[0] == pytest.approx(0.1, abs=1e-12)
        np.testing.assert_allclose(np.diff(values), 0.1 / 3, atol=1e-12)
    (x_lo, x_hi), (y_lo, y_hi) = env.hole_region
    assert (holes[:, 0].min(), holes[:, 0].max(), holes[:, 1].min(), holes[:, 1].max()) == pytest.approx(
        (x_lo, x_hi, y_lo, y_hi), abs=1e-12
    )
    env.close()


def test_peg_inserted_pose_is_detected_and_starts_are_not() -> None:
    env = PegInsertionEnv()
    for k in range(len(env.CONDITIONS)):
        obs, info = env.reset(options={"condition": k})
        assert info["inserted"] is False and info["distance"] > 0.2
    for seed in range(5):
        _, info = env.reset(seed=seed)
        assert info["inserted"] is False
    for k in (0, 5, 15):
        obs, info = env.reset(options={"condition": k})
        hole = env.hole_position
        q_in = _peg_ik(env, obs[0:7], hole, hole + [0.0, 0.0, env.HOLE_DEPTH])
        env.set_state(q_in, np.zeros(env.model.nv))
        info = env.metrics()
        assert info["inserted"] is True and info["distance"] < 1e-6
        np.testing.assert_allclose(env._get_obs()[14:20], 0.0, atol=1e-6)
        # Lifting the peg 5 cm keeps it in the hole but no longer at the bottom.
        q_up = _peg_ik(env, q_in, hole + [0.0, 0.0, 0.05], hole + [0.0, 0.0, 0.15])
        env.set_state(q_up, np.zeros(env.model.nv))
        assert env.metrics()["inserted"] is False
    env.close()


def _descend(
    env: PegInsertionEnv, options: dict[str, Any], offset: np.ndarray
) -> tuple[dict[str, Any], np.ndarray, float]:
    """Scripted insertion: hover above ``hole + offset``, then descend vertically to the bottom.

    Joint PD tracks IK waypoints (one per control step during the descent).

    Returns:
        The final info, the peg tip's offsets from the hole bottom centre after every step
        (100 × 3), and the deepest penetration of the peg into a wall over the episode (m, ≥ 0).
    """
    obs, _ = env.reset(options=options)
    aim = env.hole_position + offset
    up = np.array([0.0, 0.0, env.HOLE_DEPTH])
    waypoints = [_peg_ik(env, obs[0:7], aim + [0.0, 0.0, 0.17], aim + [0.0, 0.0, 0.27])]
    for z in np.linspace(0.17, -0.005, 36)[1:]:
        waypoints.append(_peg_ik(env, waypoints[-1], aim + [0.0, 0.0, z], aim + [0.0, 0.0, z] + up, iters=20))
    walls = {env.model.geom(f"wall_{s}").id for s in ("px", "nx", "py", "ny")}
    peg = env.model.geom("peg").id
    kp, kd = 3.0, 0.5 * np.array([1.0, 1.0, 0.6, 0.6, 0.2, 0.2, 0.2])
    tips = []
    penetration = 0.0
    info: dict[str, Any] = {}
    for t in range(HORIZON):
        q_goal = waypoints[min(max(t - 40, 0), len(waypoints) - 1)]
        obs, _, _, _, info = env.step(np.clip(kp * (q_goal - obs[0:7]) - kd * obs[7:14], -1.0, 1.0))
        tips.append(obs[14:17])
        for c in env.data.contact[: env.data.ncon]:
            if peg in (c.geom1, c.geom2) and {c.geom1, c.geom2} & walls:
                penetration = max(penetration, -float(c.dist))
    return info, np.array(tips), penetration


def test_peg_can_be_inserted_from_every_condition() -> None:
    env = PegInsertionEnv()
    for k in range(len(env.CONDITIONS)):
        info, _, _ = _descend(env, {"condition": k}, np.zeros(3))
        assert info["inserted"] is True, f"condition {k}: final distance {info['distance']:.4f} m"
    env.close()


def test_peg_cannot_pass_through_a_wall() -> None:
    env = PegInsertionEnv()
    # Aim 3 cm off-centre in x, straight down onto the +x wall (x from 0.02 to 0.04 m, z from 0
    # to 0.1 m in the hole's frame). The peg lands on the wall and slides off one side or the
    # other, but never enters it.
    info, tips, penetration = _descend(env, {"condition": 6}, np.array([0.03, 0.0, 0.0]))
    assert penetration > 0.0, "the peg never touched a wall"
    assert penetration < 0.003, f"the peg sank {penetration * 1000:.1f} mm into a wall"
    inside_wall = (np.abs(tips[:, 0] - 0.03) < 0.007) & (np.abs(tips[:, 1]) < 0.037) & (tips[:, 2] < 0.097)
    assert not inside_wall.any(), f"the tip went into the wall at steps {np.flatnonzero(inside_wall).tolist()}"
    assert info["inserted"] is False
    env.close()


def test_peg_hole_moves_its_collision_geometry() -> None:
    env = PegInsertionEnv()
    for k in (0, 15):
        env.reset(options={"condition": k})
        walls = [env.data.geom_xpos[env.model.geom(f"wall_{s}").id] for s in ("px", "nx", "py", "ny")]
        centre = np.mean(walls, axis=0)
        assert centre[:2] == pytest.approx(env.CONDITIONS[k], abs=1e-12)
    env.close()


@pytest.mark.parametrize("make", [Reacher3LinkEnv, PegInsertionEnv])
def test_info_at_reset_matches_observation(make: Callable[[], gym.Env]) -> None:
    env = make()
    obs, info = env.reset(seed=2)
    offset = obs[6:8] if isinstance(env, Reacher3LinkEnv) else obs[14:17]
    assert info["distance"] == float(np.linalg.norm(offset))
    env.close()
