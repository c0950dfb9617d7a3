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
    /// The torques that hold the arm against gravity at `q`, into `out[..dof]`: what every mode
    /// that drives the arm adds, so that the arm does not sag. Zero (the default) for hardware that
    /// compensates gravity itself, as the PR2's arms do.
    fn gravity(&self, _q: &[f64], out: &mut [f64]) {
        out.fill(0.0);
    }
    /// Coordinates of the end-effector point the driver's kinematics gives (2 for a planar arm,
    /// 3 in space; 0, the default, where there is none). The trial state carries it as GPS's
    /// end-effector point relative to the target, and its velocity.
    fn ee_dim(&self) -> usize {
        0
    }
    /// The end-effector point at `q` into `pos[..ee_dim]` and its velocity `J(q) q̇` into
    /// `vel[..ee_dim]`. Called from the loop: no allocation.
    fn end_effector(&self, _q: &[f64], _qd: &[f64], _pos: &mut [f64], _vel: &mut [f64]) {}
    /// Whether the hardware e-stop input is pressed (`false` where there is none).
    fn estop_pressed(&self) -> bool {
        false
    }
    /// Advances simulated time by one control period; real hardware ignores it (its time passes
    /// by itself).
    fn tick(&mut self, _dt: f64) {}
}
