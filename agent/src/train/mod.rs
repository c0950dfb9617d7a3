//! Guided cost learning (paper Algorithm 1): the policy step of [`crate::algorithm`] under a
//! neural cost that [`crate::ioc`] learns from demonstrations as it goes.
//!
//! Per iteration, for every condition m:
//! 1. run m's current controller `N_s` times (it joins m's controller history);
//! 2. add the samples to the background set;
//! 3. update the cost: K IOC steps from the current θ, the importance weights computed under
//!    the fusion of m's history and the demo density;
//! 4. fit the dynamics, adapt the step size judged with the cost *before* step 3, and run the
//!    KL-constrained policy step under the new cost.
//!
//! Sampling goes through the same [`Sampler`] as `gcl optimize`, so any env address works.
//! Either a whole iteration happens or none does: on an error the state is as before.
//!
//! - [`config`]: the `gcl train` TOML file.
//! - [`checkpoint`]: the loop's state on disk, for `gcl train --resume`.

pub mod checkpoint;
pub mod config;

use std::time::Instant;

use gymwire_proto::rollout::Trajectory;
use serde::{Deserialize, Serialize};

use crate::algorithm::{AlgorithmConfig, ConditionReport, TrajOptAlgorithm};
use crate::cost::neural::{NeuralCostConfig, NeuralCostParams};
use crate::cost::{BoxedCost, Cost};
use crate::demos::Demos;
use crate::error::{Error, Result};
use crate::ioc::objective::{IocTrajectory, LossTerms};
use crate::ioc::weights::log_fused_density;
use crate::ioc::{Ioc, IocConfig};
use crate::optimize::{self, ActionModel, Init, OptimizeConfig, TaskInfo, derive_seed};
use crate::policy::LinearGaussianPolicy;
use crate::sample::SampleSet;
use crate::sampler::Sampler;

/// Where the first controllers come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyInit {
    /// Zero mean, `init_var·I` noise (random exploration).
    Zero,
    /// GPS `init_lqr` around the start state.
    Lqr,
    /// Fitted to the condition's demos (all demos where it has fewer than two), with `init_var`
    /// added to the fitted noise so that the first samples explore.
    Demos,
}

/// The demo density `q_demo` in the importance weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DemoDensity {
    /// A linear-Gaussian controller fitted to the demos by per-step regression: per condition
    /// where it has ≥ 2 demos, else one fitted to all demos; a demo's own density is fitted
    /// without it (leave one out), where that leaves ≥ 2.
    Fitted,
    /// As `Fitted`, but every demo evaluated under the density fitted to it as well (the plain
    /// estimate; it overstates the demos' likelihood, see `docs/train.md`).
    FittedInSample,
    /// The controllers that generated the demos (stored in the demos file): the paper's "true
    /// demo weights", known only for synthetic demos.
    True,
}

/// Everything a GCL run is set by.
#[derive(Clone, Debug, PartialEq)]
pub struct GclConfig {
    /// Conditions, iterations, samples per condition, horizon, seed, action model, initial
    /// variance and the policy step's settings (its `init` is replaced by [`Self::init`]).
    pub run: OptimizeConfig,
    /// Initial controllers.
    pub init: PolicyInit,
    /// The neural cost's shape.
    pub cost: NeuralCostConfig,
    /// The cost update.
    pub ioc: IocConfig,
    /// The demo density of the importance weights.
    pub demo_density: DemoDensity,
    /// Regularization of the state covariance in the demo-density fit.
    pub demo_fit_regularization: f64,
    /// Variance added to the fitted demo density's Σ_t.
    pub demo_fit_min_var: f64,
}

impl Default for GclConfig {
    fn default() -> Self {
        GclConfig {
            run: OptimizeConfig { iterations: 15, ..OptimizeConfig::default() },
            init: PolicyInit::Zero,
            cost: NeuralCostConfig::default(),
            ioc: IocConfig::default(),
            demo_density: DemoDensity::Fitted,
            demo_fit_regularization: 1e-6,
            demo_fit_min_var: 1e-4,
        }
    }
}

