//! `gcl demo`: the whole method on the embedded default, in-process, no Python.
//!
//! 1. Nav2D-v0 (`local:`): the policy step under the true cost on all 32 starts gives the
//!    expert controllers; 40 noisy rollouts of them are the demos (2 from the first 8 starts,
//!    1 from the others: the paper's 40 demos from 32 starts).
//! 2. `gcl train` on those demos with the learned neural cost, in the run folder.
//! 3. A summary: distance to the goal at the last step, the learned controllers (means and
//!    samples) against the demos, and the cost map plotted with demos and samples on it.

use std::path::Path;
use std::time::Instant;

use crate::error::{Context, Result, bail};
use serde_json::json;

use crate::algorithm::TrajOptAlgorithm;
use crate::algorithm::gcl::config::TrainConfig;
use crate::algorithm::optimize::{self, Init, OptimizeConfig, TaskInfo};
use crate::io::demos::Demos;
use crate::policy::LinearGaussianPolicy;
use crate::sampler::{Sampler, SamplerOptions};

use crate::commands::train::{Progress, evaluate, train};

/// Settings of the demo that the tests shrink.
pub struct DemoArgs<'a> {
    /// Where the demos, the run folder and the plots go; rerunning resumes.
    pub run_dir: &'a Path,
    /// Iterations of the expert's policy step under the true cost.
    pub expert_iterations: usize,
    /// GCL iterations.
    pub iterations: usize,
    /// IOC steps per GCL iteration.
    pub ioc_steps: usize,
    /// Starts used (the first N of Nav2D's 32).
    pub conditions: usize,
    /// Print a JSON summary as the last line.
    pub json: bool,
}

/// `gcl demo`: Nav2D in-process, demos from the true cost, GCL learns the cost; a summary of
/// the learned controllers' distance to the goal against the demos', and the plots.
pub fn run_demo(a: &DemoArgs<'_>) -> Result<()> {
    let started = Instant::now();
    std::fs::create_dir_all(a.run_dir).with_context(|| format!("creating {}", a.run_dir.display()))?;
    let env = "local:Nav2D-v0";
    let demos_path = a.run_dir.join("demos.safetensors");
    let conditions: Vec<usize> = (0..a.conditions.clamp(1, 32)).collect();
    if !demos_path.exists() {
        let d = expert_demos(&conditions, a.expert_iterations)?;
        d.save(&demos_path)?;
        eprintln!("gcl demo: {} demos written to {}", d.len(), demos_path.display());
    }
    let train_config = TrainConfig {
        env: env.into(),
        demos: demos_path.clone(),
        iterations: a.iterations,
        conditions,
        ioc: crate::ioc::IocConfig { steps: a.ioc_steps, ..Default::default() },
        // Nav2D's demos: 1–2 per start from 32 starts (docs/RESULTS.md, "Cost learning").
        demo_density: crate::algorithm::gcl::DemoDensity::PerConditionPrior,
        ..TrainConfig::default()
    };
    // Nav2D in process: no zenoh network.
    let t = train(&train_config, &a.run_dir.join("run"), Progress::Bar, &Default::default())?;
    let mut session = t.session;
    let evals = evaluate(&mut session, &t.gcl, 5)?;
    let demos = Demos::load(&demos_path)?;
    let goal = demo_goal(&demos);
    let demo_dist: Vec<f64> = (0..demos.len())
        .map(|i| {
            let s = &demos.states[(i * (demos.horizon + 1) + demos.horizon) * demos.dx..];
            (s[0] - goal[0]).hypot(s[1] - goal[1])
        })
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let pick = |e: &crate::commands::train::ConditionEval, samples: bool| {
        let m = if samples { &e.samples } else { &e.mean };
        m.iter().find(|(k, _)| k == "distance_to_goal").map_or(f64::NAN, |p| p.1)
    };
    let learned_mean = mean(&evals.iter().map(|e| pick(e, false)).collect::<Vec<_>>());
    let learned_samples = mean(&evals.iter().map(|e| pick(e, true)).collect::<Vec<_>>());
    let demo_mean = mean(&demo_dist);
    let secs = started.elapsed().as_secs_f64();
    println!(
        "gcl demo: Nav2D-v0, {} conditions, {} demos, {} GCL iterations",
        evals.len(),
        demos.len(),
        t.gcl.iteration_count()
    );
    println!("  distance to goal at the last step (mean over conditions):");
    println!("    demos                          {demo_mean:.4}");
    println!("    learned controllers, means     {learned_mean:.4}");
    println!("    learned controllers, samples   {learned_samples:.4}");
    println!("  plots: {0}/run/cost_map.png, {0}/run/progress.png; {secs:.1} s", a.run_dir.display());
    if a.json {
        println!(
            "{}",
            json!({"env_id": "Nav2D-v0", "conditions": evals.len(), "demos": demos.len(),
                   "iterations": t.gcl.iteration_count(), "distance_to_goal": {"demos": demo_mean,
                   "learned_means": learned_mean, "learned_samples": learned_samples}, "seconds": secs,
                   "run_dir": a.run_dir.join("run")})
        );
    }
    Ok(())
}

