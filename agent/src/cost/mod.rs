//! Costs and their per-timestep quadratizations (GPS's `cost` package and `_eval_cost`).
//!
//! A [`Cost`] adds `c(x_t, u_t)` and its derivatives at one step into a [`StepMut`]; the provided
//! [`Cost::eval`] runs it over a trajectory into [`CostDerivs`] (GPS's `l, lx, lu, lxx, luu,
//! lux`), checking dimensions once and the result for NaN. [`TrajCost`] is the quadratic model
//! the LQR uses: the expansions around each sample, shifted to absolute coordinates and averaged.

pub mod distance;
pub mod nav2d;
pub mod neural;
pub mod quadratic;
pub mod sum;
pub mod task;

use nalgebra::{DMatrix, DVector};

use crate::error::{Error, Result};
use crate::linalg::add_scaled;
use crate::sample::SampleSet;

pub use distance::{DistanceCost, DistanceHessian};
pub use nav2d::Nav2dCost;
pub use quadratic::QuadraticCost;
pub use sum::SumCost;
pub use task::{BoxedCost, cost_network, cost_spec, task_description, true_cost, true_cost_with};

/// Derivatives of a cost along one trajectory, row-major.
///
/// # Shapes
/// `l` `[T]`, `lx` `[T, dX]`, `lu` `[T, dU]`, `lxx` `[T, dX, dX]`, `luu` `[T, dU, dU]`,
/// `lux` `[T, dU, dX]`.
#[derive(Clone, Debug, PartialEq)]
pub struct CostDerivs {
    /// T
    pub horizon: usize,
    /// dX
    pub dx: usize,
    /// dU
    pub du: usize,
    /// c(x_t, u_t)
    pub l: Vec<f64>,
    /// ∂c/∂x
    pub lx: Vec<f64>,
    /// ∂c/∂u
    pub lu: Vec<f64>,
    /// ∂²c/∂x²
    pub lxx: Vec<f64>,
    /// ∂²c/∂u²
    pub luu: Vec<f64>,
    /// ∂²c/∂u∂x
    pub lux: Vec<f64>,
}

/// Mutable views of one step of [`CostDerivs`]; costs add into them.
#[derive(Debug)]
pub struct StepMut<'a> {
    /// c
    pub l: &'a mut f64,
    /// `[dX]`
    pub lx: &'a mut [f64],
    /// `[dU]`
    pub lu: &'a mut [f64],
    /// `[dX, dX]` row-major
    pub lxx: &'a mut [f64],
    /// `[dU, dU]` row-major
    pub luu: &'a mut [f64],
    /// `[dU, dX]` row-major
    pub lux: &'a mut [f64],
}

impl CostDerivs {
    /// All zeros.
    pub fn zeros(horizon: usize, dx: usize, du: usize) -> Self {
        CostDerivs {
            horizon,
            dx,
            du,
            l: vec![0.0; horizon],
            lx: vec![0.0; horizon * dx],
            lu: vec![0.0; horizon * du],
            lxx: vec![0.0; horizon * dx * dx],
            luu: vec![0.0; horizon * du * du],
            lux: vec![0.0; horizon * du * dx],
        }
    }

    /// Step `t`'s slices.
    pub fn step_mut(&mut self, t: usize) -> StepMut<'_> {
        let (dx, du) = (self.dx, self.du);
        StepMut {
            l: &mut self.l[t],
            lx: &mut self.lx[t * dx..(t + 1) * dx],
            lu: &mut self.lu[t * du..(t + 1) * du],
            lxx: &mut self.lxx[t * dx * dx..(t + 1) * dx * dx],
            luu: &mut self.luu[t * du * du..(t + 1) * du * du],
            lux: &mut self.lux[t * du * dx..(t + 1) * du * dx],
        }
    }

    /// Total cost `Σ_t l_t`.
    pub fn total(&self) -> f64 {
        self.l.iter().sum()
    }

    fn check_finite(&self) -> Result<()> {
        for (name, v, w) in [
            ("l", &self.l, 1),
            ("lx", &self.lx, self.dx),
            ("lu", &self.lu, self.du),
            ("lxx", &self.lxx, self.dx * self.dx),
            ("luu", &self.luu, self.du * self.du),
            ("lux", &self.lux, self.du * self.dx),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::NonFinite {
                    what: format!("cost {name}"),
                    at: format!("t = {}, entry {}", i / w.max(1), i % w.max(1)),
                    value: v[i],
                });
            }
        }
        Ok(())
    }
}

/// A per-timestep cost `c_t(x, u)` with derivatives.
pub trait Cost {
    /// The (dX, dU) this cost is defined for; `None` where any size works.
    fn dims(&self) -> (Option<usize>, Option<usize>);

