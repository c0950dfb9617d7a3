//! The policy step: KL-constrained maximum-entropy LQR (GPS's `TrajOptLQRPython`), the KL
//! between trajectory distributions ([`kl`]), and the step-size rule ([`step_size`]).
//!
//! [`TrajOptLqr::update`] searches the dual variable η: each iteration runs the backward pass
//! ([`lqr::backward`]) on `(c − η log p̂)/(η + ν)`, the forward pass ([`lqr::forward`]) under the
//! fitted dynamics, and compares `KL(p ‖ p̂)` with `ε_tot = kl_step · step_mult · T`.

pub mod kl;
pub mod lqr;
pub mod step_size;

use crate::cost::TrajCost;
use crate::dynamics::LinearGaussianDynamics;
use crate::error::{Error, Result};
use crate::policy::LinearGaussianPolicy;

pub use kl::{traj_kl, traj_kl_per_step};
pub use lqr::{LqrWorkspace, Marginals, backward, forward};
pub use step_size::{StepAdjust, StepSizeConfig, estimate_cost, expected_cost_of_marginals, step_adjust};

/// Settings of the policy step. Defaults are GPS's (`TRAJ_OPT_LQR`, `DGD_MAX_ITER`, ALG
/// `kl_step`).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrajOptConfig {
    /// Entropy weight ν (GPS `max_ent_traj`): 1 for MaxEnt (GCL), 0 for the ablation.
    pub nu: f64,
    /// Base KL step per time step (GPS `kl_step`, 0.2).
    pub kl_step: f64,
    /// Lower end of the η bracket (1e-8).
    pub min_eta: f64,
    /// Upper end of the η bracket, and the limit for the PD fix (1e16).
    pub max_eta: f64,
    /// First increment of η when Q_uu is indefinite, doubled on every failure (GPS `del0`, 1e-4).
    pub del0: f64,
    /// Most dual iterations (GPS `DGD_MAX_ITER`, 50).
    pub max_iterations: usize,
}

impl Default for TrajOptConfig {
    fn default() -> Self {
        TrajOptConfig { nu: 1.0, kl_step: 0.2, min_eta: 1e-8, max_eta: 1e16, del0: 1e-4, max_iterations: 50 }
    }
}

/// The result of one policy step.
#[derive(Clone, Debug, PartialEq)]
pub struct TrajOptResult {
    /// The new controller.
    pub policy: LinearGaussianPolicy,
    /// The η it was computed with (start the next step from it, as GPS does).
    pub eta: f64,
    /// `KL(p ‖ p̂)` summed over time.
    pub kl: f64,
    /// `ε_tot = kl_step · step_mult · T`.
    pub kl_target: f64,
    /// Dual iterations run.
    pub iterations: usize,
    /// `|KL − ε_tot| < 0.1 ε_tot` was reached.
    pub converged: bool,
    /// KL stayed below the target at the smallest η: the constraint is inactive and the policy
    /// is the unconstrained optimum under the fitted dynamics (not a failure).
    pub inactive: bool,
}

/// The KL-constrained LQR with reusable buffers for one (T, dX, dU).
#[derive(Clone, Debug)]
pub struct TrajOptLqr {
    /// Settings.
    pub config: TrajOptConfig,
    ws: LqrWorkspace,
    marginals: Marginals,
    horizon: usize,
    dx: usize,
    du: usize,
}

impl TrajOptLqr {
    /// A solver for horizon T, state dX, action dU.
    pub fn new(config: TrajOptConfig, horizon: usize, dx: usize, du: usize) -> Self {
        TrajOptLqr {
            config,
            ws: LqrWorkspace::new(horizon, dx, du),
            marginals: Marginals::zeros(horizon, dx, du),
            horizon,
            dx,
            du,
        }
    }