/// Nav2D demos: the policy step under the true cost on `conditions` for `iterations`, then 40
/// noisy rollouts of the final controllers (two from the first starts, one from the others).
pub(crate) fn expert_demos(conditions: &[usize], iterations: usize) -> Result<Demos> {
    let mut sampler = Sampler::connect("local:Nav2D-v0", &SamplerOptions::default())?;
    let mut config =
        OptimizeConfig { conditions: conditions.to_vec(), iterations, init: Init::Lqr, ..OptimizeConfig::default() };
    config.algorithm.traj_opt.kl_step = 1.0;
    let extra = 40usize.saturating_sub(conditions.len()).min(conditions.len());
    let per_condition: Vec<usize> = (0..conditions.len()).map(|m| if m < extra { 2 } else { 1 }).collect();
    Ok(expert_demos_from(&mut sampler, &config, 1, &per_condition, "gcl demo".into())?.0)
}

/// Demonstrations as the paper made them: the policy step under the task's true cost with
/// `config`, then `per_condition[m]` noisy rollouts of condition m's final controller. Returns
/// the demos and their rollouts (with the env's `info`) by condition.
///
/// With `restarts` > 1 the policy step runs that many times, from seeds `config.seed`,
/// `config.seed + 1`, …, and each condition keeps the run whose demos have the highest mean
/// return (the lowest true cost; every run's demos are drawn with the same noise). The policy
/// step is a local method: on the reacher a run from seed 0 leaves 3 of 12 conditions in a
/// basin at a third of the others' cost (demos 4.7 cm from the target), one from seed 1 two
/// other conditions, so a single run's demos are partly a draw of that luck.
pub(crate) fn expert_demos_from(
    sampler: &mut Sampler,
    config: &OptimizeConfig,
    restarts: usize,
    per_condition: &[usize],
    created_by: String,
) -> Result<(Demos, Vec<Vec<gymwire_proto::rollout::Trajectory>>)> {
    let (dx, du) = sampler.dims();
    let task = TaskInfo::new(sampler.spec(), dx, du, config)?;
    if per_condition.len() != task.conditions.len() || per_condition.contains(&0) {
        bail!(
            "every one of the {} expert conditions needs at least one demonstration ({} asked for)",
            task.conditions.len(),
            per_condition.iter().sum::<usize>()
        );
    }
    if restarts == 0 {
        bail!("the expert needs at least 1 run of the policy step (restarts = 0)");
    }
    let cost = crate::cost::true_cost(sampler.spec(), dx, du)?;
    let most = per_condition.iter().copied().max().unwrap_or(1);
    let mut best: Vec<Option<ExpertRun>> = vec![None; task.conditions.len()];
    for r in 0..restarts {
        let config = OptimizeConfig { seed: config.seed.wrapping_add(r as u64), ..config.clone() };
        let mut alg = TrajOptAlgorithm::new(config.algorithm, optimize::initial_policies(sampler, &task, &config)?)?;
        let of = if restarts > 1 { format!(", run {} of {restarts}", r + 1) } else { String::new() };
        eprintln!(
            "gcl: optimizing the expert controllers under the true cost ({} conditions, {} iterations{of})",
            task.conditions.len(),
            config.iterations
        );
        let bar = indicatif::ProgressBar::new(config.iterations as u64);
        let last = optimize::run(sampler, &task, &mut alg, cost.as_ref(), &config, |s, _| {
            bar.inc(1);
            bar.set_message(format!("cost {:.3}", s.cost));
            Ok(())
        })?;
        bar.finish_and_clear();
        if let Some(s) = last.last() {
            let m: String = s.metrics.iter().map(|(k, v)| format!(" {k} {v:.4}")).collect();
            eprintln!("gcl: expert after {} iterations: cost {:.3}{m}", s.iteration + 1, s.cost);
        }
        let policies = alg.policies();
        let trajs = optimize::sample_conditions(sampler, &task, &policies, most, 0xD3_05, Some(u64::MAX - 2))?;
        for (m, (t, p)) in trajs.into_iter().zip(&policies).enumerate() {
            let ret = t.iter().map(|t| t.rewards.iter().sum::<f64>()).sum::<f64>() / t.len().max(1) as f64;
            if best[m].as_ref().is_none_or(|b| ret > b.ret) {
                best[m] = Some(ExpertRun { ret, policy: (*p).clone(), demos: t, run: r });
            }
        }
    }
    let best: Vec<_> = best.into_iter().flatten().collect();
    if restarts > 1 {
        let runs: Vec<usize> = best.iter().map(|b| b.run + 1).collect();
        eprintln!("gcl: expert: per condition the best of {restarts} runs by its demos' return: runs {runs:?}");
    }
    let policies: Vec<&LinearGaussianPolicy> = best.iter().map(|b| &b.policy).collect();
    let mut trajs: Vec<Vec<gymwire_proto::rollout::Trajectory>> = best.iter().map(|b| b.demos.clone()).collect();
    for (t, &n) in trajs.iter_mut().zip(per_condition) {
        t.truncate(n);
    }
    let d = Demos::from_rollouts(&task, &sampler.spec().metadata, &policies, &trajs, created_by)?;
    Ok((d, trajs))
}

