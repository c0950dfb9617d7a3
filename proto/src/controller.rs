//! Time-varying linear-Gaussian controllers, `p(u_t | x_t) = N(K_t x_t + k_t, L_t L_tᵀ)`.

use crate::error::{Error, Result};

/// A time-varying linear-Gaussian controller over `horizon` steps.
///
/// # Shapes
/// - `gain` K: `[T, dU, dX]`, row-major
/// - `bias` k: `[T, dU]`
/// - `chol` L: `[T, dU, dU]`, lower-triangular; `Σ_t = L_t L_tᵀ`
#[derive(Clone, Debug, PartialEq)]
pub struct LinearGaussianController {
    horizon: usize,
    dx: usize,
    du: usize,
    gain: Vec<f64>,
    bias: Vec<f64>,
    chol: Vec<f64>,
}

impl LinearGaussianController {
    /// Validates shapes, finiteness and triangularity once, so [`act`](Self::act) need not.
    pub fn new(horizon: usize, dx: usize, du: usize, gain: Vec<f64>, bias: Vec<f64>, chol: Vec<f64>) -> Result<Self> {
        let bad = |what: &str, got: usize, want: usize, shape: String| {
            Err(Error::InvalidArgument(format!("controller {what} has {got} entries, expected {want} ({shape})")))
        };
        if horizon == 0 || du == 0 {
            return Err(Error::InvalidArgument(format!(
                "controller needs T ≥ 1 and dU ≥ 1, got T = {horizon}, dU = {du}"
            )));
        }
        if gain.len() != horizon * du * dx {
            return bad("gain K", gain.len(), horizon * du * dx, format!("[T={horizon}, dU={du}, dX={dx}]"));
        }
        if bias.len() != horizon * du {
            return bad("bias k", bias.len(), horizon * du, format!("[T={horizon}, dU={du}]"));
        }
        if chol.len() != horizon * du * du {
            return bad("chol L", chol.len(), horizon * du * du, format!("[T={horizon}, dU={du}, dU={du}]"));
        }
        for (name, v) in [("gain K", &gain), ("bias k", &bias), ("chol L", &chol)] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::InvalidArgument(format!(
                    "controller {name} entry {i} is {}; expected finite",
                    v[i]
                )));
            }
        }
        for t in 0..horizon {
            for r in 0..du {
                for c in r + 1..du {
                    let v = chol[(t * du + r) * du + c];
                    if v != 0.0 {
                        return Err(Error::InvalidArgument(format!(
                            "controller chol L[{t}] has {v} above the diagonal at ({r}, {c}); expected a lower-triangular Cholesky factor"
                        )));
                    }
                }
            }
        }
        Ok(LinearGaussianController { horizon, dx, du, gain, bias, chol })
    }

    /// A controller with zero gains, bias `u0` at every step and covariance `var·I`.
    pub fn constant(horizon: usize, dx: usize, u0: &[f64], var: f64) -> Result<Self> {
        let du = u0.len();
        let mut chol = vec![0.0; horizon * du * du];
        for t in 0..horizon {
            for i in 0..du {
                chol[(t * du + i) * du + i] = var.sqrt();
            }
        }
        Self::new(horizon, dx, du, vec![0.0; horizon * du * dx], u0.repeat(horizon), chol)
    }

    /// T
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    /// dX
    pub fn dx(&self) -> usize {
        self.dx
    }
    /// dU
    pub fn du(&self) -> usize {
        self.du
    }
    /// K, `[T, dU, dX]`.
    pub fn gain(&self) -> &[f64] {
        &self.gain
    }
    /// k, `[T, dU]`.
    pub fn bias(&self) -> &[f64] {
        &self.bias
    }
    /// L, `[T, dU, dU]`.
    pub fn chol(&self) -> &[f64] {
        &self.chol
    }

    /// `u = K_t x + k_t + L_t eps`, written into `u` (length dU). No allocation; the summation
    /// order is fixed (bias, then K x in column order, then L eps), so every caller that uses
    /// this function gets bit-identical actions.
    ///
    /// `x.len() == dX`, `eps.len() == dU`, `t < T` (checked in debug builds; callers validate
    /// dimensions once per rollout).
    pub fn act(&self, t: usize, x: &[f64], eps: &[f64], u: &mut [f64]) {
        let (dx, du) = (self.dx, self.du);
        debug_assert!(t < self.horizon && x.len() == dx && eps.len() == du && u.len() == du);
        let k = &self.gain[t * du * dx..(t + 1) * du * dx];
        let l = &self.chol[t * du * du..(t + 1) * du * du];
        for i in 0..du {
            let mut acc = self.bias[t * du + i];
            for (kij, xj) in k[i * dx..(i + 1) * dx].iter().zip(x) {
                acc += kij * xj;
            }
            for (lij, ej) in l[i * du..i * du + i + 1].iter().zip(eps) {
                acc += lij * ej;
            }
            u[i] = acc;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn act_is_affine_plus_scaled_noise() {
        // T=1, dX=2, dU=2: K=[[1,2],[3,4]], k=[0.5,-0.5], L=[[2,0],[1,1]]
        let c = LinearGaussianController::new(1, 2, 2, vec![1., 2., 3., 4.], vec![0.5, -0.5], vec![2., 0., 1., 1.])
            .unwrap();
        let mut u = [0.0; 2];
        c.act(0, &[1.0, 1.0], &[1.0, -1.0], &mut u);
        assert_eq!(u, [0.5 + 3.0 + 2.0, -0.5 + 7.0 + 1.0 - 1.0]);
    }

    #[test]
    fn rejects_bad_controllers() {
        let e = LinearGaussianController::new(1, 2, 2, vec![0.; 3], vec![0.; 2], vec![0.; 4]).unwrap_err();
        assert!(e.to_string().contains("gain K has 3 entries, expected 4"), "{e}");
        let e = LinearGaussianController::new(1, 1, 2, vec![0.; 2], vec![0.; 2], vec![1., 1., 0., 1.]).unwrap_err();
        assert!(e.to_string().contains("above the diagonal"), "{e}");
        let e = LinearGaussianController::new(1, 1, 1, vec![f64::NAN], vec![0.], vec![1.]).unwrap_err();
        assert!(e.to_string().contains("NaN"), "{e}");
    }
}
