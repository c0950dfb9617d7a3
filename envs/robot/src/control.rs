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

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::MAX_DOF;
use crate::config::{RobotConfig, SafeMode};
use crate::driver::{Driver, JointState};
use crate::error::{Error, Result};
use crate::safety::{AtPositionLimit, SafetyCounters, SafetyLayer};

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
    fn code(self) -> u8 {
        self as u8
    }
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

const JITTER_BUCKETS: usize = 2000;
const JITTER_BUCKET_US: f64 = 5.0;

fn f64_atomics(n: usize) -> Box<[AtomicU64]> {
    (0..n).map(|_| AtomicU64::new(0)).collect()
}

fn load(a: &AtomicU64) -> f64 {
    f64::from_bits(a.load(Ordering::Relaxed))
}

fn store(a: &AtomicU64, v: f64) {
    a.store(v.to_bits(), Ordering::Relaxed);
}

/// A seqlock read: runs `read` until it ran with no write in progress and none meanwhile
/// (writers make `seq` odd while they write).
fn seq_read<T>(seq: &AtomicU64, mut read: impl FnMut() -> T) -> T {
    loop {
        let s0 = seq.load(Ordering::Acquire);
        if !s0.is_multiple_of(2) {
            std::hint::spin_loop();
            continue;
        }
        let v = read();
        if seq.load(Ordering::Acquire) == s0 {
            return v;
        }
    }
}

/// What the loop and its clients share.
struct Shared {
    dof: usize,
    /// State size: `2 dof + 2 ee_dim`.
    dx: usize,
    ee_dim: usize,
    max_steps: usize,
    stop: AtomicBool,
    /// Scheduled periods (advances over overruns too, so deadlines in ticks are deadlines in
    /// time).
    tick: AtomicU64,
    /// Periods actually run (what "within one period" of a reaction counts).
    executed: AtomicU64,
    mode: AtomicU8,
    // Requests from clients, each published by bumping its sequence number (Release) after the
    // payload is written; the loop reads the payload after seeing the number (Acquire).
    request_seq: AtomicU64,
    request_mode: AtomicU8,
    request_condition: AtomicU64,
    estop_request: AtomicBool,
    estop_latched: AtomicBool,
    estop_request_tick: AtomicU64,
    estop_seen_tick: AtomicU64,
    rearm_request: AtomicBool,
    cancel_trial: AtomicBool,
    // Per-step command: seqlock (odd while being written).
    command_seq: AtomicU64,
    command: Box<[AtomicU64]>,
    command_tick: AtomicU64,
    watchdog_fired_tick: AtomicU64,
    // Trial controller and record.
    trial_steps: AtomicU64,
    trial_seed: AtomicU64,
    gain: Box<[AtomicU64]>,
    bias: Box<[AtomicU64]>,
    chol: Box<[AtomicU64]>,
    states: Box<[AtomicU64]>,
    actions: Box<[AtomicU64]>,
    trial_done_seq: AtomicU64,
    trial_end: AtomicU8,
    trial_steps_run: AtomicU64,
    reset_done: AtomicBool,
    // The latest state and applied torque (heartbeat): seqlock.
    state_seq: AtomicU64,
    q: Box<[AtomicU64]>,
    qd: Box<[AtomicU64]>,
    torque: Box<[AtomicU64]>,
    /// The state in the trial's layout.
    x: Box<[AtomicU64]>,
    // Counters and timing.
    events: [AtomicU64; 8],
    jitter: Box<[AtomicU64]>,
    jitter_max_ns: AtomicU64,
    overruns: AtomicU64,
}

impl Shared {
    fn new(dof: usize, ee_dim: usize, max_steps: usize) -> Shared {
        let (dx, du) = (2 * dof + 2 * ee_dim, dof);
        Shared {
            dof,
            dx,
            ee_dim,
            max_steps,
            stop: AtomicBool::new(false),
            tick: AtomicU64::new(0),
            executed: AtomicU64::new(0),
            mode: AtomicU8::new(Mode::Safe.code()),
            request_seq: AtomicU64::new(0),
            request_mode: AtomicU8::new(Mode::Safe.code()),
            request_condition: AtomicU64::new(0),
            estop_request: AtomicBool::new(false),
            estop_latched: AtomicBool::new(false),
            estop_request_tick: AtomicU64::new(0),
            estop_seen_tick: AtomicU64::new(0),
            rearm_request: AtomicBool::new(false),
            cancel_trial: AtomicBool::new(false),
            command_seq: AtomicU64::new(0),
            command: f64_atomics(dof),
            command_tick: AtomicU64::new(0),
            watchdog_fired_tick: AtomicU64::new(0),
            trial_steps: AtomicU64::new(0),
            trial_seed: AtomicU64::new(0),
            gain: f64_atomics(max_steps * du * dx),
            bias: f64_atomics(max_steps * du),
            chol: f64_atomics(max_steps * du * du),
            states: f64_atomics((max_steps + 1) * dx),
            actions: f64_atomics(max_steps * du),
            trial_done_seq: AtomicU64::new(0),
            trial_end: AtomicU8::new(0),
            trial_steps_run: AtomicU64::new(0),
            reset_done: AtomicBool::new(false),
            state_seq: AtomicU64::new(0),
            q: f64_atomics(dof),
            qd: f64_atomics(dof),
            torque: f64_atomics(dof),
            x: f64_atomics(dx),
            events: std::array::from_fn(|_| AtomicU64::new(0)),
            jitter: (0..JITTER_BUCKETS).map(|_| AtomicU64::new(0)).collect(),
            jitter_max_ns: AtomicU64::new(0),
            overruns: AtomicU64::new(0),
        }
    }
}

// Indices into `Shared::events`.
const EV_WATCHDOG: usize = 0;
const EV_ESTOP: usize = 1;
const EV_ABORTED: usize = 2;
const EV_DRIVER: usize = 3;
const EV_REFUSED: usize = 4;
const EV_POSITION: usize = 5;
const EV_VELOCITY: usize = 6;
const EV_CLAMPED: usize = 7;

