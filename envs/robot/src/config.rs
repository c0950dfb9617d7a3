//! The robot's config file (`robot.toml`): the loop's rates, the safety limits, the safe mode,
//! the named conditions and, for the simulated driver, the arm and its faults.
//!
//! ```toml
//! loop_rate_hz = 500.0          # the control loop (500 or 1000)
//! trial_rate_hz = 20.0          # a shipped controller's rate; zero-order hold in between
//! watchdog_ms = 20.0            # per-step mode: no command for this long → safe mode
//! max_trial_steps = 200         # the longest trial accepted
//! safe_mode = "hold"            # hold (damping) | zero_torque (a passively safe arm only)
//! hold_damping = 3.0            # N·m·s/rad in hold
//!
//! [reset]                       # PD to a condition's joint angles
//! kp = 30.0
//! kd = 6.0
//! settle_angle = 0.01           # rad: settled when every joint is this close ...
//! settle_velocity = 0.02        # ... and this slow ...
//! settle_periods = 25           # ... for this many periods
//! timeout_s = 10.0              # a reset not settled by then fails
//!
//! [limits]
//! torque = [30.0, 20.0, 8.0]
//! position_low = [-3.0, -2.6, -2.6]
//! position_high = [3.0, 2.6, 2.6]
//! velocity = [6.0, 8.0, 10.0]
//! at_position_limit = "end_trial"  # a trial past a soft limit: end_trial | push_back
//!
//! [[conditions]]
//! name = "folded"
//! q = [-1.2, 1.5, 0.8]
//! target = [0.35, 0.3]          # end-effector target (m); [task].target when absent
//!
//! [task]                        # what `gymwire robot serve` asks of the arm
//! episode_steps = 100           # the env's time limit
//! target = [0.3, 0.4]
//! w = 1.0                       # cost w‖d‖² + v log(‖d‖² + α) + w_u‖u‖² on d = p − p*
//! v = 1.0
//! alpha = 1e-5
//! action_weight = 1e-3          # on the normalised action u = torque / limits.torque
//!
//! [sim]                         # the simulated driver (gymwire-robot's SimArm)
//! lengths = [0.4, 0.35, 0.25]
//! masses = [2.0, 1.5, 0.8]
//! damping = [0.5, 0.4, 0.2]
//! gravity = 9.81
//! substeps = 2
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::safety::Limits;
use crate::sim::{ArmModel, Faults};

/// What the loop does when it must stop the arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafeMode {
    /// Damping toward rest (`τ = −hold_damping · q̇`): holds a moving arm.
    Hold,
    /// No torque: only for an arm that is passively safe (gravity-balanced, or horizontal).
    ZeroTorque,
}

/// `[reset]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ResetGains {
    /// Proportional gain, N·m/rad.
    pub kp: f64,
    /// Derivative gain, N·m·s/rad.
    pub kd: f64,
    /// Settled within this angle, rad.
    pub settle_angle: f64,
    /// And below this speed, rad/s.
    pub settle_velocity: f64,
    /// For this many consecutive periods.
    pub settle_periods: u32,
    /// A reset not settled after this long fails (s).
    pub timeout_s: f64,
}

impl Default for ResetGains {
    fn default() -> Self {
        ResetGains { kp: 30.0, kd: 6.0, settle_angle: 0.01, settle_velocity: 0.02, settle_periods: 25, timeout_s: 10.0 }
    }
}

/// A named joint configuration that `reset` drives to.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Condition {
    /// Its name.
    pub name: String,
    /// Joint angles, rad.
    pub q: Vec<f64>,
    /// The end-effector target while this condition runs (m, `ee_dim` coordinates); the
    /// `[task]` target when absent.
    #[serde(default)]
    pub target: Option<Vec<f64>>,
}

/// The task the served env poses (`gymwire robot serve`): the episode length, the end-effector
/// target, and the weights of the distance cost `w‖d‖² + v log(‖d‖² + α) + w_u‖u‖²` on the
/// offset `d = p − p*` and the normalised action `u` (as the MuJoCo reacher's, `docs/tasks.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Task {
    /// Steps per episode (the env's time limit, the default rollout horizon); at most
    /// `max_trial_steps`.
    pub episode_steps: usize,
    /// The target of conditions without their own.
    pub target: Vec<f64>,
    /// `w`
    pub w: f64,
    /// `v`
    pub v: f64,
    /// `α`
    pub alpha: f64,
    /// `w_u`
    pub action_weight: f64,
}

