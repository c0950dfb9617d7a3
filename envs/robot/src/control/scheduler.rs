//! The thread that runs the tick at the control rate: [`ControlLoop`].
//!
//! Each period waits for its deadline, counts how late it woke, and ticks. An overrun (a tick
//! that ends past the next deadline) skips the periods already missed instead of bursting to
//! catch up, while the scheduled-period counter keeps counting them. Stopping runs one last
//! period that leaves the arm in safe mode.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use super::handle::RobotHandle;
use super::shared::Shared;
use super::tick::LoopCore;
use crate::config::RobotConfig;
use crate::driver::Driver;
use crate::error::{Error, Result};

/// Runs a [`LoopCore`] on its own thread at the config's rate.
pub struct ControlLoop;

impl ControlLoop {
    /// Starts the loop thread; the handle stops it (in safe mode) when dropped.
    pub fn spawn(driver: Box<dyn Driver>, config: RobotConfig) -> Result<RobotHandle> {
        let period = Duration::from_secs_f64(1.0 / config.loop_rate_hz);
        let (core, mut handle) = LoopCore::new(driver, config)?;
        let shared = handle.shared.clone();
        let thread = std::thread::Builder::new()
            .name("gymwire-robot-loop".into())
            .spawn(move || run(core, &shared, period))
            .map_err(|e| Error::Driver(format!("cannot start the control thread: {e}")))?;
        handle.thread = Some(thread);
        Ok(handle)
    }

    /// The simulated arm of `config` (`[sim]`, `[faults]`), at rest at its first condition (or
    /// straight out when it has none), under its own loop.
    pub fn spawn_sim(config: RobotConfig) -> Result<RobotHandle> {
        let q0 = config.conditions.first().map_or_else(|| vec![0.0; config.sim.dof()], |c| c.q.clone());
        let arm = crate::sim::SimArm::new(config.sim.clone(), config.faults.clone(), &q0)?;
        ControlLoop::spawn(Box::new(arm), config)
    }
}

/// The loop thread: one tick per `period` until the handle sets `stop`, then the last period.
fn run(mut core: LoopCore, shared: &Shared, period: Duration) {
    let mut deadline = Instant::now();
    while !shared.stop.load(Ordering::Acquire) {
        wait_until(deadline);
        shared.record_lateness(Instant::now().saturating_duration_since(deadline).as_nanos() as u64);
        core.tick();
        deadline += period;
        let after = Instant::now();
        if after > deadline {
            shared.overruns.fetch_add(1, Ordering::Relaxed);
            let missed = (after - deadline).as_nanos() / period.as_nanos().max(1) + 1;
            deadline += period * missed as u32;
            // Deadlines kept in ticks (the watchdog's) stay deadlines in time.
            shared.tick.fetch_add(missed as u64, Ordering::AcqRel);
        }
    }
    core.finish();
}

/// Sleeps to just before `deadline`, then spins: sleep alone wakes up tens of µs late.
fn wait_until(deadline: Instant) {
    let now = Instant::now();
    if now < deadline {
        let left = deadline - now;
        if left > Duration::from_micros(200) {
            std::thread::sleep(left - Duration::from_micros(150));
        }
        while Instant::now() < deadline {
            std::hint::spin_loop();
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::ControlLoop;
    use crate::MAX_DOF;
    use crate::control::testing::{arm, config, holding_trial};
    use crate::control::{Mode, TrialEnd};
    use crate::driver::Driver;
    use crate::sim::{ArmModel, Faults, SimArm};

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

    #[test]
    fn shutting_down_ends_a_running_trial_as_client_gone_and_leaves_the_arm_holding() {
        let (driver, _) = arm();
        let mut h = ControlLoop::spawn(driver, config()).unwrap();
        let before = h.trials_done();
        h.start_trial(&holding_trial(200)).unwrap();
        let wait = Instant::now() + Duration::from_secs(5);
        while h.mode() != Mode::Trial {
            assert!(Instant::now() < wait, "the trial never started");
            std::thread::sleep(Duration::from_millis(1));
        }
        h.shutdown();
        let r = h.last_trial().unwrap();
        assert_eq!((h.trials_done(), r.end, h.mode()), (before + 1, TrialEnd::ClientGone, Mode::Safe));
        // The last period's torque is the hold: gravity compensation plus damping, clamped.
        let (s, tau) = h.heartbeat();
        let mut g = [0.0; MAX_DOF];
        let model = SimArm::new(ArmModel::default(), Faults::default(), &[0.0; 3]).unwrap();
        model.gravity(&s.q[..3], &mut g[..3]);
        for (i, lim) in [30.0, 20.0, 8.0].into_iter().enumerate() {
            let want = (g[i] - 3.0 * s.qd[i]).clamp(-lim, lim);
            assert!((tau[i] - want).abs() < 1e-9, "joint {i}: hold {want}, got {tau:?}");
        }
    }
}
