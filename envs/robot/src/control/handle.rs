//! The client side of the loop: [`RobotHandle`]. Every call checks what it can before it
//! touches the shared state (sizes, finiteness, the e-stop latch), then publishes through
//! atomics and returns at once; the loop takes the request in its next period.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::shared::{Shared, load, seq_read, seq_write, store};
use super::{Events, Mode, Timing, TrialEnd, TrialResult, TrialSpec};
use crate::MAX_DOF;
use crate::config::RobotConfig;
use crate::driver::JointState;
use crate::error::{Error, Result};

/// A client's view of the loop: requests, commands, the heartbeat, statistics.
pub struct RobotHandle {
    pub(super) shared: Arc<Shared>,
    config: RobotConfig,
    /// The loop thread, when [`super::ControlLoop`] runs one; joined by [`Self::shutdown`].
    pub(super) thread: Option<JoinHandle<()>>,
}

impl RobotHandle {
    /// A handle on `shared` with no loop thread yet.
    pub(super) fn new(shared: Arc<Shared>, config: RobotConfig) -> RobotHandle {
        RobotHandle { shared, config, thread: None }
    }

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

    /// Publishes a request for `mode`; its payload must be stored already.
    fn request(&self, mode: Mode) {
        self.shared.request_mode.store(mode.code(), Ordering::Relaxed);
        self.shared.request_seq.fetch_add(1, Ordering::Release);
    }

    /// Latches the e-stop (taken at the next period the loop runs); returns how many periods had
    /// run when it was requested.
    pub fn estop(&self) -> u64 {
        let t = self.shared.executed.load(Ordering::Acquire);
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
        seq_write(&sh.command_seq, || {
            for (a, &v) in sh.command.iter().zip(torques) {
                store(a, v);
            }
        });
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
        self.shared.counters.snapshot()
    }

    /// The loop's timing so far (threaded loops only).
    pub fn timing(&self) -> Timing {
        self.shared.timing()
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
    use crate::control::LoopCore;
    use crate::control::testing::{arm, config, constant_trial};
    use crate::error::Result;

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
}
