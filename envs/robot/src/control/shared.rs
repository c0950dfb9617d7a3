//! What the loop and its clients share: [`Shared`], atomics only, every buffer sized when the
//! loop starts, so neither side takes a lock and the loop never allocates.
//!
//! An `f64` lives in an `AtomicU64` as its bits ([`load`], [`store`]). Each kind of data crosses
//! one way:
//! - a request (a mode, with its condition or controller): the payload is stored first, then
//!   `request_seq` is bumped (Release); the loop reads the payload once it sees a new number
//!   (Acquire);
//! - the per-step command and the heartbeat: seqlocks ([`seq_write`], [`seq_read`]), each with
//!   one writer;
//! - a trial's record: stored while the trial runs, handed over by bumping `trial_done_seq`;
//! - the e-stop, re-arm, cancel and stop flags: swapped or stored on their own.

use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};

use super::{Events, Mode, Timing};
use crate::safety::SafetyCounters;

/// Buckets of the wake-up lateness histogram; the last one also takes everything later.
const JITTER_BUCKETS: usize = 2000;
/// Width of a bucket: 2000 × 5 µs resolves lateness up to 10 ms.
const JITTER_BUCKET_US: f64 = 5.0;

/// `n` atomics holding 0 (which is also `0.0`'s bits).
fn zeros(n: usize) -> Box<[AtomicU64]> {
    (0..n).map(|_| AtomicU64::new(0)).collect()
}

/// The `f64` stored in `a`.
pub(super) fn load(a: &AtomicU64) -> f64 {
    f64::from_bits(a.load(Ordering::Relaxed))
}

/// Stores `v` in `a`; what orders it is the sequence number published after it.
pub(super) fn store(a: &AtomicU64, v: f64) {
    a.store(v.to_bits(), Ordering::Relaxed);
}

/// A seqlock write: `seq` is odd while `write` runs. One writer at a time.
pub(super) fn seq_write(seq: &AtomicU64, write: impl FnOnce()) {
    seq.fetch_add(1, Ordering::AcqRel);
    write();
    seq.fetch_add(1, Ordering::Release);
}

/// A seqlock read: runs `read` until it ran with no write in progress and none meanwhile.
pub(super) fn seq_read<T>(seq: &AtomicU64, mut read: impl FnMut() -> T) -> T {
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

/// What the loop and its clients share; see the module docs for who writes what, and how.
pub(super) struct Shared {
    /// Joints (dU).
    pub(super) dof: usize,
    /// State size: `2 dof + 2 ee_dim`.
    pub(super) dx: usize,
    pub(super) ee_dim: usize,
    /// The longest trial the buffers hold.
    pub(super) max_steps: usize,
    /// Set by the handle to end the loop thread.
    pub(super) stop: AtomicBool,
    /// Scheduled periods (advances over overruns too, so deadlines in ticks are deadlines in
    /// time).
    pub(super) tick: AtomicU64,
    /// Periods actually run (what "within one period" of a reaction counts).
    pub(super) executed: AtomicU64,
    /// The loop's mode ([`Mode::code`]), for clients.
    pub(super) mode: AtomicU8,
    // Requests: the payload (`request_mode`, `request_condition`, the trial controller below),
    // then `request_seq`.
    pub(super) request_seq: AtomicU64,
    pub(super) request_mode: AtomicU8,
    pub(super) request_condition: AtomicU64,
    pub(super) estop_request: AtomicBool,
    pub(super) estop_latched: AtomicBool,
    /// `executed` when the loop latched the last e-stop.
    pub(super) estop_seen_tick: AtomicU64,
    pub(super) rearm_request: AtomicBool,
    pub(super) cancel_trial: AtomicBool,
    // The per-step command (seqlock), and the scheduled period it arrived in.
    pub(super) command_seq: AtomicU64,
    pub(super) command: Box<[AtomicU64]>,
    pub(super) command_tick: AtomicU64,
    pub(super) watchdog_fired_tick: AtomicU64,
    // The trial controller: `[T, dU, dX]`, `[T, dU]`, `[T, dU, dU]` of `max_steps` rows.
    pub(super) trial_steps: AtomicU64,
    pub(super) trial_seed: AtomicU64,
    pub(super) gain: Box<[AtomicU64]>,
    pub(super) bias: Box<[AtomicU64]>,
    pub(super) chol: Box<[AtomicU64]>,
    // The trial record: `[max_steps + 1, dX]` states, `[max_steps, dU]` actions, then how it
    // ended, published by `trial_done_seq`.
    pub(super) states: Box<[AtomicU64]>,
    pub(super) actions: Box<[AtomicU64]>,
    pub(super) trial_done_seq: AtomicU64,
    pub(super) trial_end: AtomicU8,
    pub(super) trial_steps_run: AtomicU64,
    pub(super) reset_done: AtomicBool,
    // The heartbeat (seqlock): the latest state and the torque applied with it.
    pub(super) state_seq: AtomicU64,
    pub(super) q: Box<[AtomicU64]>,
    pub(super) qd: Box<[AtomicU64]>,
    pub(super) torque: Box<[AtomicU64]>,
    /// The state in the trial's layout.
    pub(super) x: Box<[AtomicU64]>,
    pub(super) counters: Counters,
    // Timing, written by the loop thread only.
    jitter: Box<[AtomicU64]>,
    jitter_max_ns: AtomicU64,
    pub(super) overruns: AtomicU64,
}

impl Shared {
    /// Zeroed state for `dof` joints, an end-effector of `ee_dim` coordinates and trials of up to
    /// `max_steps` steps: the loop starts in safe mode with nothing requested.
    pub(super) fn new(dof: usize, ee_dim: usize, max_steps: usize) -> Shared {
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
            estop_seen_tick: AtomicU64::new(0),
            rearm_request: AtomicBool::new(false),
            cancel_trial: AtomicBool::new(false),
            command_seq: AtomicU64::new(0),
            command: zeros(dof),
            command_tick: AtomicU64::new(0),
            watchdog_fired_tick: AtomicU64::new(0),
            trial_steps: AtomicU64::new(0),
            trial_seed: AtomicU64::new(0),
            gain: zeros(max_steps * du * dx),
            bias: zeros(max_steps * du),
            chol: zeros(max_steps * du * du),
            states: zeros((max_steps + 1) * dx),
            actions: zeros(max_steps * du),
            trial_done_seq: AtomicU64::new(0),
            trial_end: AtomicU8::new(0),
            trial_steps_run: AtomicU64::new(0),
            reset_done: AtomicBool::new(false),
            state_seq: AtomicU64::new(0),
            q: zeros(dof),
            qd: zeros(dof),
            torque: zeros(dof),
            x: zeros(dx),
            counters: Counters::default(),
            jitter: zeros(JITTER_BUCKETS),
            jitter_max_ns: AtomicU64::new(0),
            overruns: AtomicU64::new(0),
        }
    }

    /// Counts a wake-up `late_ns` after its deadline.
    pub(super) fn record_lateness(&self, late_ns: u64) {
        let bucket = ((late_ns as f64 / 1e3 / JITTER_BUCKET_US) as usize).min(JITTER_BUCKETS - 1);
        self.jitter[bucket].fetch_add(1, Ordering::Relaxed);
        self.jitter_max_ns.fetch_max(late_ns, Ordering::Relaxed);
    }

    /// The timing so far; a quantile is the upper edge of the bucket it falls in (NaN before
    /// the first period).
    pub(super) fn timing(&self) -> Timing {
        let counts: Vec<u64> = self.jitter.iter().map(|a| a.load(Ordering::Relaxed)).collect();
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
            overruns: self.overruns.load(Ordering::Relaxed),
            jitter_p50_us: quantile(0.5),
            jitter_p99_us: quantile(0.99),
            jitter_max_us: self.jitter_max_ns.load(Ordering::Relaxed) as f64 / 1e3,
        }
    }
}

