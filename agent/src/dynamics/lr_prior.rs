//! Per-timestep linear-Gaussian regression with a normal-inverse-Wishart prior (GPS's
//! `DynamicsLRPrior.fit` and `gauss_fit_joint_prior`), and the initial-state distribution (GPS's
//! `Algorithm._update_dynamics`).

use nalgebra::{DMatrix, DVector};

use super::{DynamicsPriorGmm, LinearGaussianDynamics, NiwPrior};
use crate::error::{Error, Result, check_finite};
use crate::linalg::{cholesky_in_place, cholesky_solve, fblock, fm, fm_mut, mm, symmetrize};
use crate::sample::SampleSet;

/// Settings of the dynamics fit. Defaults are GPS's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DynamicsFitConfig {
    /// Added to the diagonal of the `(x, u)` block of the joint covariance before conditioning
    /// (GPS `DYN_LR_PRIOR.regularization`, 1e-6).
    pub regularization: f64,
    /// Lower bound on the per-coordinate variance of x_0 (GPS `initial_state_var`, 1e-6).
    pub initial_state_var: f64,
}

impl Default for DynamicsFitConfig {
    fn default() -> Self {
        DynamicsFitConfig { regularization: 1e-6, initial_state_var: 1e-6 }
    }
}

/// Fits `y ~ N(F x + f, Σ)` to the rows `[x; y]` of `pts` (`[N, dxu + dy]`, uniform weights),
/// combining the empirical moments with an optional NIW prior:
/// `Σ = (N S + Φ + N m/(N+m) (μ̂−μ0)(μ̂−μ0)ᵀ) / (N + n0)`, mean μ̂ (GPS uses the empirical mean),
/// then `reg·I` on the `x` block and conditioning: `F = Σ_yx Σ_xx⁻¹`, `f = μ_y − F μ_x`,
/// `Σ_dyn = Σ_yy − F Σ_xx Fᵀ`.
///
/// Returns `(F [dy, dxu], f [dy], Σ_dyn [dy, dy])`.
pub fn gauss_fit_joint_prior(
    pts: &DMatrix<f64>,
    prior: Option<&NiwPrior>,
    dxu: usize,
    reg: f64,
) -> Result<(DMatrix<f64>, DVector<f64>, DMatrix<f64>)> {
    let (n, d) = pts.shape();
    if dxu == 0 || dxu >= d {
        return Err(Error::InvalidArgument(format!("joint fit needs 0 < dxu < D, got dxu = {dxu}, D = {d}")));
    }
    if n == 0 {
        return Err(Error::TooFewSamples { what: "joint Gaussian fit".into(), got: 0, need: 1 });
    }
    check_finite("joint fit points", pts.as_slice())?;
    let nf = n as f64;
    let mun: DVector<f64> = pts.row_sum().transpose() / nf;
    let mut diff = pts.clone();
    for mut r in diff.row_iter_mut() {
        r -= mun.transpose();
    }
    let mut sigma = DMatrix::zeros(d, d);
    // N·S = Σ_i (y_i − μ̂)(y_i − μ̂)ᵀ
    mm(fm_mut(&mut sigma), false, 1.0, fm(&diff).transpose(), fm(&diff));
    let denom = match prior {
        Some(p) => {
            if p.mu0.len() != d || p.phi.shape() != (d, d) {
                return Err(Error::dim("NIW prior dimension", p.mu0.len(), d));
            }
            let dm = &mun - &p.mu0;
            sigma += &p.phi;
            sigma.ger(nf * p.m / (nf + p.m), &dm, &dm, 1.0);
            nf + p.n0
        }
        None => nf,
    };
    sigma /= denom;
    symmetrize(&mut sigma);
    for i in 0..dxu {
        sigma[(i, i)] += reg;
    }
    let dy = d - dxu;
    let mut l = sigma.view((0, 0), (dxu, dxu)).into_owned();
    if !cholesky_in_place(&mut l) {
        return Err(Error::NotPositiveDefinite {
            what: "the (x, u) block of the fitted joint covariance (add regularization or samples)".into(),
        });
    }
    // Fᵀ = Σ_xx⁻¹ Σ_xy
    let mut ft = sigma.view((0, dxu), (dxu, dy)).into_owned();
    cholesky_solve(&l, &mut ft);
    let f = ft.transpose();
    let fc = mun.rows(dxu, dy) - &f * mun.rows(0, dxu);
    let mut dynsig = sigma.view((dxu, dxu), (dy, dy)).into_owned();
    mm(fm_mut(&mut dynsig), true, -1.0, fm(&f), fblock(&sigma, (0, dxu), (dxu, dy)));
    symmetrize(&mut dynsig);
    Ok((f, fc, dynsig))
}

