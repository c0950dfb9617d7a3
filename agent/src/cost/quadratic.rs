//! Quadratic state/action cost to a target (GPS's `CostState` + `CostAction` with an L2 penalty).

use nalgebra::{DMatrix, DVector};

use super::{Cost, StepMut};
use crate::error::{Error, Result, check_finite};

/// `c(x, u) = ½ (x − x*)ᵀ Q (x − x*) + ½ (u − u*)ᵀ R (u − u*)`.
///
/// # Shapes
/// `q` `[dX, dX]`, `r` `[dU, dU]`, `x_target` `[dX]`, `u_target` `[dU]`.
#[derive(Clone, Debug, PartialEq)]
pub struct QuadraticCost {
    q: DMatrix<f64>,
    r: DMatrix<f64>,
    x_target: DVector<f64>,
    u_target: DVector<f64>,
}

impl QuadraticCost {
    /// Checks shapes, symmetry and finiteness.
    pub fn new(q: DMatrix<f64>, r: DMatrix<f64>, x_target: DVector<f64>, u_target: DVector<f64>) -> Result<Self> {
        let (dx, du) = (x_target.len(), u_target.len());
        if q.shape() != (dx, dx) {
            return Err(Error::InvalidArgument(format!(
                "state weight Q is {:?}, expected [dX, dX] = [{dx}, {dx}]",
                q.shape()
            )));
        }
        if r.shape() != (du, du) {
            return Err(Error::InvalidArgument(format!(
                "action weight R is {:?}, expected [dU, dU] = [{du}, {du}]",
                r.shape()
            )));
        }
        for (n, m) in [("Q", &q), ("R", &r)] {
            check_finite(&format!("cost weight {n}"), m.as_slice())?;
            if (m - m.transpose()).amax() > 1e-12 * m.amax().max(1.0) {
                return Err(Error::InvalidArgument(format!(
                    "cost weight {n} is not symmetric; expected a symmetric matrix"
                )));
            }
        }
        check_finite("cost state target", x_target.as_slice())?;
        check_finite("cost action target", u_target.as_slice())?;
        Ok(QuadraticCost { q, r, x_target, u_target })
    }

    /// Diagonal weights: `Q = diag(wx)`, `R = diag(wu)`.
    pub fn diagonal(wx: &[f64], wu: &[f64], x_target: &[f64], u_target: &[f64]) -> Result<Self> {
        if wx.len() != x_target.len() {
            return Err(Error::dim("state weights length", wx.len(), x_target.len()));
        }
        if wu.len() != u_target.len() {
            return Err(Error::dim("action weights length", wu.len(), u_target.len()));
        }
        Self::new(
            DMatrix::from_diagonal(&DVector::from_column_slice(wx)),
            DMatrix::from_diagonal(&DVector::from_column_slice(wu)),
            DVector::from_column_slice(x_target),
            DVector::from_column_slice(u_target),
        )
    }
}

impl Cost for QuadraticCost {
    fn dims(&self) -> (Option<usize>, Option<usize>) {
        (Some(self.x_target.len()), Some(self.u_target.len()))
    }

    fn eval_step(&self, _t: usize, x: &[f64], u: &[f64], out: &mut StepMut<'_>) {
        let (dx, du) = (x.len(), u.len());
        let mut l = 0.0;
        for i in 0..dx {
            let mut g = 0.0;
            for j in 0..dx {
                g += self.q[(i, j)] * (x[j] - self.x_target[j]);
                out.lxx[i * dx + j] += self.q[(i, j)];
            }
            out.lx[i] += g;
            l += 0.5 * g * (x[i] - self.x_target[i]);
        }
        for i in 0..du {
            let mut g = 0.0;
            for j in 0..du {
                g += self.r[(i, j)] * (u[j] - self.u_target[j]);
                out.luu[i * du + j] += self.r[(i, j)];
            }
            out.lu[i] += g;
            l += 0.5 * g * (u[i] - self.u_target[i]);
        }
        *out.l += l;
    }
}
