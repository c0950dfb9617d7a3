//! Time-varying linear-Gaussian policies `p(u_t | x_t) = N(K_t x_t + k_t, Σ_t)` (GPS's
//! `LinearGaussianPolicy`) and their initializations (GPS's `init_pd`, zero-mean noise).

use gymwire_proto::controller::LinearGaussianController;
use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Result, check_finite};
use crate::linalg::{cholesky_in_place, cholesky_inverse, cholesky_logdet};

/// A time-varying linear-Gaussian policy over `T` steps, with `Σ_t`, its lower Cholesky factor
/// `L_t` (`Σ_t = L_t L_tᵀ`) and its inverse `Σ_t⁻¹` kept consistent by every constructor.
///
/// # Shapes
/// `gain(t)` K_t `[dU, dX]`, `bias(t)` k_t `[dU]`, `covar(t)`, `chol(t)`, `inv_covar(t)` `[dU, dU]`,
/// for `t < T`.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearGaussianPolicy {
    dx: usize,
    du: usize,
    pub(crate) gain: Vec<DMatrix<f64>>,
    pub(crate) bias: Vec<DVector<f64>>,
    pub(crate) covar: Vec<DMatrix<f64>>,
    pub(crate) chol: Vec<DMatrix<f64>>,
    pub(crate) inv_covar: Vec<DMatrix<f64>>,
}

impl LinearGaussianPolicy {
    /// A policy from gains, biases and covariances (one per step); checks shapes, finiteness and
    /// that every `Σ_t` is symmetric positive definite.
    pub fn new(gain: Vec<DMatrix<f64>>, bias: Vec<DVector<f64>>, covar: Vec<DMatrix<f64>>) -> Result<Self> {
        let horizon = gain.len();
        if horizon == 0 {
            return Err(Error::InvalidArgument("a policy needs T ≥ 1 steps, got 0".into()));
        }
        let (du, dx) = gain[0].shape();
        if du == 0 {
            return Err(Error::InvalidArgument("a policy needs dU ≥ 1, got 0".into()));
        }
        if bias.len() != horizon {
            return Err(Error::dim("number of policy biases k_t", bias.len(), horizon));
        }
        if covar.len() != horizon {
            return Err(Error::dim("number of policy covariances Σ_t", covar.len(), horizon));
        }
        let mut p = Self::zeroed(horizon, dx, du);
        for t in 0..horizon {
            if gain[t].shape() != (du, dx) {
                return Err(Error::InvalidArgument(format!(
                    "policy gain K_{t} is {:?}, expected [dU, dX] = [{du}, {dx}]",
                    gain[t].shape()
                )));
            }
            if bias[t].len() != du {
                return Err(Error::dim(format!("policy bias k_{t} length"), bias[t].len(), du));
            }
            if covar[t].shape() != (du, du) {
                return Err(Error::InvalidArgument(format!(
                    "policy covariance Σ_{t} is {:?}, expected [dU, dU] = [{du}, {du}]",
                    covar[t].shape()
                )));
            }
            check_finite(&format!("policy gain K_{t}"), gain[t].as_slice())?;
            check_finite(&format!("policy bias k_{t}"), bias[t].as_slice())?;
            check_finite(&format!("policy covariance Σ_{t}"), covar[t].as_slice())?;
            if (&covar[t] - covar[t].transpose()).amax() > 1e-10 * covar[t].amax().max(1.0) {
                return Err(Error::NotPositiveDefinite { what: format!("policy covariance Σ_{t} (not symmetric)") });
            }
        }
        p.gain = gain;
        p.bias = bias;
        for (t, c) in covar.into_iter().enumerate() {
            p.set_covar(t, c)?;
        }
        Ok(p)
    }

    /// All-zero buffers (Σ = 0, so not a valid policy until every step is filled in).
    pub(crate) fn zeroed(horizon: usize, dx: usize, du: usize) -> Self {
        LinearGaussianPolicy {
            dx,
            du,
            gain: vec![DMatrix::zeros(du, dx); horizon],
            bias: vec![DVector::zeros(du); horizon],
            covar: vec![DMatrix::zeros(du, du); horizon],
            chol: vec![DMatrix::zeros(du, du); horizon],
            inv_covar: vec![DMatrix::zeros(du, du); horizon],
        }
    }

