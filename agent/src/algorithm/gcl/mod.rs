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
//! - [`crate::io::gcl_checkpoint`]: the loop's state on disk, for `gcl train --resume`.

pub mod config;

use std::time::Instant;

use gymwire_proto::rollout::Trajectory;
use serde::{Deserialize, Serialize};

use crate::algorithm::optimize::{self, ActionModel, Init, OptimizeConfig, TaskInfo, derive_seed};
use crate::algorithm::{AlgorithmConfig, ConditionReport, TrajOptAlgorithm};
use crate::cost::Cost;
use crate::cost::neural::{NeuralCostConfig, NeuralCostParams};
use crate::error::{Error, Result};
use crate::io::demos::Demos;
use crate::ioc::objective::{IocTrajectory, LossTerms, PartitionStats, partition_stats};
use crate::ioc::weights::log_fused_density;
use crate::ioc::{Ioc, IocConfig};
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
///
/// A fitted density is a linear-Gaussian controller regressed on the demos step by step where
/// there are at least dX + 2 of them (the regression's residual covariance then has degrees of
/// freedom left); with fewer it is refused in favour of a state-independent Gaussian per step
/// (full covariance from dU + 2 demos, diagonal from 2), and [`DemoData::warnings`] says so. A
/// regression on one or two demos in 10–26 dimensions is not a density: it puts the demos it saw
/// at +1,000 nats and the others at −10⁵ to −10⁶, and one demo then owns the partition function.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DemoDensity {
    /// One density fitted to every demo of every condition, shared by all demos and samples (as
    /// GPS's experimental branch does); each demo itself is evaluated under the same fit made
    /// without it (leave one out), which removes the in-sample bias of about half a nat per
    /// parameter and step (the reacher's and the peg's configs).
    Pooled,
    /// As `Pooled`, every demo evaluated under the fit that saw it too: the GPS code's choice
    /// and the default. The in-sample bias keeps the demos' weights at the samples' level, so
    /// the samples keep a say in the partition function (docs/RESULTS.md, Nav2D).
    PooledInSample,
    /// One density per condition, fitted to that condition's demos where they are enough for a
    /// regression (dX + 2 after leaving one out), else the pooled one; leave one out.
    #[serde(alias = "fitted")]
    PerCondition,
    /// As `PerCondition`, every demo evaluated under the fit that saw it too.
    #[serde(alias = "fitted_in_sample")]
    PerConditionInSample,
    /// One regression per condition on its own demos, however few, shrunk towards the pooled
    /// demos by a normal-inverse-Wishart prior per step (mean and covariance of all demos'
    /// `[x_t; u_t]`, strength [`DEMO_PRIOR_STRENGTH`]) — the way the dynamics fit borrows from
    /// its GMM prior. The mean follows the condition's demos; the covariance cannot collapse
    /// onto one or two of them. Each demo is evaluated in sample.
    PerConditionPrior,
    /// The controllers that generated the demos (stored in the demos file): the paper's "true
    /// demo weights", known only for synthetic demos.
    True,
}

impl DemoDensity {
    /// Each demo under a fit made without it.
    fn leave_one_out(self) -> bool {
        matches!(self, DemoDensity::Pooled | DemoDensity::PerCondition)
    }

    fn per_condition(self) -> bool {
        matches!(self, DemoDensity::PerCondition | DemoDensity::PerConditionInSample)
    }
}

/// How [`PolicyInit::Demos`] fits a condition's first controller to the demos.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitFit {
    /// A regression on the condition's own demos, all demos where it has fewer than two (the
    /// first round's): with one or two demos in dX dimensions the gains off the line through
    /// them are set by the regularization alone, and a single-demo condition gets a controller
    /// fitted to every other start.
    OwnDemos,
    /// The regression of [`DemoDensity::PerConditionPrior`]: the mean follows the condition's
    /// demos, the gains and noise are shrunk towards all demos'.
    PooledPrior,
}

/// What the neural cost reads: the state as it comes, or rescaled by the demos' statistics
/// (folded into θ's first layer at initialization, see
/// [`NeuralCostParams::fold_input_affine`]). Raw states mix units: the reacher's fingertip
/// offset is centimetres where its joint angles are radians, so the identity cost `‖x‖²`
/// starts almost blind to the offset the task is about, and Adam's fixed step size needs
/// thousands of steps to grow the weights that would see it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CostInput {
    /// `x` (the paper's and the first round's).
    Raw,
    /// `x / σ`, σ the demos' standard deviation per state entry (over demos and steps): units
    /// made comparable, the origin kept (the identity cost still starts at `x = 0`).
    Scaled,
    /// `(x − μ) / σ`: as `Scaled`, centred on the demos' mean state.
    Standardized,
}

