//! Synthetic samples drawn from the fitted dynamics (GPS experimental branch,
//! `synthetic_cost_samples` and `_traj_samples`): more points to quadratize a learned cost on
//! than the handful of real rollouts.
//!
//! A learned ReLU cost is piecewise quadratic in the state; its Gauss-Newton expansion at five
//! real samples describes it at five points. The LQR then trusts that model over the whole
//! state distribution its step moves through. Averaging the expansion over ~100 draws from the
//! controller's state marginals under the fitted dynamics makes the quadratic model an average
//! over the region the step actually reasons about.
//!
//! Each step's state is drawn from the marginal `N(μ_t, Σ_t)` of the forward pass (independently
//! per step, as GPS does), with `Σ_t`'s spread capped at `var_limit` times the real samples'
//! spread around μ_t in the coordinates of that spread: where the real samples hardly move (a
//! target position that is part of the state, say) the synthetic ones do not wander either, and
//! a dynamics fit that overestimates the variance cannot send them far from the data. Actions
//! come from the controller, `u_t = K_t x_t + k_t + chol(Σ^u_t) ε`.

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::dynamics::LinearGaussianDynamics;
use crate::error::{Error, Result};
use crate::policy::LinearGaussianPolicy;
use crate::sample::SampleSet;
use crate::traj_opt::forward;

/// GPS's bound on the synthetic spread relative to the real samples' (its hard-coded 2).
pub const VAR_LIMIT: f64 = 2.0;

/// Variance floor of a coordinate the real samples do not move in (GPS: 1e-6 on eigenvalues).
const VAR_FLOOR: f64 = 1e-6;

/// `n` trajectories of `policy` under `dynamics`, states drawn per step from the forward pass's
/// marginals with their spread capped at `var_limit` × that of `real` (the samples `dynamics`
/// was fitted to).
///
/// The final state `x_T` (which the cost does not quadratize) is copied from the mean.
pub fn synthetic_samples(
    policy: &LinearGaussianPolicy,
    dynamics: &LinearGaussianDynamics,
    real: &SampleSet,
    n: usize,
    var_limit: f64,
    rng: &mut impl Rng,
) -> Result<SampleSet> {
    let (horizon, dx, du) = (policy.horizon(), policy.dx(), policy.du());
    if (real.horizon(), real.dx(), real.du()) != (horizon, dx, du) {
        return Err(Error::InvalidArgument(format!(
            "the real samples are (T, dX, dU) = {:?}; the controller is {:?}",
            (real.horizon(), real.dx(), real.du()),
            (horizon, dx, du)
        )));
    }
    if n == 0 {
        return Err(Error::TooFewSamples { what: "synthetic samples".into(), got: 0, need: 1 });
    }
    if !(var_limit > 0.0 && var_limit.is_finite()) {
        return Err(Error::InvalidArgument(format!("the synthetic variance limit must be > 0, got {var_limit}")));
    }
    let marginals = forward(policy, dynamics)?;
    let mut states = vec![0.0; n * (horizon + 1) * dx];
    let mut actions = vec![0.0; n * horizon * du];
    for t in 0..horizon {
        let mu = marginals.mu[t].rows(0, dx).into_owned();
        let draw = capped_sqrt(&mu, &marginals.sigma[t].view((0, 0), (dx, dx)).into_owned(), real, t, var_limit);
        for i in 0..n {
            let e = DVector::<f64>::from_fn(dx, |_, _| rng.sample(StandardNormal));
            let x = &mu + &draw * e;
            let eu = DVector::<f64>::from_fn(du, |_, _| rng.sample(StandardNormal));
            let u = policy.gain(t) * &x + policy.bias(t) + policy.chol(t) * eu;
            states[(i * (horizon + 1) + t) * dx..][..dx].copy_from_slice(x.as_slice());
            actions[(i * horizon + t) * du..][..du].copy_from_slice(u.as_slice());
        }
    }
    let mean_next = &dynamics.fm[horizon - 1] * &marginals.mu[horizon - 1] + &dynamics.fv[horizon - 1];
    for i in 0..n {
        states[(i * (horizon + 1) + horizon) * dx..][..dx].copy_from_slice(mean_next.as_slice());
    }
    SampleSet::new(n, horizon, dx, du, states, actions)
}

