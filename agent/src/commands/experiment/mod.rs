//! `gcl experiment --config configs/TASK.toml`: one of the paper's simulated experiments, from
//! the demonstrations to the tables and plots (see `docs/experiments.md`).
//!
//! 1. **Demonstrations**: the policy step under the true cost on the `[expert]` conditions,
//!    then noisy rollouts of the final controllers (`demos.safetensors`).
//! 2. **Main comparison** (the paper's Figure 2): GCL from each `[main] inits` over `seeds` runs
//!    on the `[train] conditions`, and the relative-entropy IRL baseline on the same conditions
//!    with the same samples per iteration: its cost learned from samples of the fixed initial
//!    controllers, then re-optimized by the policy step; the task metric at the last step of
//!    noisy samples against the number of samples used, the demos' own value as reference.
//! 3. **Regularization ablation** (Appendix E): full, without lcr, without mono.
//! 4. **Generalization**: each learned cost re-optimized from the held-out starts, against the
//!    controllers learned during IOC on the training conditions.
//!
//! The run folder (`runs/NAME` by default) holds `experiment.toml` (the resolved settings), the
//! demos, one `gcl train` run folder per GCL run (resumed per iteration after a kill), a
//! `result.json` per finished unit (skipped when rerun), `results.json`, `results.md` and the
//! plots. `--markdown FILE` puts the tables between `<!-- experiment:NAME:begin/end -->` there.

pub mod config;
mod plots;
mod tables;

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use indicatif::MultiProgress;

use crate::error::{Context, Error, Result, bail};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::algorithm::TrajOptAlgorithm;
use crate::algorithm::gcl::config::TrainConfig;
use crate::algorithm::gcl::{Gcl, PolicyInit};
use crate::algorithm::optimize::{self, Init, OptimizeConfig, TaskInfo};
use crate::commands::experiment::config::{ExperimentConfig, Variant, reset_options};
use crate::cost::Cost;
use crate::cost::neural::NeuralCost;
use crate::report::plot::{self, PALETTE, Series};
use crate::report::table::Table;
use crate::run::{RunFolder, write_atomic, write_between_markers};
use crate::sample::SampleSet;
use crate::sampler::{Sampler, SamplerOptions};
use crate::stats::{Summary, paired_difference, paired_ratio};
use gymwire_bridge::zenoh_transport::ZenohOptions;
use gymwire_bridge::{Address, SpawnOptions, SpawnedServer};
use gymwire_proto::rollout::Trajectory;

use crate::commands::train::{Progress, Session, train};

/// What the command line sets.
pub struct ExperimentArgs<'a> {
    /// The experiment file (TOML, [`config::ExperimentConfig`]).
    pub config: &'a Path,
    /// The run folder (default `runs/NAME`, or `runs/NAME-tiny`).
    pub run_dir: Option<&'a Path>,
    /// Also write the tables into this Markdown file, between experiment markers.
    pub markdown: Option<&'a Path>,
    /// Every budget shrunk to seconds (the test suite's version of the command).
    pub tiny: bool,
    /// Print a JSON summary as the last line.
    pub json: bool,
    /// The zenoh network of a `zenoh:` env address (the `gcl` flags).
    pub zenoh: &'a ZenohOptions,
    /// Units (GCL runs, baselines) run at once; 0: [`default_jobs`]. A unit's result does not
    /// depend on it: every unit seeds its own rollouts and minibatches.
    pub jobs: usize,
}

/// Units at once by default: one per core, at most 4. A unit's own threads (per-condition
/// dynamics and policy steps, parallel rollouts) keep a core busy only part of the time (the
/// IOC steps are one thread), so one unit leaves most of a second core idle. The cap is a
/// guess, not measured: the one env server's Python steps take turns on the GIL.
pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()).min(4)
}

/// The task metric (and success rate) of one set of controllers.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
struct Score {
    /// Mean over conditions and noisy samples of the metric at the last step (JSON `null` where
    /// it is not a number).
    #[serde(deserialize_with = "nan_if_null")]
    samples: f64,
    /// Mean over conditions of the metric of the controllers' means (no noise); the demos have
    /// none.
    means: Option<f64>,
    /// Fraction of noisy samples that succeed, where the task has a success metric.
    success_samples: Option<f64>,
    /// Fraction of conditions whose mean controller succeeds.
    success_means: Option<f64>,
}

fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// What a unit of the experiment keeps (its `result.json`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct UnitResult {
    /// `gcl-zero-s0`, `relent-s1`, `no_lcr-demos-s0`, ...
    label: String,
    /// `(samples used, metric of noisy samples at the last step)`.
    curve: Vec<(f64, f64)>,
    /// The final controllers on the training conditions.
    score: Score,
    /// The learned cost re-optimized from the held-out starts.
    held_out: Option<Score>,
    /// Per baseline budget: `(budget in iterations, samples used, score after re-optimization)`.
    budgets: Vec<(usize, f64, Score)>,
    /// State-plane polylines of the final noisy samples (seed-0 runs, for the sketch).
    sketch: Vec<Vec<(f64, f64)>>,
    /// Learned cost per time step, mean over the demos and over the final samples; the true
    /// cost likewise where known.
    cost_along: Option<CostAlong>,
    seconds: f64,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct CostAlong {
    demos_learned: Vec<f64>,
    samples_learned: Vec<f64>,
    demos_true: Option<Vec<f64>>,
    samples_true: Option<Vec<f64>>,
}