    /// Sets `Σ_t` and recomputes `L_t` and `Σ_t⁻¹`.
    fn set_covar(&mut self, t: usize, covar: DMatrix<f64>) -> Result<()> {
        self.chol[t].copy_from(&covar);
        if !cholesky_in_place(&mut self.chol[t]) {
            return Err(Error::NotPositiveDefinite { what: format!("policy covariance Σ_{t}") });
        }
        let mut scratch = DMatrix::zeros(self.du, self.du);
        cholesky_inverse(&self.chol[t], &mut scratch, &mut self.inv_covar[t]);
        self.covar[t] = covar;
        Ok(())
    }

    /// Zero gains, bias `u0` and covariance `var·I` at every step: GPS's zero-mean exploration
    /// initialization (with `u0 = 0`).
    pub fn constant(horizon: usize, dx: usize, u0: &[f64], var: f64) -> Result<Self> {
        let du = u0.len();
        if var.is_nan() || var <= 0.0 || !var.is_finite() {
            return Err(Error::InvalidArgument(format!("initial variance must be finite and > 0, got {var}")));
        }
        check_finite("initial action u0", u0)?;
        Self::new(
            vec![DMatrix::zeros(du, dx); horizon],
            vec![DVector::from_column_slice(u0); horizon],
            vec![DMatrix::identity(du, du) * var; horizon],
        )
    }

    /// GPS's `init_pd`: a PD controller holding `x0`,
    /// `u = −pos_gain (x[pos] − x0[pos]) − pos_gain·vel_gains_mult (x[vel] − x0[vel])`, plus
    /// noise `N(0, init_var·I)`. `pos_idx[i]`/`vel_idx[i]` are the state indices driven by action
    /// `i`, so both have length dU.
    pub fn init_pd(
        horizon: usize,
        x0: &[f64],
        pos_idx: &[usize],
        vel_idx: &[usize],
        pos_gain: f64,
        vel_gains_mult: f64,
        init_var: f64,
    ) -> Result<Self> {
        let (dx, du) = (x0.len(), pos_idx.len());
        if vel_idx.len() != du {
            return Err(Error::dim("init_pd velocity indices", vel_idx.len(), du));
        }
        if let Some(&i) = pos_idx.iter().chain(vel_idx).find(|&&i| i >= dx) {
            return Err(Error::InvalidArgument(format!("init_pd state index {i} is out of range for dX = {dx}")));
        }
        let mut k = DMatrix::<f64>::zeros(du, dx);
        for i in 0..du {
            k[(i, pos_idx[i])] -= pos_gain;
            k[(i, vel_idx[i])] -= pos_gain * vel_gains_mult;
        }
        let bias: DVector<f64> = -(&k * DVector::<f64>::from_column_slice(x0));
        let mut p = Self::constant(horizon, dx, &vec![0.0; du], init_var)?;
        p.gain.fill(k);
        p.bias.fill(bias);
        check_finite("init_pd gains", p.gain[0].as_slice())?;
        Ok(p)
    }

