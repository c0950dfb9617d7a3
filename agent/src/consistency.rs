//! The consistency evaluation of the paper's Appendix B: can GCL recover a known trajectory
//! distribution?
//!
//! The system is `PointMass-v0` (exactly linear, deterministic) from its four corners
//! (±1, ±1). The *true* distribution of each condition is the maximum-entropy optimum of
//! `c(x, u) = ‖p‖² + w_u‖u‖²` under the exact dynamics, `p(τ) ∝ exp(−c(τ))`: a linear-Gaussian
//! controller with `Σ_t = Q_uu,t⁻¹` from one backward pass of the MaxEnt LQR (η = 0, ν = 1).
//! Being ∝ exp(−c) for a cost the network can represent, it is what IOC should recover.
//! `w_u` = 0.1 (the env's own 0.01 gives an action noise of σ ≈ 7, which the ±10 action box
//! would clip, and a clipped distribution is no longer linear-Gaussian).
//!
//! The score is `KL(p_learned ‖ p_true)` summed over the 100 steps: the learned controllers
//! rolled forward under the exact dynamics from the exact start, `Σ_t E_{x_t∼p_learned}
//! KL(π_learned(·|x_t) ‖ π_true(·|x_t))` ([`crate::traj_opt::traj_kl`]), with the
//! action-noise variance ratio `tr Σ_learned / tr Σ_true` beside it.

use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use crate::cost::TrajCost;
use crate::dynamics::LinearGaussianDynamics;
use crate::error::Result;
use crate::policy::LinearGaussianPolicy;
use crate::traj_opt::{backward, forward, traj_kl};

/// `w_u` of the true cost.
pub const ACTION_WEIGHT: f64 = 0.1;

/// The exact dynamics of `PointMass-v0` from the start `(px, py)` at rest, over `horizon`
/// steps (a 1e-10 dynamics covariance keeps the Gaussians proper).
pub fn true_dynamics(start: [f64; 2], horizon: usize) -> Result<LinearGaussianDynamics> {
    let (a, b) = gymwire_envs::point_mass::dynamics_matrices();
    let a = DMatrix::from_row_slice(4, 4, &a);
    let b = DMatrix::from_row_slice(4, 2, &b);
    LinearGaussianDynamics::time_invariant(
        horizon,
        &a,
        &b,
        &DVector::zeros(4),
        &(DMatrix::identity(4, 4) * 1e-10),
        DVector::from_vec(vec![start[0], start[1], 0.0, 0.0]),
        DMatrix::identity(4, 4) * 1e-10,
    )
}

/// `c = ‖p‖² + w_u‖u‖²` as the LQR's quadratic model (exact: the cost is quadratic).
pub fn true_cost_model(horizon: usize) -> TrajCost {
    let mut cm = DMatrix::zeros(6, 6);
    for i in 0..2 {
        cm[(i, i)] = 2.0;
        cm[(4 + i, 4 + i)] = 2.0 * ACTION_WEIGHT;
    }
    TrajCost { cc: vec![0.0; horizon], cv: vec![DVector::zeros(6); horizon], cm: vec![cm; horizon] }
}

/// The true controller of a start: the MaxEnt LQR optimum under the true cost and dynamics.
pub fn true_policy(start: [f64; 2], horizon: usize) -> Result<LinearGaussianPolicy> {
    let dynamics = true_dynamics(start, horizon)?;
    let prev = LinearGaussianPolicy::constant(horizon, 4, &[0.0, 0.0], 1.0)?;
    Ok(backward(&prev, &dynamics, &true_cost_model(horizon), 0.0, 1.0)?.0)
}

/// How close a learned controller is to the true one.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Consistency {
    /// `KL(p_learned ‖ p_true)` summed over time.
    pub kl: f64,
    /// Mean over t of `tr Σ_learned,t / tr Σ_true,t`.
    pub variance_ratio: f64,
    /// Distance of the learned mean's final position from the true mean's.
    pub final_mean_gap: f64,
}

/// Compares `learned` with the true controller of `start`.
pub fn compare(learned: &LinearGaussianPolicy, start: [f64; 2]) -> Result<Consistency> {
    let t = learned.horizon();
    let dynamics = true_dynamics(start, t)?;
    let truth = true_policy(start, t)?;
    let marginals = forward(learned, &dynamics)?;
    let kl = traj_kl(&marginals, learned, &truth)?;
    let variance_ratio = (0..t).map(|i| learned.covar(i).trace() / truth.covar(i).trace()).sum::<f64>() / t as f64;
    let true_marginals = forward(&truth, &dynamics)?;
    let (a, b) = (&marginals.mu[t - 1], &true_marginals.mu[t - 1]);
    let final_mean_gap = (a[0] - b[0]).hypot(a[1] - b[1]);
    Ok(Consistency { kl, variance_ratio, final_mean_gap })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_true_controller_is_the_maxent_optimum_and_scores_zero_against_itself() {
        let p = true_policy([1.0, -1.0], 100).unwrap();
        let c = compare(&p, [1.0, -1.0]).unwrap();
        assert!(c.kl.abs() < 1e-9 && (c.variance_ratio - 1.0).abs() < 1e-12 && c.final_mean_gap < 1e-12, "{c:?}");
        // Σ_T = Q_uu⁻¹ = (2 w_u I)⁻¹ at the last step, where nothing follows.
        assert!((p.covar(99)[(0, 0)] - 1.0 / (2.0 * ACTION_WEIGHT)).abs() < 1e-9);
        // The mean goes to the origin.
        let m = forward(&p, &true_dynamics([1.0, -1.0], 100).unwrap()).unwrap();
        assert!(m.mu[99][0].abs() < 0.05 && m.mu[99][1].abs() < 0.05, "{:?}", m.mu[99]);
    }

    #[test]
    fn a_wider_or_shifted_controller_scores_worse() {
        let p = true_policy([-1.0, 1.0], 100).unwrap();
        let t = p.horizon();
        let wide = LinearGaussianPolicy::new(
            (0..t).map(|i| p.gain(i).clone()).collect(),
            (0..t).map(|i| p.bias(i).clone()).collect(),
            (0..t).map(|i| p.covar(i) * 4.0).collect(),
        )
        .unwrap();
        let c = compare(&wide, [-1.0, 1.0]).unwrap();
        // Per step ½ (dU·4 − dU − dU·log 4) = ½ (8 − 2 − 2 log 4) ≈ 1.614, summed over 100.
        assert!((c.kl - 100.0 * 0.5 * (8.0 - 2.0 - 2.0 * 4f64.ln())).abs() < 1e-6, "{c:?}");
        assert!((c.variance_ratio - 4.0).abs() < 1e-12);
    }
}