/// A square root `R` (`R Rᵀ = Σ'`) of the state covariance `sigma` with its spread capped:
/// with `D = diag(sd_i)`, `sd_i` the real samples' root-mean-square deviation from `mu` in
/// coordinate i (floored), `Σ' = D clip(D⁻¹ Σ D⁻¹, 0, var_limit) D`.
fn capped_sqrt(mu: &DVector<f64>, sigma: &DMatrix<f64>, real: &SampleSet, t: usize, var_limit: f64) -> DMatrix<f64> {
    let dx = mu.len();
    let mut sd = DVector::<f64>::zeros(dx);
    for k in 0..real.len() {
        for (i, x) in real.x(k, t).iter().enumerate() {
            sd[i] += (x - mu[i]).powi(2);
        }
    }
    sd.apply(|v| *v = (*v / real.len() as f64).max(VAR_FLOOR).sqrt());
    let mut scaled = DMatrix::from_fn(dx, dx, |i, j| sigma[(i, j)] / (sd[i] * sd[j]));
    scaled = (&scaled + scaled.transpose()) * 0.5;
    let eig = scaled.symmetric_eigen();
    let root = DVector::from_iterator(dx, eig.eigenvalues.iter().map(|&l| l.clamp(0.0, var_limit).sqrt()));
    let mut r = eig.eigenvectors;
    for (j, s) in root.iter().enumerate() {
        r.column_mut(j).scale_mut(*s);
    }
    for i in 0..dx {
        r.row_mut(i).scale_mut(sd[i]);
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A 2-d double integrator (x = [p, v], u scalar) under a fixed feedback controller.
    fn problem(x0var: f64) -> (LinearGaussianPolicy, LinearGaussianDynamics) {
        let horizon = 20;
        let a = DMatrix::from_row_slice(2, 2, &[1.0, 0.1, 0.0, 1.0]);
        let b = DMatrix::from_row_slice(2, 1, &[0.0, 0.1]);
        let c = DVector::zeros(2);
        let w = DMatrix::identity(2, 2) * 1e-3;
        let d = LinearGaussianDynamics::time_invariant(
            horizon,
            &a,
            &b,
            &c,
            &w,
            DVector::from_vec(vec![1.0, 0.0]),
            DMatrix::identity(2, 2) * x0var,
        )
        .unwrap();
        let p = LinearGaussianPolicy::new(
            vec![DMatrix::from_row_slice(1, 2, &[-1.0, -0.5]); horizon],
            vec![DVector::from_vec(vec![0.2]); horizon],
            vec![DMatrix::from_element(1, 1, 0.04); horizon],
        )
        .unwrap();
        (p, d)
    }

    fn real_from(p: &LinearGaussianPolicy, d: &LinearGaussianDynamics, n: usize, seed: u64) -> SampleSet {
        // Real samples as wide as the marginals: synthetic ones with a cap ≥ 1 reproduce them.
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        synthetic_samples(
            p,
            d,
            &SampleSet::new(1, p.horizon(), 2, 1, vec![0.0; 42], vec![0.0; 20]).unwrap(),
            n,
            1e12,
            &mut rng,
        )
        .unwrap()
    }

    #[test]
    fn synthetic_samples_follow_the_marginals_of_the_forward_pass() {
        let (p, d) = problem(0.01);
        let real = real_from(&p, &d, 400, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let s = synthetic_samples(&p, &d, &real, 4000, VAR_LIMIT, &mut rng).unwrap();
        let m = forward(&p, &d).unwrap();
        for t in [0, 7, 19] {
            for j in 0..3 {
                let v: Vec<f64> = (0..s.len()).map(|i| if j < 2 { s.x(i, t)[j] } else { s.u(i, t)[0] }).collect();
                let mean = v.iter().sum::<f64>() / v.len() as f64;
                let var = v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / v.len() as f64;
                let sd = m.sigma[t][(j, j)].sqrt();
                assert!((mean - m.mu[t][j]).abs() < 4.0 * sd / (v.len() as f64).sqrt() + 1e-9, "t {t} j {j} mean");
                assert!(
                    (var / m.sigma[t][(j, j)] - 1.0).abs() < 0.12,
                    "t {t} j {j} var {var} vs {}",
                    m.sigma[t][(j, j)]
                );
            }
        }
    }

    #[test]
    fn the_synthetic_spread_is_capped_at_the_limit_times_the_real_spread() {
        // Dynamics that claim a wide x_0 while the real samples all start within ±0.01.
        let (p, wide) = problem(1.0);
        let (_, narrow) = problem(1e-4);
        let real = real_from(&p, &narrow, 50, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let s = synthetic_samples(&p, &wide, &real, 2000, VAR_LIMIT, &mut rng).unwrap();
        let real_var = (0..real.len()).map(|i| (real.x(i, 0)[0] - 1.0).powi(2)).sum::<f64>() / real.len() as f64;
        let syn_var = (0..s.len()).map(|i| (s.x(i, 0)[0] - 1.0).powi(2)).sum::<f64>() / s.len() as f64;
        assert!(syn_var <= VAR_LIMIT * real_var * 1.15, "synthetic var {syn_var}, real {real_var}");
        assert!(syn_var > 0.5 * VAR_LIMIT * real_var, "the cap binds at the limit: {syn_var} vs {real_var}");
        assert!(syn_var < 0.01, "the fitted 1.0 variance is not reproduced: {syn_var}");
    }

    #[test]
    fn bad_requests_are_refused() {
        let (p, d) = problem(0.01);
        let real = real_from(&p, &d, 5, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert!(synthetic_samples(&p, &d, &real, 0, VAR_LIMIT, &mut rng).is_err());
        assert!(synthetic_samples(&p, &d, &real, 5, 0.0, &mut rng).is_err());
        let other = SampleSet::new(1, 20, 3, 1, vec![0.0; 63], vec![0.0; 20]).unwrap();
        assert!(synthetic_samples(&p, &d, &other, 5, VAR_LIMIT, &mut rng).is_err());
    }
}