    /// GPS's `init_lqr`: the LQR controller that holds `x0` under guessed dynamics, a
    /// position-velocity model in which action `i` accelerates joint `i`:
    ///
    /// ```text
    /// q' = q + dt q̇ + dt² diag(gains) u + dt² acc,   q̇' = q̇ + dt diag(gains) u + dt acc
    /// ```
    ///
    /// with `q = x[0:dU]`, `q̇ = x[dU:2dU]` and the rest of the state frozen at zero (GPS's
    /// convention; the MuJoCo tasks' states start with the joint angles and velocities). The cost
    /// is `½ (z − [x0; 0])ᵀ L (z − [x0; 0])`, `L = diag(stiffness, stiffness·stiffness_vel, 0, 1)
    /// / init_var` (`final_weight` times that at the last step); `Σ_t = Q_uu,t⁻¹`, so the noise
    /// is `init_var` where the state costs nothing.
    pub fn init_lqr(horizon: usize, x0: &[f64], dt: f64, config: &InitLqrConfig) -> Result<Self> {
        let (dx, du) = (x0.len(), config.gains.len());
        if config.acc.len() != du {
            return Err(Error::dim("init_lqr accelerations (one per action)", config.acc.len(), du));
        }
        if dx < 2 * du {
            return Err(Error::InvalidArgument(format!(
                "init_lqr needs the state to start with dU joint angles and dU velocities; dX = {dx} < 2·dU = {}",
                2 * du
            )));
        }
        check_finite("init_lqr x0", x0)?;
        check_finite("init_lqr gains", &config.gains)?;
        check_finite("init_lqr accelerations", &config.acc)?;
        let positive = [config.init_var, config.stiffness, config.final_weight, dt];
        if positive.iter().any(|v| !(v.is_finite() && *v > 0.0))
            || config.stiffness_vel.is_nan()
            || config.stiffness_vel < 0.0
        {
            return Err(Error::InvalidArgument(format!(
                "init_lqr needs finite init_var, stiffness, final_weight, dt > 0 and stiffness_vel ≥ 0; got {:?}, dt = {dt}",
                config
            )));
        }
        let n = dx + du;
        let mut fd = DMatrix::<f64>::zeros(dx, n);
        let mut fc = DVector::<f64>::zeros(dx);
        for i in 0..du {
            fd[(i, i)] = 1.0;
            fd[(i, du + i)] = dt;
            fd[(i, dx + i)] = dt * dt * config.gains[i];
            fd[(du + i, du + i)] = 1.0;
            fd[(du + i, dx + i)] = dt * config.gains[i];
            fc[i] = config.acc[i] * dt * dt;
            fc[du + i] = config.acc[i] * dt;
        }
        let mut ltt = DMatrix::<f64>::zeros(n, n);
        for i in 0..du {
            ltt[(i, i)] = config.stiffness;
            ltt[(du + i, du + i)] = config.stiffness * config.stiffness_vel;
            ltt[(dx + i, dx + i)] = 1.0;
        }
        ltt /= config.init_var;
        let mut z0 = DVector::<f64>::zeros(n);
        z0.rows_mut(0, dx).copy_from_slice(x0);
        let lt: DVector<f64> = -(&ltt * &z0);

        let (mut gain, mut bias, mut covar) = (
            vec![DMatrix::zeros(du, dx); horizon],
            vec![DVector::zeros(du); horizon],
            vec![DMatrix::zeros(du, du); horizon],
        );
        let mut vxx = DMatrix::<f64>::zeros(dx, dx);
        let mut vx = DVector::<f64>::zeros(dx);
        for t in (0..horizon).rev() {
            let w = if t + 1 == horizon { config.final_weight } else { 1.0 };
            let qtt = &ltt * w + fd.transpose() * &vxx * &fd;
            let qt = &lt * w + fd.transpose() * (&vx + &vxx * &fc);
            let quu = qtt.view((dx, dx), (du, du)).clone_owned();
            let chol = quu
                .clone()
                .cholesky()
                .ok_or_else(|| Error::NotPositiveDefinite { what: format!("init_lqr Q_uu at t = {t}") })?;
            let k = -chol.solve(&qtt.view((dx, 0), (du, dx)).clone_owned());
            let kb = -chol.solve(&qt.rows(dx, du).clone_owned());
            let qxu = qtt.view((0, dx), (dx, du));
            vxx = qtt.view((0, 0), (dx, dx)) + qxu * &k;
            vxx = (&vxx + vxx.transpose()) * 0.5;
            vx = qt.rows(0, dx) + qxu * &kb;
            covar[t] = chol.inverse();
            gain[t] = k;
            bias[t] = kb;
        }
        Self::new(gain, bias, covar)
    }

