//! Importance weights of the IOC objective: `z_τ = 1 / ((1/k) Σ_κ q_κ(τ))`, the inverse of the
//! fusion of every density the background trajectories of one condition were drawn from — each
//! controller run so far on that condition, and the demo density.
//!
//! Every `q_κ(τ) = p(x_0) Π p(x_{t+1}|x_t, u_t) Π q_κ(u_t|x_t)` shares the initial-state and
//! dynamics factors, which therefore cancel within a condition and are left out; what remains
//! is the controllers' action log-likelihood of the commanded actions, in log space throughout.

use crate::error::{Error, Result};
use crate::linalg::logsumexp;
use crate::policy::LinearGaussianPolicy;

/// `log (1/k) Σ_κ q_κ(u|x)` for one trajectory: `states` `[≥T, dX]`, `commanded` `[T, dU]`.
pub fn log_fused_density(densities: &[&LinearGaussianPolicy], states: &[f64], commanded: &[f64]) -> Result<f64> {
    if densities.is_empty() {
        return Err(Error::InvalidArgument(
            "importance weights need at least one density (a controller run or the demo density)".into(),
        ));
    }
    let ll = densities.iter().map(|p| p.log_likelihood(states, commanded)).collect::<Result<Vec<f64>>>()?;
    Ok(logsumexp(&ll) - (densities.len() as f64).ln())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    /// A T = 2, dX = 1, dU = 1 controller `u ~ N(k·x + b, s²)`.
    fn policy(k: f64, b: f64, s: f64) -> LinearGaussianPolicy {
        LinearGaussianPolicy::new(
            vec![DMatrix::from_element(1, 1, k); 2],
            vec![DVector::from_element(1, b); 2],
            vec![DMatrix::from_element(1, 1, s * s); 2],
        )
        .unwrap()
    }

    fn normal_pdf(u: f64, m: f64, s: f64) -> f64 {
        (-(u - m).powi(2) / (2.0 * s * s)).exp() / (s * (2.0 * std::f64::consts::PI).sqrt())
    }

    #[test]
    fn fused_density_is_the_hand_computed_mixture() {
        let (p1, p2, demo) = (policy(0.5, 0.1, 0.3), policy(-1.0, 0.0, 1.0), policy(0.0, 0.4, 0.05));
        let x = [0.2, -0.4, 9.0]; // the last state (x_T) is not part of the density
        let u = [0.3, 0.35];
        let q = |k: f64, b: f64, s: f64| normal_pdf(u[0], k * x[0] + b, s) * normal_pdf(u[1], k * x[1] + b, s);
        let mixture = (q(0.5, 0.1, 0.3) + q(-1.0, 0.0, 1.0) + q(0.0, 0.4, 0.05)) / 3.0;
        let got = log_fused_density(&[&p1, &p2, &demo], &x, &u).unwrap();
        assert!((got - mixture.ln()).abs() < 1e-12, "{got} vs {}", mixture.ln());
        // The weight is its inverse: z = 1/mixture.
        assert!(((-got).exp() - 1.0 / mixture).abs() < 1e-9 / mixture);
    }

    #[test]
    fn stays_finite_where_each_density_underflows() {
        // log q ≈ −5000 each: exp underflows to 0 in f64, log-sum-exp does not.
        let p = policy(0.0, 0.0, 0.01);
        let got = log_fused_density(&[&p, &p], &[0.0, 0.0], &[1.0, 1.0]).unwrap();
        assert!(got.is_finite() && got < -9000.0, "{got}");
    }

    #[test]
    fn no_density_is_an_error() {
        assert!(log_fused_density(&[], &[0.0], &[0.0]).is_err());
    }
}
