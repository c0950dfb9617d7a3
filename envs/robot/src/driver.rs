//! The interface between the control loop and a robot.

use crate::MAX_DOF;
use crate::error::Result;

/// Joint angles (rad) and velocities (rad/s); entries past the robot's DOF are zero.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct JointState {
    /// Joint angles.
    pub q: [f64; MAX_DOF],
    /// Joint velocities.
    pub qd: [f64; MAX_DOF],
}

/// A robot, as the control loop sees it. Called from the loop's thread once per period, so an
/// implementation must not block for long; it may not allocate either.
pub trait Driver: Send {
    /// Number of joints (≤ [`MAX_DOF`]).
    fn dof(&self) -> usize;
    /// Reads the current joint state into `out`.
    fn read(&mut self, out: &mut JointState) -> Result<()>;
    /// Applies `torques` (N·m, one per joint) until the next call. The control loop only passes
    /// torques that went through the safety layer.
    fn write(&mut self, torques: &[f64]) -> Result<()>;
    /// The torques that hold the arm against gravity at `q`, into `out[..dof]`: what reset's PD
    /// and the hold mode add so that the arm does not sag. Zero (the default) for hardware that
    /// compensates gravity itself, as the PR2's arms do.
    fn gravity(&self, _q: &[f64], out: &mut [f64]) {
        out.fill(0.0);
    }
    /// Whether the hardware e-stop input is pressed (`false` where there is none).
    fn estop_pressed(&self) -> bool {
        false
    }
    /// Advances simulated time by one control period; real hardware ignores it (its time passes
    /// by itself).
    fn tick(&mut self, _dt: f64) {}
}