/// The demonstrations' unit: their score and the time they took.
#[derive(Serialize, Deserialize)]
struct DemoUnit {
    score: Score,
    seconds: f64,
}

/// Noisy rollouts per training condition of the demonstrator's reference score.
const DEMONSTRATOR_SAMPLES: usize = 20;

/// Seed of those rollouts (apart from every unit's 0, 1, …).
const DEMONSTRATOR_SEED: u64 = 0xDE30;

/// Time and memory over every invocation of one experiment (`usage.json`): a resumed or
/// rerun experiment reports what the whole took, not what its last invocation did.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
struct Usage {
    /// Sum of the units' own times (demos, each run), seconds.
    compute_seconds: f64,
    /// Wall-clock time of the invocations, summed, seconds (units run at once overlap, so this
    /// is less than `compute_seconds` with `jobs` > 1).
    #[serde(default)]
    wall_seconds: f64,
    /// Units run at once by the last invocation.
    #[serde(default)]
    jobs: usize,
    /// Largest peak resident memory of the agent process over the invocations, bytes.
    peak_agent: Option<u64>,
    /// Likewise for the env server it spawned.
    peak_server: Option<u64>,
}

/// The experiment as it runs: settings, folders, the env address.
struct Experiment {
    cfg: ExperimentConfig,
    dir: PathBuf,
    address: String,
    demos: PathBuf,
    sketch: Option<[usize; 2]>,
    /// Units started, for the progress lines.
    units_done: AtomicUsize,
    started: Instant,
    /// Sum of the units' times (see [`Usage`]).
    compute_seconds: f64,
    zenoh: ZenohOptions,
    /// The per-unit progress bars (one per running unit).
    bars: MultiProgress,
}

