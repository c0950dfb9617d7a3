//! The robot as a Gymnasium env, for `gymwire robot serve`: the protocol's handshake, reset,
//! per-step and rollout calls mapped onto the control loop.
//!
//! - **Spaces.** Observations `Box(-inf, inf, (dX,), float64)` in GPS's layout
//!   `[q, q̇, p − p*, ṗ]` (joint angles, joint velocities, end-effector point relative to the
//!   target, its velocity), described in the handshake as `task.state_layout`. Actions
//!   `Box(-1, 1, (dof,), float64)`: normalised joint torques, `τ = u · limits.torque` (as the
//!   MuJoCo tasks'), on top of the loop's gravity compensation.
//! - **Reset** drives to a named condition (`{"condition": 2}` or `{"condition": "folded"}`;
//!   condition 0 without options) and returns once the arm has settled.
//! - **Step** (a per-step session) holds the action for `dt = 1/trial_rate` and returns the
//!   state reached; the watchdog then runs from the end of the step: a client silent for
//!   `watchdog_ms` puts the arm in safe mode and the episode ends (`truncated`, `info
//!   ["end_reason"] = "watchdog"`).
//! - **Rollout** is a trial: the whole controller is shipped into the loop, which runs it at the
//!   trial rate with zero-order hold; the reply carries the sample, and when it ended early
//!   (`truncated`) `final_info["end_reason"]` says why (`limit_hit`, `estop`, `client_gone`,
//!   `refused`, `driver_fault`) and `final_info["steps_run"]` how many steps ran.
//! - **Cost.** `c = w‖d‖² + v log(‖d‖² + α) + w_u‖u‖²` on `d = p − p*`, charged on the state
//!   reached and the action applied (reward `−c`, as GPS and the MuJoCo tasks), described in the
//!   handshake so that `gcl` rebuilds it.
//!
//! Sessions share the one arm: each call holds it for its duration, and the session that reset
//! last drives it (another's step is refused until it resets). A poisoned lease lock only means
//! a call panicked; the arm's state lives in the loop, so the lease stays sound.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::rollout::{RolloutSpec, Trajectory};
use gymwire_proto::{
    CostSpec, DType, Dict, DistanceTerm, Env, EnvFactory, EnvSpec, Error as ProtoError, Result as ProtoResult, Space,
    Step, Tensor, Value,
};
use serde_json::json;

use crate::control::{Mode, RobotHandle, TrialEnd, TrialSpec};
use crate::error::Error;

/// The env id the robot is served under.
pub const ROBOT_ENV_ID: &str = "gymwire/Robot-v0";

impl From<Error> for ProtoError {
    fn from(e: Error) -> ProtoError {
        match e {
            Error::Config(m) => ProtoError::InvalidArgument(m),
            Error::Refused(m) => ProtoError::FailedPrecondition(m),
            Error::Driver(m) => ProtoError::Env(m),
        }
    }
}

impl TrialEnd {
    /// The name the protocol reports (`final_info["end_reason"]`).
    pub fn name(self) -> &'static str {
        match self {
            TrialEnd::Completed => "completed",
            TrialEnd::LimitHit => "limit_hit",
            TrialEnd::EStop => "estop",
            TrialEnd::ClientGone => "client_gone",
            TrialEnd::Refused => "refused",
            TrialEnd::DriverFault => "driver_fault",
        }
    }
}

/// Makes [`RobotEnv`]s of one robot; registered under [`ROBOT_ENV_ID`].
///
/// Every session gets an env, but they share one arm: each call holds the robot for its
/// duration (so calls of different sessions never interleave), and the session that reset last
/// drives it; the others' steps are refused until they reset again.
pub struct RobotEnvFactory {
    handle: Arc<RobotHandle>,
    spec: EnvSpec,
    lease: Arc<Mutex<u64>>,
    next_id: AtomicU64,
}

impl RobotEnvFactory {
    /// The factory for the robot behind `handle`.
    pub fn new(handle: Arc<RobotHandle>) -> ProtoResult<RobotEnvFactory> {
        let spec = robot_spec(&handle)?;
        Ok(RobotEnvFactory { handle, spec, lease: Arc::new(Mutex::new(0)), next_id: AtomicU64::new(1) })
    }
}

impl EnvFactory for RobotEnvFactory {
    fn spec(&self) -> EnvSpec {
        self.spec.clone()
    }

