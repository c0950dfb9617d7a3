//! One control period: [`LoopCore::tick`], the stages it runs in order, and one method per mode.
//!
//! A period reads the joint state, takes the e-stop, then any request, lets the current mode
//! compute a command (gravity compensation included), passes it through the safety layer, writes
//! the torque and publishes the heartbeat. The safe mode has no command: its torque is what
//! the period writes whenever the loop is in safe mode by then, including when something stopped
//! the motion earlier in the same period. Whatever stops a motion is an [`Event`], reported in
//! one place ([`LoopCore::report`]) so that each one ends a running trial, enters safe mode and
//! leaves its trace for clients the same way.
//!
//! Nothing here allocates or locks: per-joint quantities live in `[f64; MAX_DOF]` arrays, and
//! everything clients see goes through [`Shared`]'s atomics.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::handle::RobotHandle;
use super::shared::{Counters, Shared, load, seq_read, seq_write, store};
use super::{Mode, TrialEnd};
use crate::MAX_DOF;
use crate::config::{RobotConfig, SafeMode};
use crate::driver::{Driver, JointState};
use crate::error::{Error, Result};
use crate::safety::{AtPositionLimit, SafetyLayer};

/// A state in the trial's layout `[q, q̇, p − p*, ṗ]`, in its first dX entries.
type StateBuf = [f64; 4 * MAX_DOF];

/// What a period reports when it stops the arm's motion: [`LoopCore::report`] counts or stamps
/// it where clients read it, ends a running trial with [`Event::trial_end`], and enters safe
/// mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Event {
    /// The driver's read or write failed; counted.
    DriverFault,
    /// The e-stop latched; counted, and the period stamped for
    /// [`RobotHandle::estop_seen_tick`].
    EStop,
    /// No per-step command within the watchdog's time; counted, and `tick` (the scheduled
    /// period it fired in) stamped for [`RobotHandle::watchdog_fired_tick`].
    Watchdog { tick: u64 },
    /// The client cancelled the trial, or the loop is stopping.
    ClientGone,
    /// The safety layer refused the command (a non-finite torque).
    Refused,
    /// A trial's joint went past a soft position limit, under `at_position_limit = "end_trial"`.
    LimitHit,
    /// The trial ran its last step.
    TrialCompleted,
}

impl Event {
    /// How a trial running when the event happens ends (`None`: the watchdog only fires in
    /// per-step mode).
    fn trial_end(self) -> Option<TrialEnd> {
        match self {
            Event::DriverFault => Some(TrialEnd::DriverFault),
            Event::EStop => Some(TrialEnd::EStop),
            Event::Watchdog { .. } => None,
            Event::ClientGone => Some(TrialEnd::ClientGone),
            Event::Refused => Some(TrialEnd::Refused),
            Event::LimitHit => Some(TrialEnd::LimitHit),
            Event::TrialCompleted => Some(TrialEnd::Completed),
        }
    }
}

/// A trial's progress through its controller.
struct TrialProgress {
    /// Controller steps taken so far.
    step: usize,
    /// The trial's T.
    steps: usize,
    /// Periods left to hold `held` before the next controller step.
    hold_left: u32,
    /// The current step's action (zero-order hold).
    held: [f64; MAX_DOF],
    /// The source of the controller's ε, seeded per trial.
    rng: ChaCha8Rng,
}

/// A reset's progress toward its condition.
struct ResetProgress {
    /// The condition's joint angles.
    target: [f64; MAX_DOF],
    /// Periods in a row the arm has been within the settle band.
    settled_for: u32,
}

