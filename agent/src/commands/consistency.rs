//! `gcl consistency`: the paper's Appendix B evaluation (see `crate::consistency`), every variant
//! over several seeds, as a table (and, with `--markdown FILE`, written into FILE between the
//! markers `<!-- consistency:begin -->` and `<!-- consistency:end -->`, or
//! `consistency-random-init:…` with `--cost-init random`).
//!
//! Variants, as in the paper's Figure 4:
//! - `true`: importance weights with the true demo density (the controllers that made them);
//! - `estimated`: importance weights with one demo density fitted to all demos
//!   (`demo_density = "pooled"`), each demo's own density fitted without it (leave one out);
//! - `estimated_in_sample`: the same with every demo under the density fitted to it too (GPS's
//!   choice and `gcl train`'s default);
//! - `estimated_per_condition`: one fitted density per corner, leave one out (the first
//!   round's default);
//! - `no_iw`: every importance weight 1;
//! - `no_maxent`: estimated weights, and the policy step without its entropy term (ν = 0).

use std::path::Path;
use std::time::Instant;

use crate::error::{Context, Result, bail};
use serde_json::json;

use crate::algorithm::gcl::{DemoData, DemoDensity, Gcl, GclConfig, PolicyInit, default_algorithm};
use crate::algorithm::optimize::{self, OptimizeConfig, TaskInfo};
use crate::consistency::{self, Consistency};
use crate::cost::neural::{CostInit, NeuralCostConfig};
use crate::io::demos::Demos;
use crate::ioc::IocConfig;
use crate::sampler::{Sampler, SamplerOptions};

/// The variants, their names and the paper's numbers (KL summed over 100 steps).
pub const VARIANTS: [(&str, &str); 6] = [
    ("true", "230.66"),
    ("estimated", "272.71"),
    ("estimated_in_sample", "—"),
    ("estimated_per_condition", "—"),
    ("no_iw", "variance overestimated"),
    ("no_maxent", "variance → 0"),
];

/// What `gcl consistency` is run with.
pub struct ConsistencyArgs<'a> {
    /// Seeds per variant (0, 1, …).
    pub seeds: usize,
    /// GCL iterations per run.
    pub iterations: usize,
    /// IOC steps per GCL iteration.
    pub ioc_steps: usize,
    /// Demos per condition.
    pub demos_per_condition: usize,
    /// The variants to run (names of [`VARIANTS`]).
    pub variants: &'a [String],
    /// Also write the table into this Markdown file, between consistency markers.
    pub markdown: Option<&'a Path>,
    /// The cost network's initialization.
    pub cost_init: CostInit,
    /// Print a JSON summary as the last line.
    pub json: bool,
}

/// One run's result: per condition, the iterations, and its wall time.
pub(crate) struct RunResult {
    pub(crate) per_condition: Vec<Consistency>,
    pub(crate) history: Vec<crate::algorithm::gcl::GclSummary>,
    pub(crate) seconds: f64,
}

/// One GCL run of `variant` from seed `seed`.
pub(crate) fn run_one(sampler: &mut Sampler, variant: &str, seed: u64, a: &ConsistencyArgs<'_>) -> Result<RunResult> {
    let started = Instant::now();
    let (dx, du) = sampler.dims();
    let starts = gymwire_envs::point_mass::CONDITIONS;
    let mut algorithm = default_algorithm();
    algorithm.traj_opt.nu = if variant == "no_maxent" { 0.0 } else { 1.0 };
    let run = OptimizeConfig {
        conditions: (0..starts.len()).collect(),
        iterations: a.iterations,
        samples_per_condition: 5,
        horizon: Some(100),
        seed,
        algorithm,
        ..OptimizeConfig::default()
    };
    let task = TaskInfo::new(sampler.spec(), dx, du, &run)?;
    let truth = starts.iter().map(|&s| consistency::true_policy(s, task.horizon)).collect::<crate::Result<Vec<_>>>()?;
    let refs: Vec<_> = truth.iter().collect();
    let trajs = optimize::sample_conditions(sampler, &task, &refs, a.demos_per_condition, seed, Some(u64::MAX - 2))?;
    let demos = Demos::from_rollouts(&task, &sampler.spec().metadata, &refs, &trajs, "gcl consistency".into())?;
    let config = GclConfig {
        run,
        init: PolicyInit::Zero,
        cost: NeuralCostConfig {
            init: a.cost_init,
            ..NeuralCostConfig::for_task(
                crate::cost::cost_network(sampler.spec())?.as_ref(),
                dx,
                consistency::ACTION_WEIGHT,
            )
        },
        ioc: IocConfig { steps: a.ioc_steps, importance_weights: variant != "no_iw", ..IocConfig::default() },
        demo_density: match variant {
            "true" => DemoDensity::True,
            "estimated_in_sample" => DemoDensity::PooledInSample,
            "estimated_per_condition" => DemoDensity::PerCondition,
            _ => DemoDensity::Pooled,
        },
        ..GclConfig::default()
    };
    let data = DemoData::new(&demos, &task, &config)?;
    let mut gcl = Gcl::new(sampler, &task, &config, &data)?;
    let history = gcl.run(sampler, &task, &config, &data, None, |_, _| Ok(()))?;
    let per_condition = gcl
        .algorithm
        .policies()
        .iter()
        .zip(starts)
        .map(|(p, s)| consistency::compare(p, s))
        .collect::<crate::Result<Vec<_>>>()?;
    Ok(RunResult { per_condition, history, seconds: started.elapsed().as_secs_f64() })
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (m, var.sqrt())
}

