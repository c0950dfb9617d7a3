//! Per-timestep linear-Gaussian regression with a normal-inverse-Wishart prior (GPS's
//! `DynamicsLRPrior.fit` and `gauss_fit_joint_prior`), and the initial-state distribution (GPS's
//! `Algorithm._update_dynamics`).

use nalgebra::{DMatrix, DVector};

use super::{DynamicsPriorGmm, LinearGaussianDynamics, NiwPrior};
use faer::MatRef;

use crate::error::{Error, Result};
use crate::linalg::{cholesky_partial_strided, clear_upper_state, fblock, fm, fm_mut, mm, solve_right_lower_in_place};
use crate::sample::SampleSet;

/// Settings of the dynamics fit. Defaults are GPS's.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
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
/// Φ is taken to be symmetric: only its lower triangle is read (as of every other symmetric
/// matrix here).
///
/// Returns `(F [dy, dxu], f [dy], Σ_dyn [dy, dy])`.
pub fn gauss_fit_joint_prior(
    pts: &DMatrix<f64>,
    prior: Option<&NiwPrior>,
    dxu: usize,
    reg: f64,
) -> Result<(DMatrix<f64>, DVector<f64>, DMatrix<f64>)> {
    let (n, d) = pts.shape();
    let mut work = JointFitWork::new(n, d);
    gauss_fit_joint_prior_into(fm(pts), prior, dxu, reg, &mut work)
}

/// The buffers of [`gauss_fit_joint_prior_into`] for `n` points of dimension `d`, reused across
/// the steps of [`fit_dynamics`].
struct JointFitWork {
    /// The empirical mean μ̂, then μ̂ − μ0 from `d` on: `[2d]`.
    mu: Vec<f64>,
    /// The centred points, `[n, d]`.
    diff: DMatrix<f64>,
    /// The joint covariance, `[d, d]`, lower triangle only; its first `dxu` columns are
    /// overwritten with those of its Cholesky factor.
    sigma: DMatrix<f64>,
}

impl JointFitWork {
    fn new(n: usize, d: usize) -> Self {
        JointFitWork { mu: vec![0.0; 2 * d], diff: DMatrix::zeros(n, d), sigma: DMatrix::zeros(d, d) }
    }
}