/// One period's work; owns the driver and the safety layer.
pub struct LoopCore {
    driver: Box<dyn Driver>,
    safety: SafetyLayer,
    config: RobotConfig,
    shared: Arc<Shared>,
    mode: Mode,
    state: JointState,
    out: [f64; MAX_DOF],
    seen_request: u64,
    // Trial progress.
    step: usize,
    steps: usize,
    hold_left: u32,
    held: [f64; MAX_DOF],
    rng: ChaCha8Rng,
    // Reset progress.
    target: [f64; MAX_DOF],
    /// The end-effector target of the condition last reset to.
    ee_target: [f64; MAX_DOF],
    settled_for: u32,
    dt: f64,
}

impl LoopCore {
    /// A loop for `driver` under `config` (validated against the driver's DOF), and the handle
    /// its clients use.
    pub fn new(driver: Box<dyn Driver>, config: RobotConfig) -> Result<(LoopCore, RobotHandle)> {
        let (dof, ee_dim) = (driver.dof(), driver.ee_dim());
        config.validate(dof)?;
        if ee_dim > MAX_DOF {
            return Err(Error::Config(format!(
                "the driver's end-effector has {ee_dim} coordinates; at most {MAX_DOF}"
            )));
        }
        if ee_dim > 0
            && let Some(k) = (0..config.conditions.len()).find(|&k| config.target_of(k).len() != ee_dim)
        {
            return Err(Error::Config(format!(
                "condition {:?} has a target of {} coordinates; this driver's end-effector has {ee_dim}",
                config.conditions[k].name,
                config.target_of(k).len()
            )));
        }
        let safety = SafetyLayer::new(config.limits.clone(), dof)?;
        let shared = Arc::new(Shared::new(dof, ee_dim, config.max_trial_steps));
        let handle = RobotHandle { shared: shared.clone(), config: config.clone(), thread: None };
        let dt = 1.0 / config.loop_rate_hz;
        Ok((
            LoopCore {
                driver,
                safety,
                config,
                shared,
                mode: Mode::Safe,
                state: JointState::default(),
                out: [0.0; MAX_DOF],
                seen_request: 0,
                step: 0,
                steps: 0,
                hold_left: 0,
                held: [0.0; MAX_DOF],
                rng: ChaCha8Rng::seed_from_u64(0),
                target: [0.0; MAX_DOF],
                ee_target: [0.0; MAX_DOF],
                settled_for: 0,
                dt,
            },
            handle,
        ))
    }

    /// The driver (e.g. the simulated arm, for inspection in tests).
    pub fn driver(&self) -> &dyn Driver {
        self.driver.as_ref()
    }

    /// One control period: read, decide, filter, write, publish, advance simulated time.
    pub fn tick(&mut self) {
        let sh = self.shared.clone();
        let n = sh.dof;
        let tick = sh.tick.load(Ordering::Relaxed);
        if self.driver.read(&mut self.state).is_err() {
            sh.events[EV_DRIVER].fetch_add(1, Ordering::Relaxed);
            self.end_trial(TrialEnd::DriverFault);
            self.enter(Mode::Safe);
        }
        // E-stop first: nothing below may move the arm while it is latched.
        // Both sources are read every period, so that a request made while the hardware input
        // was pressed is consumed with it rather than latching again after a re-arm.
        let requested = sh.estop_request.swap(false, Ordering::AcqRel);
        let pressed = self.driver.estop_pressed();
        if (pressed || requested) && !sh.estop_latched.swap(true, Ordering::AcqRel) {
            sh.events[EV_ESTOP].fetch_add(1, Ordering::Relaxed);
            sh.estop_seen_tick.store(sh.executed.load(Ordering::Relaxed), Ordering::Release);
            self.end_trial(TrialEnd::EStop);
            self.enter(Mode::Safe);
        }
        if sh.rearm_request.swap(false, Ordering::AcqRel) && !self.driver.estop_pressed() {
            sh.estop_latched.store(false, Ordering::Release);
        }
        let latched = sh.estop_latched.load(Ordering::Acquire);
        let req = sh.request_seq.load(Ordering::Acquire);
        if req != self.seen_request {
            self.seen_request = req;
            if !latched {
                self.start(Mode::from_code(sh.request_mode.load(Ordering::Relaxed)), tick);
            }
        }
        let mut command = [0.0; MAX_DOF];
        let mode = self.mode;
        let use_filter = match mode {
            Mode::Safe => false,
            Mode::Reset => {
                let mut g = [0.0; MAX_DOF];
                self.driver.gravity(&self.state.q[..n], &mut g[..n]);
                let (r, s) = (&self.config.reset, &self.state);
                let mut settled = true;
                for i in 0..n {
                    let e = self.target[i] - s.q[i];
                    command[i] = g[i] + r.kp * e - r.kd * s.qd[i];
                    settled &= e.abs() < r.settle_angle && s.qd[i].abs() < r.settle_velocity;
                }
                self.settled_for = if settled { self.settled_for + 1 } else { 0 };
                if self.settled_for >= r.settle_periods {
                    sh.reset_done.store(true, Ordering::Release);
                }
                true
            }
            Mode::Trial => {
                if sh.cancel_trial.swap(false, Ordering::AcqRel) {
                    self.end_trial(TrialEnd::ClientGone);
                    self.enter(Mode::Safe);
                    false
                } else {
                    self.trial_command(&mut command)
                }
            }
            Mode::PerStep => {
                let deadline = sh.command_tick.load(Ordering::Acquire)
                    + (self.config.watchdog_ms * 1e-3 * self.config.loop_rate_hz).ceil() as u64;
                if tick > deadline {
                    sh.events[EV_WATCHDOG].fetch_add(1, Ordering::Relaxed);
                    sh.watchdog_fired_tick.store(tick, Ordering::Release);
                    self.enter(Mode::Safe);
                    false
                } else {
                    self.read_command(&mut command);
                    true
                }
            }
        };
        if use_filter && matches!(mode, Mode::Trial | Mode::PerStep) && self.mode == mode {
            let mut g = [0.0; MAX_DOF];
            self.driver.gravity(&self.state.q[..n], &mut g[..n]);
            for i in 0..n {
                command[i] += g[i];
            }
        }
        if use_filter && self.mode != Mode::Safe {
            let before = self.safety.counters;
            if self.safety.filter(&command[..n], &self.state, &mut self.out).is_err() {
                self.end_trial(TrialEnd::Refused);
                self.enter(Mode::Safe);
            } else if self.mode == Mode::Trial
                && self.config.limits.at_position_limit == AtPositionLimit::EndTrial
                && self.safety.counters.position_limit > before.position_limit
            {
                // The step still applies the layer's push-back; the trial ends here.
                self.end_trial(TrialEnd::LimitHit);
                self.enter(Mode::Safe);
            }
        }
        if self.mode == Mode::Safe {
            match self.config.safe_mode {
                SafeMode::Hold => {
                    let mut g = [0.0; MAX_DOF];
                    self.driver.gravity(&self.state.q[..n], &mut g[..n]);
                    self.safety.hold(&self.state, self.config.hold_damping, &g, &mut self.out);
                }
                SafeMode::ZeroTorque => self.out = [0.0; MAX_DOF],
            }
        }
        if self.driver.write(&self.out[..n]).is_err() {
            sh.events[EV_DRIVER].fetch_add(1, Ordering::Relaxed);
            self.end_trial(TrialEnd::DriverFault);
            self.enter(Mode::Safe);
        }
        self.publish();
        self.driver.tick(self.dt);
        sh.tick.store(tick + 1, Ordering::Release);
        sh.executed.fetch_add(1, Ordering::Release);
    }