/// `gcl experiment`: the whole experiment, resumed unit by unit; tables to stdout, the run
/// folder and `markdown`.
pub fn run_experiment(a: &ExperimentArgs<'_>) -> Result<()> {
    let started = Instant::now();
    let mut cfg = ExperimentConfig::load(a.config)?;
    if a.tiny {
        shrink(&mut cfg);
    }
    let dir = match a.run_dir {
        Some(d) => d.to_path_buf(),
        None => PathBuf::from("runs").join(if a.tiny { format!("{}-tiny", cfg.name) } else { cfg.name.clone() }),
    };
    // Compared as settings, not as text: a run folder written before a setting existed holds
    // the same experiment when the new setting is at its default.
    RunFolder::create(&dir)?.settings_file("experiment.toml", &cfg)?;

    // One server for the whole experiment: every GCL run reconnects to it.
    let server = match gymwire_bridge::Address::parse(&cfg.env).map_err(|e| Error::InvalidArgument(e.to_string()))? {
        Address::Spawn { env_id } => {
            eprintln!("gcl experiment: starting gymwire-serve {env_id}");
            let opts = SpawnOptions { max_num_envs: Some(cfg.parallel.max(1) as u32), ..SpawnOptions::default() };
            Some(SpawnedServer::start(&env_id, &opts)?)
        }
        _ => None,
    };
    let address = server.as_ref().map_or_else(|| cfg.env.clone(), |s| format!("grpc://{}", s.authority()));
    let sketch = sketch_axes(&cfg);
    let mut x = Experiment {
        demos: dir.join("demos.safetensors"),
        cfg,
        dir,
        address,
        sketch,
        units_done: AtomicUsize::new(0),
        started,
        compute_seconds: 0.0,
        zenoh: a.zenoh.clone(),
        bars: MultiProgress::new(),
    };
    let jobs = if a.jobs == 0 { default_jobs() } else { a.jobs };

    let demo_score = x.demos()?;
    let demonstrator = x.demonstrator()?;
    let (main, ablation) = x.units(jobs)?;
    let tables = Tables { demo: demo_score, demonstrator, main, ablation };
    let seconds = started.elapsed().as_secs_f64();
    let saved: Usage = std::fs::read_to_string(x.dir.join("usage.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let max = |a: Option<u64>, b: Option<u64>| a.max(b);
    let usage = Usage {
        compute_seconds: x.compute_seconds,
        wall_seconds: saved.wall_seconds + started.elapsed().as_secs_f64(),
        jobs,
        peak_agent: max(saved.peak_agent, gymwire_bridge::spawn::peak_rss_of("/proc/self/status")),
        peak_server: max(saved.peak_server, server.as_ref().and_then(SpawnedServer::peak_rss_bytes)),
    };
    write_atomic(&x.dir.join("usage.json"), serde_json::to_string(&usage)?.as_bytes())?;
    let md = x.markdown(&tables, &usage, a);
    write_atomic(&x.dir.join("results.md"), md.as_bytes())?;
    // The frames are rendered through the server, so it stops only after the plots.
    x.plots(&tables)?;
    drop(server);
    let summary = x.summary_json(&tables, seconds, &usage);
    write_atomic(&x.dir.join("results.json"), format!("{summary:#}\n").as_bytes())?;
    if let Some(path) = a.markdown {
        write_between_markers(path, &format!("experiment:{}", x.cfg.name), &md)?;
    }
    println!("{md}");
    println!("run folder {}; {seconds:.0} s", x.dir.display());
    if a.json {
        println!("{summary}");
    }
    Ok(())
}

/// The test suite's budget: one seed, two iterations of 20 steps, a handful of IOC steps; the
/// structure (every method, arm, held-out start) stays.
fn shrink(c: &mut ExperimentConfig) {
    let horizon = Some(20);
    c.expert.iterations = 2;
    c.expert.conditions = c.train.conditions.clone();
    c.expert.demos = c.train.conditions.len().max(1) + 1;
    c.train.iterations = 2;
    c.train.horizon = horizon;
    c.train.ioc.steps = 5;
    c.main.seeds = 1;
    c.main.baseline_budgets = if c.main.baseline_budgets.is_empty() { Vec::new() } else { vec![1, 2] };
    c.main.reoptimize_iterations = 1;
    c.ablation.seeds = 1;
    c.generalization.held_out.truncate(2);
    c.generalization.reoptimize_iterations = 1;
}

/// The two state entries the trajectory sketch plots, by task.
fn sketch_axes(c: &ExperimentConfig) -> Option<[usize; 2]> {
    match c.sketch.as_slice() {
        [a, b] => Some([*a, *b]),
        _ => None,
    }
}

impl Experiment {
    fn progress(&self, what: &str) {
        let n = self.units_done.fetch_add(1, Ordering::Relaxed) + 1;
        let line =
            format!("gcl experiment {}: [{n}] {what} ({:.0} s)", self.cfg.name, self.started.elapsed().as_secs_f64());
        if self.bars.is_hidden() {
            eprintln!("{line}");
        } else {
            self.bars.suspend(|| eprintln!("{line}"));
        }
    }

    fn sampler(&self) -> Result<Sampler> {
        let opts = SamplerOptions { parallel: self.cfg.parallel, zenoh: self.zenoh.clone(), ..Default::default() };
        Sampler::connect(&self.address, &opts)
    }

    /// The demonstrations (made once) and their own score on the training conditions
    /// (`demos_score.json`, written with them).
    fn demos(&mut self) -> Result<Score> {
        let score_path = self.dir.join("demos_score.json");
        if self.demos.exists()
            && let Ok(text) = std::fs::read_to_string(&score_path)
        {
            let d: DemoUnit =
                serde_json::from_str(&text).with_context(|| format!("reading {}", score_path.display()))?;
            self.compute_seconds += d.seconds;
            return Ok(d.score);
        }
        self.progress("expert demonstrations under the true cost");
        let started = Instant::now();
        let e = &self.cfg.expert;
        let mut oc = e.optimize_config();
        oc.horizon = self.cfg.train.horizon;
        let mut sampler = self.sampler()?;
        let n = if oc.conditions.is_empty() {
            let (dx, du) = sampler.dims();
            TaskInfo::new(sampler.spec(), dx, du, &oc)?.conditions.len()
        } else {
            oc.conditions.len()
        };
        let created_by = format!("gcl experiment {} (gcl {})", self.cfg.name, env!("CARGO_PKG_VERSION"));
        let (d, trajs) =
            crate::commands::demo::expert_demos_from(&mut sampler, &oc, e.restarts, &e.per_condition(n), created_by)?;
        // The demos' metric at their last step, on the training conditions (all demos where none
        // is on them).
        let on_train: Vec<&Vec<Trajectory>> = d
            .conditions
            .iter()
            .zip(&trajs)
            .filter(|(c, _)| self.cfg.train.conditions.contains(c))
            .map(|p| p.1)
            .collect();
        let pick: Vec<Vec<Trajectory>> =
            if on_train.is_empty() { trajs.clone() } else { on_train.into_iter().cloned().collect() };
        let (dx, du) = sampler.dims();
        let task = TaskInfo::new(sampler.spec(), dx, du, &oc)?;
        let metric = |name: &str| {
            optimize::metric_means(&TaskInfo { metrics: vec![name.to_string()], ..task.clone() }, &pick)
                .first()
                .map(|p| p.1)
        };
        let score = Score {
            samples: metric(&self.cfg.metric).unwrap_or(f64::NAN),
            means: None,
            success_samples: (!self.cfg.success.is_empty()).then(|| metric(&self.cfg.success)).flatten(),
            success_means: None,
        };
        d.save(&self.demos).with_context(|| format!("writing {}", self.demos.display()))?;
        let unit = DemoUnit { score, seconds: started.elapsed().as_secs_f64() };
        self.compute_seconds += unit.seconds;
        write_atomic(&self.dir.join("demos_score.json"), serde_json::to_string(&unit)?.as_bytes())?;
        eprintln!(
            "gcl experiment: {} demonstrations, {} {:.4} at the last step",
            d.len(),
            self.cfg.metric,
            score.samples
        );
        Ok(score)
    }

    /// The demonstrator's own controllers (saved with the demos) on the training conditions,
    /// scored like a GCL unit but over [`DEMONSTRATOR_SAMPLES`] noisy rollouts per condition
    /// (`demonstrator_score.json`). The demos are a handful of draws from it: on Nav2D's
    /// training conditions five demos end 0.267 from the goal where their controllers expect
    /// 0.42, so a target stated against the demos alone is partly a statement about luck.
    /// `None` where the demos file lacks a training condition's controller.
    fn demonstrator(&mut self) -> Result<Option<Score>> {
        let path = self.dir.join("demonstrator_score.json");
        if let Ok(text) = std::fs::read_to_string(&path) {
            let d: DemoUnit = serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))?;
            self.compute_seconds += d.seconds;
            return Ok(Some(d.score));
        }
        let demos =
            crate::io::demos::Demos::load(&self.demos).with_context(|| format!("reading {}", self.demos.display()))?;
        let started = Instant::now();
        let mut sampler = self.sampler()?;
        let (dx, du) = sampler.dims();
        let oc = OptimizeConfig {
            conditions: self.cfg.train.conditions.clone(),
            horizon: self.cfg.train.horizon,
            ..OptimizeConfig::default()
        };
        let task = TaskInfo::new(sampler.spec(), dx, du, &oc)?;
        let Some(policies) = task
            .conditions
            .iter()
            .map(|m| demos.conditions.iter().position(|c| c == m).map(|i| &demos.controllers[i]))
            .collect::<Option<Vec<_>>>()
        else {
            return Ok(None);
        };
        self.progress("the demonstrator's controllers on the training conditions");
        let (score, _) = self.score_n(&mut sampler, &task, &policies, DEMONSTRATOR_SEED, DEMONSTRATOR_SAMPLES)?;
        let unit = DemoUnit { score, seconds: started.elapsed().as_secs_f64() };
        self.compute_seconds += unit.seconds;
        write_atomic(&self.dir.join("demonstrator_score.json"), serde_json::to_string(&unit)?.as_bytes())?;
        Ok(Some(score))
    }

    fn train_config(&self, init: PolicyInit, seed: u64, variant: Variant) -> TrainConfig {
        let mut t = variant.apply(&self.cfg.train);
        t.env = self.address.clone();
        t.demos = std::path::absolute(&self.demos).unwrap_or_else(|_| self.demos.clone());
        t.init = init;
        t.seed = seed;
        t.parallel = self.cfg.parallel;
        t
    }

    fn load_unit(path: &Path) -> Option<UnitResult> {
        serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
    }

    fn save_unit(dir: &Path, r: &UnitResult) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        write_atomic(&dir.join("result.json"), serde_json::to_string(r)?.as_bytes())?;
        Ok(())
    }

    /// One GCL run into `sub/label`, with its score, curve and (with held-out starts) the
    /// re-optimized cost from them.
    fn gcl_run(&self, sub: &str, init: PolicyInit, seed: u64, variant: Variant) -> Result<UnitResult> {
        let label =
            format!("{}-{}-s{seed}", if variant == Variant::Full { "gcl" } else { variant.name() }, init_name(init));
        let dir = self.dir.join(sub).join(&label);
        if let Some(r) = Self::load_unit(&dir.join("result.json")) {
            if seed == 0 && sub == "main" && !dir.join("frame.png").exists() {
                // A unit finished before frames were rendered: its checkpoint has the controllers.
                let t = train(&self.train_config(init, seed, variant), &dir.join("run"), Progress::Quiet, &self.zenoh)?;
                self.save_frame(&dir, &t.session.task, &t.gcl.algorithm.policies())?;
            }
            return Ok(r);
        }
        self.progress(&format!("{sub}/{label}"));
        let started = Instant::now();
        let t = train(
            &self.train_config(init, seed, variant),
            &dir.join("run"),
            Progress::Multi(&self.bars, &format!("{sub}/{label}")),
            &self.zenoh,
        )?;
        let mut session = t.session;
        let per_itr = (session.task.conditions.len() * session.config.run.samples_per_condition) as f64;
        let history = std::fs::read_to_string(dir.join("run/metrics.jsonl")).context("the run's metrics.jsonl")?;
        let mut curve: Vec<(f64, f64)> = history
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .enumerate()
            .filter_map(|(k, h)| h["metrics"][&self.cfg.metric].as_f64().map(|v| (k as f64 * per_itr, v)))
            .collect();
        let cost = t.gcl.cost();
        let policies = t.gcl.algorithm.policies();
        let (score, trajs) = self.score(&mut session.sampler, &session.task, &policies, seed)?;
        if score.samples.is_finite() {
            curve.push((t.gcl.iteration_count() as f64 * per_itr, score.samples));
        }
        let held_out = self.held_out(&mut session, &cost, seed)?;
        let keep_plots = seed == 0;
        if keep_plots && sub == "main" {
            self.save_frame(&dir, &session.task, &policies)?;
        }
        let r = UnitResult {
            label,
            curve,
            score,
            held_out,
            sketch: if keep_plots { self.sketch_lines(&trajs) } else { Vec::new() },
            cost_along: if keep_plots { Some(cost_along(&session, &cost, &trajs)?) } else { None },
            seconds: started.elapsed().as_secs_f64(),
            ..UnitResult::default()
        };
        Self::save_unit(&dir, &r)?;
        Ok(r)
    }

    /// The relative-entropy IRL baseline for one seed: the cost learned from samples of the
    /// fixed initial controllers (demos in the background set, importance weights as GCL's),
    /// re-optimized by the policy step after each budget.
    fn relent_run(&self, seed: u64) -> Result<UnitResult> {
        let label = format!("relent-s{seed}");
        let dir = self.dir.join("main").join(&label);
        if let Some(r) = Self::load_unit(&dir.join("result.json")) {
            return Ok(r);
        }
        self.progress(&format!("main/{label}"));
        let started = Instant::now();
        let train_cfg = self.train_config(PolicyInit::Zero, seed, Variant::Full);
        let mut session = Session::open(&train_cfg, &self.zenoh)?;
        let mut gcl = Gcl::new(&mut session.sampler, &session.task, &session.config, &session.demos)?;
        let per_itr = (session.task.conditions.len() * session.config.run.samples_per_condition) as f64;
        let mut budgets = self.cfg.main.baseline_budgets.clone();
        budgets.sort_unstable();
        budgets.dedup();
        let mut out = UnitResult { label, ..UnitResult::default() };
        let mut last_trajs = Vec::new();
        let mut last_cost = None;
        let mut last_policies = Vec::new();
        for &b in &budgets {
            while gcl.sampled_iterations() < b {
                let Session { sampler, task, config, demos, .. } = &mut session;
                gcl.fixed_sampling_iteration(sampler, task, config, demos, None)?;
            }
            let cost = gcl.cost();
            let alg = reoptimize(
                &mut session.sampler,
                &session.task,
                &cost,
                &session.config.run,
                self.cfg.main.reoptimize_iterations,
            )?;
            let (score, trajs) = self.score(&mut session.sampler, &session.task, &alg.policies(), seed)?;
            eprintln!(
                "  relent budget {b}: {} {:.4} (samples) {:.4} (means)",
                self.cfg.metric,
                score.samples,
                score.means.unwrap_or(f64::NAN)
            );
            out.budgets.push((b, b as f64 * per_itr, score));
            if score.samples.is_finite() {
                out.curve.push((b as f64 * per_itr, score.samples));
            }
            out.score = score;
            last_trajs = trajs;
            last_cost = Some(cost);
            last_policies = alg.policies().into_iter().cloned().collect::<Vec<_>>();
        }
        if let Some(cost) = &last_cost {
            out.held_out = self.held_out(&mut session, cost, seed)?;
            if seed == 0 {
                self.save_frame(&dir, &session.task, &last_policies.iter().collect::<Vec<_>>())?;
                out.sketch = self.sketch_lines(&last_trajs);
                out.cost_along = Some(cost_along(&session, cost, &last_trajs)?);
            }
        }
        out.seconds = started.elapsed().as_secs_f64();
        Self::save_unit(&dir, &out)?;
        Ok(out)
    }

    /// The learned cost re-optimized from the held-out starts, scored there.
    fn held_out(&self, session: &mut Session, cost: &NeuralCost, seed: u64) -> Result<Option<Score>> {
        let g = &self.cfg.generalization;
        if g.held_out.is_empty() {
            return Ok(None);
        }
        let mut task = session.task.clone();
        task.reset_options =
            g.held_out.iter().map(|t| reset_options(t).map_err(Error::InvalidArgument)).collect::<Result<Vec<_>>>()?;
        task.conditions = (0..task.reset_options.len()).collect();
        let alg = reoptimize(&mut session.sampler, &task, cost, &session.config.run, g.reoptimize_iterations)?;
        Ok(Some(self.score(&mut session.sampler, &task, &alg.policies(), seed)?.0))
    }

    /// Scores `policies`: 5 noisy samples and the mean of each, the metric at the last step.
    fn score(
        &self,
        sampler: &mut Sampler,
        task: &TaskInfo,
        policies: &[&crate::policy::LinearGaussianPolicy],
        seed: u64,
    ) -> Result<(Score, Vec<Vec<Trajectory>>)> {
        self.score_n(sampler, task, policies, seed, 5)
    }

    /// [`score`](Self::score) with `n` noisy samples per condition.
    fn score_n(
        &self,
        sampler: &mut Sampler,
        task: &TaskInfo,
        policies: &[&crate::policy::LinearGaussianPolicy],
        seed: u64,
        n: usize,
    ) -> Result<(Score, Vec<Vec<Trajectory>>)> {
        let noisy = optimize::sample_conditions(sampler, task, policies, n, seed, Some(u64::MAX - 1))?;
        let means = optimize::sample_conditions(sampler, task, policies, 1, seed, None)?;
        let metric = |trajs: &[Vec<Trajectory>], name: &str| -> Option<f64> {
            optimize::metric_means(&TaskInfo { metrics: vec![name.to_string()], ..task.clone() }, trajs)
                .first()
                .map(|p| p.1)
        };
        let success = (!self.cfg.success.is_empty()).then_some(self.cfg.success.as_str());
        let score = Score {
            samples: metric(&noisy, &self.cfg.metric).unwrap_or(f64::NAN),
            means: metric(&means, &self.cfg.metric),
            success_samples: success.and_then(|s| metric(&noisy, s)),
            success_means: success.and_then(|s| metric(&means, s)),
        };
        Ok((score, noisy))
    }

    /// `dir/frame.png`: the last frame of the first condition's controller mean, where the env
    /// renders `rgb_array` (MuJoCo headless through EGL, the native envs' own raster).
    fn save_frame(&self, dir: &Path, task: &TaskInfo, policies: &[&crate::policy::LinearGaussianPolicy]) -> Result<()> {
        let Some(p) = policies.first() else { return Ok(()) };
        if let Some(frame) = self.render_final(task, p, 0)? {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            write_atomic(&dir.join("frame.png"), &frame.to_png().context("encoding a PNG")?)?;
        }
        Ok(())
    }

    /// Runs `policy`'s mean from condition `m` of `task` on an env opened with
    /// `render_mode = "rgb_array"` and returns the last frame; `None` where the env has no such
    /// mode.
    fn render_final(
        &self,
        task: &TaskInfo,
        policy: &crate::policy::LinearGaussianPolicy,
        m: usize,
    ) -> Result<Option<plot::Canvas>> {
        use gymwire_proto::Env;
        let mode = Some("rgb_array");
        let mut env: Box<dyn Env> = match Address::parse(&self.address)
            .map_err(|e| Error::InvalidArgument(e.to_string()))?
        {
            Address::Local { env_id } => {
                let registry = gymwire_envs::registry();
                let probe = registry.make(&env_id, None)?;
                if !probe.spec().render_modes.iter().any(|r| r == "rgb_array") {
                    return Ok(None);
                }
                registry.make(&env_id, mode)?
            }
            a @ (Address::Grpc { .. } | Address::Framed { .. }) => {
                let opts = gymwire_bridge::OpenOptions {
                    render_mode: mode.map(String::from),
                    ..gymwire_bridge::OpenOptions::env("")
                };
                let config = gymwire_bridge::ClientConfig::from_env()?;
                let env = match &a {
                    Address::Framed { endpoint } => gymwire_bridge::RemoteEnv::connect_framed(endpoint, &opts, config),
                    _ => gymwire_bridge::RemoteEnv::connect(&a.to_string(), &opts, config),
                };
                match env {
                    Ok(e) => Box::new(e),
                    // A server whose env cannot render refuses the mode at open.
                    Err(e) if e.to_string().contains("render_mode") => return Ok(None),
                    Err(e) => return Err(e.into()),
                }
            }
            Address::Spawn { .. } => bail!("internal: the experiment's address is resolved before rendering"),
            // Frames over zenoh would need a render-mode session through the bridge; not wired
            // yet, so a zenoh experiment has its tables and plots but no frames.
            Address::Zenoh { .. } => return Ok(None),
            // dm_env_rpc has no render call.
            Address::DmEnv { .. } => return Ok(None),
        };
        let spec = gymwire_proto::rollout::RolloutSpec {
            reset_seed: Some(optimize::derive_seed(self.cfg.train.seed, &[1, m as u64])),
            reset_options: task.reset_options[m].clone(),
            noise: gymwire_proto::rollout::Noise::Zero,
        };
        gymwire_proto::rollout::rollout(env.as_mut(), &policy.to_controller()?, &spec, task.horizon)?;
        let frame = env.render()?;
        env.close();
        let (shape, rgb) = (frame.shape().to_vec(), frame.as_slice::<u8>().map(<[u8]>::to_vec));
        Ok(match (shape.as_slice(), rgb) {
            ([h, w, 3], Some(rgb)) => plot::Canvas::from_rgb(*w as u32, *h as u32, rgb),
            _ => None,
        })
    }

    fn sketch_lines(&self, trajs: &[Vec<Trajectory>]) -> Vec<Vec<(f64, f64)>> {
        let Some([i, j]) = self.sketch else { return Vec::new() };
        trajs
            .iter()
            .flatten()
            .map(|t| {
                let dx = t.states.len() / (t.length + 1).max(1);
                t.states.chunks(dx.max(1)).filter(|x| x.len() > i.max(j)).map(|x| (x[i], x[j])).collect()
            })
            .collect()
    }

    /// Every unit of the main comparison and the ablation, `jobs` at once: the main
    /// comparison's GCL runs and baselines, then the ablation's variants (its `full` runs are
    /// the main comparison's). Units are started in that order; after a failure no new one
    /// starts, the running ones finish (and are saved for the resume), and the first failure
    /// in unit order is the error.
    fn units(&mut self, jobs: usize) -> Result<(MainResults, Ablation)> {
        let (main, ab) = (self.cfg.main.clone(), self.cfg.ablation.clone());
        let mut units = Vec::new();
        for &init in &main.inits {
            units.extend((0..main.seeds as u64).map(|seed| Unit::Gcl {
                sub: "main",
                init,
                seed,
                variant: Variant::Full,
            }));
        }
        if !main.baseline_budgets.is_empty() {
            units.extend((0..main.seeds as u64).map(|seed| Unit::Relent { seed }));
        }
        // The main comparison's run of (init, seed), the ablation's `full` variant reuses.
        let reused = |init: PolicyInit, seed: u64| {
            let i = main.inits.iter().position(|&i| i == init)?;
            (seed < main.seeds as u64).then(|| i * main.seeds + seed as usize)
        };
        let mut table = Vec::new();
        for &variant in &ab.variants {
            for &init in &ab.inits {
                let mut at = Vec::new();
                for seed in 0..ab.seeds as u64 {
                    match reused(init, seed).filter(|_| variant == Variant::Full) {
                        Some(i) => at.push(i),
                        None => {
                            at.push(units.len());
                            units.push(Unit::Gcl { sub: "ablation", init, seed, variant });
                        }
                    }
                }
                table.push((variant, init, at));
            }
        }
        let mut results = self.run_units(&units, jobs)?;
        let ablation =
            table.into_iter().map(|(v, i, at)| (v, i, at.into_iter().map(|k| results[k].clone()).collect())).collect();
        let n_gcl = main.inits.len() * main.seeds;
        let relent = results
            .split_off(n_gcl)
            .into_iter()
            .take(if main.baseline_budgets.is_empty() { 0 } else { main.seeds })
            .collect();
        let mut it = results.into_iter();
        let gcl = main.inits.iter().map(|&init| (init, it.by_ref().take(main.seeds).collect())).collect();
        Ok((MainResults { gcl, relent }, ablation))
    }

    /// Runs `units` on `jobs` threads (see [`units`](Self::units)); their results in order.
    fn run_units(&mut self, units: &[Unit], jobs: usize) -> Result<Vec<UnitResult>> {
        let next = AtomicUsize::new(0);
        let failed = AtomicBool::new(false);
        let slots: Vec<Mutex<Option<Result<UnitResult>>>> = units.iter().map(|_| Mutex::new(None)).collect();
        let this = &*self;
        std::thread::scope(|s| {
            for _ in 0..jobs.clamp(1, units.len().max(1)) {
                s.spawn(|| {
                    while !failed.load(Ordering::Relaxed) {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(&unit) = units.get(i) else { break };
                        let r = match unit {
                            Unit::Gcl { sub, init, seed, variant } => this.gcl_run(sub, init, seed, variant),
                            Unit::Relent { seed } => this.relent_run(seed),
                        };
                        failed.fetch_or(r.is_err(), Ordering::Relaxed);
                        *slots[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
                    }
                });
            }
        });
        let mut out = Vec::with_capacity(units.len());
        for slot in slots {
            match slot.into_inner().unwrap_or_else(|e| e.into_inner()) {
                Some(r) => {
                    let r = r?;
                    self.compute_seconds += r.seconds;
                    out.push(r);
                }
                // Units are started in order, so an unstarted one follows a failed one.
                None => bail!("internal: an experiment unit was not run and no earlier one failed"),
            }
        }
        Ok(out)
    }
}

