//! The step-size rule of Levine et al. 2015 as GPS implements it (`_stepadjust`,
//! `_set_new_mult`), and the expected cost it compares (GPS `estimate_cost`).

use super::lqr::{Blocks, LqrWorkspace, Marginals, check_problem, forward_into};
use crate::cost::TrajCost;
use crate::dynamics::LinearGaussianDynamics;
use crate::error::{Error, Result};
use crate::policy::LinearGaussianPolicy;

/// Bounds of the step-size multiplier (GPS `min_step_mult`, `max_step_mult`).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StepSizeConfig {
    /// Smallest multiplier (GPS: 0.01).
    pub min_step_mult: f64,
    /// Largest multiplier (GPS: 10).
    pub max_step_mult: f64,
}

impl Default for StepSizeConfig {
    fn default() -> Self {
        StepSizeConfig { min_step_mult: 0.01, max_step_mult: 10.0 }
    }
}

/// The outcome of [`step_adjust`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepAdjust {
    /// The new `step_mult`.
    pub step_mult: f64,
    /// `previous − new_predicted`.
    pub predicted_improvement: f64,
    /// `previous − new_actual`.
    pub actual_improvement: f64,
    /// The factor applied, in [0.1, 5].
    pub mult: f64,
}

/// Adapts `step_mult` from three expected costs, all under the *previous* cost function (the
/// one the last policy step optimized, as the GCL paper prescribes):
/// - `previous`: the previous controller under the previous iteration's dynamics;
/// - `new_predicted`: the controller that step produced, under those same dynamics;
/// - `new_actual`: that controller under the dynamics fitted to its own samples.
///
/// `mult = pred / (2 max(1e-4, pred − act))` clipped to [0.1, 5] (the minimizer of the model
/// `I(KL) = pred/KL·KL + (act − pred)/KL²·KL²`), then
/// `step_mult ← clip(step_mult · mult, min_step_mult, max_step_mult)`.
pub fn step_adjust(
    step_mult: f64,
    previous: f64,
    new_predicted: f64,
    new_actual: f64,
    config: &StepSizeConfig,
) -> StepAdjust {
    let pred = previous - new_predicted;
    let act = previous - new_actual;
    let mult = (pred / (2.0 * (pred - act).max(1e-4))).clamp(0.1, 5.0);
    StepAdjust {
        step_mult: (step_mult * mult).clamp(config.min_step_mult, config.max_step_mult),
        predicted_improvement: pred,
        actual_improvement: act,
        mult,
    }
}

/// GPS `estimate_cost`: the expected cost of each step of `policy` under `dynamics` and the
/// quadratic cost model, `cc_t + ½ tr(Σ_t Cm_t) + ½ μ_tᵀ Cm_t μ_t + μ_tᵀ cv_t`, with (μ_t, Σ_t)
/// the state-action marginals. `[T]`.
pub fn estimate_cost(
    policy: &LinearGaussianPolicy,
    dynamics: &LinearGaussianDynamics,
    cost: &TrajCost,
) -> Result<Vec<f64>> {
    check_problem(policy, dynamics, Some(cost))?;
    let (horizon, dx, du) = (policy.horizon(), policy.dx(), policy.du());
    let mut ws = LqrWorkspace::new(horizon, dx, du);
    let mut m = Marginals::zeros(horizon, dx, du);
    forward_into(policy, dynamics, &mut ws, &mut m, Blocks::Joint);
    expected_cost_of_marginals(&m, cost)
}

/// The expected cost of given marginals under the quadratic cost model, `[T]`.
pub fn expected_cost_of_marginals(m: &Marginals, cost: &TrajCost) -> Result<Vec<f64>> {
    let ok = m.mu.len() == cost.horizon()
        && m.sigma.len() == cost.horizon()
        && (0..cost.horizon()).all(|t| {
            let dz = cost.cv[t].len();
            m.mu[t].len() == dz && m.sigma[t].shape() == (dz, dz) && cost.cm[t].shape() == (dz, dz)
        });
    if !ok {
        return Err(Error::InvalidArgument(format!(
            "marginals ({} steps) and cost model ({} steps) differ in T or in the size of [x; u]",
            m.mu.len(),
            cost.horizon()
        )));
    }
    Ok((0..cost.horizon())
        .map(|t| {
            let (mu, s, cm) = (&m.mu[t], &m.sigma[t], &cost.cm[t]);
            cost.cc[t] + 0.5 * s.dot(cm) + 0.5 * mu.dot(&(cm * mu)) + mu.dot(&cost.cv[t])
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_adjust_follows_gps() {
        let c = StepSizeConfig::default();
        // Prediction came true: pred − act = 0 → max(1e-4, 0), mult clipped to 5.
        let s = step_adjust(1.0, 10.0, 8.0, 8.0, &c);
        assert_eq!((s.mult, s.step_mult), (5.0, 5.0));
        // Half the predicted improvement realized: mult = 2 / (2·1) = 1.
        let s = step_adjust(2.0, 10.0, 8.0, 9.0, &c);
        assert!((s.mult - 1.0).abs() < 1e-15 && (s.step_mult - 2.0).abs() < 1e-15);
        // Cost went up: mult = 2 / (2·4) = 0.25; then clipped to 0.1, and the product to the bounds.
        let s = step_adjust(0.05, 10.0, 8.0, 12.0, &c);
        assert!((s.mult - 2.0 / 8.0).abs() < 1e-15, "{s:?}");
        let s = step_adjust(0.05, 10.0, 9.9, 30.0, &c);
        assert_eq!((s.mult, s.step_mult), (0.1, 0.01));
        let s = step_adjust(9.0, 10.0, 8.0, 8.0, &c);
        assert_eq!(s.step_mult, 10.0);
    }
}
