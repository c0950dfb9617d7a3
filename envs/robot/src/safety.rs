//! The safety layer every torque passes through before it reaches the driver.
//!
//! In order, per control period:
//! 1. a command of the wrong size, or with a NaN or an infinity, is refused whole (the loop then
//!    goes to its safe mode);
//! 2. beyond a soft position limit, the part of the command that pushes further out is dropped,
//!    and a spring-damper `−k (q − limit) − d q̇` (damping only while moving outwards) pushes back;
//! 3. beyond a velocity limit, the part of the command that accelerates further is dropped, and
//!    `−d (q̇ − v_max)` brakes;
//! 4. every torque is clamped to `±torque_limit`, last, so no branch above can exceed it.
//!
//! Every intervention is counted. The limits come from the robot's config file only; nothing
//! that arrives over the network can change them.

use serde::{Deserialize, Serialize};

use crate::MAX_DOF;
use crate::driver::JointState;
use crate::error::{Error, Result};

/// Per-joint limits and the gains that enforce them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// Largest torque magnitude, N·m.
    pub torque: Vec<f64>,
    /// Lower soft position limit, rad.
    pub position_low: Vec<f64>,
    /// Upper soft position limit, rad.
    pub position_high: Vec<f64>,
    /// Largest velocity magnitude, rad/s.
    pub velocity: Vec<f64>,
    /// Stiffness pushing back beyond a position limit, N·m/rad.
    #[serde(default = "default_stiffness")]
    pub limit_stiffness: f64,
    /// Damping beyond a position or velocity limit, N·m·s/rad.
    #[serde(default = "default_damping")]
    pub limit_damping: f64,
    /// What a trial does when a joint passes a soft position limit (the push-back applies
    /// either way).
    #[serde(default)]
    pub at_position_limit: AtPositionLimit,
}

/// A trial's fate at a soft position limit.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AtPositionLimit {
    /// End the trial (`limit_hit`) and go to safe mode: the conservative default.
    #[default]
    EndTrial,
    /// Keep running against the layer's push-back, as a trial runs against a hard joint stop:
    /// learning from samples needs them whole (GPS's PR2 trials ran into the arm's own limits).
    PushBack,
}

fn default_stiffness() -> f64 {
    20.0
}

fn default_damping() -> f64 {
    2.0
}

impl Limits {
    /// Checks that there is one finite, ordered entry per joint.
    pub fn validate(&self, dof: usize) -> Result<()> {
        for (name, v) in [
            ("torque", &self.torque),
            ("position_low", &self.position_low),
            ("position_high", &self.position_high),
            ("velocity", &self.velocity),
        ] {
            if v.len() != dof {
                return Err(Error::Config(format!("limits.{name} has {} entries for {dof} joints", v.len())));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(Error::Config(format!("limits.{name} must be finite, got {v:?}")));
            }
        }
        if let Some(i) = (0..dof).find(|&i| self.torque[i] <= 0.0 || self.velocity[i] <= 0.0) {
            return Err(Error::Config(format!("joint {i}: torque and velocity limits must be > 0")));
        }
        if let Some(i) = (0..dof).find(|&i| self.position_low[i] >= self.position_high[i]) {
            return Err(Error::Config(format!(
                "joint {i}: position_low {} must lie below position_high {}",
                self.position_low[i], self.position_high[i]
            )));
        }
        if !(self.limit_stiffness >= 0.0 && self.limit_damping >= 0.0) {
            return Err(Error::Config("limit_stiffness and limit_damping must be ≥ 0".into()));
        }
        Ok(())
    }
}

/// How many times each rule stepped in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct SafetyCounters {
    /// Commands refused (wrong size, NaN, infinity).
    pub refused: u64,
    /// Periods in which a joint was beyond a position limit.
    pub position_limit: u64,
    /// Periods in which a joint was beyond its velocity limit.
    pub velocity_limit: u64,
    /// Torque entries clamped to their limit.
    pub torque_clamped: u64,
}

/// The filter; see the module docs.
#[derive(Clone, Debug)]
pub struct SafetyLayer {
    limits: Limits,
    dof: usize,
    /// What it did so far.
    pub counters: SafetyCounters,
}