impl Default for Task {
    fn default() -> Self {
        Task { episode_steps: 100, target: vec![0.3, 0.4], w: 1.0, v: 1.0, alpha: 1e-5, action_weight: 1e-3 }
    }
}

/// The whole file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Control loop rate, Hz.
    #[serde(default = "default_loop_rate")]
    pub loop_rate_hz: f64,
    /// Rate of a shipped controller's steps, Hz (it must divide the loop rate).
    #[serde(default = "default_trial_rate")]
    pub trial_rate_hz: f64,
    /// Per-step mode's deadline, ms.
    #[serde(default = "default_watchdog")]
    pub watchdog_ms: f64,
    /// The longest trial accepted, in controller steps.
    #[serde(default = "default_max_trial_steps")]
    pub max_trial_steps: usize,
    /// What stopping means.
    #[serde(default = "default_safe_mode")]
    pub safe_mode: SafeMode,
    /// Damping in [`SafeMode::Hold`], N·m·s/rad.
    #[serde(default = "default_hold_damping")]
    pub hold_damping: f64,
    /// Reset's PD.
    #[serde(default)]
    pub reset: ResetGains,
    /// The safety limits.
    pub limits: Limits,
    /// Named joint configurations.
    #[serde(default)]
    pub conditions: Vec<Condition>,
    /// What the served env asks of the arm.
    #[serde(default)]
    pub task: Task,
    /// The simulated arm (for the simulated driver).
    #[serde(default)]
    pub sim: ArmModel,
    /// Its faults.
    #[serde(default)]
    pub faults: Faults,
}

fn default_loop_rate() -> f64 {
    500.0
}
fn default_trial_rate() -> f64 {
    20.0
}
fn default_watchdog() -> f64 {
    20.0
}
fn default_max_trial_steps() -> usize {
    200
}
fn default_safe_mode() -> SafeMode {
    SafeMode::Hold
}
fn default_hold_damping() -> f64 {
    3.0
}

