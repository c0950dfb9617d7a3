//! The distance cost of the GCL/GPS experiments on a linear slice of the state:
//! `c(x) = w d² + v log(d² + α)`, `d² = ‖A x − y*‖²`.

use nalgebra::{DMatrix, DVector};

use super::{Cost, StepMut};
use crate::error::{Error, Result, check_finite};

/// Which Hessian [`DistanceCost`] reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistanceHessian {
    /// The exact Hessian, `Aᵀ [(2w + 2v/(d²+α)) I − 4v/(d²+α)² r rᵀ] A` with `r = A x − y*`.
    /// The second term is negative semidefinite, so near the target (`d² > α`, `v > 8αw`) the
    /// Hessian is indefinite. GPS uses it as-is (`evallogl2term`), and the KL-constrained LQR
    /// copes by raising η when Q_uu stops being positive definite; this is the default so that
    /// the quadratic model is the true second-order expansion.
    #[default]
    Exact,
    /// Only `(2w + 2v/(d²+α)) AᵀA`: positive semidefinite, at the price of a model that
    /// overestimates the curvature of the log term.
    GaussNewton,
}

/// `c(x, u) = w d² + v log(d² + α)` with `d² = ‖A x − y*‖²`; independent of `u`.
///
/// # Shapes
/// `a` `[dY, dX]`, `target` `[dY]`.
#[derive(Clone, Debug, PartialEq)]
pub struct DistanceCost {
    a: DMatrix<f64>,
    target: DVector<f64>,
    w: f64,
    v: f64,
    alpha: f64,
    hessian: DistanceHessian,
}

impl DistanceCost {
    /// Checks shapes and that `w, v ≥ 0`, `α > 0`.
    pub fn new(
        a: DMatrix<f64>,
        target: DVector<f64>,
        w: f64,
        v: f64,
        alpha: f64,
        hessian: DistanceHessian,
    ) -> Result<Self> {
        if a.nrows() != target.len() {
            return Err(Error::dim("distance cost target length (rows of A)", target.len(), a.nrows()));
        }
        check_finite("distance cost A", a.as_slice())?;
        check_finite("distance cost target", target.as_slice())?;
        if !(w >= 0.0 && v >= 0.0 && alpha > 0.0 && w.is_finite() && v.is_finite() && alpha.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "distance cost needs finite w ≥ 0, v ≥ 0, α > 0; got w = {w}, v = {v}, α = {alpha}"
            )));
        }
        Ok(DistanceCost { a, target, w, v, alpha, hessian })
    }
}

impl Cost for DistanceCost {
    fn dims(&self) -> (Option<usize>, Option<usize>) {
        (Some(self.a.ncols()), None)
    }

    fn eval_step(&self, _t: usize, x: &[f64], _u: &[f64], out: &mut StepMut<'_>) {
        let (dy, dx) = self.a.shape();
        let mut r = vec![0.0; dy];
        for (i, ri) in r.iter_mut().enumerate() {
            *ri = (0..dx).map(|j| self.a[(i, j)] * x[j]).sum::<f64>() - self.target[i];
        }
        let s: f64 = r.iter().map(|v| v * v).sum();
        let sa = s + self.alpha;
        *out.l += self.w * s + self.v * sa.ln();
        let c1 = 2.0 * self.w + 2.0 * self.v / sa;
        let c2 = match self.hessian {
            DistanceHessian::Exact => 4.0 * self.v / (sa * sa),
            DistanceHessian::GaussNewton => 0.0,
        };
        // Aᵀ r
        let atr: Vec<f64> = (0..dx).map(|j| (0..dy).map(|i| self.a[(i, j)] * r[i]).sum()).collect();
        for j in 0..dx {
            out.lx[j] += c1 * atr[j];
            for k in 0..dx {
                let ata: f64 = (0..dy).map(|i| self.a[(i, j)] * self.a[(i, k)]).sum();
                out.lxx[j * dx + k] += c1 * ata - c2 * atr[j] * atr[k];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::fd;

    fn cost(h: DistanceHessian) -> DistanceCost {
        let a = DMatrix::from_row_slice(2, 3, &[1.0, 0.5, 0.0, -0.3, 0.0, 2.0]);
        DistanceCost::new(a, DVector::from_column_slice(&[0.2, -0.1]), 1.5, 2.0, 0.01, h).unwrap()
    }

    #[test]
    fn distance_derivatives_match_finite_differences() {
        let c = cost(DistanceHessian::Exact);
        let f = |x: &[f64]| c.eval(x, &[], 1, 3, 0).unwrap().l[0];
        for x in [[0.3, -0.2, 0.1], [0.25, -0.05, -0.02], [2.0, 1.0, -1.0]] {
            let d = c.eval(&x, &[], 1, 3, 0).unwrap();
            let g = fd::grad(&f, &x, 1e-6);
            for j in 0..3 {
                assert!((d.lx[j] - g[j]).abs() < 1e-6 * (1.0 + g[j].abs()), "lx {:?} vs fd {g:?}", d.lx);
            }
            let h = fd::hessian(&f, &x, 1e-4);
            for j in 0..9 {
                assert!((d.lxx[j] - h[j]).abs() < 1e-4 * (1.0 + h[j].abs()), "lxx {:?} vs fd {h:?}", d.lxx);
            }
        }
    }

    #[test]
    fn gauss_newton_drops_only_the_negative_term() {
        let (e, g) = (cost(DistanceHessian::Exact), cost(DistanceHessian::GaussNewton));
        let x = [0.3, -0.2, 0.1];
        let (de, dg) = (e.eval(&x, &[], 1, 3, 0).unwrap(), g.eval(&x, &[], 1, 3, 0).unwrap());
        assert_eq!(de.l, dg.l);
        assert_eq!(de.lx, dg.lx);
        let diff = DMatrix::from_row_slice(3, 3, &dg.lxx) - DMatrix::from_row_slice(3, 3, &de.lxx);
        // The dropped term is 4v/(s+α)² (Aᵀr)(Aᵀr)ᵀ: PSD of rank one.
        let eig = diff.symmetric_eigenvalues();
        assert!(eig.iter().all(|&l| l > -1e-12), "{eig}");
        assert!(eig.iter().filter(|&&l| l > 1e-9).count() == 1, "{eig}");
        let gn = DMatrix::from_row_slice(3, 3, &dg.lxx).symmetric_eigenvalues();
        assert!(gn.iter().all(|&l| l > -1e-12), "{gn}");
    }
}