/// The demonstrations as the loop uses them, prepared once.
#[derive(Clone, Debug)]
pub struct DemoData {
    /// Per demo: states `[T, dX]`, action cost; `log_q` is filled per iteration.
    pub trajectories: Vec<IocTrajectory>,
    /// Per demo: commanded actions `[T, dU]` (what the densities are evaluated on).
    commanded: Vec<Vec<f64>>,
    /// Per demo: the run condition it belongs to, if that condition is trained.
    run_condition: Vec<Option<usize>>,
    /// Per demo: its density in `densities`.
    density_of_demo: Vec<usize>,
    /// Per run condition: its demo density in `densities`.
    density_of_condition: Vec<usize>,
    /// The demo densities: one per demos-file condition, then (fitted) one per demo, left out.
    pub densities: Vec<LinearGaussianPolicy>,
    /// Per run condition, the controller fitted to its demos (only for [`PolicyInit::Demos`]).
    fitted: Vec<LinearGaussianPolicy>,
    /// All demos as one sample set (plots, evaluation).
    pub samples: SampleSet,
}

impl DemoData {
    /// Matches `demos` to the run's conditions and builds the demo densities.
    pub fn new(demos: &Demos, task: &TaskInfo, config: &GclConfig) -> Result<DemoData> {
        demos.validate()?;
        demos.check_task(&task.env_id, task.dx, task.du)?;
        if demos.is_empty() {
            return Err(Error::TooFewSamples { what: "demonstrations".into(), got: 0, need: 1 });
        }
        if demos.horizon != task.horizon {
            return Err(Error::InvalidArgument(format!(
                "the demos have T = {}, this run T = {} (set the run's horizon to the demos')",
                demos.horizon, task.horizon
            )));
        }
        let (t, dx, du) = (demos.horizon, demos.dx, demos.du);
        let wu = config.cost.action_weight;
        let acts = |i: usize| match config.run.action_model {
            ActionModel::Applied => &demos.actions[i * t * du..(i + 1) * t * du],
            ActionModel::Commanded => &demos.commanded[i * t * du..(i + 1) * t * du],
        };
        let trajectories = (0..demos.len())
            .map(|i| IocTrajectory {
                states: demos.states[i * (t + 1) * dx..i * (t + 1) * dx + t * dx].to_vec(),
                action_cost: wu * acts(i).iter().map(|v| v * v).sum::<f64>(),
                log_q: 0.0,
            })
            .collect();
        let commanded = (0..demos.len()).map(|i| demos.commanded[i * t * du..(i + 1) * t * du].to_vec()).collect();
        let env_condition: Vec<usize> = demos.condition.iter().map(|&c| demos.conditions[c]).collect();
        let run_condition = env_condition.iter().map(|e| task.conditions.iter().position(|c| c == e)).collect();

        let all: Vec<usize> = (0..demos.len()).collect();
        let fit = |idx: &[usize]| -> Result<LinearGaussianPolicy> {
            let s: Vec<&[f64]> = idx.iter().map(|&i| &demos.states[i * (t + 1) * dx..(i + 1) * (t + 1) * dx]).collect();
            let a: Vec<&[f64]> = idx.iter().map(|&i| &demos.commanded[i * t * du..(i + 1) * t * du]).collect();
            let p =
                LinearGaussianPolicy::fit(&s, &a, t, dx, du, config.demo_fit_regularization, config.demo_fit_min_var)?;
            // The regression's residual covariance is the maximum-likelihood one, short by
            // (N − dX − 1)/N: with 10 demos in 4 dimensions the fitted density would be half
            // as wide as the demos' and weight them as far likelier than they are. Where there
            // are enough demos, the unbiased estimate.
            let n = idx.len();
            if n > dx + 1 { scale_covariance(&p, n as f64 / (n - dx - 1) as f64) } else { Ok(p) }
        };
        // Fitted densities, one per demos-file condition (index c into `demos.conditions`):
        // from its own demos where it has ≥ 2, else from all demos.
        let fit_all = || -> Result<Vec<LinearGaussianPolicy>> {
            let pooled = if all.len() >= 2 { Some(fit(&all)?) } else { None };
            (0..demos.conditions.len())
                .map(|c| {
                    let idx: Vec<usize> = all.iter().copied().filter(|&i| demos.condition[i] == c).collect();
                    if idx.len() >= 2 {
                        fit(&idx)
                    } else {
                        pooled.clone().ok_or_else(|| Error::TooFewSamples {
                            what: "a fitted demo density (demos in all)".into(),
                            got: all.len(),
                            need: 2,
                        })
                    }
                })
                .collect()
        };
        let needs_fit = config.demo_density != DemoDensity::True || config.init == PolicyInit::Demos;
        let fits = if needs_fit { fit_all()? } else { Vec::new() };
        let densities = match config.demo_density {
            DemoDensity::True => demos.controllers.clone(),
            DemoDensity::Fitted | DemoDensity::FittedInSample => fits.clone(),
        };
        let of_file_condition: Vec<usize> = (0..demos.conditions.len()).collect();
        let mut densities = densities;
        let mut density_of_demo: Vec<usize> = demos.condition.iter().map(|&c| of_file_condition[c]).collect();
        if config.demo_density == DemoDensity::Fitted {
            // Each demo's own density is fitted without it (leave one out). Evaluated on the
            // demos it was fitted to, a regression overstates their likelihood by about half a
            // nat per parameter and step (hundreds of nats over T = 100), which would make the
            // demos' importance weights vanish from the partition function.
            for i in 0..demos.len() {
                let own: Vec<usize> =
                    all.iter().copied().filter(|&j| demos.condition[j] == demos.condition[i]).collect();
                let set = if own.len() >= 2 { own } else { all.clone() };
                if set.len() >= 3 {
                    let rest: Vec<usize> = set.into_iter().filter(|&j| j != i).collect();
                    density_of_demo[i] = densities.len();
                    densities.push(fit(&rest)?);
                }
            }
        }
        let density_of_condition = task
            .conditions
            .iter()
            .map(|e| {
                demos.conditions.iter().position(|c| c == e).map(|c| of_file_condition[c]).ok_or_else(|| {
                    Error::InvalidArgument(format!(
                        "run condition {e} has no demos; the demos cover conditions {:?}",
                        demos.conditions
                    ))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let fitted = if config.init == PolicyInit::Demos {
            density_of_condition.iter().map(|&c| fits[c].clone()).collect()
        } else {
            Vec::new()
        };
        let samples = SampleSet::with_commanded(
            demos.len(),
            t,
            dx,
            du,
            demos.states.clone(),
            demos.actions.clone(),
            demos.commanded.clone(),
        )?;
        Ok(DemoData {
            trajectories,
            commanded,
            run_condition,
            density_of_demo,
            density_of_condition,
            densities,
            fitted,
            samples,
        })
    }
}

/// The loop's state.
#[derive(Clone, Debug)]
pub struct Gcl {
    /// The policy step's state (controllers, η, step_mult, dynamics priors).
    pub algorithm: TrajOptAlgorithm,
    /// θ and Adam.
    pub ioc: Ioc,
    /// Per run condition, every controller run so far, oldest first.
    pub history: Vec<Vec<LinearGaussianPolicy>>,
    /// Per run condition, the samples of each iteration (from `history[m][i]`).
    pub background: Vec<Vec<SampleSet>>,
}

/// Seconds spent in each part of one iteration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Timings {
    /// Rollouts.
    pub sampling: f64,
    /// Importance weights and IOC steps.
    pub ioc: f64,
    /// Dynamics fits (wall time, apportioned: see [`Gcl::iteration`]).
    pub dynamics: f64,
    /// Cost quadratization, step-size rule and policy steps (wall time, apportioned).
    pub policy: f64,
    /// The whole iteration, wall clock.
    pub total: f64,
}

/// One iteration's summary.
#[derive(Clone, Debug, Serialize)]
pub struct GclSummary {
    /// 0-based iteration.
    pub iteration: usize,
    /// IOC loss terms of the first and the last minibatch of this update.
    pub ioc_first: LossTerms,
    /// See `ioc_first`.
    pub ioc_last: LossTerms,
    /// IOC steps per second.
    pub ioc_steps_per_second: f64,
    /// Mean learned cost of this iteration's samples (under the updated cost).
    pub learned_cost: f64,
    /// Mean true cost of this iteration's samples, where the task's cost is known.
    pub true_cost: Option<f64>,
    /// Mean over conditions of `KL(p_new ‖ p_old)`.
    pub kl: f64,
    /// Mean over conditions of the KL target.
    pub kl_target: f64,
    /// Mean over conditions of `step_mult`.
    pub step_mult: f64,
    /// Task metrics of this iteration's samples (means at the last step).
    pub metrics: Vec<(String, f64)>,
    /// Fraction of action entries the env clipped.
    pub clipped: f64,
    /// Where the time went.
    pub seconds: Timings,
    /// Per condition.
    #[serde(skip)]
    pub conditions: Vec<ConditionReport>,
}

impl Gcl {
    /// A fresh loop: θ initialized (seeded by the run seed), the first controllers as
    /// `config.init` says.
    pub fn new(sampler: &mut Sampler, task: &TaskInfo, config: &GclConfig, demos: &DemoData) -> Result<Gcl> {
        config.ioc.validate()?;
        let params = NeuralCostParams::init(&config.cost, task.dx, derive_seed(config.run.seed, &[4]))?;
        let policies = match config.init {
            PolicyInit::Zero | PolicyInit::Lqr => {
                let init = if config.init == PolicyInit::Zero { Init::Zero } else { Init::Lqr };
                optimize::initial_policies(sampler, task, &OptimizeConfig { init, ..config.run.clone() })?
            }
            PolicyInit::Demos => {
                let var = config.run.init_var.unwrap_or_else(|| optimize::default_init_var(sampler.spec()));
                demos.fitted.iter().map(|p| widen(p, var)).collect::<Result<Vec<_>>>()?
            }
        };
        let n = policies.len();
        Ok(Gcl {
            algorithm: TrajOptAlgorithm::new(config.run.algorithm, policies)?,
            ioc: Ioc::new(params),
            history: vec![Vec::new(); n],
            background: vec![Vec::new(); n],
        })
    }

    /// Iterations done.
    pub fn iteration_count(&self) -> usize {
        self.algorithm.iteration_count()
    }

    /// The learned cost as it is now.
    pub fn cost(&self) -> crate::cost::neural::NeuralCost {
        self.ioc.params.cost()
    }

    /// The IOC batch data: demos and every background sample, with their log fused densities
    /// (zero without importance weights).
    pub fn ioc_data(&self, config: &GclConfig, demos: &DemoData) -> Result<(Vec<IocTrajectory>, Vec<IocTrajectory>)> {
        let weighted = config.ioc.importance_weights;
        let densities_of = |m: Option<usize>, demo_density: usize| -> Vec<&LinearGaussianPolicy> {
            let mut d: Vec<&LinearGaussianPolicy> = m.map(|m| self.history[m].iter().collect()).unwrap_or_default();
            d.push(&demos.densities[demo_density]);
            d
        };
        let mut demo_trajs = demos.trajectories.clone();
        if weighted {
            for (i, tr) in demo_trajs.iter_mut().enumerate() {
                let d = densities_of(demos.run_condition[i], demos.density_of_demo[i]);
                tr.log_q = log_fused_density(&d, &tr.states, &demos.commanded[i])?;
            }
        }
        let wu = config.cost.action_weight;
        let mut samples = Vec::new();
        for (m, sets) in self.background.iter().enumerate() {
            let d = densities_of(Some(m), demos.density_of_condition[m]);
            for s in sets {
                let (t, dx) = (s.horizon(), s.dx());
                for n in 0..s.len() {
                    let states = s.states(n)[..t * dx].to_vec();
                    let log_q = if weighted { log_fused_density(&d, &states, s.commanded(n))? } else { 0.0 };
                    let action_cost = wu * s.actions(n).iter().map(|v| v * v).sum::<f64>();
                    samples.push(IocTrajectory { states, action_cost, log_q });
                }
            }
        }
        Ok((demo_trajs, samples))
    }

    /// One iteration of Algorithm 1 (see the module docs).
    pub fn iteration(
        &mut self,
        sampler: &mut Sampler,
        task: &TaskInfo,
        config: &GclConfig,
        demos: &DemoData,
        true_cost: Option<&(dyn Cost + Sync)>,
    ) -> Result<GclSummary> {
        self.step(sampler, task, config, demos, true_cost, true)
    }

    /// One iteration of the relative-entropy IRL baseline (Boularias et al. 2011) in this
    /// framework: sampling and the cost update as in [`Self::iteration`], but no policy step, so
    /// every sample comes from the initial controllers (a fixed sampling distribution, whose
    /// density is the importance weight's). What GCL adds over it is exactly the adaptation of
    /// the sampler to the current cost. [`Self::iteration_count`] does not advance;
    /// [`Self::sampled_iterations`] does.
    pub fn fixed_sampling_iteration(
        &mut self,
        sampler: &mut Sampler,
        task: &TaskInfo,
        config: &GclConfig,
        demos: &DemoData,
        true_cost: Option<&(dyn Cost + Sync)>,
    ) -> Result<GclSummary> {
        self.step(sampler, task, config, demos, true_cost, false)
    }

    /// Iterations whose samples are in the background set (for GCL, [`Self::iteration_count`]).
    pub fn sampled_iterations(&self) -> usize {
        self.history.first().map_or(0, Vec::len)
    }

    fn step(
        &mut self,
        sampler: &mut Sampler,
        task: &TaskInfo,
        config: &GclConfig,
        demos: &DemoData,
        true_cost: Option<&(dyn Cost + Sync)>,
        policy_step: bool,
    ) -> Result<GclSummary> {
        let started = Instant::now();
        let itr = self.sampled_iterations();
        let run = &config.run;
        if run.samples_per_condition < 2 {
            return Err(Error::TooFewSamples {
                what: "samples per condition".into(),
                got: run.samples_per_condition,
                need: 2,
            });
        }
        let mut next = self.clone();
        let policies: Vec<LinearGaussianPolicy> = next.algorithm.policies().into_iter().cloned().collect();
        let refs: Vec<&LinearGaussianPolicy> = policies.iter().collect();
        let trajs =
            optimize::sample_conditions(sampler, task, &refs, run.samples_per_condition, run.seed, Some(itr as u64))?;
        let sampling = started.elapsed().as_secs_f64();
        let sets = sample_sets(&trajs, run.action_model)?;
        for (m, (p, s)) in policies.into_iter().zip(&sets).enumerate() {
            next.history[m].push(p);
            next.background[m].push(s.clone());
        }

        let ioc_started = Instant::now();
        let previous = next.ioc.params.cost();
        let (demo_trajs, sample_trajs) = next.ioc_data(config, demos)?;
        let report = next.ioc.update(
            &config.ioc,
            &demo_trajs,
            &sample_trajs,
            task.horizon,
            derive_seed(run.seed, &[3, itr as u64]),
            itr,
        )?;
        let ioc_seconds = ioc_started.elapsed().as_secs_f64();
        let cost = next.ioc.params.cost();
        let policy_started = Instant::now();
        let reports = if policy_step {
            next.algorithm.iteration(&sets, &cost, Some(&previous)).map_err(|e| at_iteration(itr, e))?
        } else {
            Vec::new()
        };
        let policy_wall = policy_started.elapsed().as_secs_f64();
        // Conditions run on parallel threads, so their own clocks overlap; the wall time of the
        // step is split between dynamics and policy in the ratio of their summed clocks.
        let (dyn_sum, pol_sum): (f64, f64) =
            reports.iter().fold((0.0, 0.0), |(d, p), r| (d + r.dynamics_seconds, p + r.policy_seconds));
        let dyn_share = if dyn_sum + pol_sum > 0.0 { dyn_sum / (dyn_sum + pol_sum) } else { 0.5 };

        let true_cost = match true_cost {
            Some(c) => Some(mean_cost(c, &sets)?),
            None => None,
        };
        let mean = |f: &dyn Fn(&ConditionReport) -> f64| {
            if reports.is_empty() { 0.0 } else { reports.iter().map(f).sum::<f64>() / reports.len() as f64 }
        };
        let learned_cost = if policy_step { mean(&|r| r.sample_cost) } else { mean_cost(&cost, &sets)? };
        let summary = GclSummary {
            iteration: itr,
            ioc_first: report.first,
            ioc_last: report.last,
            ioc_steps_per_second: if report.seconds > 0.0 { report.steps as f64 / report.seconds } else { 0.0 },
            learned_cost,
            true_cost,
            kl: mean(&|r| r.kl),
            kl_target: mean(&|r| r.kl_target),
            step_mult: mean(&|r| r.step_mult),
            metrics: optimize::metric_means(task, &trajs),
            clipped: optimize::clipped_fraction(&trajs),
            seconds: Timings {
                sampling,
                ioc: ioc_seconds,
                dynamics: policy_wall * dyn_share,
                policy: policy_wall * (1.0 - dyn_share),
                total: started.elapsed().as_secs_f64(),
            },
            conditions: reports,
        };
        *self = next;
        Ok(summary)
    }

    /// Runs iterations until `config.run.iterations`, calling `on_iteration` after each (the
    /// checkpoint goes there).
    pub fn run(
        &mut self,
        sampler: &mut Sampler,
        task: &TaskInfo,
        config: &GclConfig,
        demos: &DemoData,
        true_cost: Option<&(dyn Cost + Sync)>,
        mut on_iteration: impl FnMut(&GclSummary, &Gcl) -> Result<()>,
    ) -> Result<Vec<GclSummary>> {
        let mut out = Vec::new();
        while self.iteration_count() < config.run.iterations {
            let s = self.iteration(sampler, task, config, demos, true_cost)?;
            on_iteration(&s, self)?;
            out.push(s);
        }
        Ok(out)
    }
}

/// Says in which GCL iteration the policy step failed (a NaN in the learned cost's
/// quadratization, an indefinite Q_uu), keeping the error's kind.
fn at_iteration(itr: usize, e: Error) -> Error {
    match e {
        Error::NonFinite { what, at, value } => Error::NonFinite {
            what: format!("GCL iteration {itr}, policy step under the learned cost: {what}"),
            at,
            value,
        },
        Error::InvalidArgument(s) => Error::InvalidArgument(format!("GCL iteration {itr}, policy step: {s}")),
        other => other,
    }
}

/// `p` with every Σ_t multiplied by `factor`.
fn scale_covariance(p: &LinearGaussianPolicy, factor: f64) -> Result<LinearGaussianPolicy> {
    let t = p.horizon();
    LinearGaussianPolicy::new(
        (0..t).map(|i| p.gain(i).clone()).collect(),
        (0..t).map(|i| p.bias(i).clone()).collect(),
        (0..t).map(|i| p.covar(i) * factor).collect(),
    )
}

/// `p` with `var·I` added to every Σ_t.
fn widen(p: &LinearGaussianPolicy, var: f64) -> Result<LinearGaussianPolicy> {
    let t = p.horizon();
    let covar = (0..t).map(|i| p.covar(i) + nalgebra::DMatrix::identity(p.du(), p.du()) * var).collect();
    LinearGaussianPolicy::new(
        (0..t).map(|i| p.gain(i).clone()).collect(),
        (0..t).map(|i| p.bias(i).clone()).collect(),
        covar,
    )
}

/// Rollouts grouped by condition as sample sets of the actions `model` says.
pub fn sample_sets(trajs: &[Vec<Trajectory>], model: ActionModel) -> Result<Vec<SampleSet>> {
    trajs
        .iter()
        .map(|t| {
            let s = SampleSet::from_trajectories(t)?;
            Ok(match model {
                ActionModel::Applied => s,
                ActionModel::Commanded => s.commanded_as_applied(),
            })
        })
        .collect()
}

/// Mean over all trajectories of `cost`'s total.
pub fn mean_cost(cost: &(dyn Cost + Sync), sets: &[SampleSet]) -> Result<f64> {
    let (mut total, mut n) = (0.0, 0usize);
    for s in sets {
        for d in cost.eval_samples(s)? {
            total += d.total();
            n += 1;
        }
    }
    Ok(if n == 0 { f64::NAN } else { total / n as f64 })
}

/// The task's true cost where its metadata describes one.
pub fn known_true_cost(sampler: &Sampler, dx: usize, du: usize) -> Option<BoxedCost> {
    crate::cost::true_cost(sampler.spec(), dx, du).ok()
}

/// The policy step's settings with GCL's reference step size: `kl_step` 1.0 as in the paper's
/// point-mass IOC runs (GPS's default 0.2 is for a fixed cost).
pub fn default_algorithm() -> AlgorithmConfig {
    let mut a = AlgorithmConfig::default();
    a.traj_opt.kl_step = 1.0;
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Five demos of one condition, T = 4, dX = 1, dU = 1, with noisy actions.
    fn demos_and_task() -> (Demos, TaskInfo) {
        let (n, t) = (5, 4);
        let mut states = Vec::new();
        let mut actions = Vec::new();
        for i in 0..n {
            for s in 0..=t {
                states.push(0.3 * i as f64 - 0.5 + 0.1 * s as f64);
            }
            for s in 0..t {
                actions.push(((i * 7 + s * 3) % 5) as f64 * 0.2 - 0.4);
            }
        }
        let p = LinearGaussianPolicy::constant(t, 1, &[0.0], 1.0).unwrap();
        let demos = Demos {
            env_id: "PointMass-v0".into(),
            horizon: t,
            dx: 1,
            du: 1,
            conditions: vec![0],
            task: serde_json::Map::new(),
            states,
            commanded: actions.clone(),
            actions,
            rewards: vec![0.0; n * t],
            noise: vec![0.0; n * t],
            condition: vec![0; n],
            controllers: vec![p],
            created_by: "test".into(),
        };
        let task = TaskInfo {
            env_id: "PointMass-v0".into(),
            dx: 1,
            du: 1,
            horizon: t,
            conditions: vec![0],
            reset_options: vec![gymwire_proto::Dict::new()],
            metrics: Vec::new(),
            dt: 0.05,
        };
        (demos, task)
    }

    #[test]
    fn each_demo_is_weighted_by_a_density_fitted_without_it() {
        let (demos, task) = demos_and_task();
        let data = |density| {
            let config = GclConfig { demo_density: density, ..GclConfig::default() };
            DemoData::new(&demos, &task, &config).unwrap()
        };
        let (loo, in_sample) = (data(DemoDensity::Fitted), data(DemoDensity::FittedInSample));
        // Samples of the condition use the full fit either way.
        assert_eq!(loo.densities[loo.density_of_condition[0]], in_sample.densities[0]);
        for i in 0..demos.len() {
            assert_ne!(loo.density_of_demo[i], in_sample.density_of_demo[i]);
            let x = &loo.trajectories[i].states;
            let ll = |d: &DemoData| d.densities[d.density_of_demo[i]].log_likelihood(x, &d.commanded[i]).unwrap();
            // The fit flatters the demos it saw.
            assert!(ll(&loo) < ll(&in_sample), "demo {i}: left out {} vs in sample {}", ll(&loo), ll(&in_sample));
        }
    }
}