impl RobotConfig {
    /// Parses and validates `text` for a robot of `dof` joints; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str, dof: usize) -> Result<RobotConfig> {
        let c: RobotConfig = toml::from_str(text).map_err(|e| Error::Config(format!("{origin}: {}", e.message())))?;
        c.validate(dof).map_err(|e| Error::Config(format!("{origin}: {e}")))?;
        Ok(c)
    }

    /// Reads `path` (see [`Self::parse`]).
    pub fn load(path: &Path, dof: usize) -> Result<RobotConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        Self::parse(&text, &path.display().to_string(), dof)
    }

    /// Reads a config for the simulated arm: the joint count is its `[sim]` arm's.
    pub fn load_sim(path: &Path) -> Result<RobotConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        let origin = path.display().to_string();
        let raw: RobotConfig =
            toml::from_str(&text).map_err(|e| Error::Config(format!("{origin}: {}", e.message())))?;
        raw.sim.validate().map_err(|e| Error::Config(format!("{origin}: [sim]: {e}")))?;
        Self::parse(&text, &origin, raw.sim.dof())
    }

    /// The end-effector target of condition `k`: its own, else the task's.
    pub fn target_of(&self, k: usize) -> &[f64] {
        self.conditions.get(k).and_then(|c| c.target.as_deref()).unwrap_or(&self.task.target)
    }

    /// Loop periods per controller step: `loop_rate / trial_rate`.
    pub fn hold_periods(&self) -> u32 {
        (self.loop_rate_hz / self.trial_rate_hz).round() as u32
    }

    /// Checks every value against the robot's `dof`.
    pub fn validate(&self, dof: usize) -> Result<()> {
        let cfg = |s: String| Err(Error::Config(s));
        if !(self.loop_rate_hz >= 1.0 && self.loop_rate_hz <= 10_000.0) {
            return cfg(format!("loop_rate_hz must lie in 1..=10000, got {}", self.loop_rate_hz));
        }
        let ratio = self.loop_rate_hz / self.trial_rate_hz;
        if !(self.trial_rate_hz > 0.0 && ratio >= 1.0 && (ratio - ratio.round()).abs() < 1e-9) {
            return cfg(format!(
                "trial_rate_hz ({}) must divide loop_rate_hz ({}) a whole number of times",
                self.trial_rate_hz, self.loop_rate_hz
            ));
        }
        if !(self.watchdog_ms > 0.0 && self.watchdog_ms.is_finite()) {
            return cfg(format!("watchdog_ms must be > 0, got {}", self.watchdog_ms));
        }
        if self.max_trial_steps == 0 {
            return cfg("max_trial_steps must be ≥ 1".into());
        }
        if !(self.hold_damping >= 0.0 && self.hold_damping.is_finite()) {
            return cfg(format!("hold_damping must be ≥ 0, got {}", self.hold_damping));
        }
        let r = &self.reset;
        if !(r.kp > 0.0
            && r.kd >= 0.0
            && r.settle_angle > 0.0
            && r.settle_velocity > 0.0
            && r.settle_periods > 0
            && r.timeout_s > 0.0
            && r.timeout_s.is_finite())
        {
            return cfg("[reset] needs kp > 0, kd ≥ 0 and positive settle tolerances, periods and timeout_s".into());
        }
        self.limits.validate(dof)?;
        let t = &self.task;
        if !(1..=self.max_trial_steps).contains(&t.episode_steps) {
            return cfg(format!(
                "task.episode_steps must lie in 1..=max_trial_steps ({}), got {}",
                self.max_trial_steps, t.episode_steps
            ));
        }
        if !([t.w, t.v, t.alpha, t.action_weight].iter().all(|x| x.is_finite() && *x >= 0.0) && t.alpha > 0.0) {
            return cfg("task needs finite w, v, action_weight ≥ 0 and alpha > 0".into());
        }
        if t.target.iter().chain(self.conditions.iter().flat_map(|c| c.target.iter().flatten())).any(|x| !x.is_finite())
        {
            return cfg("targets must be finite".into());
        }
        let mut names = std::collections::HashSet::new();
        if let Some(c) = self.conditions.iter().find(|c| !names.insert(c.name.as_str())) {
            return cfg(format!("two conditions are named {:?}; names must be unique", c.name));
        }
        for c in &self.conditions {
            if c.q.len() != dof {
                return cfg(format!("condition {:?} has {} angles for {dof} joints", c.name, c.q.len()));
            }
            if let Some(i) =
                (0..dof).find(|&i| !(self.limits.position_low[i]..=self.limits.position_high[i]).contains(&c.q[i]))
            {
                return cfg(format!("condition {:?}: joint {i} at {} lies outside the soft limits", c.name, c.q[i]));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> String {
        include_str!("config.rs")
            .lines()
            .skip_while(|l| !l.starts_with("//! ```toml"))
            .skip(1)
            .take_while(|l| !l.starts_with("//! ```"))
            .map(|l| l.trim_start_matches("//!").trim_start().to_string() + "\n")
            .collect()
    }

    #[test]
    fn the_documented_example_is_valid() {
        let c = RobotConfig::parse(&example(), "example", 3).unwrap();
        assert_eq!(c.hold_periods(), 25);
        assert_eq!(c.conditions[0].name, "folded");
        assert_eq!(c.sim, ArmModel::default());
    }

    #[test]
    fn bad_values_name_what_is_wrong() {
        let e = |from: &str, to: &str| {
            RobotConfig::parse(&example().replace(from, to), "r.toml", 3).unwrap_err().to_string()
        };
        assert!(e("trial_rate_hz = 20.0", "trial_rate_hz = 30.0").contains("a whole number of times"));
        assert!(e("watchdog_ms = 20.0", "watchdog_ms = 0.0").contains("watchdog_ms"));
        assert!(e("q = [-1.2, 1.5, 0.8]", "q = [-1.2, 2.9, 0.8]").contains("outside the soft limits"));
        assert!(e("torque = [30.0, 20.0, 8.0]", "torque = [30.0, 20.0]").contains("limits.torque has 2 entries"));
        assert!(e("safe_mode = \"hold\"", "safe_mode = \"off\"").contains("r.toml"));
        assert!(e("hold_damping", "hold_dampnig").contains("unknown field"));
    }
}