/// [`gauss_fit_joint_prior`] on a view of the points (`[N, D]`, any strides), with the buffers
/// of `work` (built for the same `N` and `D`); only the results are allocated.
///
/// Only the lower triangle of Σ is formed. A partial Cholesky factorization of it gives
/// `Σ_xx = L Lᵀ` and `X = Σ_yx L⁻ᵀ`; then `F = X L⁻¹` (= `Σ_yx Σ_xx⁻¹`) by back substitution and
/// `Σ_dyn = Σ_yy − X Xᵀ` (= `Σ_yy − F Σ_xx Fᵀ`) with one faer product.
fn gauss_fit_joint_prior_into(
    pts: MatRef<'_, f64>,
    prior: Option<&NiwPrior>,
    dxu: usize,
    reg: f64,
    work: &mut JointFitWork,
) -> Result<(DMatrix<f64>, DVector<f64>, DMatrix<f64>)> {
    let (n, d) = (pts.nrows(), pts.ncols());
    if dxu == 0 || dxu >= d {
        return Err(Error::InvalidArgument(format!("joint fit needs 0 < dxu < D, got dxu = {dxu}, D = {d}")));
    }
    if n == 0 {
        return Err(Error::TooFewSamples { what: "joint Gaussian fit".into(), got: 0, need: 1 });
    }
    debug_assert_eq!(work.diff.shape(), (n, d));
    let nf = n as f64;
    let JointFitWork { mu, diff, sigma } = work;
    // μ̂ and the centred points; a non-finite entry is reported at its column-major flat index.
    for j in 0..d {
        let col = pts.col(j);
        let mut s = 0.0;
        for i in 0..n {
            let v = col[i];
            if !v.is_finite() {
                return Err(Error::NonFinite {
                    what: "joint fit points".into(),
                    at: format!("flat index {}", j * n + i),
                    value: v,
                });
            }
            s += v;
        }
        mu[j] = s / nf;
    }
    for (j, dc) in diff.as_mut_slice().chunks_exact_mut(n).enumerate() {
        let col = pts.col(j);
        for (i, o) in dc.iter_mut().enumerate() {
            *o = col[i] - mu[j];
        }
    }
    // N·S = Σ_i (y_i − μ̂)(y_i − μ̂)ᵀ
    mm(fm_mut(sigma), false, 1.0, fm(diff).transpose(), fm(diff));
    let s = sigma.as_mut_slice();
    match prior {
        Some(p) => {
            if p.mu0.len() != d || p.phi.shape() != (d, d) {
                return Err(Error::dim("NIW prior dimension", p.mu0.len(), d));
            }
            // Σ = (N S + Φ + N m/(N+m) (μ̂−μ0)(μ̂−μ0)ᵀ) / (N + n0), lower triangle, one pass.
            let (mun, dm) = mu.split_at_mut(d);
            for ((o, a), b) in dm.iter_mut().zip(mun.iter()).zip(p.mu0.iter()) {
                *o = a - b;
            }
            let c = nf * p.m / (nf + p.m);
            let inv = 1.0 / (nf + p.n0);
            let phi = p.phi.as_slice();
            for j in 0..d {
                let cj = c * dm[j];
                let r = j * d + j..(j + 1) * d;
                for ((o, f), m) in s[r.clone()].iter_mut().zip(&phi[r]).zip(&dm[j..]) {
                    *o = (*o + f + cj * m) * inv;
                }
            }
        }
        None => {
            let inv = 1.0 / nf;
            for j in 0..d {
                for o in &mut s[j * d + j..(j + 1) * d] {
                    *o *= inv;
                }
            }
        }
    }
    for i in 0..dxu {
        s[i * d + i] += reg;
    }
    let dy = d - dxu;
    // Σ_xx = L Lᵀ and X = Σ_yx L⁻ᵀ (the first dxu columns of the joint's Cholesky factor), in place.
    if !cholesky_partial_strided(s, d, d, dxu) {
        return Err(Error::NotPositiveDefinite {
            what: "the (x, u) block of the fitted joint covariance (add regularization or samples)".into(),
        });
    }
    // F = Σ_yx Σ_xx⁻¹ = X L⁻¹
    let mut f = DMatrix::zeros(dy, dxu);
    for (fj, sj) in f.as_mut_slice().chunks_exact_mut(dy).zip(s.chunks_exact(d)) {
        fj.copy_from_slice(&sj[dxu..]);
    }
    solve_right_lower_in_place(f.as_mut_slice(), dy, s, d, dxu);
    let mut fc = DVector::from_column_slice(&mu[dxu..d]);
    for (j, fj) in f.column_iter().enumerate() {
        fc.axpy(-mu[j], &fj, 1.0);
    }
    // Σ_dyn = Σ_yy − X Xᵀ (= Σ_yy − F Σ_xx Fᵀ), symmetrized in the same pass.
    let mut xxt = DMatrix::zeros(dy, dy);
    mm(
        fm_mut(&mut xxt),
        false,
        1.0,
        fblock(sigma, (dxu, 0), (dy, dxu)),
        fblock(sigma, (dxu, 0), (dy, dxu)).transpose(),
    );
    let s = sigma.as_slice();
    let p = xxt.as_mut_slice();
    for j in 0..dy {
        let col = &s[(dxu + j) * d + dxu..(dxu + j + 1) * d];
        for i in j..dy {
            let v = col[i] - 0.5 * (p[j * dy + i] + p[i * dy + j]);
            p[j * dy + i] = v;
            p[i * dy + j] = v;
        }
    }
    Ok((f, fc, xxt))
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
    let mut fmats = Vec::with_capacity(horizon);
    let mut fv = Vec::with_capacity(horizon);
    let mut covar = Vec::with_capacity(horizon);
    let n = samples.len();
    let d = 2 * dx + du;
    // The transition points of every step, rows t·N + i: [x_t; u_t; x_{t+1}] of sample i.
    let mut all = DMatrix::zeros(n * horizon, d);
    for t in 0..horizon {
        for i in 0..n {
            let row = samples.x(i, t).iter().chain(samples.u(i, t)).chain(samples.x(i, t + 1));
            for (j, v) in row.enumerate() {
                all[(t * n + i, j)] = *v;
            }
        }
    }
    // The prior for every step at once: one E-step over all N·T points.
    clear_upper_state();
    let priors = match prior {
        Some(p) => Some(p.eval_groups(dx, du, &all, n)?),
        None => None,
    };
    let mut work = JointFitWork::new(n, d);
    for t in 0..horizon {
        let pts = fm(&all).subrows(t * n, n);
        let niw = priors.as_ref().map(|p| &p[t]);
        let (f, c, s) = gauss_fit_joint_prior_into(pts, niw, dx + du, config.regularization, &mut work)?;
        fmats.push(f);
        fv.push(c);
        covar.push(s);
    }
    let (x0mu, x0sigma) = initial_state(samples, prior, config.initial_state_var)?;
    LinearGaussianDynamics::new(fmats, fv, covar, x0mu, x0sigma)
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