    /// Adds `c_t(x, u)` and its derivatives at `(x, u)` into `out`. Called only with `x.len()`
    /// and `u.len()` matching [`dims`](Self::dims).
    fn eval_step(&self, t: usize, x: &[f64], u: &[f64], out: &mut StepMut<'_>);

    /// Checks that this cost fits states of size `dx` and actions of size `du`.
    fn check_dims(&self, dx: usize, du: usize) -> Result<()> {
        let (cx, cu) = self.dims();
        if let Some(cx) = cx
            && cx != dx
        {
            return Err(Error::InvalidArgument(format!(
                "cost is defined for dX = {cx}, but the states have dX = {dx}"
            )));
        }
        if let Some(cu) = cu
            && cu != du
        {
            return Err(Error::InvalidArgument(format!(
                "cost is defined for dU = {cu}, but the actions have dU = {du}"
            )));
        }
        Ok(())
    }

    /// Checks the arguments of [`eval`](Self::eval).
    fn check_trajectory(&self, x: &[f64], u: &[f64], horizon: usize, dx: usize, du: usize) -> Result<()> {
        self.check_dims(dx, du)?;
        if x.len() < horizon * dx {
            return Err(Error::dim("cost states entries (at least T·dX)", x.len(), horizon * dx));
        }
        if u.len() != horizon * du {
            return Err(Error::dim("cost actions entries (T·dU)", u.len(), horizon * du));
        }
        Ok(())
    }

    /// Derivatives along one trajectory: `x` `[≥T, dX]` (a final state is ignored), `u` `[T, dU]`.
    fn eval(&self, x: &[f64], u: &[f64], horizon: usize, dx: usize, du: usize) -> Result<CostDerivs> {
        self.check_trajectory(x, u, horizon, dx, du)?;
        let mut d = CostDerivs::zeros(horizon, dx, du);
        for t in 0..horizon {
            self.eval_step(t, &x[t * dx..(t + 1) * dx], &u[t * du..(t + 1) * du], &mut d.step_mut(t));
        }
        d.check_finite()?;
        Ok(d)
    }

    /// Derivatives along every trajectory of `samples` (applied actions).
    fn eval_samples(&self, samples: &SampleSet) -> Result<Vec<CostDerivs>> {
        let (h, dx, du) = (samples.horizon(), samples.dx(), samples.du());
        (0..samples.len()).map(|n| self.eval(samples.states(n), samples.actions(n), h, dx, du)).collect()
    }
}

/// The quadratic cost model of one condition in absolute coordinates (GPS's `traj_info.cc`,
/// `cv`, `Cm`): `c_t(z) ≈ cc_t + cv_tᵀ z + ½ zᵀ Cm_t z`, `z = [x; u]`.
///
/// # Shapes
/// `cc` `[T]`, `cv[t]` `[dX+dU]`, `cm[t]` `[dX+dU, dX+dU]`.
#[derive(Clone, Debug, PartialEq)]
pub struct TrajCost {
    /// Constant terms.
    pub cc: Vec<f64>,
    /// Linear terms.
    pub cv: Vec<DVector<f64>>,
    /// Quadratic terms (symmetric).
    pub cm: Vec<DMatrix<f64>>,
}

impl TrajCost {
    /// GPS `_eval_cost`: expand the cost around each sample `ŷ = [x_t; u_t]`,
    /// `l + g·(z − ŷ) + ½ (z − ŷ)ᵀ H (z − ŷ)`, rewrite it in `z`, and average over samples.
    pub fn from_derivs(derivs: &[CostDerivs], samples: &SampleSet) -> Result<Self> {
        let (horizon, dx, du) = (samples.horizon(), samples.dx(), samples.du());
        if derivs.len() != samples.len() {
            return Err(Error::dim("number of cost derivative sets", derivs.len(), samples.len()));
        }
        if let Some(d) = derivs.iter().find(|d| (d.horizon, d.dx, d.du) != (horizon, dx, du)) {
            return Err(Error::InvalidArgument(format!(
                "cost derivatives are for (T, dX, dU) = {:?}; the samples have {:?}",
                (d.horizon, d.dx, d.du),
                (horizon, dx, du)
            )));
        }
        let dz = dx + du;
        let nf = samples.len() as f64;
        let mut out = TrajCost {
            cc: vec![0.0; horizon],
            cv: vec![DVector::zeros(dz); horizon],
            cm: vec![DMatrix::zeros(dz, dz); horizon],
        };
        let mut h = DMatrix::zeros(dz, dz);
        let mut g = DVector::zeros(dz);
        let mut y = DVector::zeros(dz);
        let mut hy = DVector::zeros(dz);
        for (n, d) in derivs.iter().enumerate() {
            for t in 0..horizon {
                for i in 0..dx {
                    g[i] = d.lx[t * dx + i];
                    for j in 0..dx {
                        h[(i, j)] = d.lxx[(t * dx + i) * dx + j];
                    }
                }
                for i in 0..du {
                    g[dx + i] = d.lu[t * du + i];
                    for j in 0..du {
                        h[(dx + i, dx + j)] = d.luu[(t * du + i) * du + j];
                    }
                    for j in 0..dx {
                        let v = d.lux[(t * du + i) * dx + j];
                        h[(dx + i, j)] = v;
                        h[(j, dx + i)] = v;
                    }
                }
                y.rows_mut(0, dx).copy_from_slice(samples.x(n, t));
                y.rows_mut(dx, du).copy_from_slice(samples.u(n, t));
                hy.gemv(1.0, &h, &y, 0.0);
                out.cc[t] += (d.l[t] - g.dot(&y) + 0.5 * y.dot(&hy)) / nf;
                out.cv[t].axpy(1.0 / nf, &g, 1.0);
                out.cv[t].axpy(-1.0 / nf, &hy, 1.0);
                add_scaled(&mut out.cm[t], 1.0 / nf, &h);
            }
        }
        Ok(out)
    }

