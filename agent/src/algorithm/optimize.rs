//! The policy step on its own (`gcl optimize`, `gcl demos`): GPS-style trajectory optimization
//! of one controller per condition against a known cost, with samples from a [`Sampler`].
//!
//! Each iteration draws `samples_per_condition` rollouts from every condition's controller
//! (noise and reset seeds derived from the run's seed, so a run is reproducible), then runs one
//! [`TrajOptAlgorithm::iteration`]. The task metric is the mean over the samples of each
//! metric the env reports in the last step's `info` (e.g. `distance`, `inserted`).

use gymwire_proto::rollout::{Noise, RolloutSpec, Trajectory};
use gymwire_proto::{Dict, EnvSpec, Value};
use serde::Serialize;
use serde_json::Value as Json;

use crate::algorithm::{AlgorithmConfig, ConditionReport, TrajOptAlgorithm};
use crate::cost::Cost;
use crate::error::{Error, Result};
use crate::policy::{InitLqrConfig, LinearGaussianPolicy};
use crate::sample::SampleSet;
use crate::sampler::Sampler;

/// How the first controller of each condition is made.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// GPS `init_lqr`: LQR holding the start state under guessed position-velocity dynamics.
    Lqr,
    /// Zero gains and bias, noise `init_var·I` (GPS's zero-mean exploration).
    Zero,
}

/// Which actions the dynamics are fitted to and the cost charges.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionModel {
    /// What the env applied (clipped into the action Box): the physics exactly, but a
    /// controller that asks for more than the Box allows is told it gets it.
    Applied,
    /// What the controller commanded: the clipping becomes part of the fitted dynamics (a
    /// commanded torque beyond the limit has no further effect) and the action cost charges the
    /// whole command, so the LQR learns to stay inside the Box.
    Commanded,
}

/// Settings of a run.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimizeConfig {
    /// The env's condition numbers to optimize; empty for all it declares.
    pub conditions: Vec<usize>,
    /// Iterations.
    pub iterations: usize,
    /// Rollouts per condition and iteration (5 in the paper).
    pub samples_per_condition: usize,
    /// Steps per rollout; `None` for the env's time limit.
    pub horizon: Option<usize>,
    /// Seed of the noise and of the resets.
    pub seed: u64,
    /// Initial controllers.
    pub init: Init,
    /// Actions the dynamics fit and the cost use.
    pub action_model: ActionModel,
    /// Initial action variance; `None`: `(0.3 · half-range)²` of the action Box, per dimension
    /// the smallest.
    pub init_var: Option<f64>,
    /// The loop's settings.
    pub algorithm: AlgorithmConfig,
}

impl Default for OptimizeConfig {
    fn default() -> Self {
        OptimizeConfig {
            conditions: Vec::new(),
            iterations: 10,
            samples_per_condition: 5,
            horizon: None,
            seed: 0,
            init: Init::Zero,
            action_model: ActionModel::Applied,
            init_var: None,
            algorithm: AlgorithmConfig::default(),
        }
    }
}

/// What the run knows about the task, from the handshake.
#[derive(Clone, Debug)]
pub struct TaskInfo {
    /// Env id.
    pub env_id: String,
    /// dX
    pub dx: usize,
    /// dU
    pub du: usize,
    /// T
    pub horizon: usize,
    /// The env's condition numbers run.
    pub conditions: Vec<usize>,
    /// Reset options of each run condition.
    pub reset_options: Vec<Dict>,
    /// Metric names from the metadata.
    pub metrics: Vec<String>,
    /// Seconds per step.
    pub dt: f64,
    /// The true cost the env describes in its handshake, if it does.
    pub cost: Option<gymwire_proto::CostSpec>,
}

impl TaskInfo {
    /// Reads the conditions, metrics, horizon and cost from `spec`, checking `config.conditions`.
    pub fn new(spec: &EnvSpec, dx: usize, du: usize, config: &OptimizeConfig) -> Result<TaskInfo> {
        let bad = |reason: String| Error::UnsupportedEnv { env_id: spec.id.clone(), reason };
        let meta = crate::cost::task_description(spec);
        let declared = match meta.get("conditions") {
            Some(Json::Array(a)) => a.len(),
            Some(Json::Object(o)) => o.get("count").and_then(Json::as_u64).unwrap_or(0) as usize,
            _ => 0,
        };
        if declared == 0 {
            return Err(bad("its metadata declares no \"conditions\"; the policy step optimizes one controller per \
                 named initial condition (reset option \"condition\")"
                .into()));
        }
        let conditions = if config.conditions.is_empty() { (0..declared).collect() } else { config.conditions.clone() };
        if let Some(c) = conditions.iter().find(|&&c| c >= declared) {
            return Err(bad(format!("condition {c} does not exist; the env declares conditions 0..{declared}")));
        }
        let horizon = match (config.horizon, spec.max_episode_steps) {
            (Some(h), Some(limit)) if h > limit as usize => {
                return Err(bad(format!("horizon {h} exceeds the env's time limit of {limit} steps")));
            }
            (Some(0), _) => return Err(Error::InvalidArgument("horizon must be ≥ 1".into())),
            (Some(h), _) => h,
            (None, Some(limit)) => limit as usize,
            (None, None) => {
                return Err(bad("it has no time limit; pass the horizon (--horizon T)".into()));
            }
        };
        let metrics = match (meta.get("metrics"), meta.get("metric")) {
            (Some(Json::Array(a)), _) => {
                a.iter().filter_map(|m| m.get("name").and_then(Json::as_str).map(str::to_string)).collect()
            }
            (_, Some(Json::String(s))) => vec![s.clone()],
            _ => Vec::new(),
        };
        let reset_options = conditions.iter().map(|&c| Dict::new().with("condition", Value::i64(c as i64))).collect();
        let cost = crate::cost::cost_spec(spec).ok();
        Ok(TaskInfo { env_id: spec.id.clone(), dx, du, horizon, conditions, reset_options, metrics, dt: spec.dt, cost })
    }
}

