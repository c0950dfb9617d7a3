//! `gcl optimize` and `gcl demos`: the policy step on its own under the task's true cost
//! ([`crate::algorithm::optimize`]), with an optional run folder that a rerun resumes, and the
//! demonstrations recorded from its final controllers.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

use crate::algorithm::TrajOptAlgorithm;
use crate::algorithm::optimize::{self, IterationSummary, OptimizeConfig, TaskInfo};
use crate::cost::{DistanceHessian, true_cost_with};
use crate::error::{Context, Result, bail};
use crate::io::checkpoint;
use crate::io::demos::Demos;
use crate::report::plot;
use crate::run::{RunFolder, RunSettings};
use crate::sampler::{Sampler, SamplerOptions};
use gymwire_bridge::zenoh_transport::ZenohOptions;

/// What `gcl optimize` and `gcl demos` are run with.
#[derive(Clone, Debug, Default)]
pub struct OptimizeArgs {
    /// Where the env is: `local:ENV_ID`, `grpc://HOST:PORT`, `zenoh:…`, `spawn:…`.
    pub env: String,
    /// The env to make on a server that serves several.
    pub env_id: Option<String>,
    /// Env instances stepped in parallel (0: automatic).
    pub parallel: usize,
    /// The zenoh network of a `zenoh:` address.
    pub zenoh: ZenohOptions,
    /// Quadratization of the true cost's distance terms.
    pub hessian: DistanceHessian,
    /// The run folder, if any.
    pub run_dir: Option<PathBuf>,
    /// The loop's settings.
    pub config: OptimizeConfig,
}

/// Everything one run produced.
pub struct Outcome {
    /// The connection to the env.
    pub sampler: Sampler,
    /// The task as the env described it.
    pub task: TaskInfo,
    /// The loop after its last iteration.
    pub algorithm: TrajOptAlgorithm,
    /// The cost optimized.
    pub cost: crate::cost::BoxedCost,
    /// Wall time of the run.
    pub elapsed: Duration,
}

/// `gcl optimize`: the policy step under the task's true cost, into an optional run folder;
/// prints one line per iteration and the final cost and metrics (and, with `json`, a summary).
pub fn run_optimize(args: &OptimizeArgs, json: bool) -> Result<Outcome> {
    let config = args.config.clone();
    if config.iterations == 0 {
        bail!("--iterations must be ≥ 1");
    }
    let started = Instant::now();
    let opts = SamplerOptions {
        env_id: args.env_id.clone(),
        parallel: args.parallel,
        zenoh: args.zenoh.clone(),
        ..Default::default()
    };
    let mut sampler = Sampler::connect(&args.env, &opts)?;
    let (dx, du) = sampler.dims();
    let task = TaskInfo::new(sampler.spec(), dx, du, &config)?;
    let hessian = args.hessian;
    let cost = true_cost_with(sampler.spec(), dx, du, hessian)?;
    let settings = OptimizeSettings {
        env: args.env.clone(),
        env_id: task.env_id.clone(),
        dx: task.dx,
        du: task.du,
        horizon: task.horizon,
        conditions: task.conditions.clone(),
        cost: "true".into(),
        hessian,
        config: config.clone(),
    };
    let mut run_dir = match &args.run_dir {
        Some(dir) => Some(RunDir::open(dir, &settings)?),
        None => None,
    };
    let mut algorithm = match run_dir.as_mut().and_then(|r| r.resumed.take()) {
        Some(a) => {
            eprintln!(
                "gcl optimize: resuming after iteration {} from the checkpoint in the run directory",
                a.iteration_count()
            );
            a
        }
        None => TrajOptAlgorithm::new(config.algorithm, optimize::initial_policies(&mut sampler, &task, &config)?)?,
    };
    eprintln!(
        "gcl optimize: {} ({}), dX = {dx}, dU = {du}, T = {}, {} conditions × {} samples, {} iterations",
        task.env_id,
        args.env,
        task.horizon,
        task.conditions.len(),
        config.samples_per_condition,
        config.iterations
    );
    let bar = ProgressBar::new(config.iterations as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} iterations  {elapsed_precise}  {msg}  {prefix}")
            .expect("valid template"),
    );
    bar.set_position(algorithm.iteration_count().min(config.iterations) as u64);
    sampler.show_pool_progress(&bar);
    let summaries = optimize::run(&mut sampler, &task, &mut algorithm, cost.as_ref(), &config, |s, alg| {
        let line = format_summary(s);
        // A hidden bar (stderr not a terminal) drops println; the log must still show the lines.
        if bar.is_hidden() {
            eprintln!("{line}");
        } else {
            bar.println(&line);
        }
        bar.set_message(format!("cost {:.4}", s.cost));
        bar.inc(1);
        if let Some(r) = run_dir.as_mut() {
            r.record(s, alg)?;
        }
        Ok(())
    });
    bar.finish_and_clear();
    let summaries = summaries?;
    let eval_n = config.samples_per_condition;
    let (final_cost, final_metrics, _) =
        optimize::evaluate(&mut sampler, &task, &algorithm.policies(), cost.as_ref(), eval_n, config.seed, true)?;
    let (mean_cost, mean_metrics, _) =
        optimize::evaluate(&mut sampler, &task, &algorithm.policies(), cost.as_ref(), 1, config.seed, false)?;
    let elapsed = started.elapsed();
    println!("final ({eval_n} samples per condition): cost {final_cost:.4}{}", format_metrics(&final_metrics));
    println!("final (controller means, no noise): cost {mean_cost:.4}{}", format_metrics(&mean_metrics));
    if json {
        let summary = OptimizeSummary {
            env_id: &task.env_id,
            address: &args.env,
            iterations: summaries.len(),
            conditions: &task.conditions,
            samples_per_condition: config.samples_per_condition,
            horizon: task.horizon,
            history: &summaries,
            final_samples: Evaluation { cost: final_cost, metrics: final_metrics },
            final_mean: Evaluation { cost: mean_cost, metrics: mean_metrics },
            seconds: elapsed.as_secs_f64(),
            pool: sampler.pool_stats().map(PoolSummary::from),
        };
        let summary = serde_json::to_string(&summary)?;
        println!("{summary}");
    }
    Ok(Outcome { sampler, task, algorithm, cost, elapsed })
}