/// `gcl consistency`: KL(learned ‖ true) on the point mass per variant over seeds, as a table.
pub fn run_consistency(a: &ConsistencyArgs<'_>) -> Result<()> {
    for v in a.variants {
        if !VARIANTS.iter().any(|(n, _)| n == v) {
            bail!("unknown variant {v:?}; expected some of {}", VARIANTS.map(|v| v.0).join(", "));
        }
    }
    if a.seeds == 0 || a.iterations == 0 {
        bail!("--seeds and --iterations must be ≥ 1");
    }
    let mut sampler = Sampler::connect("local:PointMass-v0", &SamplerOptions::default())?;
    let mut rows = Vec::new();
    for (name, paper) in VARIANTS.iter().filter(|(n, _)| a.variants.iter().any(|v| v == n)) {
        let (mut kls, mut ratios, mut gaps, mut secs) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for seed in 0..a.seeds as u64 {
            let r = run_one(&mut sampler, name, seed, a).with_context(|| format!("variant {name}, seed {seed}"))?;
            let n = r.per_condition.len() as f64;
            let kl = r.per_condition.iter().map(|c| c.kl).sum::<f64>() / n;
            let ratio = r.per_condition.iter().map(|c| c.variance_ratio).sum::<f64>() / n;
            let gap = r.per_condition.iter().map(|c| c.final_mean_gap).sum::<f64>() / n;
            eprintln!(
                "gcl consistency: {name:>9} seed {seed}: KL {kl:9.2}  variance ratio {ratio:6.3}  final mean gap {gap:.4}  ({:.1} s)",
                r.seconds
            );
            kls.push(kl);
            ratios.push(ratio);
            gaps.push(gap);
            secs.push(r.seconds);
        }
        rows.push((name.to_string(), paper.to_string(), kls, ratios, gaps, secs));
    }
    let mut table = String::from(
        "| variant | KL(learned ‖ true), sum over 100 steps | variance ratio learned/true | final mean gap | s per run | paper (KL) |\n|---|---|---|---|---|---|\n",
    );
    for (name, paper, kls, ratios, gaps, secs) in &rows {
        let (k, ks) = mean_std(kls);
        let (r, rs) = mean_std(ratios);
        let (g, gs) = mean_std(gaps);
        let (s, _) = mean_std(secs);
        table.push_str(&format!(
            "| {name} | {k:.1} ± {ks:.1} | {r:.3} ± {rs:.3} | {g:.3} ± {gs:.3} | {s:.1} | {paper} |\n"
        ));
    }
    let init = match a.cost_init {
        CostInit::Identity => "identity",
        CostInit::Random => "random",
    };
    let note = format!(
        "Mean ± standard deviation over {} seeds (seeds 0–{}); each seed: 4 conditions × {} demos, {} GCL iterations × 5 samples, {} IOC steps per iteration, cost initialized `{init}`; KL and variance ratio averaged over the 4 conditions. Command: `gcl consistency --seeds {} --iterations {} --ioc-steps {} --cost-init {init}`.\n",
        a.seeds,
        a.seeds - 1,
        a.demos_per_condition,
        a.iterations,
        a.ioc_steps,
        a.seeds,
        a.iterations,
        a.ioc_steps
    );
    println!("{table}\n{note}");
    if let Some(path) = a.markdown {
        let marker = if a.cost_init == CostInit::Identity { "consistency" } else { "consistency-random-init" };
        crate::run::write_between_markers(path, marker, &format!("{table}\n{note}"))?;
        eprintln!("gcl consistency: wrote the table into {}", path.display());
    }
    if a.json {
        let v: Vec<_> = rows
            .iter()
            .map(|(name, _, kls, ratios, gaps, secs)| {
                json!({"variant": name, "kl": kls, "variance_ratio": ratios, "final_mean_gap": gaps, "seconds": secs})
            })
            .collect();
        println!("{}", json!({"consistency": v}));
    }
    Ok(())
}
