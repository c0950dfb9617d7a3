//! `gcl`: guided cost learning from the command line.
//!
//! - `gcl optimize --env ADDRESS --cost true`: trajectory optimization of one controller per
//!   condition under the task's true cost; prints per-iteration cost, KL, step_mult and the
//!   task metric.
//! - `gcl demos --env ADDRESS --out FILE`: the same, then records demonstrations from the final
//!   controllers (the paper's way of making them) into a demos file (`gcl::io::demos`).
//! - `gcl train --config FILE.toml` / `gcl train --resume RUN_DIR`: guided cost learning
//!   (`gcl::algorithm::gcl`), into a run folder.
//! - `gcl eval RUN_DIR`: the final metric per condition of a run's controllers.
//! - `gcl demo`: the whole method on Nav2D in-process (expert, demos, GCL, summary, plots).
//! - `gcl consistency`: the paper's Appendix B evaluation over variants and seeds.
//! - `gcl bench`: timings of the policy step's routines (`gcl::bench`); `gcl bench-train`: of
//!   the IOC step and of a GCL iteration's parts.

//!
//! This file is the command line only: each command's work is a function of
//! [`gcl::commands`] (or [`gcl::bench`]) taking typed arguments.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};

use gcl::algorithm::AlgorithmConfig;
use gcl::algorithm::optimize::{ActionModel, Init, OptimizeConfig};
use gcl::commands;
use gcl::cost::DistanceHessian;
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
        /// The run's settings (TOML; see `gcl::algorithm::gcl::config`).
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
        /// The experiment (TOML; see `gcl::commands::experiment::config`).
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
        /// Units (GCL runs, baselines) run at once [default: one per core, at most 4]; the
        /// results do not depend on it.
        #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
        jobs: Option<usize>,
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
    fn optimize_args(&self, zenoh: &ZenohOptions) -> commands::optimize::OptimizeArgs {
        // The true cost is the only one `optimize` knows; the flag names it for the reader.
        let CostArg::True = self.cost;
        commands::optimize::OptimizeArgs {
            env: self.env.clone(),
            env_id: self.env_id.clone(),
            parallel: self.parallel,
            zenoh: zenoh.clone(),
            hessian: match self.hessian {
                HessianArg::GaussNewton => DistanceHessian::GaussNewton,
                HessianArg::Exact => DistanceHessian::Exact,
            },
            run_dir: self.run_dir.clone(),
            config: self.config(),
        }
    }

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
        Command::Optimize { run, json } => {
            commands::optimize::run_optimize(&run.optimize_args(&zenoh), json).map(|_| ())
        }
        Command::Demos { run, out, demos_per_condition } => {
            commands::optimize::run_demos(&run.optimize_args(&zenoh), &out, demos_per_condition)
        }
        Command::Train { config, resume, run_dir, iterations, json } => commands::train::run_train(
            config.as_deref(),
            resume.as_deref(),
            run_dir.as_deref(),
            iterations,
            json,
            &zenoh,
        ),
        Command::Eval { run_dir, samples, json } => commands::train::run_eval(&run_dir, samples, json, &zenoh),
        Command::Demo { run_dir, expert_iterations, iterations, ioc_steps, conditions, json } => {
            commands::demo::run_demo(&commands::demo::DemoArgs {
                run_dir: &run_dir,
                expert_iterations,
                iterations,
                ioc_steps,
                conditions,
                json,
            })
        }
        Command::Experiment { config, run_dir, markdown, tiny, json, jobs } => {
            commands::experiment::run_experiment(&commands::experiment::ExperimentArgs {
                config: &config,
                run_dir: run_dir.as_deref(),
                markdown: markdown.as_deref(),
                tiny,
                json,
                zenoh: &zenoh,
                jobs: jobs.unwrap_or(0),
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
        } => commands::consistency::run_consistency(&commands::consistency::ConsistencyArgs {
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
            gcl::bench::train::run_bench(repeats, iterations, write_inputs.as_deref(), json)
        }
        Command::Bench { repeats, seed, em_iterations, write_inputs, inputs, json } => {
            let opts =
                gcl::bench::policy_step::BenchOptions { inputs, write_inputs, repeats, seed, json, em_iterations };
            gcl::bench::policy_step::run(&opts).map(|r| println!("{r}"))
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