impl SafetyLayer {
    /// A layer for `dof` joints.
    pub fn new(limits: Limits, dof: usize) -> Result<SafetyLayer> {
        limits.validate(dof)?;
        Ok(SafetyLayer { limits, dof, counters: SafetyCounters::default() })
    }

    /// The limits it enforces.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Checks a command's size and entries, without changing anything but the counter.
    pub fn check(&mut self, command: &[f64]) -> Result<()> {
        if command.len() != self.dof {
            self.counters.refused += 1;
            return Err(Error::Refused(format!("{} torques for {} joints", command.len(), self.dof)));
        }
        if let Some(i) = command.iter().position(|v| !v.is_finite()) {
            self.counters.refused += 1;
            return Err(Error::Refused(format!("torque {i} is {}", command[i])));
        }
        Ok(())
    }

    /// The torques to apply for `command` at `state` into `out[..dof]`; refuses a bad command
    /// (see [`Self::check`]) and leaves `out` untouched then.
    pub fn filter(&mut self, command: &[f64], state: &JointState, out: &mut [f64; MAX_DOF]) -> Result<()> {
        self.check(command)?;
        let l = &self.limits;
        let (k, d) = (l.limit_stiffness, l.limit_damping);
        let (mut pos_hit, mut vel_hit) = (false, false);
        for i in 0..self.dof {
            let (q, qd) = (state.q[i], state.qd[i]);
            let mut tau = command[i];
            if q > l.position_high[i] {
                pos_hit = true;
                tau = tau.min(0.0) - k * (q - l.position_high[i]) - d * qd.max(0.0);
            } else if q < l.position_low[i] {
                pos_hit = true;
                tau = tau.max(0.0) - k * (q - l.position_low[i]) - d * qd.min(0.0);
            }
            let vmax = l.velocity[i];
            if qd > vmax {
                vel_hit = true;
                tau = tau.min(0.0) - d * (qd - vmax);
            } else if qd < -vmax {
                vel_hit = true;
                tau = tau.max(0.0) - d * (qd + vmax);
            }
            // A non-finite state (a sensor fault) must not turn into a torque either.
            if !tau.is_finite() {
                tau = 0.0;
            }
            let lim = l.torque[i];
            if tau.abs() > lim {
                self.counters.torque_clamped += 1;
                tau = tau.clamp(-lim, lim);
            }
            out[i] = tau;
        }
        self.counters.position_limit += u64::from(pos_hit);
        self.counters.velocity_limit += u64::from(vel_hit);
        Ok(())
    }