/// Everything a GCL run is set by.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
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
    /// The model of a fitted demo density.
    pub demo_model: DensityModel,
    /// How [`PolicyInit::Demos`] fits the first controllers.
    pub init_fit: InitFit,
    /// What the cost reads.
    pub cost_input: CostInput,
}

impl Default for GclConfig {
    fn default() -> Self {
        GclConfig {
            run: OptimizeConfig { iterations: 15, ..OptimizeConfig::default() },
            init: PolicyInit::Zero,
            cost: NeuralCostConfig::default(),
            ioc: IocConfig::default(),
            demo_density: DemoDensity::PooledInSample,
            demo_fit_regularization: 1e-6,
            demo_fit_min_var: 1e-4,
            demo_model: DensityModel::Regression,
            init_fit: InitFit::OwnDemos,
            cost_input: CostInput::Raw,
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
    /// The demo densities: the fits (or true controllers) the samples use, then, with leave one
    /// out, one per demo fitted without it.
    pub densities: Vec<LinearGaussianPolicy>,
    /// Per run condition, the controller fitted to its demos (only for [`PolicyInit::Demos`]).
    fitted: Vec<LinearGaussianPolicy>,
    /// All demos as one sample set (plots, evaluation).
    pub samples: SampleSet,
    /// What the density fits had to give up (too few demos for a regression, for leaving one
    /// out); empty when every fit is the one `config.demo_density` names. Printed by `gcl`.
    pub warnings: Vec<String>,
    /// Per fitted density: its model and the held-out log-likelihoods it was chosen by.
    pub notes: Vec<String>,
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
                condition: None,
            })
            .collect();
        let commanded = (0..demos.len()).map(|i| demos.commanded[i * t * du..(i + 1) * t * du].to_vec()).collect();
        let env_condition: Vec<usize> = demos.condition.iter().map(|&c| demos.conditions[c]).collect();
        let run_condition = env_condition.iter().map(|e| task.conditions.iter().position(|c| c == e)).collect();

