//! `gcl`: guided cost learning from the command line.
//!
//! - `gcl optimize --env ADDRESS --cost true`: trajectory optimization of one controller per
//!   condition under the task's true cost; prints per-iteration cost, KL, step_mult and the
//!   task metric.
//! - `gcl demos --env ADDRESS --out FILE`: the same, then records demonstrations from the final
//!   controllers (the paper's way of making them) into a demos file (`gcl::demos`).
//! - `gcl train --config FILE.toml` / `gcl train --resume RUN_DIR`: guided cost learning
//!   (`gcl::train`), into a run folder.
//! - `gcl eval RUN_DIR`: the final metric per condition of a run's controllers.
//! - `gcl demo`: the whole method on Nav2D in-process (expert, demos, GCL, summary, plots).
//! - `gcl consistency`: the paper's Appendix B evaluation over variants and seeds.
//! - `gcl bench`: timings of the policy step's routines (`gcl::bench`); `gcl bench-train`: of
//!   the IOC step and of a GCL iteration's parts.

mod cli;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

use gcl::algorithm::{AlgorithmConfig, TrajOptAlgorithm};
use gcl::checkpoint;
use gcl::cost::{DistanceHessian, true_cost_with};
use gcl::demos::Demos;
use gcl::optimize::{self, ActionModel, Init, IterationSummary, OptimizeConfig, TaskInfo};
use gcl::sampler::{Sampler, SamplerOptions};
use gymwire_bridge::zenoh_transport::ZenohOptions;

