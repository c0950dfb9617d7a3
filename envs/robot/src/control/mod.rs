//! The fixed-rate control loop: modes, watchdog, e-stop latch, trials with zero-order hold, and
//! its timing statistics.
//!
//! [`LoopCore::tick`] is one period's work and runs without a thread, so tests drive it tick by
//! tick; [`ControlLoop::spawn`] runs it on a thread of its own at `loop_rate_hz`. Clients talk to
//! the loop through a [`RobotHandle`]: atomics only (per-element `AtomicU64` for `f64`s, a
//! sequence number per record), so the loop never takes a lock and never allocates. Every buffer
//! is sized when the loop starts, from the config's `max_trial_steps`.
//!
//! Modes:
//! - **safe**: hold with damping, or zero torque (config `safe_mode`); where the loop starts and
//!   where every failure ends;
//! - **reset**: PD to a named condition's joint angles, reported done once settled;
//! - **trial**: a linear-Gaussian controller `u = K_t x + k_t + L_t ε` shipped whole, evaluated
//!   every `loop_rate / trial_rate` periods and held in between (GPS on the PR2), its states and
//!   actions recorded; `x = [q, q̇, p − p*, ṗ]` with `p` the driver's end-effector point and `p*`
//!   the target of the condition last reset to (GPS's state layout; `dX = 2 dof + 2 ee_dim`);
//! - **per-step**: the client's latest torque command, with a watchdog: no command within
//!   `watchdog_ms` → safe mode, counted.
//!
//! Trial and per-step torques are added to the driver's gravity compensation (zero for hardware
//! that compensates itself), so every arm looks gravity-compensated to a controller, as the
//! PR2's did.
//!
//! An e-stop (the driver's hardware input, or [`RobotHandle::estop`]) latches: the loop goes to
//! safe mode within the period and refuses every motion until [`RobotHandle::rearm`].
//!
//! The parts, one module each:
//! - `shared`: the lock-free state the loop and its clients share, and its atomic and seqlock
//!   helpers;
//! - `tick`: [`LoopCore`], one period's work: its stages, one method per mode, and the events
//!   that stop a motion;
//! - `scheduler`: [`ControlLoop`], the thread that runs the tick at the control rate;
//! - `handle`: [`RobotHandle`], the client side.

mod handle;
mod scheduler;
mod shared;
#[cfg(test)]
mod testing;
mod tick;

pub use handle::RobotHandle;
pub use scheduler::ControlLoop;
pub use tick::LoopCore;

use crate::safety::SafetyCounters;

/// What the loop is doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Holding or limp; see the module docs.
    Safe,
    /// Driving to a condition.
    Reset,
    /// Running a shipped controller.
    Trial,
    /// Following the client's commands.
    PerStep,
}

impl Mode {
    /// The mode as it is stored in an `AtomicU8`.
    fn code(self) -> u8 {
        self as u8
    }

    /// The inverse of [`Self::code`]; an unknown code reads as the safe mode.
    fn from_code(c: u8) -> Mode {
        match c {
            1 => Mode::Reset,
            2 => Mode::Trial,
            3 => Mode::PerStep,
            _ => Mode::Safe,
        }
    }
}

/// Why a trial ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrialEnd {
    /// Every step ran.
    Completed,
    /// A joint went past a soft position limit.
    LimitHit,
    /// The e-stop latched.
    EStop,
    /// The client went away (or cancelled).
    ClientGone,
    /// The controller produced a non-finite torque.
    Refused,
    /// The driver failed.
    DriverFault,
}

impl TrialEnd {
    /// The inverse of [`Self::code`]; 0 (no trial ended yet) and unknown codes are `None`.
    fn from_code(c: u8) -> Option<TrialEnd> {
        Some(match c {
            1 => TrialEnd::Completed,
            2 => TrialEnd::LimitHit,
            3 => TrialEnd::EStop,
            4 => TrialEnd::ClientGone,
            5 => TrialEnd::Refused,
            6 => TrialEnd::DriverFault,
            _ => return None,
        })
    }

    /// The end as it is stored in an `AtomicU8` (never 0).
    fn code(self) -> u8 {
        match self {
            TrialEnd::Completed => 1,
            TrialEnd::LimitHit => 2,
            TrialEnd::EStop => 3,
            TrialEnd::ClientGone => 4,
            TrialEnd::Refused => 5,
            TrialEnd::DriverFault => 6,
        }
    }
}

/// A controller for one trial: `T` steps of `u = K x + k + L ε` in the loop's state layout
/// ([`RobotHandle::dx`]).
#[derive(Clone, Debug, PartialEq)]
pub struct TrialSpec {
    /// Steps T.
    pub steps: usize,
    /// `[T, dU, dX]` row-major.
    pub gain: Vec<f64>,
    /// `[T, dU]`.
    pub bias: Vec<f64>,
    /// `[T, dU, dU]` lower-triangular noise factors (zeros: the controller's mean).
    pub chol: Vec<f64>,
    /// Seed of ε.
    pub noise_seed: u64,
}

/// What a trial recorded.
#[derive(Clone, Debug, PartialEq)]
pub struct TrialResult {
    /// Why it ended.
    pub end: TrialEnd,
    /// Controller steps that ran.
    pub steps_run: usize,
    /// `[steps_run + 1, dX]`: the state before each step and after the last.
    pub states: Vec<f64>,
    /// `[steps_run, dU]`: the commanded actions (before the safety layer).
    pub actions: Vec<f64>,
}

/// Timing of the loop's periods.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Timing {
    /// Periods run.
    pub ticks: u64,
    /// Periods whose work ended after the next deadline.
    pub overruns: u64,
    /// Wake-up lateness, µs: median, 99th percentile, maximum.
    pub jitter_p50_us: f64,
    /// See `jitter_p50_us`.
    pub jitter_p99_us: f64,
    /// See `jitter_p50_us`.
    pub jitter_max_us: f64,
}

/// Events counted by the loop.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Events {
    /// Per-step watchdog expiries.
    pub watchdog: u64,
    /// E-stops latched.
    pub estops: u64,
    /// Trials that ended early.
    pub aborted_trials: u64,
    /// Driver errors.
    pub driver_faults: u64,
    /// The safety layer's interventions.
    pub safety: SafetyCounters,
}