    /// A policy fitted to trajectories by per-timestep linear-Gaussian regression of `u_t` on
    /// `x_t` (the demo density of guided cost learning): the joint Gaussian of `(x_t, u_t)`
    /// conditioned on `x_t`, with `regularization·I` added to the state covariance so that a
    /// few demos in many dimensions still give a well-posed fit, and `min_var` added to Σ_t.
    ///
    /// # Shapes
    /// `states` `[N][≥T·dX]`, `actions` `[N][T·dU]` row-major; N ≥ 2.
    pub fn fit(
        states: &[&[f64]],
        actions: &[&[f64]],
        horizon: usize,
        dx: usize,
        du: usize,
        regularization: f64,
        min_var: f64,
    ) -> Result<Self> {
        let n = states.len();
        if n < 2 || actions.len() != n {
            return Err(Error::TooFewSamples {
                what: "a controller fit (states and actions of each)".into(),
                got: n.min(actions.len()),
                need: 2,
            });
        }
        if !(regularization >= 0.0 && min_var > 0.0 && regularization.is_finite() && min_var.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "controller fit needs finite regularization ≥ 0 and min_var > 0; got {regularization}, {min_var}"
            )));
        }
        for i in 0..n {
            if states[i].len() < horizon * dx {
                return Err(Error::dim(
                    format!("fit trajectory {i} state entries (at least T·dX)"),
                    states[i].len(),
                    horizon * dx,
                ));
            }
            if actions[i].len() != horizon * du {
                return Err(Error::dim(
                    format!("fit trajectory {i} action entries (T·dU)"),
                    actions[i].len(),
                    horizon * du,
                ));
            }
        }
        let (mut gain, mut bias, mut covar) =
            (Vec::with_capacity(horizon), Vec::with_capacity(horizon), Vec::with_capacity(horizon));
        let mut pts = DMatrix::<f64>::zeros(n, dx + du);
        for t in 0..horizon {
            for i in 0..n {
                for j in 0..dx {
                    pts[(i, j)] = states[i][t * dx + j];
                }
                for j in 0..du {
                    pts[(i, dx + j)] = actions[i][t * du + j];
                }
            }
            check_finite(&format!("fit points at t = {t}"), pts.as_slice())?;
            let (k, kb, mut sigma) = crate::dynamics::lr_prior::gauss_fit_joint_prior(&pts, None, dx, regularization)?;
            sigma = (&sigma + sigma.transpose()) * 0.5;
            for j in 0..du {
                sigma[(j, j)] += min_var;
            }
            gain.push(k);
            bias.push(kb);
            covar.push(sigma);
        }
        Self::new(gain, bias, covar)
    }

    /// T
    pub fn horizon(&self) -> usize {
        self.gain.len()
    }
    /// dX
    pub fn dx(&self) -> usize {
        self.dx
    }
    /// dU
    pub fn du(&self) -> usize {
        self.du
    }
    /// K_t, `[dU, dX]`.
    pub fn gain(&self, t: usize) -> &DMatrix<f64> {
        &self.gain[t]
    }
    /// k_t, `[dU]`.
    pub fn bias(&self, t: usize) -> &DVector<f64> {
        &self.bias[t]
    }
    /// Σ_t, `[dU, dU]`.
    pub fn covar(&self, t: usize) -> &DMatrix<f64> {
        &self.covar[t]
    }
    /// Lower Cholesky factor L_t of Σ_t, `[dU, dU]`.
    pub fn chol(&self, t: usize) -> &DMatrix<f64> {
        &self.chol[t]
    }
    /// Σ_t⁻¹, `[dU, dU]`.
    pub fn inv_covar(&self, t: usize) -> &DMatrix<f64> {
        &self.inv_covar[t]
    }

    /// `Σ_t log N(u_t; K_t x_t + k_t, Σ_t)` over `t < T`.
    ///
    /// # Shapes
    /// `x` `[≥T, dX]` row-major (a trailing final state is ignored), `u` `[T, dU]` row-major.
    pub fn log_likelihood(&self, x: &[f64], u: &[f64]) -> Result<f64> {
        let (horizon, dx, du) = (self.horizon(), self.dx, self.du);
        if !x.len().is_multiple_of(dx.max(1)) || x.len() / dx.max(1) < horizon {
            return Err(Error::InvalidArgument(format!(
                "log_likelihood states have {} entries, expected at least T·dX = {horizon}·{dx}",
                x.len()
            )));
        }
        if u.len() != horizon * du {
            return Err(Error::dim("log_likelihood actions entries (T·dU)", u.len(), horizon * du));
        }
        check_finite("log_likelihood states", &x[..horizon * dx])?;
        check_finite("log_likelihood actions", u)?;
        let mut r = vec![0.0; du];
        let mut ll = 0.0;
        for t in 0..horizon {
            let (xt, ut) = (&x[t * dx..(t + 1) * dx], &u[t * du..(t + 1) * du]);
            let (k, l) = (&self.gain[t], &self.chol[t]);
            for i in 0..du {
                let mut m = self.bias[t][i];
                for j in 0..dx {
                    m += k[(i, j)] * xt[j];
                }
                r[i] = ut[i] - m;
            }
            // z = L⁻¹ r by forward substitution, in place.
            for i in 0..du {
                let mut v = r[i];
                for j in 0..i {
                    v -= l[(i, j)] * r[j];
                }
                r[i] = v / l[(i, i)];
            }
            let q: f64 = r.iter().map(|z| z * z).sum();
            ll += -0.5 * q - 0.5 * cholesky_logdet(l) - 0.5 * du as f64 * (2.0 * std::f64::consts::PI).ln();
        }
        Ok(ll)
    }

    /// Differential entropy of the action noise summed over time, `Σ_t ½ log det(2πe Σ_t)`.
    pub fn entropy(&self) -> f64 {
        let c = self.du as f64 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln();
        self.chol.iter().map(|l| 0.5 * (c + cholesky_logdet(l))).sum()
    }

    /// The wire controller (row-major K `[T, dU, dX]`, k `[T, dU]`, L `[T, dU, dU]`).
    pub fn to_controller(&self) -> Result<LinearGaussianController> {
        let (horizon, dx, du) = (self.horizon(), self.dx, self.du);
        let mut gain = Vec::with_capacity(horizon * du * dx);
        let mut bias = Vec::with_capacity(horizon * du);
        let mut chol = Vec::with_capacity(horizon * du * du);
        for t in 0..horizon {
            for i in 0..du {
                gain.extend((0..dx).map(|j| self.gain[t][(i, j)]));
                chol.extend((0..du).map(|j| if j <= i { self.chol[t][(i, j)] } else { 0.0 }));
            }
            bias.extend(self.bias[t].iter());
        }
        Ok(LinearGaussianController::new(horizon, dx, du, gain, bias, chol)?)
    }

    /// A policy from a wire controller; `Σ_t = L_t L_tᵀ` must be positive definite (every
    /// diagonal entry of L nonzero).
    pub fn from_controller(c: &LinearGaussianController) -> Result<Self> {
        let (horizon, dx, du) = (c.horizon(), c.dx(), c.du());
        let mut gain = Vec::with_capacity(horizon);
        let mut bias = Vec::with_capacity(horizon);
        let mut covar = Vec::with_capacity(horizon);
        for t in 0..horizon {
            gain.push(DMatrix::from_row_slice(du, dx, &c.gain()[t * du * dx..(t + 1) * du * dx]));
            bias.push(DVector::from_column_slice(&c.bias()[t * du..(t + 1) * du]));
            let l = DMatrix::from_row_slice(du, du, &c.chol()[t * du * du..(t + 1) * du * du]);
            if let Some(i) = (0..du).find(|&i| l[(i, i)] == 0.0) {
                return Err(Error::NotPositiveDefinite {
                    what: format!("controller covariance L_{t} L_{t}ᵀ (L[{i}, {i}] = 0)"),
                });
            }
            covar.push(&l * l.transpose());
        }
        Self::new(gain, bias, covar)
    }
}