/// `gcl demos`: [`run_optimize`], then `per_condition` noisy rollouts of every final controller
/// written to `out` as demonstrations (`docs/demos.md`).
pub fn run_demos(args: &OptimizeArgs, out: &Path, per_condition: usize) -> Result<()> {
    if per_condition == 0 {
        bail!("--demos-per-condition must be ≥ 1");
    }
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty())
        && !parent.is_dir()
    {
        bail!("{}: the directory {} does not exist", out.display(), parent.display());
    }
    let mut o = run_optimize(args, false)?;
    let policies = o.algorithm.policies();
    let (_, metrics, trajs) = optimize::evaluate(
        &mut o.sampler,
        &o.task,
        &policies,
        o.cost.as_ref(),
        per_condition,
        args.config.seed ^ 0xD3_05,
        true,
    )?;
    let created_by = format!("gcl demos {} (gcl {})", args.env, env!("CARGO_PKG_VERSION"));
    let d = Demos::from_rollouts(&o.task, &o.sampler.spec().metadata, &policies, &trajs, created_by)?;
    d.save(out).with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wrote {} demonstrations ({} conditions × {per_condition}) to {}{}; {:.1} s",
        d.len(),
        d.conditions.len(),
        out.display(),
        format_metrics(&metrics),
        o.elapsed.as_secs_f64()
    );
    Ok(())
}

/// The `--json` line of `gcl optimize`.
#[derive(serde::Serialize)]
struct OptimizeSummary<'a> {
    env_id: &'a str,
    address: &'a str,
    iterations: usize,
    conditions: &'a [usize],
    samples_per_condition: usize,
    horizon: usize,
    history: &'a [IterationSummary],
    /// The final controllers' noisy samples.
    #[serde(rename = "final")]
    final_samples: Evaluation,
    /// The final controllers' means (no noise).
    final_mean: Evaluation,
    seconds: f64,
    /// A pool's totals: every result kept once, wherever it ran.
    pool: Option<PoolSummary>,
}

/// A cost and the task metrics of one evaluation.
#[derive(serde::Serialize)]
struct Evaluation {
    cost: f64,
    #[serde(serialize_with = "crate::run::named_values")]
    metrics: Vec<(String, f64)>,
}

/// [`gymwire_bridge::pool::PoolStats`] as JSON objects.
#[derive(serde::Serialize)]
struct PoolSummary {
    rollouts: u64,
    redispatched: u64,
    duplicates_dropped: u64,
    per_worker: Vec<WorkerRollouts>,
    refused: Vec<WorkerRefusal>,
}

#[derive(serde::Serialize)]
struct WorkerRollouts {
    worker: String,
    rollouts: u64,
}