    fn enter(&mut self, mode: Mode) {
        self.mode = mode;
        self.shared.mode.store(mode.code(), Ordering::Release);
    }

    /// Starts a requested mode (the payload is in `shared`).
    fn start(&mut self, mode: Mode, tick: u64) {
        let sh = self.shared.clone();
        if self.mode == Mode::Trial {
            self.end_trial(TrialEnd::ClientGone);
        }
        match mode {
            Mode::Reset => {
                let k = sh.request_condition.load(Ordering::Relaxed) as usize;
                let Some(c) = self.config.conditions.get(k) else { return self.enter(Mode::Safe) };
                self.target = [0.0; MAX_DOF];
                self.target[..c.q.len()].copy_from_slice(&c.q);
                self.ee_target = [0.0; MAX_DOF];
                let t = self.config.target_of(k);
                let e = self.shared.ee_dim.min(t.len());
                self.ee_target[..e].copy_from_slice(&t[..e]);
                self.settled_for = 0;
                sh.reset_done.store(false, Ordering::Release);
            }
            Mode::Trial => {
                self.steps = sh.trial_steps.load(Ordering::Relaxed) as usize;
                self.step = 0;
                self.hold_left = 0;
                self.rng = ChaCha8Rng::seed_from_u64(sh.trial_seed.load(Ordering::Relaxed));
                sh.cancel_trial.store(false, Ordering::Release);
            }
            Mode::PerStep => sh.command_tick.store(tick, Ordering::Release),
            Mode::Safe => {}
        }
        self.enter(mode);
    }

    /// The trial's command this period: a new controller step every `hold_periods`, held in
    /// between; records the step's state and action.
    fn trial_command(&mut self, command: &mut [f64; MAX_DOF]) -> bool {
        let sh = self.shared.clone();
        let (n, dx) = (sh.dof, sh.dx);
        if self.hold_left == 0 {
            if self.step == self.steps {
                self.record_state(self.step);
                self.end_trial(TrialEnd::Completed);
                self.enter(Mode::Safe);
                return false;
            }
            let t = self.step;
            self.record_state(t);
            let mut x = [0.0; 4 * MAX_DOF];
            self.observe(&mut x[..dx]);
            let mut eps = [0.0; MAX_DOF];
            for e in eps.iter_mut().take(n) {
                *e = StandardNormal.sample(&mut self.rng);
            }
            for i in 0..n {
                let mut u = load(&sh.bias[t * n + i]);
                for j in 0..dx {
                    u += load(&sh.gain[(t * n + i) * dx + j]) * x[j];
                }
                for j in 0..=i {
                    u += load(&sh.chol[(t * n + i) * n + j]) * eps[j];
                }
                self.held[i] = u;
                store(&sh.actions[t * n + i], u);
            }
            self.step += 1;
            self.hold_left = self.config.hold_periods();
        }
        self.hold_left -= 1;
        command[..n].copy_from_slice(&self.held[..n]);
        true
    }

    /// The state in the trial's layout `[q, q̇, p − p*, ṗ]`.
    fn observe(&self, x: &mut [f64]) {
        let (n, e) = (self.shared.dof, self.shared.ee_dim);
        x[..n].copy_from_slice(&self.state.q[..n]);
        x[n..2 * n].copy_from_slice(&self.state.qd[..n]);
        if e > 0 {
            let (pos, vel) = x[2 * n..].split_at_mut(e);
            self.driver.end_effector(&self.state.q[..n], &self.state.qd[..n], pos, &mut vel[..e]);
            for (p, t) in pos.iter_mut().zip(&self.ee_target) {
                *p -= t;
            }
        }
    }

    fn record_state(&self, t: usize) {
        let sh = &self.shared;
        let mut x = [0.0; 4 * MAX_DOF];
        self.observe(&mut x[..sh.dx]);
        for (a, &v) in sh.states[t * sh.dx..(t + 1) * sh.dx].iter().zip(&x) {
            store(a, v);
        }
    }

