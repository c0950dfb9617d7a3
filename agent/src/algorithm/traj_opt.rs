//! The policy step run as trajectory optimization under unknown dynamics (GPS's
//! `AlgorithmTrajOpt`): per iteration and per condition, fit the dynamics to the new samples
//! (with the GMM prior), adapt the step size from the last step's predicted and actual
//! improvement, and run the KL-constrained MaxEnt LQR under the cost.
//!
//! Guided cost learning calls [`TrajOptAlgorithm::iteration`] with the learned cost of this
//! iteration and the one before (the step size is judged with the cost the last step
//! optimized); `gcl optimize` calls it with the task's true cost for both.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::algorithm::optimize::derive_seed;
use crate::cost::{Cost, TrajCost};
use crate::dynamics::synthetic::VAR_LIMIT as SYNTHETIC_VAR_LIMIT;
use crate::dynamics::{
    DynamicsFitConfig, DynamicsPriorGmm, DynamicsPriorGmmConfig, LinearGaussianDynamics, fit_dynamics,
    synthetic_samples,
};
use crate::error::{Error, Result};
use crate::policy::LinearGaussianPolicy;
use crate::sample::SampleSet;
use crate::traj_opt::{StepSizeConfig, TrajOptConfig, TrajOptLqr, estimate_cost, step_adjust};

/// Settings of the loop; defaults are GPS's.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlgorithmConfig {
    /// The LQR and its η search (ν, kl_step, η bracket).
    pub traj_opt: TrajOptConfig,
    /// Bounds of `step_mult`.
    pub step_size: StepSizeConfig,
    /// Regularization of the dynamics fit.
    pub dynamics: DynamicsFitConfig,
    /// The GMM prior of the dynamics.
    pub prior: DynamicsPriorGmmConfig,
    /// η of the first step (GPS: 1).
    pub initial_eta: f64,
    /// `step_mult` of the first step (GPS: 1).
    pub initial_step_mult: f64,
    /// One dynamics prior for all conditions, fitted to every condition's samples and keeping
    /// `prior.max_samples` trajectories *per condition* (GPS: one prior per condition). Where the
    /// conditions share their physics (the peg's hole positions), the pooled mixture sees M
    /// times the data.
    pub shared_prior: bool,
    /// Trajectories drawn from each condition's fitted dynamics under its current controller
    /// and added to the real samples when the cost is quadratized for the LQR and for the step
    /// size (GPS experimental branch `synthetic_cost_samples`: 0 by default, 100 in its IOC
    /// experiments). A learned cost is a different function away from the five real samples;
    /// see [`crate::dynamics::synthetic`].
    pub synthetic_cost_samples: usize,
    /// Seed of the synthetic samples' noise (mixed with the iteration and condition).
    pub synthetic_seed: u64,
}

impl Default for AlgorithmConfig {
    fn default() -> Self {
        AlgorithmConfig {
            traj_opt: TrajOptConfig::default(),
            step_size: StepSizeConfig::default(),
            dynamics: DynamicsFitConfig::default(),
            prior: DynamicsPriorGmmConfig::default(),
            initial_eta: 1.0,
            initial_step_mult: 1.0,
            shared_prior: false,
            synthetic_cost_samples: 0,
            synthetic_seed: 0,
        }
    }
}

/// What one iteration did for one condition.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ConditionReport {
    /// Mean over this iteration's samples of `Σ_t c(x_t, u_t)` under the cost.
    pub sample_cost: f64,
    /// `KL(p_new ‖ p_old)` of the new controller, summed over time.
    pub kl: f64,
    /// `ε_tot = kl_step · step_mult · T`.
    pub kl_target: f64,
    /// η of the new controller.
    pub eta: f64,
    /// `step_mult` the step used.
    pub step_mult: f64,
    /// Dual iterations of the η search.
    pub dual_iterations: usize,
    /// The η search hit the KL target within 10%.
    pub converged: bool,
    /// The KL constraint was inactive (KL below target at the smallest η).
    pub inactive: bool,
    /// `previous − new_predicted` expected cost (none in the first iteration).
    pub predicted_improvement: Option<f64>,
    /// `previous − new_actual` expected cost (none in the first iteration).
    pub actual_improvement: Option<f64>,
    /// Entropy of the new controller's action noise, summed over time.
    pub entropy: f64,
    /// Seconds in the dynamics fit (prior update included; the shared prior's is not).
    pub dynamics_seconds: f64,
    /// Seconds in the cost quadratization, step-size rule and policy step.
    pub policy_seconds: f64,
}