    /// Gravity compensation plus damping toward rest, clamped: the "hold" safe mode's torque.
    pub fn hold(&mut self, state: &JointState, gain: f64, gravity: &[f64; MAX_DOF], out: &mut [f64; MAX_DOF]) {
        for i in 0..self.dof {
            let tau = gravity[i] - gain * state.qd[i];
            let lim = self.limits.torque[i];
            out[i] = if tau.is_finite() { tau.clamp(-lim, lim) } else { 0.0 };
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};

    use super::*;

    fn limits() -> Limits {
        Limits {
            torque: vec![10.0, 6.0, 2.0],
            position_low: vec![-3.0, -2.5, -2.5],
            position_high: vec![3.0, 2.5, 2.5],
            velocity: vec![4.0, 5.0, 6.0],
            limit_stiffness: 20.0,
            limit_damping: 2.0,
            at_position_limit: AtPositionLimit::EndTrial,
        }
    }

    fn state(q: &[f64], qd: &[f64]) -> JointState {
        let mut s = JointState::default();
        s.q[..q.len()].copy_from_slice(q);
        s.qd[..qd.len()].copy_from_slice(qd);
        s
    }

    #[test]
    fn bad_commands_are_refused_and_leave_the_output_alone() {
        let mut s = SafetyLayer::new(limits(), 3).unwrap();
        let mut out = [7.0; MAX_DOF];
        let st = state(&[0.0; 3], &[0.0; 3]);
        assert!(s.filter(&[1.0, 2.0], &st, &mut out).unwrap_err().to_string().contains("2 torques for 3 joints"));
        assert!(s.filter(&[1.0, f64::NAN, 0.0], &st, &mut out).unwrap_err().to_string().contains("torque 1 is NaN"));
        assert!(s.filter(&[f64::INFINITY, 0.0, 0.0], &st, &mut out).is_err());
        assert_eq!(out, [7.0; MAX_DOF]);
        assert_eq!(s.counters.refused, 3);
    }

    #[test]
    fn beyond_a_position_limit_the_arm_is_pushed_back_not_further() {
        let mut s = SafetyLayer::new(limits(), 3).unwrap();
        let mut out = [0.0; MAX_DOF];
        // Joint 1 past its upper limit and still moving out; the command pushes further out.
        s.filter(&[0.0, 5.0, 0.0], &state(&[0.0, 2.6, 0.0], &[0.0, 1.0, 0.0]), &mut out).unwrap();
        assert!(out[1] < 0.0, "{out:?}");
        assert!((out[1] - (-20.0 * 0.1 - 2.0)).abs() < 1e-12);
        assert_eq!(s.counters.position_limit, 1);
        // A command back inside passes (plus the spring).
        s.filter(&[0.0, -1.0, 0.0], &state(&[0.0, 2.55, 0.0], &[0.0, -0.5, 0.0]), &mut out).unwrap();
        assert!((out[1] - (-1.0 - 20.0 * 0.05)).abs() < 1e-12, "{out:?}");
    }

    #[test]
    fn beyond_a_velocity_limit_the_command_cannot_accelerate() {
        let mut s = SafetyLayer::new(limits(), 3).unwrap();
        let mut out = [0.0; MAX_DOF];
        s.filter(&[3.0, 0.0, 0.0], &state(&[0.0; 3], &[5.0, 0.0, 0.0]), &mut out).unwrap();
        assert!((out[0] - (-2.0)).abs() < 1e-12, "{out:?}");
        assert_eq!(s.counters.velocity_limit, 1);
    }

    #[test]
    fn no_command_and_no_state_ever_yields_a_torque_beyond_its_limit() {
        // Property test: random commands (huge, tiny, negative) at random states (inside, far
        // beyond the limits, non-finite sensors) never give |τ| > limit or a non-finite τ.
        let mut s = SafetyLayer::new(limits(), 3).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut out = [0.0; MAX_DOF];
        for case in 0..20_000 {
            let scale = 10f64.powi(rng.random_range(-3..7));
            let cmd: Vec<f64> = (0..3).map(|_| rng.random_range(-1.0..1.0) * scale).collect();
            let mut st = state(
                &(0..3).map(|_| rng.random_range(-6.0..6.0)).collect::<Vec<_>>(),
                &(0..3).map(|_| rng.random_range(-50.0..50.0)).collect::<Vec<_>>(),
            );
            if case % 97 == 0 {
                st.qd[case % 3] = f64::NAN;
            }
            s.filter(&cmd, &st, &mut out).unwrap();
            for i in 0..3 {
                assert!(out[i].is_finite() && out[i].abs() <= limits().torque[i], "case {case}: {out:?}");
            }
            s.hold(&st, 5.0, &[1e9, -1e9, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0], &mut out);
            assert!((0..3).all(|i| out[i].is_finite() && out[i].abs() <= limits().torque[i]));
        }
        assert!(s.counters.torque_clamped > 0 && s.counters.position_limit > 0 && s.counters.velocity_limit > 0);
    }

    #[test]
    fn inconsistent_limits_are_config_errors() {
        let mut l = limits();
        l.position_low[2] = 3.0;
        assert!(SafetyLayer::new(l, 3).unwrap_err().to_string().contains("joint 2: position_low"));
        assert!(SafetyLayer::new(limits(), 2).unwrap_err().to_string().contains("3 entries for 2 joints"));
        let mut l = limits();
        l.torque[0] = 0.0;
        assert!(SafetyLayer::new(l, 3).is_err());
    }
}