    fn end_trial(&mut self, end: TrialEnd) {
        if self.mode != Mode::Trial {
            return;
        }
        let sh = &self.shared;
        if end != TrialEnd::Completed {
            // The state at the end, after the steps that ran.
            self.record_state(self.step);
            sh.events[EV_ABORTED].fetch_add(1, Ordering::Relaxed);
        }
        sh.trial_steps_run.store(self.step as u64, Ordering::Relaxed);
        sh.trial_end.store(end.code(), Ordering::Relaxed);
        sh.trial_done_seq.fetch_add(1, Ordering::Release);
    }

    fn read_command(&self, out: &mut [f64; MAX_DOF]) {
        let sh = &self.shared;
        seq_read(&sh.command_seq, || {
            for i in 0..sh.dof {
                out[i] = load(&sh.command[i]);
            }
        });
    }

    fn publish(&self) {
        let sh = &self.shared;
        let mut x = [0.0; 4 * MAX_DOF];
        self.observe(&mut x[..sh.dx]);
        let s = sh.state_seq.fetch_add(1, Ordering::AcqRel);
        debug_assert!(s.is_multiple_of(2));
        for i in 0..sh.dof {
            store(&sh.q[i], self.state.q[i]);
            store(&sh.qd[i], self.state.qd[i]);
            store(&sh.torque[i], self.out[i]);
        }
        for (a, &v) in sh.x.iter().zip(&x) {
            store(a, v);
        }
        sh.state_seq.fetch_add(1, Ordering::Release);
        let c = self.safety.counters;
        for (k, v) in [
            (EV_REFUSED, c.refused),
            (EV_POSITION, c.position_limit),
            (EV_VELOCITY, c.velocity_limit),
            (EV_CLAMPED, c.torque_clamped),
        ] {
            sh.events[k].store(v, Ordering::Relaxed);
        }
    }
}

/// Runs a [`LoopCore`] on its own thread at the config's rate.
pub struct ControlLoop;

impl ControlLoop {
    /// Starts the loop thread; the handle stops it (in safe mode) when dropped.
    pub fn spawn(driver: Box<dyn Driver>, config: RobotConfig) -> Result<RobotHandle> {
        let period = Duration::from_secs_f64(1.0 / config.loop_rate_hz);
        let (mut core, mut handle) = LoopCore::new(driver, config)?;
        let shared = handle.shared.clone();
        let thread = std::thread::Builder::new()
            .name("gymwire-robot-loop".into())
            .spawn(move || {
                let start = Instant::now();
                let mut deadline = start;
                while !shared.stop.load(Ordering::Acquire) {
                    let now = Instant::now();
                    if now < deadline {
                        // Sleep to just before the deadline, then spin: sleep alone wakes up
                        // tens of µs late.
                        let left = deadline - now;
                        if left > Duration::from_micros(200) {
                            std::thread::sleep(left - Duration::from_micros(150));
                        }
                        while Instant::now() < deadline {
                            std::hint::spin_loop();
                        }
                    }
                    let late = Instant::now().saturating_duration_since(deadline).as_nanos() as u64;
                    let bucket = ((late as f64 / 1e3 / JITTER_BUCKET_US) as usize).min(JITTER_BUCKETS - 1);
                    shared.jitter[bucket].fetch_add(1, Ordering::Relaxed);
                    shared.jitter_max_ns.fetch_max(late, Ordering::Relaxed);
                    core.tick();
                    deadline += period;
                    let after = Instant::now();
                    if after > deadline {
                        // Overrun: skip the periods already missed instead of bursting to
                        // catch up.
                        shared.overruns.fetch_add(1, Ordering::Relaxed);
                        let missed = (after - deadline).as_nanos() / period.as_nanos().max(1) + 1;
                        deadline += period * missed as u32;
                        // The tick counter keeps counting scheduled periods, so that deadlines
                        // kept in ticks (the watchdog's) stay deadlines in time.
                        shared.tick.fetch_add(missed as u64, Ordering::AcqRel);
                    }
                }
                // Leave the arm in the safe mode's torque: a request still pending is dropped
                // and a running trial ends as if its client had gone.
                core.seen_request = core.shared.request_seq.load(Ordering::Acquire);
                core.end_trial(TrialEnd::ClientGone);
                core.enter(Mode::Safe);
                core.tick();
            })
            .map_err(|e| Error::Driver(format!("cannot start the control thread: {e}")))?;
        handle.thread = Some(thread);
        Ok(handle)
    }
}

impl ControlLoop {
    /// The simulated arm of `config` (`[sim]`, `[faults]`), at rest at its first condition (or
    /// straight out when it has none), under its own loop.
    pub fn spawn_sim(config: RobotConfig) -> Result<RobotHandle> {
        let q0 = config.conditions.first().map_or_else(|| vec![0.0; config.sim.dof()], |c| c.q.clone());
        let arm = crate::sim::SimArm::new(config.sim.clone(), config.faults.clone(), &q0)?;
        ControlLoop::spawn(Box::new(arm), config)
    }
}

/// A client's view of the loop: requests, commands, the heartbeat, statistics.
pub struct RobotHandle {
    shared: Arc<Shared>,
    config: RobotConfig,
    thread: Option<JoinHandle<()>>,
}

impl RobotHandle {
    /// The config the loop runs under.
    pub fn config(&self) -> &RobotConfig {
        &self.config
    }

    /// Joints (dU).
    pub fn dof(&self) -> usize {
        self.shared.dof
    }

    /// Size of the trial's state `[q, q̇, p − p*, ṗ]` (dX).
    pub fn dx(&self) -> usize {
        self.shared.dx
    }

    /// Coordinates of the driver's end-effector point (0: the driver has no kinematics).
    pub fn ee_dim(&self) -> usize {
        self.shared.ee_dim
    }

    /// Periods actually run so far (a request made now is taken within the next one).
    pub fn executed(&self) -> u64 {
        self.shared.executed.load(Ordering::Acquire)
    }