/// One period's work; owns the driver and the safety layer.
pub struct LoopCore {
    driver: Box<dyn Driver>,
    safety: SafetyLayer,
    config: RobotConfig,
    shared: Arc<Shared>,
    mode: Mode,
    /// The joint state read this period.
    state: JointState,
    /// The torque written this period.
    out: [f64; MAX_DOF],
    /// The last `request_seq` taken.
    seen_request: u64,
    trial: TrialProgress,
    reset: ResetProgress,
    /// The end-effector target of the condition last reset to.
    ee_target: [f64; MAX_DOF],
    /// The period, s: what simulated time advances by each tick.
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
        let handle = RobotHandle::new(shared.clone(), config.clone());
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
                trial: TrialProgress {
                    step: 0,
                    steps: 0,
                    hold_left: 0,
                    held: [0.0; MAX_DOF],
                    rng: ChaCha8Rng::seed_from_u64(0),
                },
                reset: ResetProgress { target: [0.0; MAX_DOF], settled_for: 0 },
                ee_target: [0.0; MAX_DOF],
                dt,
            },
            handle,
        ))
    }

    /// The driver (e.g. the simulated arm, for inspection in tests).
    pub fn driver(&self) -> &dyn Driver {
        self.driver.as_ref()
    }

    /// One control period: read, take the e-stop and requests, run the mode, filter, write,
    /// publish, advance simulated time.
    pub fn tick(&mut self) {
        let tick = self.shared.tick.load(Ordering::Relaxed);
        self.read_state();
        self.take_estop();
        self.take_request(tick);
        let command = match self.mode {
            Mode::Safe => None,
            Mode::Reset => Some(self.reset()),
            Mode::Trial => self.trial(),
            Mode::PerStep => self.per_step(tick),
        };
        if let Some(command) = command {
            self.filter(&command);
        }
        if self.mode == Mode::Safe {
            self.safe();
        }
        self.write();
        self.publish();
        self.driver.tick(self.dt);
        self.shared.tick.store(tick + 1, Ordering::Release);
        self.shared.executed.fetch_add(1, Ordering::Release);
    }

    /// The loop's last period: a request still pending is dropped, a running trial ends as if
    /// its client had gone, and the arm is left in the safe mode's torque.
    pub(super) fn finish(&mut self) {
        self.seen_request = self.shared.request_seq.load(Ordering::Acquire);
        self.report(Event::ClientGone);
        self.tick();
    }

    // The stages of a period, in order.

    fn read_state(&mut self) {
        if self.driver.read(&mut self.state).is_err() {
            self.report(Event::DriverFault);
        }
    }

    /// The e-stop, before anything that could move the arm. Both sources are read every period,
    /// so that a request made while the hardware input was pressed is consumed with it rather
    /// than latching again after a re-arm.
    fn take_estop(&mut self) {
        let requested = self.shared.estop_request.swap(false, Ordering::AcqRel);
        let pressed = self.driver.estop_pressed();
        if (pressed || requested) && !self.shared.estop_latched.swap(true, Ordering::AcqRel) {
            self.report(Event::EStop);
        }
        if self.shared.rearm_request.swap(false, Ordering::AcqRel) && !self.driver.estop_pressed() {
            self.shared.estop_latched.store(false, Ordering::Release);
        }
    }

    /// Takes a new request, unless the e-stop is latched: then it is dropped, not deferred.
    fn take_request(&mut self, tick: u64) {
        let latched = self.shared.estop_latched.load(Ordering::Acquire);
        let req = self.shared.request_seq.load(Ordering::Acquire);
        if req != self.seen_request {
            self.seen_request = req;
            if !latched {
                self.start(Mode::from_code(self.shared.request_mode.load(Ordering::Relaxed)), tick);
            }
        }
    }

    /// Passes a driving mode's command through the safety layer into `out`. A refused command,
    /// or a trial's joint past a soft position limit under `end_trial`, stops the motion, so the
    /// safe mode's torque replaces `out` in this same period.
    fn filter(&mut self, command: &[f64; MAX_DOF]) {
        let before = self.safety.counters.position_limit;
        if self.safety.filter(&command[..self.shared.dof], &self.state, &mut self.out).is_err() {
            self.report(Event::Refused);
        } else if self.mode == Mode::Trial
            && self.config.limits.at_position_limit == AtPositionLimit::EndTrial
            && self.safety.counters.position_limit > before
        {
            self.report(Event::LimitHit);
        }
    }

    fn write(&mut self) {
        if self.driver.write(&self.out[..self.shared.dof]).is_err() {
            self.report(Event::DriverFault);
        }
    }

    /// The heartbeat: the state read this period, the torque written, the state in the trial's
    /// layout; and the safety layer's counters.
    fn publish(&self) {
        let sh = &*self.shared;
        let x = self.observe();
        seq_write(&sh.state_seq, || {
            for i in 0..sh.dof {
                store(&sh.q[i], self.state.q[i]);
                store(&sh.qd[i], self.state.qd[i]);
                store(&sh.torque[i], self.out[i]);
            }
            for (a, &v) in sh.x.iter().zip(&x) {
                store(a, v);
            }
        });
        sh.counters.mirror(&self.safety.counters);
    }

    // The modes: each driving mode returns its command, or `None` when it stopped this period.

    /// Safe: hold (gravity compensation plus damping, clamped) or zero torque, as configured.
    fn safe(&mut self) {
        match self.config.safe_mode {
            SafeMode::Hold => {
                let g = self.gravity();
                self.safety.hold(&self.state, self.config.hold_damping, &g, &mut self.out);
            }
            SafeMode::ZeroTorque => self.out = [0.0; MAX_DOF],
        }
    }

    /// Reset: PD toward the condition's angles on top of gravity compensation; the reset is done
    /// once every joint has stayed within the settle band for `settle_periods` periods in a row.
    fn reset(&mut self) -> [f64; MAX_DOF] {
        let g = self.gravity();
        let (r, s) = (&self.config.reset, &self.state);
        let mut command = [0.0; MAX_DOF];
        let mut settled = true;
        for i in 0..self.shared.dof {
            let e = self.reset.target[i] - s.q[i];
            command[i] = g[i] + r.kp * e - r.kd * s.qd[i];
            settled &= e.abs() < r.settle_angle && s.qd[i].abs() < r.settle_velocity;
        }
        self.reset.settled_for = if settled { self.reset.settled_for + 1 } else { 0 };
        if self.reset.settled_for >= r.settle_periods {
            self.shared.reset_done.store(true, Ordering::Release);
        }
        command
    }

    /// Trial: the current step's action, held for `hold_periods` periods, on top of gravity
    /// compensation. Ends when the client cancels it, or at the period after its last step's
    /// hold.
    fn trial(&mut self) -> Option<[f64; MAX_DOF]> {
        if self.shared.cancel_trial.swap(false, Ordering::AcqRel) {
            self.report(Event::ClientGone);
            return None;
        }
        if self.trial.hold_left == 0 {
            if self.trial.step == self.trial.steps {
                self.report(Event::TrialCompleted);
                return None;
            }
            self.controller_step();
        }
        self.trial.hold_left -= 1;
        Some(self.with_gravity(self.trial.held))
    }

    /// Per-step: the client's latest command on top of gravity compensation, while commands
    /// keep coming. The deadline is kept in scheduled periods, so it is a deadline in time even
    /// when the loop skips periods.
    fn per_step(&mut self, tick: u64) -> Option<[f64; MAX_DOF]> {
        let deadline = self.shared.command_tick.load(Ordering::Acquire)
            + (self.config.watchdog_ms * 1e-3 * self.config.loop_rate_hz).ceil() as u64;
        if tick > deadline {
            self.report(Event::Watchdog { tick });
            return None;
        }
        let sh = &self.shared;
        let mut command = [0.0; MAX_DOF];
        seq_read(&sh.command_seq, || {
            for i in 0..sh.dof {
                command[i] = load(&sh.command[i]);
            }
        });
        Some(self.with_gravity(command))
    }

    // What the stages and modes share.

    /// Counts or stamps `event`, ends a running trial as the event says, and enters safe mode.
    fn report(&mut self, event: Event) {
        let sh = &self.shared;
        match event {
            Event::DriverFault => Counters::bump(&sh.counters.driver_faults),
            Event::EStop => {
                Counters::bump(&sh.counters.estops);
                sh.estop_seen_tick.store(sh.executed.load(Ordering::Relaxed), Ordering::Release);
            }
            Event::Watchdog { tick } => {
                Counters::bump(&sh.counters.watchdog);
                sh.watchdog_fired_tick.store(tick, Ordering::Release);
            }
            Event::ClientGone | Event::Refused | Event::LimitHit | Event::TrialCompleted => {}
        }
        if let Some(end) = event.trial_end() {
            self.end_trial(end);
        }
        self.enter(Mode::Safe);
    }

    fn enter(&mut self, mode: Mode) {
        self.mode = mode;
        self.shared.mode.store(mode.code(), Ordering::Release);
    }

    /// Starts a requested mode (its payload is in `shared`). A running trial ends first, as if
    /// its client had gone: the client has moved on.
    fn start(&mut self, mode: Mode, tick: u64) {
        self.end_trial(TrialEnd::ClientGone);
        let sh = &self.shared;
        match mode {
            Mode::Reset => {
                let k = sh.request_condition.load(Ordering::Relaxed) as usize;
                let Some(c) = self.config.conditions.get(k) else { return self.enter(Mode::Safe) };
                self.reset.target = [0.0; MAX_DOF];
                self.reset.target[..c.q.len()].copy_from_slice(&c.q);
                self.ee_target = [0.0; MAX_DOF];
                let t = self.config.target_of(k);
                let e = sh.ee_dim.min(t.len());
                self.ee_target[..e].copy_from_slice(&t[..e]);
                self.reset.settled_for = 0;
                sh.reset_done.store(false, Ordering::Release);
            }
            Mode::Trial => {
                self.trial.steps = sh.trial_steps.load(Ordering::Relaxed) as usize;
                self.trial.step = 0;
                // No hold left: the first period takes the first controller step.
                self.trial.hold_left = 0;
                self.trial.rng = ChaCha8Rng::seed_from_u64(sh.trial_seed.load(Ordering::Relaxed));
                sh.cancel_trial.store(false, Ordering::Release);
            }
            // The watchdog's time starts now, as if a command had come.
            Mode::PerStep => sh.command_tick.store(tick, Ordering::Release),
            Mode::Safe => {}
        }
        self.enter(mode);
    }

    /// Takes controller step `t = step`: records the state it acts on, then holds and records
    /// `u = K_t x + k_t + L_t ε`.
    fn controller_step(&mut self) {
        let sh = &*self.shared;
        let (n, dx, t) = (sh.dof, sh.dx, self.trial.step);
        let x = self.record_state(t);
        let mut eps = [0.0; MAX_DOF];
        for e in eps.iter_mut().take(n) {
            *e = StandardNormal.sample(&mut self.trial.rng);
        }
        for i in 0..n {
            let mut u = load(&sh.bias[t * n + i]);
            for j in 0..dx {
                u += load(&sh.gain[(t * n + i) * dx + j]) * x[j];
            }
            for j in 0..=i {
                u += load(&sh.chol[(t * n + i) * n + j]) * eps[j];
            }
            self.trial.held[i] = u;
            store(&sh.actions[t * n + i], u);
        }
        self.trial.step += 1;
        self.trial.hold_left = self.config.hold_periods();
    }

    /// Ends a running trial (nothing otherwise): records the state after the steps that ran and
    /// publishes the record with how it ended.
    fn end_trial(&self, end: TrialEnd) {
        if self.mode != Mode::Trial {
            return;
        }
        let sh = &self.shared;
        self.record_state(self.trial.step);
        if end != TrialEnd::Completed {
            Counters::bump(&sh.counters.aborted_trials);
        }
        sh.trial_steps_run.store(self.trial.step as u64, Ordering::Relaxed);
        sh.trial_end.store(end.code(), Ordering::Relaxed);
        sh.trial_done_seq.fetch_add(1, Ordering::Release);
    }

    /// The current state into the trial record's row `t`; returns it.
    fn record_state(&self, t: usize) -> StateBuf {
        let sh = &self.shared;
        let x = self.observe();
        for (a, &v) in sh.states[t * sh.dx..(t + 1) * sh.dx].iter().zip(&x) {
            store(a, v);
        }
        x
    }

    /// The state read this period in the trial's layout `[q, q̇, p − p*, ṗ]`.
    fn observe(&self) -> StateBuf {
        let (n, e) = (self.shared.dof, self.shared.ee_dim);
        let mut buf = [0.0; 4 * MAX_DOF];
        let x = &mut buf[..self.shared.dx];
        x[..n].copy_from_slice(&self.state.q[..n]);
        x[n..2 * n].copy_from_slice(&self.state.qd[..n]);
        if e > 0 {
            let (pos, vel) = x[2 * n..].split_at_mut(e);
            self.driver.end_effector(&self.state.q[..n], &self.state.qd[..n], pos, &mut vel[..e]);
            for (p, t) in pos.iter_mut().zip(&self.ee_target) {
                *p -= t;
            }
        }
        buf
    }

    /// The driver's gravity compensation at the state read this period.
    fn gravity(&self) -> [f64; MAX_DOF] {
        let n = self.shared.dof;
        let mut g = [0.0; MAX_DOF];
        self.driver.gravity(&self.state.q[..n], &mut g[..n]);
        g
    }

    /// `command` plus gravity compensation: what the trial and per-step modes drive.
    fn with_gravity(&self, mut command: [f64; MAX_DOF]) -> [f64; MAX_DOF] {
        let g = self.gravity();
        for i in 0..self.shared.dof {
            command[i] += g[i];
        }
        command
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Duration;

    use rand::{Rng, SeedableRng};

    use super::LoopCore;
    use crate::MAX_DOF;
    use crate::control::testing::{DX, arm, commanded, config, constant_trial, holding_trial, outward_trial};
    use crate::control::{ControlLoop, Mode, RobotHandle, TrialEnd, TrialSpec};
    use crate::driver::{Driver, JointState};
    use crate::error::{Error, Result};
    use crate::safety::AtPositionLimit;
    use crate::sim::{ArmModel, Faults, SimArm};

    /// The simulated arm, its reads and writes failing while the test's flags say so.
    struct Faulty {
        arm: SimArm,
        fail_read: Arc<AtomicBool>,
        fail_write: Arc<AtomicBool>,
    }

    impl Driver for Faulty {
        fn dof(&self) -> usize {
            self.arm.dof()
        }
        fn read(&mut self, out: &mut JointState) -> Result<()> {
            if self.fail_read.load(Ordering::Relaxed) {
                return Err(Error::Driver("read failed".into()));
            }
            self.arm.read(out)
        }
        fn write(&mut self, torques: &[f64]) -> Result<()> {
            if self.fail_write.load(Ordering::Relaxed) {
                return Err(Error::Driver("write failed".into()));
            }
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
        fn tick(&mut self, dt: f64) {
            self.arm.tick(dt);
        }
    }

    /// What the hold safe mode applies at the heartbeat's state: gravity compensation plus the
    /// default damping (3 N·m·s/rad), clamped to the config's torque limits.
    fn hold_torque(core: &LoopCore, h: &RobotHandle) -> [f64; 3] {
        let (s, _) = h.heartbeat();
        let mut g = [0.0; MAX_DOF];
        core.driver().gravity(&s.q[..3], &mut g[..3]);
        let lim = [30.0, 20.0, 8.0];
        std::array::from_fn(|i| (g[i] - 3.0 * s.qd[i]).clamp(-lim[i], lim[i]))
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
            h.start_trial(&outward_trial(40)).unwrap();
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
    fn an_estop_latches_in_the_period_after_its_request_and_a_rearm_releases_it() {
        let (driver, _) = arm();
        let (mut core, h) = LoopCore::new(driver, config()).unwrap();
        h.start_trial(&constant_trial(10, 0.0)).unwrap();
        for _ in 0..30 {
            core.tick();
        }
        let asked = h.estop();
        core.tick();
        assert!(h.estop_latched());
        assert_eq!(h.estop_seen_tick(), asked);
        let r = h.last_trial().unwrap();
        // Steps 0 and 1 began at periods 0 and 25; the record ends with the state after them.
        assert_eq!((r.end, r.steps_run, r.states.len()), (TrialEnd::EStop, 2, 3 * DX));
        assert_eq!(h.mode(), Mode::Safe);
        assert_eq!((h.events().estops, h.events().aborted_trials), (1, 1));
        // Another request while latched neither counts nor needs a second re-arm.
        h.estop();
        core.tick();
        assert_eq!(h.events().estops, 1);
        h.rearm();
        core.tick();
        assert!(!h.estop_latched());
        h.begin_per_step().unwrap();
        core.tick();
        assert_eq!(h.mode(), Mode::PerStep);
    }

    #[test]
    fn a_driver_fault_ends_the_motion_in_the_safe_mode_and_is_counted() {
        let (fail_read, fail_write) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(false)));
        let arm = SimArm::new(ArmModel::default(), Faults::default(), &[-1.2, 1.5, 0.8]).unwrap();
        let driver = Faulty { arm, fail_read: fail_read.clone(), fail_write: fail_write.clone() };
        let (mut core, h) = LoopCore::new(Box::new(driver), config()).unwrap();
        h.start_trial(&constant_trial(10, 3.0)).unwrap();
        for _ in 0..30 {
            core.tick();
        }
        fail_read.store(true, Ordering::Relaxed);
        core.tick();
        let r = h.last_trial().unwrap();
        assert_eq!((r.end, r.steps_run), (TrialEnd::DriverFault, 2));
        assert_eq!(h.mode(), Mode::Safe);
        assert_eq!((h.events().driver_faults, h.events().aborted_trials), (1, 1));
        // The period still wrote the safe mode's torque, not the trial's.
        assert_eq!(h.heartbeat().1[..3], hold_torque(&core, &h));
        fail_read.store(false, Ordering::Relaxed);
        h.begin_per_step().unwrap();
        core.tick();
        assert_eq!(h.mode(), Mode::PerStep);
        fail_write.store(true, Ordering::Relaxed);
        h.command(&[0.0, 1.0, 0.0]).unwrap();
        core.tick();
        assert_eq!(h.mode(), Mode::Safe);
        assert_eq!((h.events().driver_faults, h.events().aborted_trials, h.trials_done()), (2, 1, 1));
    }

    #[test]
    fn the_period_a_trial_hits_a_position_limit_applies_the_safe_mode_torque() {
        let (driver, _) = arm();
        let mut c = config();
        c.limits.at_position_limit = AtPositionLimit::EndTrial;
        let (mut core, h) = LoopCore::new(driver, c).unwrap();
        h.start_trial(&outward_trial(40)).unwrap();
        for _ in 0..(40 * 25 + 2) {
            core.tick();
            if h.trials_done() > 0 {
                assert_eq!(h.last_trial().unwrap().end, TrialEnd::LimitHit);
                assert_eq!(h.mode(), Mode::Safe);
                assert_eq!(h.heartbeat().1[..3], hold_torque(&core, &h));
                return;
            }
        }
        panic!("the trial never reached the limit");
    }
}