/// The rows `[x_t; u_t; x_{t+1}]` of every sample at step `t`, `[N, 2dX + dU]`.
pub(crate) fn transition_points(samples: &SampleSet, t: usize) -> DMatrix<f64> {
    let (dx, du) = (samples.dx(), samples.du());
    let mut pts = DMatrix::zeros(samples.len(), 2 * dx + du);
    for n in 0..samples.len() {
        let row = samples.x(n, t).iter().chain(samples.u(n, t)).chain(samples.x(n, t + 1));
        for (j, v) in row.enumerate() {
            pts[(n, j)] = *v;
        }
    }
    pts
}

/// Fits `x_{t+1} ~ N(F_t [x_t; u_t] + f_t, Σ^dyn_t)` for every `t < T` from this iteration's
/// samples, with the GMM prior evaluated on each step's points when given, and the
/// initial-state distribution by [`initial_state`].
///
/// Needs N ≥ 2 samples (GPS refuses one). All T transitions are fitted, since the samples carry
/// x_T (GPS's X stops at x_{T−1} and leaves the last step's dynamics at zero).
pub fn fit_dynamics(
    samples: &SampleSet,
    prior: Option<&DynamicsPriorGmm>,
    config: &DynamicsFitConfig,
) -> Result<LinearGaussianDynamics> {
    if samples.len() < 2 {
        return Err(Error::TooFewSamples { what: "dynamics fit".into(), got: samples.len(), need: 2 });
    }
    let (dx, du, horizon) = (samples.dx(), samples.du(), samples.horizon());
    let mut fm = Vec::with_capacity(horizon);
    let mut fv = Vec::with_capacity(horizon);
    let mut covar = Vec::with_capacity(horizon);
    let n = samples.len();
    // The prior for every step at once: one E-step over all N·T points (rows t·N + i).
    let priors = match prior {
        Some(p) => {
            let mut all = DMatrix::zeros(n * horizon, 2 * dx + du);
            for t in 0..horizon {
                all.rows_mut(t * n, n).copy_from(&transition_points(samples, t));
            }
            Some(p.eval_groups(dx, du, &all, n)?)
        }
        None => None,
    };
    for t in 0..horizon {
        let pts = transition_points(samples, t);
        let niw = priors.as_ref().map(|p| &p[t]);
        let (f, c, s) = gauss_fit_joint_prior(&pts, niw, dx + du, config.regularization)?;
        fm.push(f);
        fv.push(c);
        covar.push(s);
    }
    let (x0mu, x0sigma) = initial_state(samples, prior, config.initial_state_var)?;
    LinearGaussianDynamics::new(fm, fv, covar, x0mu, x0sigma)
}

/// Mean and covariance of x_0: `diag(max(var(x_0), initial_state_var))`, combined with the
/// prior's initial-state NIW when given as `(N Σ̂ + Φ + N m/(N+m) (μ̂−μ0)(μ̂−μ0)ᵀ) / (N + n0)`.
///
/// GPS writes the prior combination as `Σ̂ + Φ + (N m/(N+m) (μ̂−μ0)(μ̂−μ0)ᵀ) / (N + n0)`, which
/// adds the unnormalized Φ (dX times the prior's variance) to Σ̂; we use the NIW posterior that
/// the same formula in `gauss_fit_joint_prior` uses.
pub fn initial_state(
    samples: &SampleSet,
    prior: Option<&DynamicsPriorGmm>,
    initial_state_var: f64,
) -> Result<(DVector<f64>, DMatrix<f64>)> {
    let (n, dx) = (samples.len(), samples.dx());
    let nf = n as f64;
    let mut mu = DVector::zeros(dx);
    for i in 0..n {
        mu += DVector::from_column_slice(samples.x(i, 0));
    }
    mu /= nf;
    let mut sigma = DMatrix::zeros(dx, dx);
    for j in 0..dx {
        let var = (0..n).map(|i| (samples.x(i, 0)[j] - mu[j]).powi(2)).sum::<f64>() / nf;
        sigma[(j, j)] = var.max(initial_state_var);
    }
    if let Some(p) = prior.map(|p| p.initial_state()).transpose()? {
        if p.mu0.len() != dx {
            return Err(Error::dim("initial-state prior dX", p.mu0.len(), dx));
        }
        let dm = &mu - &p.mu0;
        sigma *= nf;
        sigma += &p.phi;
        sigma.ger(nf * p.m / (nf + p.m), &dm, &dm, 1.0);
        sigma /= nf + p.n0;
    }
    Ok((mu, sigma))
}
