//! Loop timing on this machine: the simulated arm's control loop at 500 Hz and 1 kHz, holding
//! in safe mode, for a few seconds each; prints p50 / p99 / max wake-up lateness and overruns.
//!
//! `cargo run --release -p gymwire-robot --example jitter [-- SECONDS]`

use std::time::Duration;

use gymwire_robot::config::RobotConfig;
use gymwire_robot::control::ControlLoop;
use gymwire_robot::sim::{ArmModel, Faults, SimArm};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let seconds: f64 = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(5.0);
    println!("| rate | periods | overruns | jitter p50 | p99 | max |");
    println!("|---|---|---|---|---|---|");
    for rate in [500.0, 1000.0] {
        let text = format!(
            "loop_rate_hz = {rate}\n[limits]\ntorque = [30.0, 20.0, 8.0]\nposition_low = [-3.0, -2.6, -2.6]\n\
             position_high = [3.0, 2.6, 2.6]\nvelocity = [6.0, 8.0, 10.0]\n"
        );
        let config = RobotConfig::parse(&text, "jitter", 3)?;
        let arm = SimArm::new(ArmModel::default(), Faults::default(), &[-1.2, 1.5, 0.8])?;
        let mut h = ControlLoop::spawn(Box::new(arm), config)?;
        std::thread::sleep(Duration::from_secs_f64(seconds));
        h.shutdown();
        let t = h.timing();
        println!(
            "| {rate:.0} Hz | {} | {} | {:.0} µs | {:.0} µs | {:.0} µs |",
            t.ticks, t.overruns, t.jitter_p50_us, t.jitter_p99_us, t.jitter_max_us
        );
    }
    Ok(())
}