/// One condition's state between iterations.
#[derive(Clone, Debug)]
pub struct ConditionState {
    /// The controller the next samples are drawn from.
    pub policy: LinearGaussianPolicy,
    /// η to start the next search from.
    pub eta: f64,
    /// The step-size multiplier.
    pub step_mult: f64,
    /// The dynamics prior, fed with every iteration's samples (unused, empty, with a shared
    /// prior: see [`AlgorithmConfig::shared_prior`]).
    pub prior: DynamicsPriorGmm,
    /// The controller, fitted dynamics and cost model of the last iteration's samples (what
    /// the step-size rule compares against).
    pub last: Option<(LinearGaussianPolicy, LinearGaussianDynamics, TrajCost)>,
}

/// The loop's state: one [`ConditionState`] per condition.
#[derive(Clone, Debug)]
pub struct TrajOptAlgorithm {
    /// Settings.
    pub config: AlgorithmConfig,
    conditions: Vec<ConditionState>,
    /// The prior of all conditions when `config.shared_prior`.
    shared: Option<DynamicsPriorGmm>,
    iteration: usize,
    /// Wall seconds of the last iteration's shared-prior update (0 without a shared prior): it
    /// runs before the per-condition threads, so no condition's clock holds it.
    shared_prior_seconds: f64,
}