    fn make(&self, render_mode: Option<&str>) -> ProtoResult<Box<dyn Env>> {
        if let Some(m) = render_mode {
            return Err(ProtoError::InvalidArgument(format!(
                "the robot does not render; render_mode {m:?} is not offered"
            )));
        }
        Ok(Box::new(RobotEnv {
            handle: self.handle.clone(),
            spec: self.spec.clone(),
            lease: self.lease.clone(),
            id: self.next_id.fetch_add(1, Ordering::Relaxed),
            condition: 0,
            stepping: false,
            x: vec![0.0; self.handle.dx()],
        }))
    }
}

impl Drop for RobotEnv {
    fn drop(&mut self) {
        self.close();
    }
}

/// The state layout's slices, `(name, start, stop)`.
fn layout(dof: usize, ee: usize) -> Vec<(&'static str, usize, usize)> {
    let mut l = vec![("joint_angles", 0, dof), ("joint_velocities", dof, 2 * dof)];
    if ee > 0 {
        l.push(("ee_offset", 2 * dof, 2 * dof + ee));
        l.push(("ee_velocity", 2 * dof + ee, 2 * dof + 2 * ee));
    }
    l
}

/// The task's cost as the handshake describes it: one distance term on the layout's
/// `ee_offset` slice.
fn cost_spec(t: &crate::config::Task, dof: usize, ee: usize) -> CostSpec {
    let terms = layout(dof, ee)
        .into_iter()
        .filter(|(name, ..)| *name == "ee_offset")
        .map(|(name, start, stop)| DistanceTerm {
            name: Some(name.into()),
            start,
            stop,
            w: t.w,
            v: t.v,
            alpha: t.alpha,
        })
        .collect();
    CostSpec::Distance { terms, action_weight: t.action_weight }
}

/// `(distance, cost)` of state `x` and normalised action `u` under task `t`.
fn task_cost(t: &crate::config::Task, dof: usize, ee: usize, x: &[f64], u: &[f64]) -> (f64, f64) {
    let d2: f64 = x[2 * dof..2 * dof + ee].iter().map(|v| v * v).sum();
    let u2: f64 = u.iter().map(|v| v * v).sum();
    (d2.sqrt(), t.w * d2 + t.v * (d2 + t.alpha).ln() + t.action_weight * u2)
}

fn robot_spec(handle: &RobotHandle) -> ProtoResult<EnvSpec> {
    let c = handle.config();
    let (dof, ee, dx) = (handle.dof(), handle.ee_dim(), handle.dx());
    if ee == 0 {
        return Err(ProtoError::Unsupported(
            "the driver gives no end-effector point, so the task's cost (distance to a target) is undefined".into(),
        ));
    }
    if c.conditions.is_empty() {
        return Err(ProtoError::InvalidArgument(
            "the robot config has no [[conditions]]; reset needs at least one".into(),
        ));
    }
    let t = &c.task;
    let conditions: Vec<_> = (0..c.conditions.len())
        .map(|k| json!({"name": c.conditions[k].name, "q": c.conditions[k].q, "target": c.target_of(k)}))
        .collect();
    let task = json!({
        "name": "Robot",
        "env_id": ROBOT_ENV_ID,
        "dt": 1.0 / c.trial_rate_hz,
        "horizon": t.episode_steps,
        "state_dim": dx,
        "action_dim": dof,
        "state_layout": layout(dof, ee).iter().map(|(n, a, b)| json!({"name": n, "start": a, "stop": b})).collect::<Vec<_>>(),
        "action": {
            "range": [-1.0, 1.0],
            "torque_limits": c.limits.torque,
            "meaning": "normalised joint torques: torque = clip(action, -1, 1) * torque_limit, on top of gravity compensation",
        },
        "cost": cost_spec(t, dof, ee).to_json(),
        "cost_evaluated_on": "observation after the step and the action applied in it",
        "conditions": {"kind": "named_joint_configurations", "count": c.conditions.len(), "values": conditions},
        "metrics": [{"name": "distance", "unit": "m", "meaning": "end-effector distance to the target"}],
        "robot": {
            "loop_rate_hz": c.loop_rate_hz,
            "trial_rate_hz": c.trial_rate_hz,
            "watchdog_ms": c.watchdog_ms,
            "max_trial_steps": c.max_trial_steps,
            "safe_mode": c.safe_mode,
        },
    });
    let mut metadata = serde_json::Map::new();
    metadata.insert("task".into(), task);
    let inf = vec![f64::INFINITY; dx];
    Ok(EnvSpec {
        id: ROBOT_ENV_ID.into(),
        observation_space: Space::Box(gymwire_proto::space::BoxSpace::new(
            DType::Float64,
            vec![dx],
            inf.iter().map(|v| -v).collect(),
            inf,
        )?),
        action_space: Space::Box(gymwire_proto::space::BoxSpace::new(
            DType::Float64,
            vec![dof],
            vec![-1.0; dof],
            vec![1.0; dof],
        )?),
        dt: 1.0 / c.trial_rate_hz,
        max_episode_steps: Some(t.episode_steps as u32),
        render_modes: vec![],
        render_fps: 0.0,
        metadata,
        reward_threshold: None,
        nondeterministic: true,
    })
}