    /// Scheduled periods so far (advances over overruns too).
    pub fn tick(&self) -> u64 {
        self.shared.tick.load(Ordering::Acquire)
    }

    /// The current mode.
    pub fn mode(&self) -> Mode {
        Mode::from_code(self.shared.mode.load(Ordering::Acquire))
    }

    /// Whether the e-stop is latched.
    pub fn estop_latched(&self) -> bool {
        self.shared.estop_latched.load(Ordering::Acquire)
    }

    /// The latest joint state and the torque applied with it.
    pub fn heartbeat(&self) -> (JointState, [f64; MAX_DOF]) {
        let sh = &self.shared;
        seq_read(&sh.state_seq, || {
            let mut s = JointState::default();
            let mut tau = [0.0; MAX_DOF];
            for i in 0..sh.dof {
                s.q[i] = load(&sh.q[i]);
                s.qd[i] = load(&sh.qd[i]);
                tau[i] = load(&sh.torque[i]);
            }
            (s, tau)
        })
    }

    /// The latest state in the trial's layout `[q, q̇, p − p*, ṗ]` into `out[..dx]`.
    pub fn observe(&self, out: &mut [f64]) {
        let sh = &self.shared;
        seq_read(&sh.state_seq, || {
            for (o, a) in out.iter_mut().zip(sh.x.iter()) {
                *o = load(a);
            }
        });
    }

    fn refuse_if_latched(&self) -> Result<()> {
        if self.estop_latched() {
            return Err(Error::Refused("the e-stop is latched; re-arm it first".into()));
        }
        Ok(())
    }

    fn request(&self, mode: Mode) {
        self.shared.request_mode.store(mode.code(), Ordering::Relaxed);
        self.shared.request_seq.fetch_add(1, Ordering::Release);
    }

    /// Latches the e-stop (taken at the next period the loop runs); returns how many periods had
    /// run when it was requested.
    pub fn estop(&self) -> u64 {
        let t = self.shared.executed.load(Ordering::Acquire);
        self.shared.estop_request_tick.store(t, Ordering::Relaxed);
        self.shared.estop_request.store(true, Ordering::Release);
        t
    }

    /// How many periods had run when the loop latched the last e-stop (compare with
    /// [`Self::estop`]'s value: the loop reacts in the period after the request at the latest).
    pub fn estop_seen_tick(&self) -> u64 {
        self.shared.estop_seen_tick.load(Ordering::Acquire)
    }

    /// Asks to release the e-stop (refused by the loop while the hardware input is pressed).
    pub fn rearm(&self) {
        self.shared.rearm_request.store(true, Ordering::Release);
    }

    /// Drives to condition `index` (see [`Self::reset_done`]).
    pub fn reset(&self, index: usize) -> Result<()> {
        self.refuse_if_latched()?;
        if index >= self.config.conditions.len() {
            return Err(Error::Refused(format!(
                "condition {index} does not exist; the robot has {} ({})",
                self.config.conditions.len(),
                self.config.conditions.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")
            )));
        }
        self.shared.request_condition.store(index as u64, Ordering::Relaxed);
        self.shared.reset_done.store(false, Ordering::Release);
        self.request(Mode::Reset);
        Ok(())
    }

    /// Whether the last reset has settled.
    pub fn reset_done(&self) -> bool {
        self.shared.reset_done.load(Ordering::Acquire)
    }

    /// Enters per-step mode; [`Self::command`] must then come within the watchdog's time.
    pub fn begin_per_step(&self) -> Result<()> {
        self.refuse_if_latched()?;
        self.request(Mode::PerStep);
        Ok(())
    }

    /// A per-step torque command; refused (and not applied) when wrong-sized or non-finite. The
    /// safety layer still filters it in the loop. One writer at a time: the server serializes
    /// its clients' commands.
    pub fn command(&self, torques: &[f64]) -> Result<()> {
        self.refuse_if_latched()?;
        let sh = &self.shared;
        if torques.len() != sh.dof || torques.iter().any(|v| !v.is_finite()) {
            return Err(Error::Refused(format!("a command needs {} finite torques, got {torques:?}", sh.dof)));
        }
        sh.command_seq.fetch_add(1, Ordering::AcqRel);
        for (a, &v) in sh.command.iter().zip(torques) {
            store(a, v);
        }
        sh.command_seq.fetch_add(1, Ordering::Release);
        sh.command_tick.store(self.tick(), Ordering::Release);
        Ok(())
    }

    /// The period in which the last per-step command arrived (or per-step mode began).
    pub fn last_command_tick(&self) -> u64 {
        self.shared.command_tick.load(Ordering::Acquire)
    }

    /// The tick at which the watchdog last fired.
    pub fn watchdog_fired_tick(&self) -> u64 {
        self.shared.watchdog_fired_tick.load(Ordering::Acquire)
    }