        let all: Vec<usize> = (0..demos.len()).collect();
        let of_condition =
            |c: usize| -> Vec<usize> { all.iter().copied().filter(|&i| demos.condition[i] == c).collect() };
        let mut warnings = Vec::new();
        let mut warn = |w: Option<String>| {
            if let Some(w) = w
                && !warnings.contains(&w)
            {
                warnings.push(w);
            }
        };
        let density = config.demo_density;
        let loo = density.leave_one_out();
        // Per demos-file condition (index c into `demos.conditions`), the demos its density is
        // fitted to: its own where they are enough for a regression, else all of them.
        let fit_set: Vec<Vec<usize>> = (0..demos.conditions.len())
            .map(|c| {
                let own = of_condition(c);
                let enough = own.len() >= dx + 2 + usize::from(loo);
                if density.per_condition() && enough { own } else { all.clone() }
            })
            .collect();
        let mut densities: Vec<LinearGaussianPolicy>;
        let density_of_file_condition: Vec<usize>;
        let mut density_of_demo: Vec<usize>;
        let mut notes = Vec::new();
        if density == DemoDensity::True {
            densities = demos.controllers.clone();
            density_of_file_condition = (0..demos.conditions.len()).collect();
            density_of_demo = demos.condition.clone();
        } else if density == DemoDensity::PerConditionPrior {
            densities = (0..demos.conditions.len())
                .map(|c| fit_with_pooled_prior(demos, &of_condition(c), &all, config))
                .collect::<Result<Vec<_>>>()?;
            notes.push(format!(
                "{} demos: a regression per condition shrunk towards all of them (prior strength {DEMO_PRIOR_STRENGTH})",
                demos.len()
            ));
            density_of_file_condition = (0..demos.conditions.len()).collect();
            density_of_demo = demos.condition.clone();
        } else {
            // One fit per distinct set of demos (a single one when pooled).
            let mut sets: Vec<&Vec<usize>> = Vec::new();
            let mut of = Vec::with_capacity(fit_set.len());
            for set in &fit_set {
                let k = sets.iter().position(|s| *s == set).unwrap_or_else(|| {
                    sets.push(set);
                    sets.len() - 1
                });
                of.push(k);
            }
            densities = Vec::with_capacity(sets.len());
            let mut held_out = Vec::with_capacity(sets.len());
            for set in &sets {
                let f = fit_demo_density(demos, set, config)?;
                warn(f.warning.clone());
                notes.push(f.note.clone());
                densities.push(f.full);
                held_out.push(f.held_out);
            }
            density_of_demo = demos.condition.iter().map(|&c| of[c]).collect();
            if loo {
                // Each demo is evaluated under its set's fit made without it. Evaluated on the
                // demos it was fitted to, a regression overstates their likelihood by about half
                // a nat per parameter and step (hundreds of nats over T = 100), which would make
                // the demos' importance weights vanish from the partition function.
                for (k, set) in sets.iter().enumerate() {
                    match held_out[k].take() {
                        Some(fits) => {
                            for (&i, p) in set.iter().zip(fits) {
                                if of[demos.condition[i]] == k {
                                    density_of_demo[i] = densities.len();
                                    densities.push(p);
                                }
                            }
                        }
                        None => warn(Some(format!(
                            "{} demos are too few to evaluate each under a density fitted without it; \
                             they are evaluated in sample",
                            set.len()
                        ))),
                    }
                }
            }
            density_of_file_condition = of;
        }
        let density_of_condition = task
            .conditions
            .iter()
            .map(|e| {
                demos.conditions.iter().position(|c| c == e).map(|c| density_of_file_condition[c]).ok_or_else(|| {
                    Error::InvalidArgument(format!(
                        "run condition {e} has no demos; the demos cover conditions {:?}",
                        demos.conditions
                    ))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let fitted = if config.init == PolicyInit::Demos {
            task.conditions
                .iter()
                .map(|e| {
                    let c = demos.conditions.iter().position(|c| c == e).unwrap_or(0);
                    let own = of_condition(c);
                    match config.init_fit {
                        InitFit::OwnDemos => fit_controller(demos, if own.len() >= 2 { &own } else { &all }, config),
                        InitFit::PooledPrior => fit_with_pooled_prior(demos, &own, &all, config),
                    }
                })
                .collect::<Result<Vec<_>>>()?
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
            warnings,
            notes,
        })
    }
}

impl DemoData {
    /// `(shift, scale)` for `input`: the demos' mean (zero for [`CostInput::Scaled`]) and
    /// 1/σ per state entry over every demo and step `t < T`, σ floored at 10⁻³ of the largest
    /// (an entry the demos never move would otherwise be scaled without bound).
    pub fn state_statistics(&self, input: CostInput) -> (Vec<f64>, Vec<f64>) {
        let s = &self.samples;
        let (t, dx) = (s.horizon(), s.dx());
        let n = (s.len() * t).max(1) as f64;
        let (mut mean, mut sq) = (vec![0.0; dx], vec![0.0; dx]);
        for i in 0..s.len() {
            for x in s.states(i)[..t * dx].chunks(dx) {
                for j in 0..dx {
                    mean[j] += x[j] / n;
                }
            }
        }
        for i in 0..s.len() {
            for x in s.states(i)[..t * dx].chunks(dx) {
                for j in 0..dx {
                    sq[j] += (x[j] - mean[j]).powi(2) / n;
                }
            }
        }
        let sd: Vec<f64> = sq.iter().map(|v| v.sqrt()).collect();
        let floor = sd.iter().copied().fold(0.0, f64::max).max(1e-12) * 1e-3;
        let scale = sd.iter().map(|&v| 1.0 / v.max(floor)).collect();
        let shift = if input == CostInput::Standardized { mean } else { vec![0.0; dx] };
        (shift, scale)
    }
}

/// The loop's state.
#[derive(Clone, Debug)]
pub struct Gcl {
    // Private to the crate: every change goes through `iteration`'s all-or-nothing update (or
    // the checkpoint reader, which rebuilds a saved state whole).
    /// The policy step's state (controllers, η, step_mult, dynamics priors).
    pub(crate) algorithm: TrajOptAlgorithm,
    /// θ and Adam.
    pub(crate) ioc: Ioc,
    /// Per run condition, every controller run so far, oldest first.
    pub(crate) history: Vec<Vec<LinearGaussianPolicy>>,
    /// Per run condition, the samples of each iteration (from `history[m][i]`).
    pub(crate) background: Vec<Vec<SampleSet>>,
}

/// Seconds spent in each part of one iteration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Timings {
    /// Rollouts.
    pub sampling: f64,
    /// Importance weights and IOC steps.
    pub ioc: f64,
    /// Dynamics fits and the shared prior's refit (wall time, the fits apportioned: see
    /// [`Gcl::iteration`]).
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
    /// The cost update of this iteration.
    pub ioc: IocSummary,
    /// The importance-weighted partition estimate over the whole background set under the
    /// updated cost: its effective sample size first.
    pub partition: PartitionStats,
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
    /// Task metrics of this iteration's samples (means at the last step; a JSON object).
    #[serde(serialize_with = "crate::run::named_values")]
    pub metrics: Vec<(String, f64)>,
    /// Fraction of action entries the env clipped.
    pub clipped: f64,
    /// Where the time went.
    pub seconds: Timings,
    /// Per condition.
    pub conditions: Vec<ConditionReport>,
}

/// One iteration's cost update.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct IocSummary {
    /// Loss terms of the first minibatch.
    pub first: LossTerms,
    /// Loss terms of the last minibatch.
    pub last: LossTerms,
    /// IOC steps per second.
    pub steps_per_second: f64,
}