/// One unit of the experiment: a GCL run into `sub/LABEL`, or a relative-entropy IRL baseline.
#[derive(Clone, Copy, Debug)]
enum Unit {
    Gcl { sub: &'static str, init: PolicyInit, seed: u64, variant: Variant },
    Relent { seed: u64 },
}

/// The ablation's arms: variant, init and the runs of each seed.
type Ablation = Vec<(Variant, PolicyInit, Vec<UnitResult>)>;

struct MainResults {
    gcl: Vec<(PolicyInit, Vec<UnitResult>)>,
    relent: Vec<UnitResult>,
}

struct Tables {
    demo: Score,
    /// The demos' controllers over many rollouts (see `Experiment::demonstrator`).
    demonstrator: Option<Score>,
    main: MainResults,
    ablation: Ablation,
}

/// The policy step alone under `cost`, from zero-mean controllers, for `iterations`.
fn reoptimize(
    sampler: &mut Sampler,
    task: &TaskInfo,
    cost: &NeuralCost,
    run: &OptimizeConfig,
    iterations: usize,
) -> Result<TrajOptAlgorithm> {
    let config = OptimizeConfig { init: Init::Zero, iterations, ..run.clone() };
    let mut alg = TrajOptAlgorithm::new(config.algorithm, optimize::initial_policies(sampler, task, &config)?)?;
    optimize::run(sampler, task, &mut alg, cost, &config, |_, _| Ok(()))?;
    Ok(alg)
}

/// Mean per time step of the learned (and true) cost along the demos and along `trajs`.
fn cost_along(session: &Session, cost: &NeuralCost, trajs: &[Vec<Trajectory>]) -> Result<CostAlong> {
    let sets = crate::algorithm::gcl::sample_sets(trajs, session.config.run.action_model)?;
    let demos = std::slice::from_ref(&session.demos.samples);
    let along = |c: &dyn Cost, sets: &[SampleSet]| -> Result<Vec<f64>> {
        let mut sum: Vec<f64> = Vec::new();
        let mut n = 0usize;
        for s in sets {
            for d in c.eval_samples(s)? {
                if sum.is_empty() {
                    sum = vec![0.0; d.l.len()];
                }
                for (a, b) in sum.iter_mut().zip(&d.l) {
                    *a += b;
                }
                n += 1;
            }
        }
        Ok(sum.into_iter().map(|v| v / n.max(1) as f64).collect())
    };
    let truth = session.true_cost.as_deref();
    Ok(CostAlong {
        demos_learned: along(cost, demos)?,
        samples_learned: along(cost, &sets)?,
        demos_true: truth.map(|c| along(c, demos)).transpose()?,
        samples_true: truth.map(|c| along(c, &sets)).transpose()?,
    })
}

impl Experiment {
    fn summary_json(&self, t: &Tables, seconds: f64, usage: &Usage) -> serde_json::Value {
        json!({
            "name": self.cfg.name, "metric": self.cfg.metric, "seconds": seconds,
            "compute_seconds": usage.compute_seconds, "wall_seconds": usage.wall_seconds, "jobs": usage.jobs,
            "peak_rss_bytes": {"agent": usage.peak_agent, "server": usage.peak_server},
            "demos": t.demo,
            "demonstrator": t.demonstrator,
            "main": {
                "gcl": t.main.gcl.iter().map(|(i, r)| json!({"init": init_name(*i), "runs": r})).collect::<Vec<_>>(),
                "relent": t.main.relent,
            },
            "ablation": t.ablation.iter().map(|(v, i, r)| json!({"variant": v.name(), "init": init_name(*i), "runs": r})).collect::<Vec<_>>(),
        })
    }
}

fn init_name(i: PolicyInit) -> &'static str {
    match i {
        PolicyInit::Zero => "zero",
        PolicyInit::Lqr => "lqr",
        PolicyInit::Demos => "demos",
    }
}

