//! Local linear-Gaussian dynamics: the per-timestep fit with a normal-inverse-Wishart prior
//! ([`lr_prior`], GPS's `DynamicsLRPrior`), the GMM the prior comes from ([`gmm`]) and the prior
//! itself ([`prior_gmm`], GPS's `DynamicsPriorGMM`), and samples drawn from a fit
//! ([`synthetic`], to quadratize a learned cost on).
//!
//! Storage is nalgebra. The EM over thousands of `(x, u, x')` points is written so that its work
//! is a few large products (the E-step as one `[N, D(D+1)/2] × [D(D+1)/2, K]` product on lifted
//! points, the M-step's scatters over the points each cluster actually holds), and those go
//! through faer's matmul on views of the nalgebra buffers (see `linalg`): measured 2.3× faster
//! than matrixmultiply on the E-step product here. The factorizations are D×D (D = 2dX + dU ≈ 60)
//! and stay in `linalg`.

pub mod gmm;
pub mod lr_prior;
pub mod prior_gmm;
pub mod synthetic;

use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Result, check_finite};

pub use gmm::Gmm;
pub use lr_prior::{DynamicsFitConfig, fit_dynamics, gauss_fit_joint_prior, initial_state};
pub use prior_gmm::{DynamicsPriorGmm, DynamicsPriorGmmConfig};
pub use synthetic::synthetic_samples;

/// A normal-inverse-Wishart prior on the joint Gaussian of `(x_t, u_t, x_{t+1})`: mean `mu0`,
/// scatter `phi` (already multiplied by `m`, as GPS stores it), mean strength `m` and degrees of
/// freedom `n0`.
///
/// # Shapes
/// `mu0` `[D]`, `phi` `[D, D]`, D = 2dX + dU (or dX for the initial state).
#[derive(Clone, Debug, PartialEq)]
pub struct NiwPrior {
    /// μ0
    pub mu0: DVector<f64>,
    /// Φ
    pub phi: DMatrix<f64>,
    /// m
    pub m: f64,
    /// n0
    pub n0: f64,
}

/// Time-varying linear-Gaussian dynamics `x_{t+1} ~ N(F_t [x_t; u_t] + f_t, Σ^dyn_t)` and the
/// initial-state distribution `x_0 ~ N(x0mu, x0sigma)` (GPS's `Fm`, `fv`, `dyn_covar` and
/// `TrajectoryInfo.x0mu/x0sigma`).
///
/// # Shapes
/// `fm[t]` `[dX, dX+dU]`, `fv[t]` `[dX]`, `dyn_covar[t]` `[dX, dX]` for `t < T`; `x0mu` `[dX]`,
/// `x0sigma` `[dX, dX]`.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearGaussianDynamics {
    /// F_t
    pub fm: Vec<DMatrix<f64>>,
    /// f_t
    pub fv: Vec<DVector<f64>>,
    /// Σ^dyn_t
    pub dyn_covar: Vec<DMatrix<f64>>,
    /// Mean of x_0.
    pub x0mu: DVector<f64>,
    /// Covariance of x_0.
    pub x0sigma: DMatrix<f64>,
}

impl LinearGaussianDynamics {
    /// Checks shapes and finiteness; returns the dynamics unchanged.
    pub fn new(
        fm: Vec<DMatrix<f64>>,
        fv: Vec<DVector<f64>>,
        dyn_covar: Vec<DMatrix<f64>>,
        x0mu: DVector<f64>,
        x0sigma: DMatrix<f64>,
    ) -> Result<Self> {
        let d = LinearGaussianDynamics { fm, fv, dyn_covar, x0mu, x0sigma };
        d.validate()?;
        Ok(d)
    }

    /// Time-invariant dynamics `x' = A x + B u + c + N(0, W)` repeated over `horizon` steps.
    pub fn time_invariant(
        horizon: usize,
        a: &DMatrix<f64>,
        b: &DMatrix<f64>,
        c: &DVector<f64>,
        w: &DMatrix<f64>,
        x0mu: DVector<f64>,
        x0sigma: DMatrix<f64>,
    ) -> Result<Self> {
        if b.nrows() != a.nrows() {
            return Err(Error::dim("dynamics B rows", b.nrows(), a.nrows()));
        }
        let mut f = DMatrix::zeros(a.nrows(), a.ncols() + b.ncols());
        f.columns_mut(0, a.ncols()).copy_from(a);
        f.columns_mut(a.ncols(), b.ncols()).copy_from(b);
        Self::new(vec![f; horizon], vec![c.clone(); horizon], vec![w.clone(); horizon], x0mu, x0sigma)
    }

    fn validate(&self) -> Result<()> {
        let horizon = self.fm.len();
        if horizon == 0 {
            return Err(Error::InvalidArgument("dynamics need T ≥ 1 steps, got 0".into()));
        }
        let dx = self.x0mu.len();
        let dxu = self.fm[0].ncols();
        if dxu <= dx {
            return Err(Error::InvalidArgument(format!(
                "dynamics F_0 has {dxu} columns, expected dX + dU > dX = {dx}"
            )));
        }
        if self.fv.len() != horizon || self.dyn_covar.len() != horizon {
            return Err(Error::InvalidArgument(format!(
                "dynamics have {} F_t, {} f_t and {} Σ^dyn_t; expected the same number T",
                horizon,
                self.fv.len(),
                self.dyn_covar.len()
            )));
        }
        if self.x0sigma.shape() != (dx, dx) {
            return Err(Error::InvalidArgument(format!(
                "initial-state covariance is {:?}, expected [dX, dX] = [{dx}, {dx}]",
                self.x0sigma.shape()
            )));
        }
        for t in 0..horizon {
            if self.fm[t].shape() != (dx, dxu) {
                return Err(Error::InvalidArgument(format!(
                    "dynamics F_{t} is {:?}, expected [dX, dX+dU] = [{dx}, {dxu}]",
                    self.fm[t].shape()
                )));
            }
            if self.fv[t].len() != dx {
                return Err(Error::dim(format!("dynamics f_{t} length"), self.fv[t].len(), dx));
            }
            if self.dyn_covar[t].shape() != (dx, dx) {
                return Err(Error::InvalidArgument(format!(
                    "dynamics Σ^dyn_{t} is {:?}, expected [dX, dX] = [{dx}, {dx}]",
                    self.dyn_covar[t].shape()
                )));
            }
            check_finite(&format!("dynamics F_{t}"), self.fm[t].as_slice())?;
            check_finite(&format!("dynamics f_{t}"), self.fv[t].as_slice())?;
            check_finite(&format!("dynamics Σ^dyn_{t}"), self.dyn_covar[t].as_slice())?;
        }
        check_finite("initial-state mean", self.x0mu.as_slice())?;
        check_finite("initial-state covariance", self.x0sigma.as_slice())?;
        Ok(())
    }

    /// T
    pub fn horizon(&self) -> usize {
        self.fm.len()
    }
    /// dX
    pub fn dx(&self) -> usize {
        self.x0mu.len()
    }
    /// dU
    pub fn du(&self) -> usize {
        self.fm[0].ncols() - self.x0mu.len()
    }
}