/// The robot behind the `Env` trait (see the module docs).
pub struct RobotEnv {
    handle: Arc<RobotHandle>,
    spec: EnvSpec,
    /// The id of the env that drives the arm (see [`RobotEnvFactory`]).
    lease: Arc<Mutex<u64>>,
    id: u64,
    condition: usize,
    /// Per-step mode entered since the last reset.
    stepping: bool,
    x: Vec<f64>,
}

impl RobotEnv {
    fn dims(&self) -> (usize, usize, usize) {
        (self.handle.dof(), self.handle.ee_dim(), self.handle.dx())
    }

    /// `(distance, cost)` of state `x` and normalised action `u`.
    fn cost(&self, x: &[f64], u: &[f64]) -> (f64, f64) {
        let (dof, ee, _) = self.dims();
        task_cost(&self.handle.config().task, dof, ee, x, u)
    }

    /// The condition `options` name: `{"condition": k}` or `{"condition": "name"}`; 0 without.
    fn parse_condition(&self, options: &Dict) -> ProtoResult<usize> {
        let conditions = &self.handle.config().conditions;
        let names = || conditions.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ");
        if let Some(k) = options.keys().find(|k| *k != "condition") {
            return Err(ProtoError::InvalidArgument(format!(
                "unknown reset option {k:?}; the robot takes only \"condition\" (an index or one of: {})",
                names()
            )));
        }
        let k = match options.get("condition") {
            None => return Ok(0),
            Some(Value::Text(name)) => conditions.iter().position(|c| c.name == *name).ok_or_else(|| {
                ProtoError::InvalidArgument(format!("no condition is named {name:?}; the robot has: {}", names()))
            })?,
            Some(v) => match v.scalar_f64() {
                Some(f) if f.fract() == 0.0 && f >= 0.0 => f as usize,
                _ => {
                    return Err(ProtoError::InvalidArgument(format!(
                        "reset option \"condition\" must be an index or a name, got {}",
                        v.describe()
                    )));
                }
            },
        };
        if k >= conditions.len() {
            return Err(ProtoError::InvalidArgument(format!(
                "condition {k} does not exist; the robot has {} ({})",
                conditions.len(),
                names()
            )));
        }
        Ok(k)
    }

    /// Heartbeat fields for `info`.
    fn status_info(&self, info: &mut Dict) {
        let h = &self.handle;
        let e = h.events();
        info.insert("mode", Value::Text(format!("{:?}", h.mode()).to_lowercase()));
        info.insert("estop_latched", Value::bool(h.estop_latched()));
        info.insert("tick", Value::i64(h.tick() as i64));
        info.insert("watchdog_events", Value::i64(e.watchdog as i64));
        info.insert("estop_events", Value::i64(e.estops as i64));
        info.insert("torque_clamped", Value::i64(e.safety.torque_clamped as i64));
    }

    fn observation(&mut self) -> Value {
        self.handle.observe(&mut self.x);
        Value::vector(&self.x)
    }