/// One iteration's summary, across conditions.
#[derive(Clone, Debug, Serialize)]
pub struct IterationSummary {
    /// 0-based iteration.
    pub iteration: usize,
    /// Mean over conditions of the mean sample cost.
    pub cost: f64,
    /// Mean over conditions of `KL(p_new ‖ p_old)`.
    pub kl: f64,
    /// Mean over conditions of the KL target.
    pub kl_target: f64,
    /// Mean over conditions of `step_mult`.
    pub step_mult: f64,
    /// Mean over samples of each metric at the last step, `(name, value)` (a JSON object).
    #[serde(serialize_with = "crate::run::named_values")]
    pub metrics: Vec<(String, f64)>,
    /// Fraction of commanded action entries the env's action Box clipped: where it is large the
    /// fitted linear dynamics cannot predict what the controller asks for.
    pub clipped: f64,
    /// Per condition.
    pub conditions: Vec<ConditionReport>,
}

/// A stable 64-bit mix of the run seed and indices (splitmix64), so that every rollout's seed
/// differs and is reproducible.
pub fn derive_seed(seed: u64, parts: &[u64]) -> u64 {
    let mut z = seed;
    for &p in parts {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15 ^ p.wrapping_mul(0xBF58_476D_1CE4_E5B9));
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
    }
    z
}

/// Draws `n` rollouts per condition from `policies[m]`; returns them grouped by condition.
/// `stream` separates the noise of different uses (iteration number, evaluation, demos);
/// `None` runs the controllers' means (`ε = 0`).
pub fn sample_conditions(
    sampler: &mut Sampler,
    task: &TaskInfo,
    policies: &[&LinearGaussianPolicy],
    n: usize,
    seed: u64,
    stream: Option<u64>,
) -> Result<Vec<Vec<Trajectory>>> {
    let controllers = policies.iter().map(|p| p.to_controller()).collect::<Result<Vec<_>>>()?;
    let mut batch = Vec::with_capacity(policies.len() * n);
    for (m, c) in controllers.iter().enumerate() {
        for i in 0..n {
            let spec = RolloutSpec {
                reset_seed: Some(derive_seed(seed, &[1, m as u64])),
                reset_options: task.reset_options[m].clone(),
                noise: match stream {
                    Some(stream) => Noise::Seed(derive_seed(seed, &[2, stream, m as u64, i as u64])),
                    None => Noise::Zero,
                },
            };
            batch.push((c, spec));
        }
    }
    let mut trajs = sampler.sample(task.horizon, &batch)?.into_iter();
    Ok((0..policies.len()).map(|_| trajs.by_ref().take(n).collect()).collect())
}

/// Fraction of action entries whose applied value differs from the commanded one.
pub fn clipped_fraction(trajs: &[Vec<Trajectory>]) -> f64 {
    let (mut clipped, mut total) = (0usize, 0usize);
    for t in trajs.iter().flatten() {
        total += t.commanded_actions.len();
        // Applied actions are also cast to the Box's dtype; a float32 rounding is not a clip.
        clipped += t
            .commanded_actions
            .iter()
            .zip(&t.applied_actions)
            .filter(|(c, a)| (*c - *a).abs() > 1e-6 * (1.0 + c.abs()))
            .count();
    }
    if total == 0 { 0.0 } else { clipped as f64 / total as f64 }
}

/// Mean over trajectories of each metric in the last step's info.
pub fn metric_means(task: &TaskInfo, trajs: &[Vec<Trajectory>]) -> Vec<(String, f64)> {
    task.metrics
        .iter()
        .filter_map(|name| {
            let v: Vec<f64> =
                trajs.iter().flatten().filter_map(|t| t.final_info.get(name).and_then(Value::scalar_f64)).collect();
            (!v.is_empty()).then(|| (name.clone(), v.iter().sum::<f64>() / v.len() as f64))
        })
        .collect()
}