#[derive(serde::Serialize)]
struct WorkerRefusal {
    worker: String,
    reason: String,
}

impl From<gymwire_bridge::pool::PoolStats> for PoolSummary {
    fn from(p: gymwire_bridge::pool::PoolStats) -> Self {
        PoolSummary {
            rollouts: p.rollouts,
            redispatched: p.redispatched,
            duplicates_dropped: p.duplicates_dropped,
            per_worker: p
                .per_worker
                .into_iter()
                .map(|(worker, rollouts)| WorkerRollouts { worker, rollouts })
                .collect(),
            refused: p.refused.into_iter().map(|(worker, reason)| WorkerRefusal { worker, reason }).collect(),
        }
    }
}

fn format_metrics(m: &[(String, f64)]) -> String {
    m.iter().map(|(k, v)| format!(", {k} {v:.4}")).collect()
}

fn format_summary(s: &IterationSummary) -> String {
    format!(
        "iter {:3}  cost {:12.4}  kl {:9.3} / {:9.3}  step_mult {:6.3}  clipped {:4.1}%{}",
        s.iteration,
        s.cost,
        s.kl,
        s.kl_target,
        s.step_mult,
        100.0 * s.clipped,
        format_metrics(&s.metrics)
    )
}

/// The settings of a `gcl optimize` run: its `config.json`, and what a resume is checked against.
#[derive(Default, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
struct OptimizeSettings {
    /// The env address (may change on resume: a restarted server gets a new port).
    env: String,
    /// The env the server made.
    env_id: String,
    dx: usize,
    du: usize,
    horizon: usize,
    /// The conditions optimized (resolved: every one the env declares when none was named).
    conditions: Vec<usize>,
    /// The cost optimized: "true" (the task's own).
    cost: String,
    /// Quadratization of the distance terms.
    hessian: DistanceHessian,
    /// Every setting of the loop (its `iterations` may change on resume, to extend a run).
    config: OptimizeConfig,
}

impl RunSettings for OptimizeSettings {
    const RESUMABLE: &'static [&'static str] = &["env", "config.iterations"];
}

/// A `gcl optimize` run folder: `config.json` (the resolved settings), `metrics.jsonl` (one line
/// per iteration), `checkpoint.safetensors` (the loop's state after the last iteration) and
/// `progress.png` (cost, KL, step_mult and the metrics against the iteration). Rerunning the
/// same command on it resumes after the last checkpointed iteration.
struct RunDir {
    folder: RunFolder,
    /// The settings as JSON, saved in every checkpoint.
    settings: String,
    resumed: Option<TrajOptAlgorithm>,
}

impl RunDir {
    fn open(dir: &Path, settings: &OptimizeSettings) -> Result<RunDir> {
        let mut folder = RunFolder::create(dir)?;
        let resumed =
            match checkpoint::load_if_present(&folder.path("checkpoint.safetensors"), settings.config.algorithm)? {
                Some((alg, saved)) => {
                    folder.check_settings(&saved, settings)?;
                    Some(alg)
                }
                None => None,
            };
        folder.keep_metrics(resumed.as_ref().map_or(0, TrajOptAlgorithm::iteration_count))?;
        folder.write_settings("config.json", settings)?;
        Ok(RunDir { folder, settings: serde_json::to_string(settings)?, resumed })
    }

    /// After an iteration: metrics, then the checkpoint, then the plot.
    fn record(&mut self, s: &IterationSummary, alg: &TrajOptAlgorithm) -> Result<()> {
        self.folder.push_metrics(s)?;
        checkpoint::save(&self.folder.path("checkpoint.safetensors"), alg, &self.settings)?;
        let f = &self.folder;
        let mut series: Vec<(String, Vec<f64>)> = vec![
            ("mean sample cost".into(), f.column(|h| h["cost"].as_f64())),
            ("KL(new ‖ old)".into(), f.column(|h| h["kl"].as_f64())),
            ("step_mult".into(), f.column(|h| h["step_mult"].as_f64())),
        ];
        for (name, _) in &s.metrics {
            series.push((format!("{name} (last step, mean over samples)"), f.column(|h| h["metrics"][name].as_f64())));
        }
        let refs: Vec<(&str, &[f64])> = series.iter().map(|(n, v)| (n.as_str(), v.as_slice())).collect();
        f.write("progress.png", &plot::line_charts("gcl optimize", &refs).to_png().context("encoding a PNG")?)
    }
}