    /// One policy step from `prev` (GPS `TrajOptLQRPython.update`, bracketing version): starting
    /// at `eta`, run backward and forward passes and move η in log space inside
    /// `[min_eta, max_eta]` — KL too small: `max_eta ← η`, `η ← max(√(min·max), 0.1·max)`; KL too
    /// large: `min_eta ← η`, `η ← min(√(min·max), 10·min)` — until `|KL − ε_tot| < 0.1 ε_tot`.
    ///
    /// When KL is below the target and the proposal gets within 2× of `min_eta` while the lower
    /// end of the bracket is untouched, it tries `min_eta` itself and stops there if KL is still
    /// below the target (`inactive`): GPS's recurrence only approaches `min_eta` geometrically
    /// and would spend every remaining iteration on it. Returns the last policy with the η it
    /// was computed with.
    pub fn update(
        &mut self,
        prev: &LinearGaussianPolicy,
        dynamics: &LinearGaussianDynamics,
        cost: &TrajCost,
        eta: f64,
        step_mult: f64,
    ) -> Result<TrajOptResult> {
        lqr::check_problem(prev, dynamics, Some(cost))?;
        if (prev.horizon(), prev.dx(), prev.du()) != (self.horizon, self.dx, self.du) {
            return Err(Error::InvalidArgument(format!(
                "solver is sized for (T, dX, dU) = {:?}, the policy is {:?}",
                (self.horizon, self.dx, self.du),
                (prev.horizon(), prev.dx(), prev.du())
            )));
        }
        let c = self.config;
        if !(c.kl_step > 0.0 && step_mult > 0.0 && c.min_eta > 0.0 && c.min_eta < c.max_eta) {
            return Err(Error::InvalidArgument(format!(
                "policy step needs kl_step > 0, step_mult > 0 and 0 < min_eta < max_eta; got {}, {step_mult}, [{}, {}]",
                c.kl_step, c.min_eta, c.max_eta
            )));
        }
        if let Some((t, v)) = cost.cc.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::NonFinite { what: "cost model cc".into(), at: format!("t = {t}"), value: *v });
        }
        for (t, (cv, cm)) in cost.cv.iter().zip(&cost.cm).enumerate() {
            if let Some(v) = cv.iter().chain(cm.iter()).find(|v| !v.is_finite()) {
                return Err(Error::NonFinite { what: "cost model cv/Cm".into(), at: format!("t = {t}"), value: *v });
            }
        }
        let kl_target = c.kl_step * step_mult * self.horizon as f64;
        self.ws.set_prior(prev);
        let mut policy = LinearGaussianPolicy::zeroed(self.horizon, self.dx, self.du);
        let (mut min_eta, mut max_eta) = (c.min_eta, c.max_eta);
        let mut eta = eta.clamp(c.min_eta, c.max_eta);
        let mut kl = f64::NAN;
        let mut used = eta;
        for itr in 0..c.max_iterations {
            used = lqr::backward_into(dynamics, cost, eta, c.into(), &mut self.ws, &mut policy)?;
            // The KL reads the state marginals only.
            lqr::forward_into(&policy, dynamics, &mut self.ws, &mut self.marginals, lqr::Blocks::State);
            kl = kl::kl_unchecked(&self.marginals, &policy, prev).iter().sum();
            if !kl.is_finite() {
                return Err(Error::NonFinite {
                    what: "trajectory KL".into(),
                    at: format!("dual iteration {itr}, η = {used:e}"),
                    value: kl,
                });
            }
            let done = |converged, inactive| TrajOptResult {
                policy: policy.clone(),
                eta: used,
                kl,
                kl_target,
                iterations: itr + 1,
                converged,
                inactive,
            };
            let con = kl - kl_target;
            if con.abs() < 0.1 * kl_target {
                return Ok(done(true, false));
            }
            if con < 0.0 {
                if used <= c.min_eta {
                    return Ok(done(false, true));
                }
                max_eta = used;
                eta = (min_eta * max_eta).sqrt().max(0.1 * max_eta);
                if min_eta == c.min_eta && eta < 2.0 * c.min_eta {
                    eta = c.min_eta;
                }
            } else {
                min_eta = used;
                eta = (min_eta * max_eta).sqrt().min(10.0 * min_eta);
            }
        }
        Ok(TrajOptResult {
            policy,
            eta: used,
            kl,
            kl_target,
            iterations: c.max_iterations,
            converged: false,
            inactive: false,
        })
    }
}