    fn do_reset(&mut self, options: &Dict) -> ProtoResult<(Value, Dict)> {
        let k = self.parse_condition(options)?;
        let h = self.handle.clone();
        let ticks = h.executed();
        h.reset(k)?;
        let timeout = Duration::from_secs_f64(h.config().reset.timeout_s);
        let until = Instant::now() + timeout;
        // The loop takes the request at its next period.
        while h.executed() < ticks + 2 {
            std::thread::sleep(Duration::from_micros(200));
            if Instant::now() > until {
                return Err(ProtoError::Env("the control loop is not running".into()));
            }
        }
        while !h.reset_done() {
            if h.estop_latched() {
                return Err(ProtoError::FailedPrecondition(
                    "the e-stop latched during the reset; re-arm it first".into(),
                ));
            }
            if h.mode() != Mode::Reset {
                return Err(ProtoError::Env(format!("the reset was interrupted (the loop is in {:?} mode)", h.mode())));
            }
            if Instant::now() > until {
                return Err(ProtoError::Env(format!(
                    "the arm did not settle at condition {:?} within {timeout:?} ([reset] timeout_s)",
                    h.config().conditions[k].name
                )));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.condition = k;
        self.stepping = false;
        let obs = self.observation();
        let mut info = Dict::new()
            .with("condition", Value::i64(k as i64))
            .with("condition_name", Value::Text(h.config().conditions[k].name.clone()));
        let (d, _) = self.cost(&self.x, &[]);
        info.insert("distance", Value::f64(d));
        self.status_info(&mut info);
        Ok((obs, info))
    }

    /// A step cut short by the loop (watchdog or e-stop): the state now, truncated, and why.
    fn cut_step(&mut self, reason: &str) -> Step {
        let observation = self.observation();
        let (d, c) = self.cost(&self.x, &[]);
        let mut info = Dict::new().with("end_reason", Value::Text(reason.into())).with("distance", Value::f64(d));
        self.status_info(&mut info);
        self.stepping = false;
        Step { observation, reward: -c, terminated: false, truncated: true, info }
    }
}

impl Env for RobotEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, _seed: Option<u64>, options: &Dict) -> ProtoResult<(Value, Dict)> {
        // The seed has nothing to seed: the robot's noise is the world's.
        let lease = self.lease.clone();
        let mut owner = lease.lock().unwrap_or_else(|p| p.into_inner());
        let r = self.do_reset(options)?;
        *owner = self.id;
        Ok(r)
    }

    fn step(&mut self, action: &Value) -> ProtoResult<Step> {
        let dof = self.handle.dof();
        let u: Vec<f64> = action
            .as_tensor()
            .map(Tensor::to_f64)
            .filter(|u| u.len() == dof && u.iter().all(|v| v.is_finite()))
            .ok_or_else(|| ProtoError::InvalidAction(format!("expected {dof} finite normalised torques")))?;
        let u: Vec<f64> = u.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let lease = self.lease.clone();
        let owner = lease.lock().unwrap_or_else(|p| p.into_inner());
        if *owner != self.id {
            return Err(ProtoError::FailedPrecondition(
                "another session has reset the robot since this one did; reset to drive it again".into(),
            ));
        }
        let torque: Vec<f64> = u.iter().zip(&self.handle.config().limits.torque).map(|(a, l)| a * l).collect();
        let h = self.handle.clone();
        if h.estop_latched() {
            return Ok(self.cut_step("estop"));
        }
        if !self.stepping {
            h.begin_per_step()?;
            self.stepping = true;
            // Wait for the loop to take the mode, so that the checks below judge this step.
            let ticks = h.executed();
            let until = Instant::now() + Duration::from_secs(1);
            while h.executed() < ticks + 2 && Instant::now() < until {
                std::thread::sleep(Duration::from_micros(200));
            }
        } else if h.mode() != Mode::PerStep {
            let reason = if h.estop_latched() { "estop" } else { "watchdog" };
            return Ok(self.cut_step(reason));
        }
        // Hold the action for dt, refreshing the command meanwhile: the server is not silent
        // while it holds the client's step, so the watchdog runs from the step's end.
        let cfg = h.config();
        let dt = Duration::from_secs_f64(1.0 / cfg.trial_rate_hz);
        let refresh = Duration::from_secs_f64(cfg.watchdog_ms * 1e-3 / 3.0);
        let end = Instant::now() + dt;
        loop {
            if let Err(e) = h.command(&torque) {
                if h.estop_latched() {
                    return Ok(self.cut_step("estop"));
                }
                return Err(e.into());
            }
            if h.mode() != Mode::PerStep {
                let reason = if h.estop_latched() { "estop" } else { "watchdog" };
                return Ok(self.cut_step(reason));
            }
            let now = Instant::now();
            if now >= end {
                break;
            }
            std::thread::sleep(refresh.min(end - now));
        }
        let observation = self.observation();
        let (d, c) = self.cost(&self.x, &u);
        let mut info = Dict::new().with("distance", Value::f64(d));
        self.status_info(&mut info);
        Ok(Step { observation, reward: -c, terminated: false, truncated: false, info })
    }

    fn rollout_native(
        &mut self,
        ctrl: &LinearGaussianController,
        spec: &RolloutSpec,
        horizon: usize,
    ) -> Option<ProtoResult<Trajectory>> {
        let lease = self.lease.clone();
        let mut owner = lease.lock().unwrap_or_else(|p| p.into_inner());
        *owner = self.id;
        Some(self.trial(ctrl, spec, horizon))
    }

    fn close(&mut self) {
        // Leave the arm in safe mode when this session was driving it: a session that ends must
        // not leave its last torque.
        let lease = self.lease.clone();
        let mut owner = lease.lock().unwrap_or_else(|p| p.into_inner());
        if *owner == self.id {
            self.handle.safe();
            *owner = 0;
        }
        self.stepping = false;
    }
}

