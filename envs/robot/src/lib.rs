//! The robot side of gymwire: what runs next to the hardware.
//!
//! GPS ran each linear-Gaussian controller on the PR2 at 20 Hz on top of a fast control loop,
//! and only whole samples crossed the network. This crate is that robot side, made safe to point
//! at real hardware:
//!
//! - [`driver`]: the [`Driver`](driver::Driver) trait a robot implements (read the joint state,
//!   write torques, an optional hardware e-stop input).
//! - [`sim`]: [`SimArm`](sim::SimArm), planar n-link rigid-body dynamics behind the same trait,
//!   with fault injection (latency spikes, sensor noise, dropped ticks). It is what the tests and
//!   a new user run.
//! - [`safety`]: the [`SafetyLayer`](safety::SafetyLayer) every torque passes through: size and
//!   finiteness checks, torque clamping, soft position and velocity limits.
//! - [`control`]: the fixed-rate control loop on its own thread: safe, reset, trial (a shipped
//!   linear-Gaussian controller with zero-order hold) and per-step modes, the watchdog, the
//!   latching e-stop, jitter and overrun statistics; [`RobotHandle`](control::RobotHandle) is
//!   how clients reach it, lock-free.
//! - [`env`]: [`RobotEnv`](env::RobotEnv), the robot behind gymwire's `Env` trait: handshake
//!   with GPS's state layout, reset to a named condition, per-step sessions, rollouts as trials.
//!   `gymwire robot serve` serves it.
//! - [`config`]: the robot's TOML file; every limit lives there, none can be set from the
//!   network.
//! - [`error`]: the crate's error enum.

// Index loops mirror the dynamics and the controller formulas term by term.
#![allow(clippy::needless_range_loop)]

pub mod config;
pub mod control;
pub mod driver;
pub mod env;
pub mod error;
pub mod safety;
pub mod sim;

pub use error::{Error, Result};

/// The most joints a robot may have: the hot path keeps every per-joint quantity in fixed-size
/// arrays of this length, so it never allocates.
pub const MAX_DOF: usize = 8;
