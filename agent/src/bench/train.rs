//! `gcl bench-train`: where the time of guided cost learning goes. One IOC step (burn) for
//! the 2D-navigation and peg networks (`crate::bench::ioc`; `scripts/bench.sh gcl-ioc` runs the
//! NumPy peer beside it), and the wall time per GCL iteration split into sampling, IOC,
//! dynamics and policy step on PointMass (the Appendix B run, "estimated" variant) and Nav2D
//! (the `gcl demo` setup, the expert's optimization not counted).

use std::path::Path;
use std::time::Instant;

use crate::error::Result;
use serde_json::json;

use crate::algorithm::gcl::config::TrainConfig;
use crate::algorithm::gcl::{GclSummary, Timings};
use crate::sampler::{Sampler, SamplerOptions};

use crate::commands::consistency::{ConsistencyArgs, run_one};
use crate::commands::train::{Progress, train};

fn mean_timings(h: &[GclSummary]) -> (Timings, f64) {
    let n = h.len().max(1) as f64;
    let mut t = Timings::default();
    for s in h {
        t.sampling += s.seconds.sampling / n;
        t.ioc += s.seconds.ioc / n;
        t.dynamics += s.seconds.dynamics / n;
        t.policy += s.seconds.policy / n;
        t.total += s.seconds.total / n;
    }
    let steps_per_second = h.iter().map(|s| s.ioc.steps_per_second).sum::<f64>() / n;
    (t, steps_per_second)
}

fn row(name: &str, t: &Timings, sps: f64, run: f64) -> String {
    format!(
        "{name:<34} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>10.0} {:>9.1}",
        t.sampling, t.ioc, t.dynamics, t.policy, t.total, sps, run
    )
}

/// `gcl bench-train`: one IOC step timed for two network sizes, and a GCL iteration's seconds
/// split into its parts on PointMass and Nav2D; `write_inputs` keeps the IOC step's inputs for
/// `scripts/bench_ioc_numpy.py`.
pub fn run_bench(repeats: usize, iterations: usize, write_inputs: Option<&Path>, json_out: bool) -> Result<()> {
    let ioc = crate::bench::ioc::run(repeats, write_inputs)?;
    println!("one IOC step (5 demos + 5 samples, T = 100: loss, gradient by burn autodiff, Adam)");
    for t in &ioc {
        println!(
            "  {:<6} dX = {:>2}, {:>6} parameters, {:?}: median {:.3} ms, min {:.3} ms, {:.0} steps/s",
            t.name,
            t.dx,
            t.parameters,
            t.precision,
            t.step_seconds_median * 1e3,
            t.step_seconds_min * 1e3,
            t.steps_per_second
        );
    }

    let mut sampler = Sampler::connect("local:PointMass-v0", &SamplerOptions::default())?;
    let args = ConsistencyArgs {
        seeds: 1,
        iterations,
        ioc_steps: 200,
        demos_per_condition: 10,
        variants: &[],
        markdown: None,
        cost_init: crate::cost::neural::CostInit::Identity,
        json: false,
    };
    let pm = run_one(&mut sampler, "estimated", 0, &args)?;
    let (pm_t, pm_sps) = mean_timings(&pm.history);

    let dir = std::env::temp_dir().join(format!("gcl-bench-train-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let conditions: Vec<usize> = (0..32).collect();
    let demos = crate::commands::demo::expert_demos(&conditions, 12)?;
    demos.save(&dir.join("demos.safetensors"))?;
    let config = TrainConfig {
        env: "local:Nav2D-v0".into(),
        demos: dir.join("demos.safetensors"),
        iterations,
        conditions,
        ..TrainConfig::default()
    };
    let started = Instant::now();
    let nav = train(&config, &dir.join("run"), Progress::Quiet, &Default::default())?;
    let nav_run = started.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    let (nav_t, nav_sps) = mean_timings(&nav.history);

    println!("\nseconds per GCL iteration ({iterations} iterations, 5 samples per condition, 200 IOC steps)");
    println!(
        "{:<34} {:>8} {:>8} {:>8} {:>8} {:>8} {:>10} {:>9}",
        "task", "sampling", "ioc", "dynamics", "policy", "total", "IOC st/s", "run (s)"
    );
    println!("{}", row("PointMass, 4 conditions (App. B)", &pm_t, pm_sps, pm.seconds));
    println!("{}", row("Nav2D, 32 conditions (gcl demo)", &nav_t, nav_sps, nav_run));
    if json_out {
        println!(
            "{}",
            json!({"ioc_step": ioc, "point_mass": {"per_iteration": pm_t, "ioc_steps_per_second": pm_sps, "run_seconds": pm.seconds},
                   "nav2d": {"per_iteration": nav_t, "ioc_steps_per_second": nav_sps, "run_seconds": nav_run},
                   "iterations": iterations})
        );
    }
    Ok(())
}