impl RobotEnv {
    /// One trial: reset to the rollout's condition, ship the controller, wait for the record.
    fn trial(
        &mut self,
        ctrl: &LinearGaussianController,
        spec: &RolloutSpec,
        horizon: usize,
    ) -> ProtoResult<Trajectory> {
        let (du, dx) = (self.handle.dof(), self.handle.dx());
        let max = self.handle.config().max_trial_steps;
        if horizon > max {
            return Err(ProtoError::InvalidArgument(format!(
                "a trial of {horizon} steps exceeds max_trial_steps = {max}"
            )));
        }
        let eps = spec.noise.materialize(horizon, du)?;
        let (_, reset_info) = self.do_reset(&spec.reset_options)?;
        // The loop works in torques; the controller in normalised actions: τ = diag(l) u. The
        // noise is folded into the bias, so the trial's ε is exactly the rollout's.
        let limits = self.handle.config().limits.torque.clone();
        let (gain, bias, chol) = (ctrl.gain(), ctrl.bias(), ctrl.chol());
        let mut ts = TrialSpec {
            steps: horizon,
            gain: vec![0.0; horizon * du * dx],
            bias: vec![0.0; horizon * du],
            chol: vec![0.0; horizon * du * du],
            noise_seed: 0,
        };
        for t in 0..horizon {
            for i in 0..du {
                let row = (t * du + i) * dx;
                for j in 0..dx {
                    ts.gain[row + j] = limits[i] * gain[row + j];
                }
                let mut b = bias[t * du + i];
                for j in 0..=i {
                    b += chol[(t * du + i) * du + j] * eps[t * du + j];
                }
                ts.bias[t * du + i] = limits[i] * b;
            }
        }
        let h = self.handle.clone();
        let before = h.trials_done();
        h.start_trial(&ts)?;
        let budget = Duration::from_secs_f64(horizon as f64 / h.config().trial_rate_hz + 5.0);
        let r = h.wait_trial(before, budget)?;
        let n = r.steps_run;
        let commanded: Vec<f64> = r.actions.iter().enumerate().map(|(k, a)| a / limits[k % du]).collect();
        let applied: Vec<f64> = commanded.iter().map(|u| u.clamp(-1.0, 1.0)).collect();
        let rewards: Vec<f64> = (0..n)
            .map(|t| -self.cost(&r.states[(t + 1) * dx..(t + 2) * dx], &applied[t * du..(t + 1) * du]).1)
            .collect();
        let (d, _) = self.cost(&r.states[n * dx..(n + 1) * dx], &[]);
        let mut final_info = Dict::new()
            .with("end_reason", Value::Text(r.end.name().into()))
            .with("steps_run", Value::i64(n as i64))
            .with("distance", Value::f64(d));
        self.status_info(&mut final_info);
        Ok(Trajectory {
            length: n,
            dx,
            du,
            states: r.states,
            commanded_actions: commanded,
            applied_actions: applied,
            rewards,
            terminated: false,
            truncated: r.end != TrialEnd::Completed,
            noise: eps[..n * du].to_vec(),
            reset_info,
            final_info,
            index: 0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_handshake_cost_is_the_one_the_reward_charges() {
        let t = crate::config::Task { w: 2.0, v: 0.5, alpha: 1e-3, action_weight: 0.1, ..Default::default() };
        let (dof, ee) = (3, 2);
        let spec = CostSpec::from_json(&cost_spec(&t, dof, ee).to_json()).unwrap();
        spec.validate(2 * dof + 2 * ee, dof).unwrap();
        let CostSpec::Distance { terms, action_weight } = &spec else { panic!("{spec:?}") };
        assert_eq!(terms.len(), 1);
        assert_eq!((terms[0].name.as_deref(), terms[0].start, terms[0].stop), (Some("ee_offset"), 6, 8));
        let x = [0.1, 0.2, 0.3, 1.0, 2.0, 3.0, 0.05, -0.02, 9.0, 9.0];
        let u = [0.5, -0.25, 1.0];
        let d2: f64 = x[terms[0].start..terms[0].stop].iter().map(|v| v * v).sum();
        let from_spec = terms[0].w * d2
            + terms[0].v * (d2 + terms[0].alpha).ln()
            + action_weight * u.iter().map(|v| v * v).sum::<f64>();
        assert_eq!(from_spec, task_cost(&t, dof, ee, &x, &u).1);
    }
}