#[derive(Parser)]
#[command(name = "gcl", version, about = "Guided cost learning: policy optimization under unknown dynamics")]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// For zenoh: addresses: a zenoh endpoint to connect to, e.g. tcp/10.0.0.1:7447
    /// (repeatable; default GYMWIRE_ZENOH_CONNECT).
    #[arg(long, global = true)]
    connect: Vec<String>,
    /// For zenoh: addresses: a zenoh config file (JSON5: TLS links, ...; default
    /// GYMWIRE_ZENOH_CONFIG).
    #[arg(long, global = true)]
    zenoh_config: Option<PathBuf>,
    /// For zenoh: addresses: peer, client or router (default GYMWIRE_ZENOH_MODE, else peer).
    #[arg(long, global = true)]
    zenoh_mode: Option<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Optimize one linear-Gaussian controller per condition under a known cost.
    Optimize {
        #[command(flatten)]
        run: RunArgs,
        /// Print a machine-readable summary (JSON) as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Optimize with the true cost, then record demonstrations from the final controllers.
    Demos {
        #[command(flatten)]
        run: RunArgs,
        /// The demos file to write (safetensors; see docs/demos.md).
        #[arg(long)]
        out: PathBuf,
        /// Demonstrations recorded per condition.
        #[arg(long, default_value_t = 2)]
        demos_per_condition: usize,
    },
    /// Guided cost learning from demonstrations (paper Algorithm 1) into a run folder.
    Train {
        /// The run's settings (TOML; see `gcl::train::config`).
        #[arg(long, conflicts_with = "resume")]
        config: Option<PathBuf>,
        /// Continue the run in this folder (after a kill, or with more --iterations).
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Run folder for --config (default runs/<config file stem>); an existing run there
        /// with the same settings is resumed.
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Override the number of iterations (e.g. to extend a finished run).
        #[arg(long)]
        iterations: Option<usize>,
        /// Print a machine-readable summary (JSON) as the last line.
        #[arg(long)]
        json: bool,
    },
    /// The final metric, true and learned cost per condition of a run's controllers.
    Eval {
        /// The run folder.
        run_dir: PathBuf,
        /// Noisy rollouts per condition besides the mean.
        #[arg(long, default_value_t = 5)]
        samples: usize,
        /// Print a machine-readable summary (JSON) as the last line.
        #[arg(long)]
        json: bool,
    },
    /// The main job: Nav2D in-process, demos from the true cost, GCL learns the cost, plots and
    /// a summary (distance to goal of the learned controllers vs the demos).
    Demo {
        /// Where the demos, the run folder and the plots go; rerunning resumes.
        #[arg(long, default_value = "runs/demo")]
        run_dir: PathBuf,
        /// Iterations of the expert's policy step under the true cost.
        #[arg(long, default_value_t = 12)]
        expert_iterations: usize,
        /// GCL iterations.
        #[arg(long, default_value_t = 15)]
        iterations: usize,
        /// IOC steps per GCL iteration.
        #[arg(long, default_value_t = 500)]
        ioc_steps: usize,
        /// Starts used (the first N of Nav2D's 32).
        #[arg(long, default_value_t = 32)]
        conditions: usize,
        /// Print a machine-readable summary (JSON) as the last line.
        #[arg(long)]
        json: bool,
    },
    /// One of the paper's simulated experiments (configs/nav2d.toml, reacher.toml, peg.toml):
    /// demos from the true cost, GCL from random and demo init against relative-entropy IRL, the
    /// regularization ablation, generalization to held-out starts; tables and plots.
    Experiment {
        /// The experiment (TOML; see `gcl::experiment`).
        #[arg(long)]
        config: PathBuf,
        /// Run folder (default runs/<name>, or runs/<name>-tiny); rerunning resumes.
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Also write the tables into this Markdown file, between
        /// `<!-- experiment:NAME:begin -->` and `<!-- experiment:NAME:end -->`.
        #[arg(long)]
        markdown: Option<PathBuf>,
        /// Shrink every budget to seconds (one seed, two iterations of 20 steps): the test suite's
        /// version of the command.
        #[arg(long)]
        tiny: bool,
        /// Print a machine-readable summary (JSON) as the last line.
        #[arg(long)]
        json: bool,
    },
    /// The paper's Appendix B consistency evaluation: KL(learned ‖ true) on the point mass for
    /// true and estimated demo weights, no importance weights and no MaxEnt, over seeds.
    Consistency {
        /// Seeds per variant (0, 1, …).
        #[arg(long, default_value_t = 4)]
        seeds: usize,
        /// GCL iterations per run.
        #[arg(long, default_value_t = 15)]
        iterations: usize,
        /// IOC steps per GCL iteration.
        #[arg(long, default_value_t = 200)]
        ioc_steps: usize,
        /// Demos per condition (4 conditions; the paper: 10).
        #[arg(long, default_value_t = 10)]
        demos_per_condition: usize,
        /// Variants to run.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "true,estimated,estimated_in_sample,estimated_per_condition,no_iw,no_maxent"
        )]
        variants: Vec<String>,
        /// Write the table into this Markdown file (between consistency markers).
        #[arg(long)]
        markdown: Option<PathBuf>,
        /// The cost network's initialization: the paper's identity (c = ‖x‖² at the start, near
        /// this task's true cost) or random (far from it).
        #[arg(long, value_enum, default_value_t = CostInitArg::Identity)]
        cost_init: CostInitArg,
        /// Print a machine-readable summary (JSON) as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Where GCL's time goes: one IOC step for two network sizes, and the seconds per GCL
    /// iteration split into sampling, IOC, dynamics and policy step on PointMass and Nav2D.
    BenchTrain {
        /// Timed IOC steps per size.
        #[arg(long, default_value_t = 200)]
        repeats: usize,
        /// GCL iterations per task (15: the Appendix B run).
        #[arg(long, default_value_t = 15)]
        iterations: usize,
        /// Write the IOC-step inputs and results for `scripts/bench_ioc_numpy.py` here.
        #[arg(long)]
        write_inputs: Option<PathBuf>,
        /// Print a machine-readable summary (JSON) as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Time the policy step's routines (LQR passes, KL, η search, EM, dynamics fit) on a
    /// peg-sized random problem (T = 100, dX = 26, dU = 7); `scripts/bench.sh gcl` runs the NumPy
    /// reference beside it on the same inputs.
    Bench {
        /// Timed runs per routine.
        #[arg(long, default_value_t = 20)]
        repeats: usize,
        /// Seed of the generated problem.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// EM iterations of the fixed-length EM timing.
        #[arg(long, default_value_t = 10)]
        em_iterations: usize,
        /// Write the problem and the results here (for the NumPy side).
        #[arg(long)]
        write_inputs: Option<PathBuf>,
        /// Read the problem from a directory written by --write-inputs.
        #[arg(long)]
        inputs: Option<PathBuf>,
        /// One JSON line instead of the table.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum CostInitArg {
    Identity,
    Random,
}

#[derive(Clone, Copy, ValueEnum)]
enum CostArg {
    /// The task's own cost, as its env describes it in the handshake metadata.
    True,
}

#[derive(Clone, Copy, ValueEnum)]
enum HessianArg {
    /// Gauss-Newton: 2(w + v/(d²+α)) AᵀA, positive semidefinite.
    GaussNewton,
    /// The exact Hessian, indefinite where the log term is concave (away from the target).
    Exact,
}

#[derive(Clone, Copy, ValueEnum)]
enum ActionsArg {
    /// Fit the dynamics to, and charge, the actions the env applied (clipped into its Box).
    Applied,
    /// Fit the dynamics to, and charge, the actions the controller commanded (clipping becomes
    /// part of the dynamics).
    Commanded,
}

#[derive(Clone, Copy, ValueEnum)]
enum InitArg {
    /// LQR holding the start state under guessed position-velocity dynamics (GPS init_lqr).
    Lqr,
    /// Zero-mean Gaussian noise.
    Zero,
}

#[derive(Args)]
struct RunArgs {
    /// Where the env is: local:ENV_ID (in-process) or grpc://HOST:PORT.
    #[arg(long, default_value = "local:PointMass-v0")]
    env: String,
    /// Env id on a server that serves several.
    #[arg(long)]
    env_id: Option<String>,
    /// The cost to optimize.
    #[arg(long, value_enum, default_value_t = CostArg::True)]
    cost: CostArg,
    /// Condition numbers, e.g. 0,3,5; default: every condition the env declares.
    #[arg(long, value_delimiter = ',')]
    conditions: Vec<usize>,
    /// Iterations.
    #[arg(long, default_value_t = 10)]
    iterations: usize,
    /// Rollouts per condition and iteration.
    #[arg(long, default_value_t = 5)]
    samples: usize,
    /// Steps per rollout; default: the env's time limit.
    #[arg(long)]
    horizon: Option<usize>,
    /// Base KL step per time step (GPS kl_step).
    #[arg(long, default_value_t = 0.2)]
    kl_step: f64,
    /// Entropy weight ν: 1 is maximum-entropy (GCL), 0 the plain KL-constrained LQR.
    #[arg(long, default_value_t = 1.0)]
    nu: f64,
    /// Quadratization of the distance terms of the MuJoCo tasks' costs.
    #[arg(long, value_enum, default_value_t = HessianArg::GaussNewton)]
    hessian: HessianArg,
    /// Actions the dynamics fit and the cost use.
    #[arg(long, value_enum, default_value_t = ActionsArg::Applied)]
    actions: ActionsArg,
    /// One dynamics prior fitted to every condition's samples, instead of one per condition.
    #[arg(long)]
    shared_prior: bool,
    /// Initial controllers.
    #[arg(long, value_enum, default_value_t = InitArg::Zero)]
    init: InitArg,
    /// Initial action variance; default (0.3 · half the action range)².
    #[arg(long)]
    init_var: Option<f64>,
    /// Seed of the noise and the resets.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Env instances (threads for local:, server instances for grpc://); 0: automatic.
    #[arg(long, default_value_t = 0)]
    parallel: usize,
    /// Run directory: resolved config, per-iteration metrics, checkpoint and progress plot;
    /// rerunning the same command on it resumes after the last finished iteration.
    #[arg(long)]
    run_dir: Option<PathBuf>,
}

impl RunArgs {
    fn config(&self) -> OptimizeConfig {
        let mut algorithm = AlgorithmConfig::default();
        algorithm.traj_opt.kl_step = self.kl_step;
        algorithm.traj_opt.nu = self.nu;
        algorithm.shared_prior = self.shared_prior;
        OptimizeConfig {
            conditions: self.conditions.clone(),
            iterations: self.iterations,
            samples_per_condition: self.samples,
            horizon: self.horizon,
            seed: self.seed,
            init: match self.init {
                InitArg::Lqr => Init::Lqr,
                InitArg::Zero => Init::Zero,
            },
            init_var: self.init_var,
            action_model: match self.actions {
                ActionsArg::Applied => ActionModel::Applied,
                ActionsArg::Commanded => ActionModel::Commanded,
            },
            algorithm,
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // One zenoh network per invocation: every sampler of this run joins it.
    let zenoh = ZenohOptions {
        config_file: cli.zenoh_config.clone(),
        connect: cli.connect.clone(),
        listen: Vec::new(),
        mode: cli.zenoh_mode.clone(),
    };
    let r = match cli.command {
        Command::Optimize { run, json } => run_optimize(&run, json, &zenoh).map(|_| ()),
        Command::Demos { run, out, demos_per_condition } => run_demos(&run, &out, demos_per_condition, &zenoh),
        Command::Train { config, resume, run_dir, iterations, json } => {
            cli::train::run_train(config.as_deref(), resume.as_deref(), run_dir.as_deref(), iterations, json, &zenoh)
        }
        Command::Eval { run_dir, samples, json } => cli::train::run_eval(&run_dir, samples, json, &zenoh),
        Command::Demo { run_dir, expert_iterations, iterations, ioc_steps, conditions, json } => {
            cli::demo::run_demo(&cli::demo::DemoArgs {
                run_dir: &run_dir,
                expert_iterations,
                iterations,
                ioc_steps,
                conditions,
                json,
            })
        }
        Command::Experiment { config, run_dir, markdown, tiny, json } => {
            cli::experiment::run_experiment(&cli::experiment::ExperimentArgs {
                config: &config,
                run_dir: run_dir.as_deref(),
                markdown: markdown.as_deref(),
                tiny,
                json,
                zenoh: &zenoh,
            })
        }
        Command::Consistency {
            seeds,
            iterations,
            ioc_steps,
            demos_per_condition,
            variants,
            markdown,
            cost_init,
            json,
        } => cli::consistency::run_consistency(&cli::consistency::ConsistencyArgs {
            seeds,
            iterations,
            ioc_steps,
            demos_per_condition,
            variants: &variants,
            markdown: markdown.as_deref(),
            cost_init: match cost_init {
                CostInitArg::Identity => gcl::cost::neural::CostInit::Identity,
                CostInitArg::Random => gcl::cost::neural::CostInit::Random,
            },
            json,
        }),
        Command::BenchTrain { repeats, iterations, write_inputs, json } => {
            cli::bench::run_bench(repeats, iterations, write_inputs.as_deref(), json)
        }
        Command::Bench { repeats, seed, em_iterations, write_inputs, inputs, json } => {
            let opts = gcl::bench::BenchOptions { inputs, write_inputs, repeats, seed, json, em_iterations };
            gcl::bench::run(&opts).map(|r| println!("{r}")).map_err(Into::into)
        }
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Everything one run produced.
struct Outcome {
    sampler: Sampler,
    task: TaskInfo,
    algorithm: TrajOptAlgorithm,
    cost: gcl::cost::BoxedCost,
    elapsed: Duration,
}

fn run_optimize(args: &RunArgs, json: bool, zenoh: &ZenohOptions) -> Result<Outcome> {
    let config = args.config();
    if config.iterations == 0 {
        bail!("--iterations must be ≥ 1");
    }
    let started = Instant::now();
    let opts = SamplerOptions {
        env_id: args.env_id.clone(),
        parallel: args.parallel,
        zenoh: zenoh.clone(),
        ..Default::default()
    };
    let mut sampler = Sampler::connect(&args.env, &opts)?;
    let (dx, du) = sampler.dims();
    let task = TaskInfo::new(sampler.spec(), dx, du, &config)?;
    let cost = match args.cost {
        CostArg::True => true_cost_with(
            sampler.spec(),
            dx,
            du,
            match args.hessian {
                HessianArg::GaussNewton => DistanceHessian::GaussNewton,
                HessianArg::Exact => DistanceHessian::Exact,
            },
        )?,
    };
    let mut run_dir = match &args.run_dir {
        Some(dir) => Some(RunDir::open(dir, resolved_config(args, &config, &task), config.algorithm)?),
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
        let summary = json!({
            "env_id": task.env_id,
            "address": args.env,
            "iterations": summaries.len(),
            "conditions": task.conditions,
            "samples_per_condition": config.samples_per_condition,
            "horizon": task.horizon,
            "history": summaries.iter().map(|s| json!({
                "iteration": s.iteration, "cost": s.cost, "kl": s.kl, "kl_target": s.kl_target,
                "step_mult": s.step_mult, "metrics": metrics_json(&s.metrics),
            })).collect::<Vec<_>>(),
            "final": {"cost": final_cost, "metrics": metrics_json(&final_metrics)},
            "final_mean": {"cost": mean_cost, "metrics": metrics_json(&mean_metrics)},
            "seconds": elapsed.as_secs_f64(),
            // A pool's totals: every result kept once, wherever it ran.
            "pool": sampler.pool_stats().map(|p| json!({
                "rollouts": p.rollouts, "redispatched": p.redispatched,
                "duplicates_dropped": p.duplicates_dropped,
                "per_worker": p.per_worker.iter().map(|(w, n)| json!({"worker": w, "rollouts": n})).collect::<Vec<_>>(),
                "refused": p.refused.iter().map(|(w, r)| json!({"worker": w, "reason": r})).collect::<Vec<_>>(),
            })),
        });
        println!("{summary}");
    }
    Ok(Outcome { sampler, task, algorithm, cost, elapsed })
}

fn run_demos(args: &RunArgs, out: &std::path::Path, per_condition: usize, zenoh: &ZenohOptions) -> Result<()> {
    if per_condition == 0 {
        bail!("--demos-per-condition must be ≥ 1");
    }
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty())
        && !parent.is_dir()
    {
        bail!("{}: the directory {} does not exist", out.display(), parent.display());
    }
    let mut o = run_optimize(args, false, zenoh)?;
    let policies = o.algorithm.policies();
    let (_, metrics, trajs) = optimize::evaluate(
        &mut o.sampler,
        &o.task,
        &policies,
        o.cost.as_ref(),
        per_condition,
        args.seed ^ 0xD3_05,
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

fn metrics_json(m: &[(String, f64)]) -> serde_json::Value {
    serde_json::Value::Object(m.iter().map(|(k, v)| (k.clone(), json!(v))).collect())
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

/// The settings that determine a run's results, for config.json and to check a resume against.
fn resolved_config(args: &RunArgs, config: &OptimizeConfig, task: &TaskInfo) -> serde_json::Value {
    let a = &config.algorithm;
    json!({
        "env": args.env, "env_id": task.env_id, "dx": task.dx, "du": task.du, "horizon": task.horizon,
        "conditions": task.conditions, "iterations": config.iterations,
        "samples_per_condition": config.samples_per_condition, "seed": config.seed, "init": config.init,
        "init_var": config.init_var, "cost": "true", "actions": config.action_model,
        "hessian": args.hessian.to_possible_value().map(|v| v.get_name().to_string()),
        "traj_opt": {"nu": a.traj_opt.nu, "kl_step": a.traj_opt.kl_step, "min_eta": a.traj_opt.min_eta,
                     "max_eta": a.traj_opt.max_eta, "del0": a.traj_opt.del0, "max_iterations": a.traj_opt.max_iterations},
        "step_size": {"min_step_mult": a.step_size.min_step_mult, "max_step_mult": a.step_size.max_step_mult},
        "dynamics": {"regularization": a.dynamics.regularization, "initial_state_var": a.dynamics.initial_state_var},
        "prior": {"min_samples_per_cluster": a.prior.min_samples_per_cluster, "max_clusters": a.prior.max_clusters,
                  "max_samples": a.prior.max_samples, "strength": a.prior.strength},
        "initial_eta": a.initial_eta, "initial_step_mult": a.initial_step_mult, "shared_prior": a.shared_prior,
    })
}

/// A run directory: `config.json` (resolved settings), `metrics.jsonl` (one line per
/// iteration), `checkpoint.safetensors` (the loop's state after the last iteration) and
/// `progress.png` (cost, KL, step_mult and the metrics against the iteration, the chart `gcl
/// train` draws). Rerunning the same command on it resumes after the last checkpointed iteration.
struct RunDir {
    dir: PathBuf,
    config: String,
    history: Vec<serde_json::Value>,
    resumed: Option<TrajOptAlgorithm>,
}

/// Settings that may change between a run and its resume: the address (a restarted server
/// gets a new port) and the number of iterations (to extend a run).
const RESUMABLE_CHANGES: [&str; 2] = ["env", "iterations"];

impl RunDir {
    fn open(dir: &std::path::Path, resolved: serde_json::Value, algorithm: AlgorithmConfig) -> Result<RunDir> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let comparable = |v: &serde_json::Value| {
            let mut v = v.clone();
            if let Some(o) = v.as_object_mut() {
                for k in RESUMABLE_CHANGES {
                    o.remove(k);
                }
            }
            v
        };
        let mut history = Vec::new();
        let resumed = match checkpoint::load_if_present(&dir.join("checkpoint.safetensors"), algorithm)? {
            Some((alg, saved)) => {
                let saved: serde_json::Value = serde_json::from_str(&saved).context("the checkpoint's config")?;
                let (a, b) = (comparable(&saved), comparable(&resolved));
                if a != b {
                    let keys: Vec<&String> = a
                        .as_object()
                        .into_iter()
                        .flatten()
                        .filter(|(k, v)| b.get(k.as_str()) != Some(v))
                        .map(|(k, _)| k)
                        .collect();
                    bail!(
                        "{} holds a run with other settings ({}); use another --run-dir, or delete it to start over",
                        dir.display(),
                        keys.iter().map(|k| k.as_str()).collect::<Vec<_>>().join(", ")
                    );
                }
                // Keep the metrics of the checkpointed iterations only (a kill may fall between
                // the metrics line and the checkpoint).
                let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap_or_default();
                for line in text.lines().take(alg.iteration_count()) {
                    history.push(serde_json::from_str(line).context("metrics.jsonl")?);
                }
                Some(alg)
            }
            None => None,
        };
        let r = RunDir { dir: dir.to_path_buf(), config: resolved.to_string(), history, resumed };
        r.write("config.json", &(serde_json::to_string_pretty(&resolved)? + "\n"))?;
        r.write_metrics()?;
        Ok(r)
    }

    /// Writes `name` atomically (a temporary file renamed over it).
    fn write(&self, name: &str, text: &str) -> Result<()> {
        cli::write_atomic(&self.dir, name, text.as_bytes())
    }

    fn write_metrics(&self) -> Result<()> {
        let text: String = self.history.iter().map(|v| format!("{v}\n")).collect();
        self.write("metrics.jsonl", &text)
    }

    /// After an iteration: metrics, then the checkpoint, then the plot.
    fn record(&mut self, s: &IterationSummary, alg: &TrajOptAlgorithm) -> gcl::Result<()> {
        self.history.push(json!({
            "iteration": s.iteration, "cost": s.cost, "kl": s.kl, "kl_target": s.kl_target,
            "step_mult": s.step_mult, "clipped": s.clipped, "metrics": metrics_json(&s.metrics),
            "conditions": s.conditions.iter().map(|c| json!({
                "sample_cost": c.sample_cost, "kl": c.kl, "kl_target": c.kl_target, "eta": c.eta,
                "step_mult": c.step_mult, "dual_iterations": c.dual_iterations, "converged": c.converged,
                "inactive": c.inactive, "entropy": c.entropy,
            })).collect::<Vec<_>>(),
        }));
        let io = |e: anyhow::Error| gcl::Error::File { path: self.dir.display().to_string(), reason: format!("{e:#}") };
        self.write_metrics().map_err(io)?;
        checkpoint::save(&self.dir.join("checkpoint.safetensors"), alg, &self.config)?;
        let col = |f: &dyn Fn(&serde_json::Value) -> Option<f64>| -> Vec<f64> {
            self.history.iter().map(|h| f(h).unwrap_or(f64::NAN)).collect()
        };
        let mut series: Vec<(String, Vec<f64>)> = vec![
            ("mean sample cost".into(), col(&|h| h["cost"].as_f64())),
            ("KL(new ‖ old)".into(), col(&|h| h["kl"].as_f64())),
            ("step_mult".into(), col(&|h| h["step_mult"].as_f64())),
        ];
        for (name, _) in &s.metrics {
            series.push((format!("{name} (last step, mean over samples)"), col(&|h| h["metrics"][name].as_f64())));
        }
        let refs: Vec<(&str, &[f64])> = series.iter().map(|(n, v)| (n.as_str(), v.as_slice())).collect();
        let png = gcl::report::plot::line_charts("gcl optimize", &refs).to_png().map_err(|e| io(e.into()))?;
        cli::write_atomic(&self.dir, "progress.png", &png).map_err(io)
    }
}