impl TrajOptAlgorithm {
    /// Starts from one initial controller per condition; all must share (T, dX, dU).
    pub fn new(config: AlgorithmConfig, policies: Vec<LinearGaussianPolicy>) -> Result<Self> {
        let first = policies
            .first()
            .ok_or_else(|| Error::InvalidArgument("no conditions: need at least one initial controller".into()))?;
        let dims = (first.horizon(), first.dx(), first.du());
        if let Some((i, p)) = policies.iter().enumerate().find(|(_, p)| (p.horizon(), p.dx(), p.du()) != dims) {
            return Err(Error::InvalidArgument(format!(
                "initial controller {i} is for (T, dX, dU) = {:?}; controller 0 is for {dims:?}",
                (p.horizon(), p.dx(), p.du())
            )));
        }
        let ss = config.step_size;
        if !(ss.min_step_mult > 0.0 && ss.min_step_mult <= ss.max_step_mult && ss.max_step_mult.is_finite()) {
            // step_adjust clamps to these bounds; a reversed or NaN pair would make it panic.
            return Err(Error::InvalidArgument(format!(
                "step-size bounds need 0 < min_step_mult ≤ max_step_mult < ∞; got [{}, {}]",
                ss.min_step_mult, ss.max_step_mult
            )));
        }
        if !(config.initial_eta > 0.0 && config.initial_step_mult > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "initial η and step_mult must be > 0; got {} and {}",
                config.initial_eta, config.initial_step_mult
            )));
        }
        let conditions: Vec<ConditionState> = policies
            .into_iter()
            .map(|policy| ConditionState {
                policy,
                eta: config.initial_eta,
                step_mult: config.initial_step_mult,
                prior: DynamicsPriorGmm::new(config.prior),
                last: None,
            })
            .collect();
        let shared = config.shared_prior.then(|| {
            let mut c = config.prior;
            c.max_samples = c.max_samples.saturating_mul(conditions.len());
            DynamicsPriorGmm::new(c)
        });
        Ok(TrajOptAlgorithm { config, conditions, shared, iteration: 0, shared_prior_seconds: 0.0 })
    }

    /// Resumes from saved per-condition states (and the shared prior, when the config has one)
    /// at iteration `iteration`.
    pub fn from_states(
        config: AlgorithmConfig,
        conditions: Vec<ConditionState>,
        shared: Option<DynamicsPriorGmm>,
        iteration: usize,
    ) -> Result<Self> {
        let policies = conditions.iter().map(|c| c.policy.clone()).collect();
        let fresh = Self::new(config, policies)?;
        if config.shared_prior != shared.is_some() && iteration > 0 {
            return Err(Error::InvalidArgument(format!(
                "the saved state {} a shared dynamics prior but the config says shared_prior = {}",
                if shared.is_some() { "has" } else { "lacks" },
                config.shared_prior
            )));
        }
        Ok(TrajOptAlgorithm {
            config,
            conditions,
            shared: shared.or(fresh.shared),
            iteration,
            shared_prior_seconds: 0.0,
        })
    }

    /// The prior of all conditions, when `config.shared_prior`.
    pub fn shared_prior(&self) -> Option<&DynamicsPriorGmm> {
        self.shared.as_ref()
    }

    /// Iterations run so far.
    pub fn iteration_count(&self) -> usize {
        self.iteration
    }

    /// The per-condition states.
    pub fn conditions(&self) -> &[ConditionState] {
        &self.conditions
    }

    /// The current controller of every condition (what to sample next).
    pub fn policies(&self) -> Vec<&LinearGaussianPolicy> {
        self.conditions.iter().map(|c| &c.policy).collect()
    }

    /// Wall seconds the last [`iteration`](Self::iteration) spent refitting the shared dynamics
    /// prior (0 without one), before the per-condition work.
    pub fn shared_prior_seconds(&self) -> f64 {
        self.shared_prior_seconds
    }

    /// One iteration on `samples[m]`, the samples of condition m drawn from its current
    /// controller: dynamics fit, step-size update judged with `previous_cost` (the cost the
    /// last step optimized; `None`: `cost`), and the policy step under `cost`.
    ///
    /// Conditions run in parallel on scoped threads. Either every condition advances or, on an
    /// error, none does: the state is as before the call.
    pub fn iteration(
        &mut self,
        samples: &[SampleSet],
        cost: &(dyn Cost + Sync),
        previous_cost: Option<&(dyn Cost + Sync)>,
    ) -> Result<Vec<ConditionReport>> {
        if samples.len() != self.conditions.len() {
            return Err(Error::dim("sample sets (one per condition)", samples.len(), self.conditions.len()));
        }
        let p0 = &self.conditions[0].policy;
        let dims = (p0.horizon(), p0.dx(), p0.du());
        for (m, s) in samples.iter().enumerate() {
            if (s.horizon(), s.dx(), s.du()) != dims {
                return Err(Error::InvalidArgument(format!(
                    "samples of condition {m} are (T, dX, dU) = {:?}; the controllers are {dims:?}",
                    (s.horizon(), s.dx(), s.du())
                )));
            }
        }
        cost.check_dims(dims.1, dims.2)?;
        let config = self.config;
        // The shared prior learns from every condition's samples first, on a copy, so a failure
        // below leaves it as it was.
        let started = std::time::Instant::now();
        let shared = match &self.shared {
            Some(p) => {
                let mut p = p.clone();
                p.update(&concat(samples)?)?;
                Some(p)
            }
            None => None,
        };
        let shared_prior_seconds = if shared.is_some() { started.elapsed().as_secs_f64() } else { 0.0 };
        let shared_ref = shared.as_ref();
        let iteration = self.iteration as u64;
        let results: Vec<Result<(ConditionState, ConditionReport)>> = std::thread::scope(|scope| {
            let handles: Vec<_> = self
                .conditions
                .iter()
                .zip(samples)
                .enumerate()
                .map(|(m, (state, s))| {
                    scope.spawn(move || {
                        let seed = derive_seed(config.synthetic_seed, &[iteration, m as u64]);
                        condition_iteration(&config, state, s, cost, previous_cost, shared_ref, seed)
                            .map_err(|e| in_condition(m, e))
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| Err(Error::InvalidArgument("a policy-step thread panicked".into())))
                })
                .collect()
        });
        let mut next = Vec::with_capacity(results.len());
        let mut reports = Vec::with_capacity(results.len());
        for r in results {
            let (s, rep) = r?;
            next.push(s);
            reports.push(rep);
        }
        self.conditions = next;
        if shared.is_some() {
            self.shared = shared;
        }
        self.shared_prior_seconds = shared_prior_seconds;
        self.iteration += 1;
        Ok(reports)
    }
}

/// All conditions' trajectories in one set, condition by condition.
fn concat(samples: &[SampleSet]) -> Result<SampleSet> {
    let s0 = &samples[0];
    let (mut states, mut actions, mut commanded) = (Vec::new(), Vec::new(), Vec::new());
    let mut n = 0;
    for s in samples {
        for i in 0..s.len() {
            states.extend_from_slice(s.states(i));
            actions.extend_from_slice(s.actions(i));
            commanded.extend_from_slice(s.commanded(i));
            n += 1;
        }
    }
    SampleSet::with_commanded(n, s0.horizon(), s0.dx(), s0.du(), states, actions, commanded)
}