fn method_name(i: PolicyInit) -> &'static str {
    match i {
        PolicyInit::Zero => "GCL, random init",
        PolicyInit::Lqr => "GCL, LQR init",
        PolicyInit::Demos => "GCL, demo init",
    }
}

fn mean(v: &[f64]) -> f64 {
    Summary::of(v).mean
}

fn sd(v: &[f64]) -> f64 {
    let s = Summary::of(v);
    if s.n < 2 { 0.0 } else { s.sd }
}

fn pm(v: &[f64]) -> String {
    if v.len() > 1 { format!("{:.4} ± {:.4}", mean(v), sd(v)) } else { format!("{:.4}", mean(v)) }
}

fn pct(v: &[Option<f64>]) -> String {
    let f: Vec<f64> = v.iter().flatten().copied().collect();
    if f.is_empty() { "—".into() } else { format!("{:.0}%", 100.0 * mean(&f)) }
}

/// The value of a curve at `x` samples: the last point at or before it.
fn at(curve: &[(f64, f64)], x: f64) -> f64 {
    curve.iter().rev().find(|p| p.0 <= x + 1e-9).map_or(f64::NAN, |p| p.1)
}

/// A finished experiment made up in memory: two GCL arms and RelEnt over two seeds, an
/// ablation arm, held-out scores; what the tables and plots are tested on.
#[cfg(test)]
pub(super) mod fixture {
    use super::*;