/// One condition's outcome of one expert run (see [`expert_demos_from`]).
#[derive(Clone)]
struct ExpertRun {
    /// Mean return of its demos.
    ret: f64,
    policy: LinearGaussianPolicy,
    demos: Vec<gymwire_proto::rollout::Trajectory>,
    /// 0-based run.
    run: usize,
}

/// The goal of the Nav2D task from the demos' metadata.
fn demo_goal(d: &Demos) -> [f64; 2] {
    let g = d.task.get("cost").and_then(|c| c.get("goal")).and_then(|g| g.as_array());
    match g.map(|g| g.iter().filter_map(|v| v.as_f64()).collect::<Vec<_>>()) {
        Some(v) if v.len() == 2 => [v[0], v[1]],
        _ => [1.0, 0.0],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Mean return of each condition's demos.
    fn returns(trajs: &[Vec<gymwire_proto::rollout::Trajectory>]) -> Vec<f64> {
        trajs.iter().map(|t| t.iter().map(|t| t.rewards.iter().sum::<f64>()).sum::<f64>() / t.len() as f64).collect()
    }

    #[test]
    fn expert_restarts_keep_each_conditions_best_run() {
        let mut sampler = Sampler::connect("local:Nav2D-v0", &SamplerOptions::default()).unwrap();
        let config = OptimizeConfig { conditions: vec![0, 1, 2, 3], iterations: 2, ..OptimizeConfig::default() };
        let per = [2, 2, 2, 2];
        let one = |seed: u64, sampler: &mut Sampler| {
            let c = OptimizeConfig { seed, ..config.clone() };
            returns(&expert_demos_from(sampler, &c, 1, &per, "test".into()).unwrap().1)
        };
        let (r0, r1) = (one(0, &mut sampler), one(1, &mut sampler));
        let (d, trajs) = expert_demos_from(&mut sampler, &config, 2, &per, "test".into()).unwrap();
        let best = returns(&trajs);
        for m in 0..4 {
            // Each condition has the better of the two runs' demos (the same noise in both).
            assert!((best[m] - r0[m].max(r1[m])).abs() < 1e-9, "condition {m}: {best:?} vs {r0:?} / {r1:?}");
        }
        // The runs differ somewhere, so the choice is not vacuous.
        assert!(r0.iter().zip(&r1).any(|(a, b)| (a - b).abs() > 1e-6), "{r0:?} {r1:?}");
        assert_eq!(d.len(), 8);
        let e = expert_demos_from(&mut sampler, &config, 0, &per, "test".into()).unwrap_err().to_string();
        assert!(e.contains("restarts = 0"), "{e}");
    }
}