/// The counters behind [`Events`]: the loop's own, bumped as it reports events, and the safety
/// layer's, mirrored every period (the layer itself lives in the loop).
#[derive(Default)]
pub(super) struct Counters {
    pub(super) watchdog: AtomicU64,
    pub(super) estops: AtomicU64,
    pub(super) aborted_trials: AtomicU64,
    pub(super) driver_faults: AtomicU64,
    refused: AtomicU64,
    position_limit: AtomicU64,
    velocity_limit: AtomicU64,
    torque_clamped: AtomicU64,
}

impl Counters {
    /// Counts one more of `counter` (one of `self`'s).
    pub(super) fn bump(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }

    /// Publishes the safety layer's counters.
    pub(super) fn mirror(&self, c: &SafetyCounters) {
        for (a, v) in [
            (&self.refused, c.refused),
            (&self.position_limit, c.position_limit),
            (&self.velocity_limit, c.velocity_limit),
            (&self.torque_clamped, c.torque_clamped),
        ] {
            a.store(v, Ordering::Relaxed);
        }
    }

    /// All of them, for a client.
    pub(super) fn snapshot(&self) -> Events {
        let e = |a: &AtomicU64| a.load(Ordering::Relaxed);
        Events {
            watchdog: e(&self.watchdog),
            estops: e(&self.estops),
            aborted_trials: e(&self.aborted_trials),
            driver_faults: e(&self.driver_faults),
            safety: SafetyCounters {
                refused: e(&self.refused),
                position_limit: e(&self.position_limit),
                velocity_limit: e(&self.velocity_limit),
                torque_clamped: e(&self.torque_clamped),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timing_gives_the_upper_edge_of_each_quantiles_bucket_and_the_exact_maximum() {
        let sh = Shared::new(3, 2, 10);
        let t = sh.timing();
        assert_eq!((t.ticks, t.overruns, t.jitter_max_us), (0, 0, 0.0));
        assert!(t.jitter_p50_us.is_nan() && t.jitter_p99_us.is_nan(), "{t:?}");
        for _ in 0..98 {
            sh.record_lateness(1_000);
        }
        // 12 µs falls in the third bucket; 1 s past the histogram's end falls in its last.
        sh.record_lateness(12_000);
        sh.record_lateness(1_000_000_000);
        sh.overruns.fetch_add(1, Ordering::Relaxed);
        let t = sh.timing();
        assert_eq!((t.ticks, t.overruns), (100, 1));
        assert_eq!((t.jitter_p50_us, t.jitter_p99_us, t.jitter_max_us), (5.0, 15.0, 1e6));
    }

    #[test]
    fn a_seqlock_reader_never_sees_a_torn_write() {
        let sh = std::sync::Arc::new(Shared::new(3, 0, 1));
        let writer = {
            let sh = sh.clone();
            std::thread::spawn(move || {
                for k in 0..20_000u32 {
                    seq_write(&sh.command_seq, || {
                        for a in sh.command.iter() {
                            store(a, f64::from(k));
                        }
                    });
                }
            })
        };
        while !writer.is_finished() {
            let v = seq_read(&sh.command_seq, || [load(&sh.command[0]), load(&sh.command[1]), load(&sh.command[2])]);
            assert!(v[0] == v[1] && v[1] == v[2], "{v:?}");
        }
        writer.join().unwrap();
    }
}
