//! What the control loop's tests share: a config for the simulated 3-link arm, the arm with its
//! e-stop input wired to a flag, and trials to run on it.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use super::{LoopCore, RobotHandle, TrialSpec};
use crate::MAX_DOF;
use crate::config::RobotConfig;
use crate::driver::{Driver, JointState};
use crate::error::Result;
use crate::sim::{ArmModel, Faults, SimArm};

/// The simulated 3-link arm's state: angles, velocities, fingertip offset and velocity.
pub(super) const DX: usize = 10;

/// 500 Hz, trials at 20 Hz (25 periods a step), a 20 ms watchdog, one condition.
pub(super) fn config() -> RobotConfig {
    RobotConfig::parse(
        "loop_rate_hz = 500.0\ntrial_rate_hz = 20.0\nwatchdog_ms = 20.0\nmax_trial_steps = 200\n\
         [limits]\ntorque = [30.0, 20.0, 8.0]\nposition_low = [-3.0, -2.6, -2.6]\n\
         position_high = [3.0, 2.6, 2.6]\nvelocity = [6.0, 8.0, 10.0]\n\
         [[conditions]]\nname = \"folded\"\nq = [-1.2, 1.5, 0.8]\n",
        "test",
        3,
    )
    .unwrap()
}

/// The simulated arm with its e-stop input wired to a flag the test holds.
pub(super) struct Wired {
    arm: SimArm,
    estop: Arc<AtomicBool>,
}

impl Driver for Wired {
    fn dof(&self) -> usize {
        self.arm.dof()
    }
    fn read(&mut self, out: &mut JointState) -> Result<()> {
        self.arm.read(out)
    }
    fn write(&mut self, torques: &[f64]) -> Result<()> {
        self.arm.write(torques)
    }
    fn gravity(&self, q: &[f64], out: &mut [f64]) {
        self.arm.gravity(q, out);
    }
    fn ee_dim(&self) -> usize {
        self.arm.ee_dim()
    }
    fn end_effector(&self, q: &[f64], qd: &[f64], pos: &mut [f64], vel: &mut [f64]) {
        self.arm.end_effector(q, qd, pos, vel);
    }
    fn estop_pressed(&self) -> bool {
        self.estop.load(Ordering::Relaxed)
    }
    fn tick(&mut self, dt: f64) {
        self.arm.tick(dt);
    }
}

/// The arm at rest at the config's condition, and its e-stop input.
pub(super) fn arm() -> (Box<dyn Driver>, Arc<AtomicBool>) {
    let estop = Arc::new(AtomicBool::new(false));
    let arm = SimArm::new(ArmModel::default(), Faults::default(), &[-1.2, 1.5, 0.8]).unwrap();
    (Box::new(Wired { arm, estop: estop.clone() }), estop)
}

/// A trial whose controller is a PD about the start pose: the arm stays well inside its
/// limits however long a loaded machine makes the test wait.
pub(super) fn holding_trial(steps: usize) -> TrialSpec {
    let (q0, kp, kd) = ([-1.2, 1.5, 0.8], 30.0, 6.0);
    let mut s = constant_trial(steps, 0.0);
    for t in 0..steps {
        for i in 0..3 {
            s.gain[(t * 3 + i) * DX + i] = -kp;
            s.gain[(t * 3 + i) * DX + 3 + i] = -kd;
            s.bias[t * 3 + i] = kp * q0[i];
        }
    }
    s
}

/// A trial of `steps` steps that commands `torque` on every joint, noise-free.
pub(super) fn constant_trial(steps: usize, torque: f64) -> TrialSpec {
    TrialSpec {
        steps,
        gain: vec![0.0; steps * 3 * DX],
        bias: vec![torque; steps * 3],
        chol: vec![0.0; steps * 9],
        noise_seed: 1,
    }
}

/// A trial that drives the last joint outwards at its full torque (8 N·m) for `steps` steps: it
/// reaches its +2.6 rad limit in well under 40 steps (2 s).
pub(super) fn outward_trial(steps: usize) -> TrialSpec {
    let mut spec = constant_trial(steps, 0.0);
    for t in 0..steps {
        spec.bias[t * 3 + 2] = 8.0;
    }
    spec
}

/// The applied torque less the gravity compensation the loop adds to it.
pub(super) fn commanded(core: &LoopCore, h: &RobotHandle) -> [f64; MAX_DOF] {
    let (s, mut tau) = h.heartbeat();
    let mut g = [0.0; MAX_DOF];
    core.driver().gravity(&s.q[..3], &mut g[..3]);
    for i in 0..3 {
        tau[i] -= g[i];
    }
    tau
}