impl Gcl {
    /// A fresh loop: θ initialized (seeded by the run seed), the first controllers as
    /// `config.init` says.
    pub fn new(sampler: &mut Sampler, task: &TaskInfo, config: &GclConfig, demos: &DemoData) -> Result<Gcl> {
        config.ioc.validate()?;
        let mut params = NeuralCostParams::init(&config.cost, task.dx, derive_seed(config.run.seed, &[4]))?;
        if config.cost_input != CostInput::Raw {
            let (shift, scale) = demos.state_statistics(config.cost_input);
            params.fold_input_affine(&shift, &scale)?;
        }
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

    /// The policy step's state (controllers, η, step_mult, dynamics priors).
    pub fn algorithm(&self) -> &TrajOptAlgorithm {
        &self.algorithm
    }

    /// Per run condition, every controller run so far, oldest first.
    pub fn history(&self) -> &[Vec<LinearGaussianPolicy>] {
        &self.history
    }

    /// Per run condition, the samples of each iteration.
    pub fn background(&self) -> &[Vec<SampleSet>] {
        &self.background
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
        for (tr, &m) in demo_trajs.iter_mut().zip(&demos.run_condition) {
            tr.condition = m;
        }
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
                    samples.push(IocTrajectory { states, action_cost, log_q, condition: Some(m) });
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
        let partition = partition_stats(&next.ioc.params, &demo_trajs, &sample_trajs, task.horizon)?;
        let ioc_seconds = ioc_started.elapsed().as_secs_f64();
        let cost = next.ioc.params.cost();
        let policy_started = Instant::now();
        let reports = if policy_step {
            next.algorithm.iteration(&sets, &cost, Some(&previous)).map_err(|e| at_iteration(itr, e))?
        } else {
            Vec::new()
        };
        // The shared prior's refit (if any) is dynamics work that no condition's clock holds.
        let shared_prior = if policy_step { next.algorithm.shared_prior_seconds() } else { 0.0 };
        let policy_wall = (policy_started.elapsed().as_secs_f64() - shared_prior).max(0.0);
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
            ioc: IocSummary {
                first: report.first,
                last: report.last,
                steps_per_second: if report.seconds > 0.0 { report.steps as f64 / report.seconds } else { 0.0 },
            },
            partition,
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
                dynamics: shared_prior + policy_wall * dyn_share,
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

/// A linear-Gaussian controller regressed on the demos `idx` step by step, with the unbiased
/// residual covariance where there are enough of them.
fn fit_controller(demos: &Demos, idx: &[usize], config: &GclConfig) -> Result<LinearGaussianPolicy> {
    let (t, dx, du) = (demos.horizon, demos.dx, demos.du);
    let s: Vec<&[f64]> = idx.iter().map(|&i| &demos.states[i * (t + 1) * dx..(i + 1) * (t + 1) * dx]).collect();
    let a: Vec<&[f64]> = idx.iter().map(|&i| &demos.commanded[i * t * du..(i + 1) * t * du]).collect();
    let p = LinearGaussianPolicy::fit(&s, &a, t, dx, du, config.demo_fit_regularization, config.demo_fit_min_var)?;
    // The regression's residual covariance is the maximum-likelihood one, short by
    // (N − dX − 1)/N: with 10 demos in 4 dimensions the fitted density would be half as wide as
    // the demos' and weight them as far likelier than they are.
    let n = idx.len();
    if n > dx + 1 { scale_covariance(&p, n as f64 / (n - dx - 1) as f64) } else { Ok(p) }
}

/// Pseudo-demos' worth of the pooled prior in [`DemoDensity::PerConditionPrior`] (its `m` and
/// `n0`; GPS's dynamics prior uses strength 1 the same way).
pub const DEMO_PRIOR_STRENGTH: f64 = 1.0;

/// The regression of `u_t` on `x_t` over the demos `own` with, per step, a normal-inverse-
/// Wishart prior from the demos `pool`: `μ0` their mean of `[x_t; u_t]`, `Φ = m Σ̂` their
/// maximum-likelihood covariance, `m = n0 =` [`DEMO_PRIOR_STRENGTH`].
fn fit_with_pooled_prior(
    demos: &Demos,
    own: &[usize],
    pool: &[usize],
    config: &GclConfig,
) -> Result<LinearGaussianPolicy> {
    use nalgebra::{DMatrix, DVector};
    let (t, dx, du) = (demos.horizon, demos.dx, demos.du);
    if own.is_empty() || pool.len() < 2 {
        return Err(Error::TooFewSamples {
            what: "a demo density with a pooled prior".into(),
            got: pool.len(),
            need: 2,
        });
    }
    let point = |i: usize, s: usize| {
        let mut z = DVector::<f64>::zeros(dx + du);
        z.rows_mut(0, dx).copy_from_slice(&demos.states[(i * (t + 1) + s) * dx..][..dx]);
        z.rows_mut(dx, du).copy_from_slice(&demos.commanded[(i * t + s) * du..][..du]);
        z
    };
    let m = DEMO_PRIOR_STRENGTH;
    let (mut gain, mut bias, mut covar) = (Vec::with_capacity(t), Vec::with_capacity(t), Vec::with_capacity(t));
    for s in 0..t {
        let mut mu0 = DVector::<f64>::zeros(dx + du);
        for &i in pool {
            mu0 += point(i, s);
        }
        mu0 /= pool.len() as f64;
        let mut phi = DMatrix::<f64>::zeros(dx + du, dx + du);
        for &i in pool {
            let d = point(i, s) - &mu0;
            phi += &d * d.transpose();
        }
        phi *= m / pool.len() as f64;
        let prior = crate::dynamics::NiwPrior { mu0, phi, m, n0: m };
        let mut pts = DMatrix::<f64>::zeros(own.len(), dx + du);
        for (r, &i) in own.iter().enumerate() {
            pts.row_mut(r).copy_from(&point(i, s).transpose());
        }
        let (k, kb, mut sigma) =
            crate::dynamics::lr_prior::gauss_fit_joint_prior(&pts, Some(&prior), dx, config.demo_fit_regularization)?;
        sigma = (&sigma + sigma.transpose()) * 0.5;
        for j in 0..du {
            sigma[(j, j)] += config.demo_fit_min_var;
        }
        gain.push(k);
        bias.push(kb);
        covar.push(sigma);
    }
    LinearGaussianPolicy::new(gain, bias, covar)
}

/// The model of a fitted demo density.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DensityModel {
    /// Whichever of the two below predicts each demo left out of its fit best.
    Auto,
    /// `u_t ~ N(K_t x_t + k_t, Σ_t)`, regressed step by step; needs ≥ dX + 2 demos, else the
    /// state-independent model with a warning (GPS's choice, and the default).
    Regression,
    /// `u_t ~ N(k_t, Σ_t)`: the demos' mean and unbiased covariance of `u_t` (diagonal below
    /// dU + 2 demos); needs ≥ 2, and dU + 2 to be judged on held-out demos.
    StateIndependent,
}

impl DensityModel {
    fn name(self) -> &'static str {
        match self {
            DensityModel::Auto => "the better of the two on held-out demos",
            DensityModel::Regression => "linear-Gaussian regression on the state",
            DensityModel::StateIndependent => "state-independent Gaussian per step",
        }
    }

    /// Demos each fit needs for its held-out likelihoods to mean something: a regression's
    /// residual covariance, or the full action covariance, with degrees of freedom left.
    fn min_demos(self, dx: usize, du: usize) -> usize {
        match self {
            DensityModel::Regression | DensityModel::Auto => dx + 2,
            DensityModel::StateIndependent => du + 2,
        }
    }

    fn fit(self, demos: &Demos, idx: &[usize], config: &GclConfig) -> Result<LinearGaussianPolicy> {
        match self {
            DensityModel::Regression | DensityModel::Auto => fit_controller(demos, idx, config),
            DensityModel::StateIndependent => fit_state_independent(demos, idx, config),
        }
    }
}

/// A demo density fitted to one set of demos.
struct DensityFit {
    /// Fitted to the whole set.
    full: LinearGaussianPolicy,
    /// Per demo of the set, in its order, the same model fitted without it (None: too few).
    held_out: Option<Vec<LinearGaussianPolicy>>,
    /// The model and the held-out log-likelihoods it was chosen by.
    note: String,
    /// What had to be given up.
    warning: Option<String>,
}

/// The demo density of the demos `idx` (see [`DemoDensity`]). Of the two models, the one whose
/// fits predict each demo left out of them best (the sum of the held-out log-likelihoods) is
/// chosen: a regression on 19 demos from 12 starts in 10-d follows the demos it saw and puts a
/// demo from a start of its own at −10³ nats, where the state-independent Gaussian keeps every
/// demo within a few nats of the others; with 40 demos of one feedback controller in 4-d the
/// regression wins by far.
fn fit_demo_density(demos: &Demos, idx: &[usize], config: &GclConfig) -> Result<DensityFit> {
    let (t, dx, du) = (demos.horizon, demos.dx, demos.du);
    let n = idx.len();
    if n < 2 {
        return Err(Error::TooFewSamples { what: "a demo density (demos to fit it to)".into(), got: n, need: 2 });
    }
    let ll = |p: &LinearGaussianPolicy, i: usize| {
        p.log_likelihood(
            &demos.states[i * (t + 1) * dx..(i + 1) * (t + 1) * dx],
            &demos.commanded[i * t * du..(i + 1) * t * du],
        )
    };
    let candidates = match config.demo_model {
        DensityModel::Auto => vec![DensityModel::Regression, DensityModel::StateIndependent],
        DensityModel::Regression if n >= dx + 2 => vec![DensityModel::Regression],
        // Too few for a regression: the state-independent model, with the warning below.
        _ => vec![DensityModel::StateIndependent],
    };
    let mut scored = Vec::new();
    for model in candidates {
        if n - 1 < model.min_demos(dx, du) {
            continue;
        }
        let mut fits = Vec::with_capacity(n);
        let mut total = 0.0;
        for &i in idx {
            let rest: Vec<usize> = idx.iter().copied().filter(|&j| j != i).collect();
            let p = model.fit(demos, &rest, config)?;
            total += ll(&p, i)?;
            fits.push(p);
        }
        scored.push((model, fits, total));
    }
    let few = |model: DensityModel| {
        (model == DensityModel::StateIndependent && n < dx + 3).then(|| {
            format!(
                "{n} demos are too few for a demo density regressed on the state in dX = {dx} (each fit without \
                 one demo needs ≥ {}); a state-independent Gaussian per step with {} covariance instead{}",
                dx + 2,
                if n >= du + 2 { "full" } else { "diagonal" },
                if n < du + 3 { ", evaluated in sample (too few to leave one out)" } else { "" }
            )
        })
    };
    let best = scored.iter().enumerate().max_by(|a, b| a.1.2.total_cmp(&b.1.2)).map(|(k, _)| k);
    let Some(best) = best else {
        // Too few to leave one out: the forced regression, or the state-independent fit, in
        // sample.
        let model = if config.demo_model == DensityModel::Regression && n >= dx + 2 {
            DensityModel::Regression
        } else {
            DensityModel::StateIndependent
        };
        return Ok(DensityFit {
            full: model.fit(demos, idx, config)?,
            held_out: None,
            note: format!("{n} demos: {} (in sample)", model.name()),
            warning: few(model),
        });
    };
    let (model, fits, chosen_total) = scored.swap_remove(best);
    let others: String = scored.iter().map(|s| format!(" against {:.0} for the {}", s.2, s.0.name())).collect();
    let note = format!("{n} demos: {}; held-out log-likelihood {chosen_total:.0}{others}", model.name());
    Ok(DensityFit { full: model.fit(demos, idx, config)?, held_out: Some(fits), note, warning: few(model) })
}

/// A state-independent Gaussian per step (`K_t = 0`): the demos' mean and unbiased covariance
/// of `u_t`, diagonal below dU + 2 demos.
fn fit_state_independent(demos: &Demos, idx: &[usize], config: &GclConfig) -> Result<LinearGaussianPolicy> {
    let (t, dx, du) = (demos.horizon, demos.dx, demos.du);
    let n = idx.len();
    if n < 2 {
        return Err(Error::TooFewSamples { what: "a state-independent demo density".into(), got: n, need: 2 });
    }
    let full = n >= du + 2;
    let (mut gain, mut bias, mut covar) = (Vec::with_capacity(t), Vec::with_capacity(t), Vec::with_capacity(t));
    let u = |i: usize, s: usize| {
        nalgebra::DVector::from_column_slice(&demos.commanded[(i * t + s) * du..(i * t + s + 1) * du])
    };
    for s in 0..t {
        let mut mean = nalgebra::DVector::<f64>::zeros(du);
        for &i in idx {
            mean += u(i, s);
        }
        mean /= n as f64;
        let mut cov = nalgebra::DMatrix::<f64>::zeros(du, du);
        for &i in idx {
            let d = u(i, s) - &mean;
            cov += &d * d.transpose();
        }
        cov /= (n - 1) as f64;
        if !full {
            cov = nalgebra::DMatrix::from_diagonal(&cov.diagonal());
        }
        for j in 0..du {
            cov[(j, j)] += config.demo_fit_min_var;
        }
        crate::error::check_finite(&format!("demo density at t = {s}"), cov.as_slice())?;
        gain.push(nalgebra::DMatrix::zeros(du, dx));
        bias.push(mean);
        covar.push(cov);
    }
    LinearGaussianPolicy::new(gain, bias, covar)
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
            cost: None,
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
        let (loo, in_sample) = (data(DemoDensity::Pooled), data(DemoDensity::PooledInSample));
        assert!(loo.warnings.is_empty(), "{:?}", loo.warnings);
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

    #[test]
    fn state_statistics_scale_by_the_demos_spread_and_floor_a_constant_entry() {
        // dX = 1, states 0.3 i − 0.5 + 0.1 s over 5 demos and T = 4 steps.
        let (demos, task) = demos_and_task();
        let data = DemoData::new(&demos, &task, &GclConfig::default()).unwrap();
        let xs: Vec<f64> = (0..5).flat_map(|i| (0..4).map(move |s| 0.3 * i as f64 - 0.5 + 0.1 * s as f64)).collect();
        let mean = xs.iter().sum::<f64>() / 20.0;
        let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 20.0).sqrt();
        let (shift, scale) = data.state_statistics(CostInput::Standardized);
        assert!((shift[0] - mean).abs() < 1e-12 && (scale[0] - 1.0 / sd).abs() < 1e-9, "{shift:?} {scale:?}");
        assert_eq!(data.state_statistics(CostInput::Scaled).0, vec![0.0]);
        // A second, constant entry is floored at 1e-3 of the largest spread, not divided by 0.
        let (demos, task) = reacher_like(&[3, 3, 3, 3], 4);
        let mut demos = demos;
        for x in demos.states.chunks_mut(10) {
            x[9] = 2.0;
        }
        let data = DemoData::new(&demos, &task, &GclConfig::default()).unwrap();
        let (_, scale) = data.state_statistics(CostInput::Scaled);
        let widest = scale.iter().copied().fold(f64::INFINITY, f64::min); // 1/σ of the largest spread
        assert!(scale[9].is_finite() && (scale[9] * 1e-3 - widest).abs() < 1e-9 * widest, "{scale:?}");
    }