    /// The experiment, with a demos file of one demo on a condition it does not train (so that
    /// no frame needs rendering through a server).
    pub(super) fn experiment(dir: &Path) -> Experiment {
        let (t, dx, du) = (3, 4, 2);
        std::fs::create_dir_all(dir).unwrap();
        let demos = crate::io::demos::Demos {
            env_id: "PointMass-v0".into(),
            horizon: t,
            dx,
            du,
            conditions: vec![7],
            task: serde_json::Map::new(),
            states: (0..(t + 1) * dx).map(|i| 1.0 - i as f64 * 0.05).collect(),
            actions: vec![0.1; t * du],
            commanded: vec![0.1; t * du],
            rewards: vec![-1.0; t],
            noise: vec![0.0; t * du],
            condition: vec![0],
            controllers: vec![crate::policy::LinearGaussianPolicy::constant(t, dx, &[0.0; 2], 0.1).unwrap()],
            created_by: "fixture".into(),
        };
        demos.save(&dir.join("demos.safetensors")).unwrap();
        let mut cfg = ExperimentConfig { name: "fixture".into(), metric: "distance".into(), ..Default::default() };
        cfg.train.conditions = vec![0, 1];
        cfg.train.samples_per_condition = 5;
        cfg.main.seeds = 2;
        cfg.main.baseline_budgets = vec![1, 2];
        Experiment {
            cfg,
            dir: dir.to_path_buf(),
            address: "local:PointMass-v0".into(),
            demos: dir.join("demos.safetensors"),
            sketch: Some([0, 1]),
            units_done: AtomicUsize::new(0),
            started: Instant::now(),
            compute_seconds: 12.0,
            zenoh: ZenohOptions::default(),
            bars: MultiProgress::new(),
        }
    }