    /// [`from_derivs`](Self::from_derivs) of `cost` on `samples`.
    pub fn from_samples(cost: &dyn Cost, samples: &SampleSet) -> Result<Self> {
        Self::from_derivs(&cost.eval_samples(samples)?, samples)
    }

    /// T
    pub fn horizon(&self) -> usize {
        self.cc.len()
    }

    /// The model's cost at `z = [x; u]` and step `t`.
    pub fn value(&self, t: usize, z: &DVector<f64>) -> f64 {
        self.cc[t] + self.cv[t].dot(z) + 0.5 * z.dot(&(&self.cm[t] * z))
    }
}

#[cfg(test)]
pub(crate) mod fd {
    //! Central finite differences for the cost tests.

    /// `∂f/∂z` at `z`, step `h`.
    pub(crate) fn grad(f: &dyn Fn(&[f64]) -> f64, z: &[f64], h: f64) -> Vec<f64> {
        (0..z.len())
            .map(|i| {
                let (mut a, mut b) = (z.to_vec(), z.to_vec());
                a[i] += h;
                b[i] -= h;
                (f(&a) - f(&b)) / (2.0 * h)
            })
            .collect()
    }

    /// `∂²f/∂z²` at `z` (row-major), step `h`, from differences of the FD gradient.
    pub(crate) fn hessian(f: &dyn Fn(&[f64]) -> f64, z: &[f64], h: f64) -> Vec<f64> {
        let n = z.len();
        let mut out = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                let e = |si: f64, sj: f64| {
                    let mut a = z.to_vec();
                    a[i] += si * h;
                    a[j] += sj * h;
                    f(&a)
                };
                out[i * n + j] = (e(1.0, 1.0) - e(1.0, -1.0) - e(-1.0, 1.0) + e(-1.0, -1.0)) / (4.0 * h * h);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn traj_cost_reproduces_a_quadratic_cost_exactly() {
        let c = QuadraticCost::diagonal(&[1.0, 2.0], &[0.5], &[1.0, -1.0], &[0.2]).unwrap();
        let states = vec![0.3, 0.1, -0.5, 0.7, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 0.0, 0.0];
        let actions = vec![0.4, -0.2, 1.0, 0.5];
        let s = SampleSet::new(2, 2, 2, 1, states, actions).unwrap();
        let tc = TrajCost::from_samples(&c, &s).unwrap();
        for z in [[0.0, 0.0, 0.0], [1.0, -2.0, 0.3]] {
            let zv = DVector::from_column_slice(&z);
            let d = c.eval(&z[..2], &z[2..], 1, 2, 1).unwrap();
            for t in 0..2 {
                assert!((tc.value(t, &zv) - d.l[0]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn cost_dimension_mismatch_names_both_sizes() {
        let c = QuadraticCost::diagonal(&[1.0, 2.0], &[0.5], &[0.0, 0.0], &[0.0]).unwrap();
        let e = c.eval(&[0.0; 6], &[0.0; 2], 2, 3, 1).unwrap_err();
        assert_eq!(e.to_string(), "invalid argument: cost is defined for dX = 2, but the states have dX = 3");
        let e = c.eval(&[0.0; 4], &[0.0; 4], 2, 2, 2).unwrap_err();
        assert!(e.to_string().contains("dU = 1") && e.to_string().contains("dU = 2"), "{e}");
        let e = c.eval(&[0.0, f64::NAN, 0.0, 0.0], &[0.0; 2], 2, 2, 1).unwrap_err();
        assert!(matches!(e, Error::NonFinite { .. }), "{e}");
    }
}