    /// `per_condition` demos on each of `per_condition.len()` conditions, T = 20, dX = 10,
    /// dU = 3, all drawn from one linear-Gaussian controller on stable linear dynamics (so every
    /// demo is as likely as any other under a sound density).
    fn reacher_like(per_condition: &[usize], seed: u64) -> (Demos, TaskInfo) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let (t, dx, du) = (20, 10, 3);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut g = || -> f64 { StandardNormal.sample(&mut rng) };
        let (mut states, mut actions, mut condition) = (Vec::new(), Vec::new(), Vec::new());
        for (c, &n) in per_condition.iter().enumerate() {
            let x0: Vec<f64> = (0..dx).map(|j| ((c * 7 + j * 3) % 11) as f64 * 0.1 - 0.5).collect();
            for _ in 0..n {
                let mut x = x0.clone();
                for s in 0..t {
                    states.extend_from_slice(&x);
                    let u: Vec<f64> =
                        (0..du).map(|k| -0.5 * x[k] - 0.2 * x[k + du] + 0.05 * s as f64 + 0.1 * g()).collect();
                    for j in 0..dx {
                        x[j] = 0.9 * x[j] + 0.1 * u[j % du] + 0.01 * g();
                    }
                    actions.extend_from_slice(&u);
                }
                states.extend_from_slice(&x);
                condition.push(c);
            }
        }
        let n = condition.len();
        let k = per_condition.len();
        let demos = Demos {
            env_id: "PointMass-v0".into(),
            horizon: t,
            dx,
            du,
            conditions: (0..k).collect(),
            task: serde_json::Map::new(),
            states,
            commanded: actions.clone(),
            actions,
            rewards: vec![0.0; n * t],
            noise: vec![0.0; n * t * du],
            condition,
            controllers: vec![LinearGaussianPolicy::constant(t, dx, &[0.0; 3], 1.0).unwrap(); k],
            created_by: "test".into(),
        };
        let task = TaskInfo {
            env_id: "PointMass-v0".into(),
            dx,
            du,
            horizon: t,
            conditions: (0..k).collect(),
            reset_options: vec![gymwire_proto::Dict::new(); k],
            metrics: Vec::new(),
            dt: 0.05,
            cost: None,
        };
        (demos, task)
    }

    /// Each demo's log-likelihood under the density its importance weight uses.
    fn demo_log_q(data: &DemoData) -> Vec<f64> {
        (0..data.trajectories.len())
            .map(|i| {
                data.densities[data.density_of_demo[i]].log_likelihood(&data.trajectories[i].states, &data.commanded[i])
            })
            .collect::<Result<Vec<f64>>>()
            .unwrap()
    }

    fn spread(v: &[f64]) -> f64 {
        v.iter().copied().fold(f64::NEG_INFINITY, f64::max) - v.iter().copied().fold(f64::INFINITY, f64::min)
    }

    /// The first round's failure: per-condition fits on conditions of two and one demos in 10-d
    /// put the demos between +1,090 and −138,286 nats. Every density here must give each demo,
    /// alike in distribution, a finite log-likelihood within a few nats per action entry of the
    /// others'; the old fits miss that by orders of magnitude.
    #[test]
    fn demo_densities_of_two_and_one_demo_conditions_stay_finite_and_comparable() {
        let bound = |d: &Demos| 2.0 * (d.horizon * d.du) as f64;
        // The reacher's layout: 20 demos, 2 on each of 8 conditions and 1 on 4 others.
        let (demos, task) = reacher_like(&[2, 2, 2, 2, 2, 2, 2, 2, 1, 1, 1, 1], 1);
        for density in [DemoDensity::Pooled, DemoDensity::PerCondition] {
            let config = GclConfig { demo_density: density, demo_model: DensityModel::Auto, ..GclConfig::default() };
            let data = DemoData::new(&demos, &task, &config).unwrap();
            let ll = demo_log_q(&data);
            assert!(ll.iter().all(|v| v.is_finite()), "{density:?}: {ll:?}");
            assert!(spread(&ll) < bound(&demos), "{density:?}: log q spans {}: {ll:?}", spread(&ll));
            // No condition has enough demos of its own: one density for every sample.
            assert!(data.density_of_condition.iter().all(|&k| k == data.density_of_condition[0]));
            assert!(data.warnings.is_empty(), "20 demos suffice for a regression in dX = 10: {:?}", data.warnings);
            // Starts of their own put single demos outside what a regression on the others
            // saw: the held-out likelihoods choose the state-independent model.
            assert!(
                data.notes.iter().all(|n| n.contains("state-independent") && n.contains("against")),
                "{:?}",
                data.notes
            );
        }
        // Just a 2-demo and a 1-demo condition: too few for any regression in 10-d.
        let (demos, task) = reacher_like(&[2, 1], 2);
        let config =
            GclConfig { demo_density: DemoDensity::Pooled, demo_model: DensityModel::Auto, ..GclConfig::default() };
        let data = DemoData::new(&demos, &task, &config).unwrap();
        let ll = demo_log_q(&data);
        assert!(ll.iter().all(|v| v.is_finite()) && spread(&ll) < bound(&demos), "{ll:?}");
        assert!(data.warnings.iter().any(|w| w.contains("state-independent")), "{:?}", data.warnings);
        assert!((0..demos.horizon).all(|t| data.densities[0].gain(t).iter().all(|&k| k == 0.0)));

        // What the first round did, for contrast: a regression on each condition's own two
        // demos, the single demo under a fit to the other two. Its spread is what the bound
        // above rules out.
        let (demos, _) = reacher_like(&[2, 2, 2, 2, 2, 2, 2, 2, 1, 1, 1, 1], 1);
        let per = |idx: &[usize]| fit_controller(&demos, idx, &config).unwrap();
        let own = per(&[0, 1]);
        let single_under_rest = per(&(0..19).collect::<Vec<_>>());
        let d = |i: usize, p: &LinearGaussianPolicy| {
            let (t, dx, du) = (demos.horizon, demos.dx, demos.du);
            p.log_likelihood(
                &demos.states[i * (t + 1) * dx..(i + 1) * (t + 1) * dx],
                &demos.commanded[i * t * du..(i + 1) * t * du],
            )
            .unwrap()
        };
        let old = [d(0, &own), d(19, &single_under_rest)];
        assert!(spread(&old) > bound(&demos), "the old fits were degenerate: {old:?}");
    }

    #[test]
    fn per_condition_densities_with_a_pooled_prior_follow_their_demos_without_collapsing() {
        let (demos, task) = reacher_like(&[2, 2, 2, 2, 2, 2, 2, 2, 1, 1, 1, 1], 1);
        let config = GclConfig { demo_density: DemoDensity::PerConditionPrior, ..GclConfig::default() };
        let data = DemoData::new(&demos, &task, &config).unwrap();
        assert_eq!(data.densities.len(), demos.conditions.len(), "one density per condition");
        let ll = demo_log_q(&data);
        let bound = 2.0 * (demos.horizon * demos.du) as f64;
        assert!(ll.iter().all(|v| v.is_finite()) && spread(&ll) < bound, "log q spans {}: {ll:?}", spread(&ll));
        // The covariance keeps the pooled scale: no step's noise collapses onto one demo.
        let pooled = GclConfig { demo_density: DemoDensity::PooledInSample, ..GclConfig::default() };
        let pooled = DemoData::new(&demos, &task, &pooled).unwrap();
        let min_eig = |p: &LinearGaussianPolicy| {
            (0..demos.horizon).map(|t| p.covar(t).symmetric_eigenvalues().min()).fold(f64::INFINITY, f64::min)
        };
        let floor = 0.1 * min_eig(&pooled.densities[0]);
        for (c, p) in data.densities.iter().enumerate() {
            assert!(min_eig(p) > floor, "condition {c}: smallest noise variance {} under {floor}", min_eig(p));
        }
        // The mean follows the condition's own demo: a single-demo condition's demo is likelier
        // under its own density than under the pooled one.
        let (t, dx, du) = (demos.horizon, demos.dx, demos.du);
        let i = demos.len() - 1;
        let own = data.densities[demos.condition[i]]
            .log_likelihood(&demos.states[i * (t + 1) * dx..][..(t + 1) * dx], &demos.commanded[i * t * du..][..t * du])
            .unwrap();
        let all = pooled.densities[0]
            .log_likelihood(&demos.states[i * (t + 1) * dx..][..(t + 1) * dx], &demos.commanded[i * t * du..][..t * du])
            .unwrap();
        assert!(own > all, "own {own} vs pooled {all}");
    }
}