/// The initial controllers, one per condition, from the start state of each (read with a
/// one-step rollout).
pub fn initial_policies(
    sampler: &mut Sampler,
    task: &TaskInfo,
    config: &OptimizeConfig,
) -> Result<Vec<LinearGaussianPolicy>> {
    let var = match config.init_var {
        Some(v) if v > 0.0 && v.is_finite() => v,
        Some(v) => return Err(Error::InvalidArgument(format!("initial variance must be finite and > 0, got {v}"))),
        None => default_init_var(sampler.spec()),
    };
    let probe = LinearGaussianPolicy::constant(task.horizon, task.dx, &vec![0.0; task.du], var)?;
    let probes = vec![&probe; task.conditions.len()];
    let mut one = task.clone();
    one.horizon = 1;
    let starts = sample_conditions(sampler, &one, &probes, 1, config.seed, None)?;
    starts
        .iter()
        .map(|s| {
            let x0 = &s[0].states[..task.dx];
            match config.init {
                Init::Zero => LinearGaussianPolicy::constant(task.horizon, task.dx, &vec![0.0; task.du], var),
                Init::Lqr => {
                    let dt = if task.dt > 0.0 { task.dt } else { 0.05 };
                    let mut c = InitLqrConfig::new(task.du);
                    c.init_var = var;
                    LinearGaussianPolicy::init_lqr(task.horizon, x0, dt, &c)
                }
            }
        })
        .collect()
}

/// `(0.3 · half-range)²` of the tightest action dimension, or 1 for an unbounded Box (or an
/// action space that is not a Box, which the sampler refuses anyway).
pub fn default_init_var(spec: &EnvSpec) -> f64 {
    let Some(b) = spec.action_space.as_box() else { return 1.0 };
    let half = b.low().iter().zip(b.high()).map(|(l, h)| 0.5 * (h - l)).fold(f64::INFINITY, f64::min);
    if half.is_finite() && half > 0.0 { (0.3 * half).powi(2) } else { 1.0 }
}

/// Runs `config.iterations` iterations from `algorithm`'s state; calls `on_iteration` after
/// each. Returns every iteration's summary.
pub fn run(
    sampler: &mut Sampler,
    task: &TaskInfo,
    algorithm: &mut TrajOptAlgorithm,
    cost: &(dyn Cost + Sync),
    config: &OptimizeConfig,
    mut on_iteration: impl FnMut(&IterationSummary, &TrajOptAlgorithm) -> Result<()>,
) -> Result<Vec<IterationSummary>> {
    if config.samples_per_condition < 2 {
        return Err(Error::TooFewSamples {
            what: "samples per condition".into(),
            got: config.samples_per_condition,
            need: 2,
        });
    }
    let mut out = Vec::new();
    while algorithm.iteration_count() < config.iterations {
        let itr = algorithm.iteration_count();
        let trajs = sample_conditions(
            sampler,
            task,
            &algorithm.policies(),
            config.samples_per_condition,
            config.seed,
            Some(itr as u64),
        )?;
        let sets = trajs
            .iter()
            .map(|t| {
                let s = SampleSet::from_trajectories(t)?;
                Ok(match config.action_model {
                    ActionModel::Applied => s,
                    ActionModel::Commanded => s.commanded_as_applied(),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let reports = algorithm.iteration(&sets, cost, None)?;
        let mean = |f: &dyn Fn(&ConditionReport) -> f64| reports.iter().map(f).sum::<f64>() / reports.len() as f64;
        let summary = IterationSummary {
            iteration: itr,
            cost: mean(&|r| r.sample_cost),
            kl: mean(&|r| r.kl),
            kl_target: mean(&|r| r.kl_target),
            step_mult: mean(&|r| r.step_mult),
            metrics: metric_means(task, &trajs),
            clipped: clipped_fraction(&trajs),
            conditions: reports,
        };
        on_iteration(&summary, algorithm)?;
        out.push(summary);
    }
    Ok(out)
}

/// What [`evaluate`] returns: mean cost, metric means, the trajectories by condition.
pub type Evaluation = (f64, Vec<(String, f64)>, Vec<Vec<Trajectory>>);

/// Mean sample cost and metrics of the current controllers, from `n` fresh rollouts each
/// (`noisy`), or from one run of each controller's mean.
pub fn evaluate(
    sampler: &mut Sampler,
    task: &TaskInfo,
    policies: &[&LinearGaussianPolicy],
    cost: &(dyn Cost + Sync),
    n: usize,
    seed: u64,
    noisy: bool,
) -> Result<Evaluation> {
    let trajs = if noisy {
        sample_conditions(sampler, task, policies, n, seed, Some(u64::MAX - 1))?
    } else {
        sample_conditions(sampler, task, policies, 1, seed, None)?
    };
    let mut total = 0.0;
    for t in trajs.iter() {
        let s = SampleSet::from_trajectories(t)?;
        let d = cost.eval_samples(&s)?;
        total += d.iter().map(|d| d.total()).sum::<f64>() / d.len() as f64;
    }
    Ok((total / trajs.len() as f64, metric_means(task, &trajs), trajs))
}