    /// Ships a controller and starts the trial; refused while a trial runs, when the e-stop is
    /// latched, or when the controller does not fit (steps, sizes, non-finite entries).
    pub fn start_trial(&self, spec: &TrialSpec) -> Result<()> {
        self.refuse_if_latched()?;
        let sh = &self.shared;
        if self.mode() == Mode::Trial {
            return Err(Error::Refused("a trial is running".into()));
        }
        let (n, dx, t) = (sh.dof, sh.dx, spec.steps);
        if t == 0 || t > sh.max_steps {
            return Err(Error::Refused(format!("a trial needs 1..={} steps, got {t}", sh.max_steps)));
        }
        for (name, v, want) in
            [("gain", &spec.gain, t * n * dx), ("bias", &spec.bias, t * n), ("chol", &spec.chol, t * n * n)]
        {
            if v.len() != want {
                return Err(Error::Refused(format!(
                    "{name} has {} entries; T = {t}, dU = {n}, dX = {dx} needs {want}",
                    v.len()
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::Refused(format!("{name}[{i}] is {}", v[i])));
            }
        }
        for (dst, src) in [(&sh.gain, &spec.gain), (&sh.bias, &spec.bias), (&sh.chol, &spec.chol)] {
            for (a, &v) in dst.iter().zip(src.iter()) {
                store(a, v);
            }
        }
        sh.trial_steps.store(t as u64, Ordering::Relaxed);
        sh.trial_seed.store(spec.noise_seed, Ordering::Relaxed);
        self.request(Mode::Trial);
        Ok(())
    }

    /// Puts the arm in safe mode (a running trial ends as [`TrialEnd::ClientGone`]): what the
    /// server does when a session that drove the arm ends.
    pub fn safe(&self) {
        self.request(Mode::Safe);
    }

    /// Ends the running trial as [`TrialEnd::ClientGone`] (what the server does when its client
    /// disconnects).
    pub fn cancel_trial(&self) {
        self.shared.cancel_trial.store(true, Ordering::Release);
    }

    /// Trials ended so far (a counter to wait on).
    pub fn trials_done(&self) -> u64 {
        self.shared.trial_done_seq.load(Ordering::Acquire)
    }

    /// The record of the last trial that ended.
    pub fn last_trial(&self) -> Option<TrialResult> {
        let sh = &self.shared;
        if self.trials_done() == 0 {
            return None;
        }
        let (n, dx) = (sh.dof, sh.dx);
        let run = sh.trial_steps_run.load(Ordering::Relaxed) as usize;
        Some(TrialResult {
            end: TrialEnd::from_code(sh.trial_end.load(Ordering::Relaxed))?,
            steps_run: run,
            states: sh.states[..(run + 1) * dx].iter().map(load).collect(),
            actions: sh.actions[..run * n].iter().map(load).collect(),
        })
    }

    /// Waits (polling every ms) until `trials_done` exceeds `before`, for at most `timeout`.
    pub fn wait_trial(&self, before: u64, timeout: Duration) -> Result<TrialResult> {
        let until = Instant::now() + timeout;
        while self.trials_done() <= before {
            if Instant::now() > until {
                return Err(Error::Driver(format!("the trial did not end within {timeout:?}")));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.last_trial().ok_or_else(|| Error::Driver("a trial ended without a record".into()))
    }

    /// Counted events.
    pub fn events(&self) -> Events {
        let e = |k: usize| self.shared.events[k].load(Ordering::Relaxed);
        Events {
            watchdog: e(EV_WATCHDOG),
            estops: e(EV_ESTOP),
            aborted_trials: e(EV_ABORTED),
            driver_faults: e(EV_DRIVER),
            safety: SafetyCounters {
                refused: e(EV_REFUSED),
                position_limit: e(EV_POSITION),
                velocity_limit: e(EV_VELOCITY),
                torque_clamped: e(EV_CLAMPED),
            },
        }
    }

    /// The loop's timing so far (threaded loops only).
    pub fn timing(&self) -> Timing {
        let sh = &self.shared;
        let counts: Vec<u64> = sh.jitter.iter().map(|a| a.load(Ordering::Relaxed)).collect();
        let total: u64 = counts.iter().sum();
        let quantile = |p: f64| {
            let want = (p * total as f64).ceil() as u64;
            let mut acc = 0;
            for (i, c) in counts.iter().enumerate() {
                acc += c;
                if acc >= want.max(1) {
                    return (i as f64 + 1.0) * JITTER_BUCKET_US;
                }
            }
            f64::NAN
        };
        Timing {
            ticks: total,
            overruns: sh.overruns.load(Ordering::Relaxed),
            jitter_p50_us: quantile(0.5),
            jitter_p99_us: quantile(0.99),
            jitter_max_us: sh.jitter_max_ns.load(Ordering::Relaxed) as f64 / 1e3,
        }
    }

    /// Stops the loop thread (the arm left in the safe mode's torque).
    pub fn shutdown(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for RobotHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::AtomicBool;

    use rand::Rng;

    use super::*;
    use crate::sim::{ArmModel, Faults, SimArm};

    /// The simulated 3-link arm's state: angles, velocities, fingertip offset and velocity.
    const DX: usize = 10;

    fn config() -> RobotConfig {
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
    struct Wired {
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

    fn arm() -> (Box<dyn Driver>, Arc<AtomicBool>) {
        let estop = Arc::new(AtomicBool::new(false));
        let arm = SimArm::new(ArmModel::default(), Faults::default(), &[-1.2, 1.5, 0.8]).unwrap();
        (Box::new(Wired { arm, estop: estop.clone() }), estop)
    }

    /// A trial whose controller is a PD about the start pose: the arm stays well inside its
    /// limits however long a loaded machine makes the test wait.
    fn holding_trial(steps: usize) -> TrialSpec {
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

    /// The applied torque less the gravity compensation the loop adds to it.
    fn commanded(core: &LoopCore, h: &RobotHandle) -> [f64; MAX_DOF] {
        let (s, mut tau) = h.heartbeat();
        let mut g = [0.0; MAX_DOF];
        core.driver().gravity(&s.q[..3], &mut g[..3]);
        for i in 0..3 {
            tau[i] -= g[i];
        }
        tau
    }

    fn constant_trial(steps: usize, torque: f64) -> TrialSpec {
        TrialSpec {
            steps,
            gain: vec![0.0; steps * 3 * DX],
            bias: vec![torque; steps * 3],
            chol: vec![0.0; steps * 9],
            noise_seed: 1,
        }
    }

    #[test]
    fn a_trial_runs_every_step_with_zero_order_hold_and_records_it() {
        let (driver, _) = arm();
        let (mut core, h) = LoopCore::new(driver, config()).unwrap();
        let mut spec = constant_trial(4, 0.0);
        for t in 0..4 {
            spec.bias[t * 3] = 0.5 * t as f64;
        }
        h.start_trial(&spec).unwrap();
        for k in 0..100 {
            core.tick();
            assert_eq!(h.mode(), Mode::Trial, "tick {k}");
            // 25 periods per controller step at 500 Hz / 20 Hz: the step's torque is held (on
            // top of gravity compensation).
            assert!((commanded(&core, &h)[0] - 0.5 * (k / 25) as f64).abs() < 1e-9, "tick {k}");
        }
        core.tick();
        let r = h.last_trial().unwrap();
        assert_eq!((r.end, r.steps_run, r.states.len(), r.actions.len()), (TrialEnd::Completed, 4, 5 * DX, 4 * 3));
        assert_eq!(h.mode(), Mode::Safe);
        assert!((r.states[0] + 1.2).abs() < 1e-12 && (r.actions[9] - 1.5).abs() < 1e-12);
    }

    #[test]
    fn bad_trials_and_commands_are_refused_before_they_reach_the_loop() {
        let (driver, _) = arm();
        let (_core, h) = LoopCore::new(driver, config()).unwrap();
        let e = |r: Result<()>| r.unwrap_err().to_string();
        assert!(e(h.start_trial(&constant_trial(201, 0.0))).contains("1..=200 steps"));
        let mut s = constant_trial(3, 0.0);
        s.gain.pop();
        assert!(e(h.start_trial(&s)).contains("gain has 89 entries"));
        let mut s = constant_trial(3, 0.0);
        s.chol[4] = f64::NAN;
        assert!(e(h.start_trial(&s)).contains("chol[4] is NaN"));
        assert!(e(h.command(&[0.0, 1.0])).contains("3 finite torques"));
        assert!(e(h.command(&[0.0, f64::INFINITY, 0.0])).contains("3 finite torques"));
        assert!(e(h.reset(4)).contains("condition 4 does not exist"));
    }

    #[test]
    fn reset_drives_to_the_condition_and_reports_it_settled() {
        let (driver, _) = arm();
        let (mut core, h) = LoopCore::new(driver, config()).unwrap();
        // Let the arm fall for a second first.
        for _ in 0..500 {
            core.tick();
        }
        h.reset(0).unwrap();
        let mut ticks = 0;
        while !h.reset_done() {
            core.tick();
            ticks += 1;
            assert!(ticks < 10_000, "no settle in 20 s");
        }
        let s = h.heartbeat().0;
        for (i, want) in [-1.2, 1.5, 0.8].iter().enumerate() {
            assert!((s.q[i] - want).abs() < 0.011, "joint {i}: {}", s.q[i]);
        }
    }

    #[test]
    fn random_controllers_and_commands_never_exceed_a_torque_limit() {
        // Property test over thousands of cases: trials of random (large, noisy) controllers
        // and random per-step commands, ticked synchronously; every applied torque stays
        // within its limit and is finite.
        let (driver, _) = arm();
        let (mut core, h) = LoopCore::new(driver, config()).unwrap();
        let limit = [30.0, 20.0, 8.0];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let check = |h: &RobotHandle, case: usize| {
            let tau = h.heartbeat().1;
            for i in 0..3 {
                assert!(tau[i].is_finite() && tau[i].abs() <= limit[i], "case {case}: {tau:?}");
            }
        };
        for case in 0..3000 {
            if case % 2 == 0 {
                let steps = rng.random_range(1..4);
                let scale = 10f64.powi(rng.random_range(-1..5));
                let mut r = |n: usize| (0..n).map(|_| rng.random_range(-1.0..1.0) * scale).collect::<Vec<f64>>();
                let spec = TrialSpec {
                    steps,
                    gain: r(steps * 3 * DX),
                    bias: r(steps * 3),
                    chol: r(steps * 9),
                    noise_seed: case as u64,
                };
                if h.mode() != Mode::Trial {
                    h.start_trial(&spec).unwrap();
                }
                for _ in 0..30 {
                    core.tick();
                    check(&h, case);
                }
            } else {
                h.begin_per_step().unwrap();
                core.tick();
                for _ in 0..10 {
                    let scale = 10f64.powi(rng.random_range(-1..6));
                    let cmd: Vec<f64> = (0..3).map(|_| rng.random_range(-1.0..1.0) * scale).collect();
                    h.command(&cmd).unwrap();
                    core.tick();
                    check(&h, case);
                }
            }
        }
        let ev = h.events();
        assert!(ev.safety.torque_clamped > 1000, "{ev:?}");
    }

    #[test]
    fn the_watchdog_fires_on_the_first_period_past_its_deadline() {
        let (driver, _) = arm();
        let (mut core, h) = LoopCore::new(driver, config()).unwrap();
        h.begin_per_step().unwrap();
        core.tick();
        for _ in 0..30 {
            h.command(&[0.0, 0.5, 0.0]).unwrap();
            core.tick();
            assert_eq!(h.mode(), Mode::PerStep);
        }
        let last = h.last_command_tick();
        // 20 ms at 500 Hz is 10 periods: still alive at the deadline, safe one period later.
        while h.tick() <= last + 10 {
            core.tick();
            assert_eq!(h.mode(), Mode::PerStep, "tick {}", h.tick());
        }
        core.tick();
        assert_eq!(h.mode(), Mode::Safe);
        assert_eq!((h.watchdog_fired_tick(), h.events().watchdog), (last + 11, 1));
        // Commands after it are not applied: the client must begin per-step mode again.
        h.command(&[0.0, 5.0, 0.0]).unwrap();
        core.tick();
        assert_eq!(h.mode(), Mode::Safe);
    }

    #[test]
    fn the_threaded_watchdog_fires_within_two_periods_of_its_deadline() {
        let (driver, _) = arm();
        let mut h = ControlLoop::spawn(driver, config()).unwrap();
        // A loaded machine can stall this thread past the deadline while it still commands;
        // retry until the last command lands in per-step mode, then measure in loop periods.
        for attempt in 0.. {
            assert!(attempt < 20, "never kept per-step mode alive");
            h.begin_per_step().unwrap();
            let wait = Instant::now() + Duration::from_secs(2);
            while h.mode() != Mode::PerStep && Instant::now() < wait {
                std::thread::sleep(Duration::from_millis(1));
            }
            for _ in 0..20 {
                h.command(&[0.0, 0.5, 0.0]).unwrap();
                std::thread::sleep(Duration::from_millis(1));
            }
            let fired_before = h.events().watchdog;
            let overruns_before = h.timing().overruns;
            let last = h.last_command_tick();
            let wait = Instant::now() + Duration::from_secs(5);
            while h.mode() != Mode::Safe {
                assert!(Instant::now() < wait, "the watchdog never fired");
                std::thread::sleep(Duration::from_millis(1));
            }
            let fired = h.watchdog_fired_tick();
            // A starved loop thread skips periods (counted as overruns); the deadline then
            // passes while it sleeps, which says nothing about the watchdog: measure again.
            if fired > last && h.events().watchdog == fired_before + 1 && h.timing().overruns == overruns_before {
                assert!(fired <= last + 10 + 2, "last command at tick {last}, fired at {fired}");
                break;
            }
        }
        h.shutdown();
    }

    #[test]
    fn an_estop_stops_a_trial_within_one_period_and_motion_stays_refused_until_rearmed() {
        let (driver, hardware) = arm();
        let mut h = ControlLoop::spawn(driver, config()).unwrap();
        let before = h.trials_done();
        // 200 steps at 20 Hz: 10 s, far longer than the wait below even on a loaded machine.
        h.start_trial(&holding_trial(200)).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(h.mode(), Mode::Trial);
        let asked = h.estop();
        let r = h.wait_trial(before, Duration::from_secs(5)).unwrap();
        assert_eq!(r.end, TrialEnd::EStop);
        assert!(r.steps_run > 0 && r.steps_run < 200, "{}", r.steps_run);
        assert!(h.estop_seen_tick() <= asked + 1, "asked at {asked}, latched at {}", h.estop_seen_tick());
        assert!(h.start_trial(&constant_trial(5, 0.0)).unwrap_err().to_string().contains("e-stop is latched"));
        assert!(h.command(&[0.0; 3]).is_err() && h.reset(0).is_err() && h.begin_per_step().is_err());
        // The hardware input held down keeps it latched through a re-arm.
        hardware.store(true, Ordering::Relaxed);
        h.rearm();
        std::thread::sleep(Duration::from_millis(20));
        assert!(h.estop_latched());
        hardware.store(false, Ordering::Relaxed);
        h.rearm();
        std::thread::sleep(Duration::from_millis(20));
        assert!(!h.estop_latched());
        h.start_trial(&constant_trial(2, 0.0)).unwrap();
        h.shutdown();
    }

    #[test]
    fn a_soft_position_limit_ends_a_trial_or_pushes_back_as_configured() {
        for (at, want) in
            [(AtPositionLimit::EndTrial, TrialEnd::LimitHit), (AtPositionLimit::PushBack, TrialEnd::Completed)]
        {
            let (driver, _) = arm();
            let mut c = config();
            c.limits.at_position_limit = at;
            let (mut core, h) = LoopCore::new(driver, c).unwrap();
            // The last joint driven outwards at its full torque: it reaches +2.6 rad in well
            // under the trial's 2 s.
            let mut spec = constant_trial(40, 0.0);
            for t in 0..40 {
                spec.bias[t * 3 + 2] = 8.0;
            }
            h.start_trial(&spec).unwrap();
            for _ in 0..(40 * 25 + 2) {
                core.tick();
                assert!(h.heartbeat().1[2].abs() <= 8.0 + 1e-12);
            }
            let r = h.last_trial().unwrap();
            assert_eq!(r.end, want, "{at:?}");
            assert!(h.events().safety.position_limit > 0, "{at:?}: the limit was never reached");
            if want == TrialEnd::Completed {
                assert_eq!(r.steps_run, 40);
                // Pushed back: the joint went only a little past the limit.
                let (s, _) = h.heartbeat();
                assert!(s.q[2] < 2.6 + 0.5, "{at:?}: q = {}", s.q[2]);
            }
        }
    }

    #[test]
    fn a_client_gone_mid_trial_ends_in_the_safe_mode_not_a_held_torque() {
        let (driver, _) = arm();
        let (mut core, h) = LoopCore::new(driver, config()).unwrap();
        h.start_trial(&constant_trial(50, 3.0)).unwrap();
        for _ in 0..60 {
            core.tick();
        }
        assert!((commanded(&core, &h)[0] - 3.0).abs() < 1e-9, "the held torque while the trial runs");
        h.cancel_trial();
        core.tick();
        let r = h.last_trial().unwrap();
        assert_eq!((r.end, r.steps_run), (TrialEnd::ClientGone, 3));
        assert_eq!(h.mode(), Mode::Safe);
        // The hold torque: gravity compensation plus damping, clamped; not the trial's 3 N·m.
        let (s, tau) = h.heartbeat();
        let mut g = [0.0; MAX_DOF];
        core.driver().gravity(&s.q[..3], &mut g[..3]);
        for (i, lim) in [30.0, 20.0, 8.0].into_iter().enumerate() {
            let want = (g[i] - 3.0 * s.qd[i]).clamp(-lim, lim);
            assert!((tau[i] - want).abs() < 1e-9, "joint {i}: hold {want}, got {tau:?}");
        }
    }

    #[test]
    fn the_threaded_loop_keeps_its_rate_and_measures_its_jitter() {
        let (driver, _) = arm();
        let mut h = ControlLoop::spawn(driver, config()).unwrap();
        std::thread::sleep(Duration::from_millis(400));
        h.shutdown();
        let t = h.timing();
        // 0.4 s at 500 Hz; a loaded machine may overrun some periods, never run extra ones.
        assert!(t.ticks >= 50 && t.ticks <= 205, "{t:?}");
        assert!(t.jitter_p50_us <= t.jitter_p99_us && t.jitter_p99_us.is_finite(), "{t:?}");
    }
}