/// Settings of [`LinearGaussianPolicy::init_lqr`]; defaults are GPS's `INIT_LG_LQR`.
#[derive(Clone, Debug, PartialEq)]
pub struct InitLqrConfig {
    /// Action noise where the state costs nothing (1).
    pub init_var: f64,
    /// Weight on joint-angle error (1).
    pub stiffness: f64,
    /// Weight on joint velocity, relative to `stiffness` (0.5).
    pub stiffness_vel: f64,
    /// Multiplier of the cost at the last step (1).
    pub final_weight: f64,
    /// How strongly action `i` accelerates joint `i` (ones; GPS: `1 / PR2_GAINS` on the PR2).
    pub gains: Vec<f64>,
    /// Constant acceleration of each joint (zeros).
    pub acc: Vec<f64>,
}

impl InitLqrConfig {
    /// GPS's defaults for `du` actions.
    pub fn new(du: usize) -> Self {
        InitLqrConfig {
            init_var: 1.0,
            stiffness: 1.0,
            stiffness_vel: 0.5,
            final_weight: 1.0,
            gains: vec![1.0; du],
            acc: vec![0.0; du],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_policy(horizon: usize, dx: usize, du: usize, seed: u64) -> LinearGaussianPolicy {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut g = |r, c| DMatrix::from_fn(r, c, |_, _| rng.random_range(-1.0..1.0));
        let gain = (0..horizon).map(|_| g(du, dx)).collect();
        let bias = (0..horizon).map(|_| g(du, 1).column(0).into_owned()).collect();
        let covar = (0..horizon)
            .map(|_| {
                let a = g(du, du);
                &a * a.transpose() + DMatrix::identity(du, du) * 0.1
            })
            .collect();
        LinearGaussianPolicy::new(gain, bias, covar).unwrap()
    }

    #[test]
    fn covariance_cholesky_and_inverse_are_consistent() {
        let p = random_policy(4, 3, 2, 1);
        for t in 0..4 {
            assert!((p.chol(t) * p.chol(t).transpose() - p.covar(t)).norm() < 1e-12);
            assert!((p.covar(t) * p.inv_covar(t) - DMatrix::identity(2, 2)).norm() < 1e-10);
        }
    }

    #[test]
    fn controller_round_trip_preserves_the_policy() {
        let p = random_policy(5, 4, 3, 2);
        let c = p.to_controller().unwrap();
        let q = LinearGaussianPolicy::from_controller(&c).unwrap();
        for t in 0..5 {
            assert!((p.gain(t) - q.gain(t)).norm() < 1e-14);
            assert!((p.bias(t) - q.bias(t)).norm() < 1e-14);
            assert!((p.covar(t) - q.covar(t)).norm() < 1e-12);
        }
        // The controller's act() is the policy's mean plus L eps.
        let (x, eps) = ([0.3, -0.2, 0.5, 1.0], [0.1, -0.4, 0.7]);
        let mut u = [0.0; 3];
        c.act(2, &x, &eps, &mut u);
        let want =
            p.gain(2) * DVector::from_column_slice(&x) + p.bias(2) + p.chol(2) * DVector::from_column_slice(&eps);
        assert!((DVector::from_column_slice(&u) - want).norm() < 1e-12);
    }

    #[test]
    fn log_likelihood_matches_the_gaussian_density() {
        let p = random_policy(2, 2, 2, 3);
        let x = [0.5, -1.0, 0.2, 0.3, 9.0, 9.0];
        let u = [0.1, 0.2, -0.3, 0.4];
        let mut want = 0.0;
        for t in 0..2 {
            let xt = DVector::from_column_slice(&x[2 * t..2 * t + 2]);
            let r = DVector::from_column_slice(&u[2 * t..2 * t + 2]) - (p.gain(t) * xt + p.bias(t));
            let q = (r.transpose() * p.inv_covar(t) * &r)[(0, 0)];
            want += -0.5 * q - 0.5 * (p.covar(t).determinant() * (2.0 * std::f64::consts::PI).powi(2)).ln();
        }
        assert!((p.log_likelihood(&x, &u).unwrap() - want).abs() < 1e-10);
        assert!(matches!(p.log_likelihood(&x, &u[..3]), Err(Error::Dim { .. })));
        let mut bad = u;
        bad[1] = f64::NAN;
        assert!(matches!(p.log_likelihood(&x, &bad), Err(Error::NonFinite { .. })));
    }

    #[test]
    fn bad_policies_are_errors() {
        let e = LinearGaussianPolicy::new(
            vec![DMatrix::zeros(1, 2)],
            vec![DVector::zeros(1)],
            vec![DMatrix::from_element(1, 1, -1.0)],
        )
        .unwrap_err();
        assert!(matches!(e, Error::NotPositiveDefinite { .. }), "{e}");
        let e = LinearGaussianPolicy::new(
            vec![DMatrix::zeros(1, 2)],
            vec![DVector::zeros(2)],
            vec![DMatrix::identity(1, 1)],
        )
        .unwrap_err();
        assert!(e.to_string().contains("got 2") || e.to_string().contains("is 2"), "{e}");
        assert!(LinearGaussianPolicy::constant(3, 2, &[0.0], f64::NAN).is_err());
        let pd = LinearGaussianPolicy::init_pd(3, &[1.0, 2.0], &[0], &[1], 2.0, 0.5, 0.1).unwrap();
        assert_eq!(pd.gain(0)[(0, 0)], -2.0);
        assert_eq!(pd.gain(0)[(0, 1)], -1.0);
        assert!((pd.bias(1)[0] - 4.0).abs() < 1e-15);
    }

    #[test]
    fn init_lqr_holds_the_start_and_fails_on_bad_settings() {
        let x0 = [0.3, -0.2, 0.0, 0.0, 5.0];
        let c = InitLqrConfig::new(2);
        let p = LinearGaussianPolicy::init_lqr(20, &x0, 0.05, &c).unwrap();
        for t in 0..20 {
            // Its cost is minimal at x0 with u = 0: the mean action there is zero.
            let u0 = p.gain(t) * DVector::from_column_slice(&x0) + p.bias(t);
            assert!(u0.norm() < 1e-12, "t = {t}: u(x0) = {u0}");
            // The state past 2·dU is frozen in the guessed model and costs nothing.
            assert_eq!(p.gain(t)[(0, 4)], 0.0);
        }
        // Stiffer at the end (final_weight) and feedback on position and velocity before it.
        assert!(p.gain(0)[(0, 0)] < 0.0 && p.gain(0)[(0, 2)] < 0.0);
        assert_eq!(p.gain(19).norm(), 0.0, "the last action cannot affect any later state");
        assert!((p.covar(19)[(0, 0)] - c.init_var).abs() < 1e-12);
        assert!(LinearGaussianPolicy::init_lqr(20, &x0[..3], 0.05, &c).unwrap_err().to_string().contains("2·dU"));
        let bad = InitLqrConfig { init_var: -1.0, ..InitLqrConfig::new(2) };
        assert!(LinearGaussianPolicy::init_lqr(20, &x0, 0.05, &bad).is_err());
    }

    #[test]
    fn fit_recovers_the_controller_that_made_the_samples() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let (horizon, dx, du, n) = (3, 3, 2, 4000);
        let truth = random_policy(horizon, dx, du, 11);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        let mut z = || -> f64 { StandardNormal.sample(&mut rng) };
        let (mut xs, mut us) = (Vec::new(), Vec::new());
        for _ in 0..n {
            let x: Vec<f64> = (0..horizon * dx).map(|_| z()).collect();
            let mut u = Vec::with_capacity(horizon * du);
            for t in 0..horizon {
                let xt = DVector::from_column_slice(&x[t * dx..(t + 1) * dx]);
                let e = DVector::from_fn(du, |_, _| z());
                u.extend((truth.gain(t) * xt + truth.bias(t) + truth.chol(t) * e).iter());
            }
            xs.push(x);
            us.push(u);
        }
        let (xr, ur): (Vec<&[f64]>, Vec<&[f64]>) =
            (xs.iter().map(|v| &v[..]).collect(), us.iter().map(|v| &v[..]).collect());
        let fit = LinearGaussianPolicy::fit(&xr, &ur, horizon, dx, du, 1e-9, 1e-9).unwrap();
        for t in 0..horizon {
            assert!((fit.gain(t) - truth.gain(t)).norm() < 0.1, "K_{t}");
            assert!((fit.bias(t) - truth.bias(t)).norm() < 0.1, "k_{t}");
            assert!((fit.covar(t) - truth.covar(t)).norm() < 0.1 * truth.covar(t).norm(), "Σ_{t}");
        }
        assert!(matches!(
            LinearGaussianPolicy::fit(&xr[..1], &ur[..1], horizon, dx, du, 0.0, 1e-6),
            Err(Error::TooFewSamples { .. })
        ));
    }
}