    fn score(v: f64) -> Score {
        Score { samples: v, means: Some(v * 0.9), success_samples: None, success_means: None }
    }

    pub(super) fn unit(label: &str, seed: u64, final_metric: f64) -> UnitResult {
        let s = seed as f64 * 0.01;
        UnitResult {
            label: format!("{label}-s{seed}"),
            curve: vec![(10.0, 1.0 + s), (20.0, 0.5 + s), (30.0, final_metric + s)],
            score: score(final_metric + s),
            held_out: Some(score(2.0 * final_metric + s)),
            budgets: vec![(1, 10.0, score(0.8 + s)), (2, 20.0, score(0.6 + s))],
            sketch: vec![vec![(1.0, 1.0), (0.5, 0.4 + s), (0.0, 0.1)]],
            cost_along: Some(CostAlong {
                demos_learned: vec![3.0, 2.0, 1.0],
                samples_learned: vec![4.0, 2.5, 1.5],
                demos_true: Some(vec![2.0, 1.0, 0.5]),
                samples_true: None,
            }),
            seconds: 1.0,
        }
    }

    pub(super) fn tables() -> Tables {
        let runs = |label: &str, m: f64| (0..2).map(|s| unit(label, s, m)).collect::<Vec<_>>();
        Tables {
            demo: score(0.05),
            demonstrator: Some(score(0.04)),
            main: MainResults {
                gcl: vec![(PolicyInit::Zero, runs("gcl-zero", 0.1)), (PolicyInit::Demos, runs("gcl-demos", 0.08))],
                relent: runs("relent", 0.4),
            },
            ablation: vec![(Variant::NoLcr, PolicyInit::Zero, runs("no_lcr-zero", 0.2))],
        }
    }
}