/// Says which condition failed, keeping the error's kind.
fn in_condition(m: usize, e: Error) -> Error {
    match e {
        Error::InvalidArgument(s) => Error::InvalidArgument(format!("condition {m}: {s}")),
        Error::NonFinite { what, at, value } => Error::NonFinite { what: format!("condition {m}: {what}"), at, value },
        Error::NotPositiveDefinite { what } => Error::NotPositiveDefinite { what: format!("condition {m}: {what}") },
        other => other,
    }
}

/// GPS `_update_dynamics`, `_update_step_size` and `_update_trajectories` for one condition,
/// on a copy of its state.
fn condition_iteration(
    config: &AlgorithmConfig,
    state: &ConditionState,
    samples: &SampleSet,
    cost: &(dyn Cost + Sync),
    previous_cost: Option<&(dyn Cost + Sync)>,
    shared: Option<&DynamicsPriorGmm>,
    synthetic_seed: u64,
) -> Result<(ConditionState, ConditionReport)> {
    let mut next = state.clone();
    let started = std::time::Instant::now();
    let dynamics = match shared {
        Some(p) => fit_dynamics(samples, Some(p), &config.dynamics)?,
        None => {
            next.prior.update(samples)?;
            fit_dynamics(samples, Some(&next.prior), &config.dynamics)?
        }
    };

    let dynamics_seconds = started.elapsed().as_secs_f64();
    let started = std::time::Instant::now();
    let derivs = cost.eval_samples(samples)?;
    let sample_cost = derivs.iter().map(|d| d.total()).sum::<f64>() / samples.len() as f64;
    // The points the cost is quadratized on: the real samples, and where configured draws from
    // the fitted dynamics under the controller that produced them (GPS `_eval_cost`).
    let quadratized_on = match config.synthetic_cost_samples {
        0 => None,
        n => {
            let mut rng = ChaCha8Rng::seed_from_u64(synthetic_seed);
            let syn = synthetic_samples(&state.policy, &dynamics, samples, n, SYNTHETIC_VAR_LIMIT, &mut rng)?;
            Some(concat(&[syn, samples.clone()])?)
        }
    };
    let traj_cost = match &quadratized_on {
        None => TrajCost::from_derivs(&derivs, samples)?,
        Some(all) => TrajCost::from_samples(cost, all)?,
    };

    // Step size (GPS `_stepadjust`): all three expectations under the cost the last step
    // optimized, quadratized around the samples each set of dynamics came from.
    let (mut predicted, mut actual) = (None, None);
    if let Some((last_policy, last_dynamics, last_cost)) = &state.last {
        let judged = match previous_cost {
            Some(p) => TrajCost::from_samples(p, quadratized_on.as_ref().unwrap_or(samples))?,
            None => traj_cost.clone(),
        };
        let previous: f64 = estimate_cost(last_policy, last_dynamics, last_cost)?.iter().sum();
        let new_predicted: f64 = estimate_cost(&state.policy, last_dynamics, last_cost)?.iter().sum();
        let new_actual: f64 = estimate_cost(&state.policy, &dynamics, &judged)?.iter().sum();
        let adj = step_adjust(state.step_mult, previous, new_predicted, new_actual, &config.step_size);
        if !adj.step_mult.is_finite() {
            return Err(Error::NonFinite {
                what: "step_mult".into(),
                at: format!("expected costs previous {previous}, predicted {new_predicted}, actual {new_actual}"),
                value: adj.step_mult,
            });
        }
        next.step_mult = adj.step_mult;
        predicted = Some(adj.predicted_improvement);
        actual = Some(adj.actual_improvement);
    }

    let p = &state.policy;
    let mut solver = TrajOptLqr::new(config.traj_opt, p.horizon(), p.dx(), p.du());
    let r = solver.update(p, &dynamics, &traj_cost, state.eta, next.step_mult)?;
    let report = ConditionReport {
        sample_cost,
        kl: r.kl,
        kl_target: r.kl_target,
        eta: r.eta,
        step_mult: next.step_mult,
        dual_iterations: r.iterations,
        converged: r.converged,
        inactive: r.inactive,
        predicted_improvement: predicted,
        actual_improvement: actual,
        entropy: r.policy.entropy(),
        dynamics_seconds,
        policy_seconds: started.elapsed().as_secs_f64(),
    };
    next.last = Some((state.policy.clone(), dynamics, traj_cost));
    next.policy = r.policy;
    next.eta = r.eta;
    Ok((next, report))
}
