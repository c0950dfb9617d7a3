//! A weighted sum of costs (GPS's `CostSum`).

use super::{Cost, StepMut};
use crate::error::{Error, Result};

/// `c = Σ_i w_i c_i`.
pub struct SumCost {
    terms: Vec<(f64, Box<dyn Cost + Send + Sync>)>,
    dims: (Option<usize>, Option<usize>),
}

impl std::fmt::Debug for SumCost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SumCost").field("weights", &self.terms.iter().map(|t| t.0).collect::<Vec<_>>()).finish()
    }
}

impl SumCost {
    /// Checks that the terms agree on (dX, dU) where they constrain them.
    pub fn new(terms: Vec<(f64, Box<dyn Cost + Send + Sync>)>) -> Result<Self> {
        let mut dims = (None, None);
        for (i, (w, c)) in terms.iter().enumerate() {
            if !w.is_finite() {
                return Err(Error::InvalidArgument(format!("cost sum weight {i} is {w}; expected finite")));
            }
            let (cx, cu) = c.dims();
            for (name, have, new) in [("dX", &mut dims.0, cx), ("dU", &mut dims.1, cu)] {
                match (*have, new) {
                    (Some(a), Some(b)) if a != b => {
                        return Err(Error::InvalidArgument(format!(
                            "cost sum term {i} is defined for {name} = {b}, earlier terms for {name} = {a}"
                        )));
                    }
                    (None, Some(b)) => *have = Some(b),
                    _ => {}
                }
            }
        }
        Ok(SumCost { terms, dims })
    }
}

impl Cost for SumCost {
    fn dims(&self) -> (Option<usize>, Option<usize>) {
        self.dims
    }

    fn eval_step(&self, t: usize, x: &[f64], u: &[f64], out: &mut StepMut<'_>) {
        // Terms of weight 1 (the tasks' costs) add straight into `out`: costs add their
        // derivatives, so no scratch is needed.
        for (_, c) in self.terms.iter().filter(|(w, _)| *w == 1.0) {
            c.eval_step(t, x, u, out);
        }
        if self.terms.iter().all(|(w, _)| *w == 1.0) {
            return;
        }
        let (dx, du) = (x.len(), u.len());
        // Other terms write into zeroed scratch, then are added with their weight.
        let (mut lx, mut lu) = (vec![0.0; dx], vec![0.0; du]);
        let (mut lxx, mut luu, mut lux) = (vec![0.0; dx * dx], vec![0.0; du * du], vec![0.0; du * dx]);
        for (w, c) in self.terms.iter().filter(|(w, _)| *w != 1.0) {
            let mut l = 0.0;
            for v in [&mut lx, &mut lu, &mut lxx, &mut luu, &mut lux] {
                v.fill(0.0);
            }
            c.eval_step(
                t,
                x,
                u,
                &mut StepMut { l: &mut l, lx: &mut lx, lu: &mut lu, lxx: &mut lxx, luu: &mut luu, lux: &mut lux },
            );
            *out.l += w * l;
            for (dst, src) in [
                (&mut *out.lx, &lx),
                (&mut *out.lu, &lu),
                (&mut *out.lxx, &lxx),
                (&mut *out.luu, &luu),
                (&mut *out.lux, &lux),
            ] {
                for (d, s) in dst.iter_mut().zip(src.iter()) {
                    *d += w * s;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::{DistanceCost, DistanceHessian, QuadraticCost};
    use nalgebra::{DMatrix, DVector};

    #[test]
    fn sum_is_the_weighted_sum_of_terms() {
        let q = QuadraticCost::diagonal(&[1.0, 2.0], &[0.5], &[1.0, 0.0], &[0.0]).unwrap();
        let d = DistanceCost::new(DMatrix::identity(2, 2), DVector::zeros(2), 1.0, 0.5, 0.1, DistanceHessian::Exact)
            .unwrap();
        let (x, u) = ([0.3, -0.4], [0.7]);
        let dq = q.eval(&x, &u, 1, 2, 1).unwrap();
        let dd = d.eval(&x, &u, 1, 2, 1).unwrap();
        let (q2, d2) = (q.clone(), d.clone());
        let s = SumCost::new(vec![(2.0, Box::new(q)), (0.5, Box::new(d))]).unwrap();
        let ds = s.eval(&x, &u, 1, 2, 1).unwrap();
        assert!((ds.l[0] - (2.0 * dq.l[0] + 0.5 * dd.l[0])).abs() < 1e-14);
        for j in 0..4 {
            assert!((ds.lxx[j] - (2.0 * dq.lxx[j] + 0.5 * dd.lxx[j])).abs() < 1e-14);
        }
        assert!((ds.lu[0] - 2.0 * dq.lu[0]).abs() < 1e-14);
        // Unit weights (the allocation-free path), alone and mixed with another weight.
        let s = SumCost::new(vec![(1.0, Box::new(q2.clone())), (1.0, Box::new(d2.clone()))]).unwrap();
        let du1 = s.eval(&x, &u, 1, 2, 1).unwrap();
        assert!((du1.l[0] - (dq.l[0] + dd.l[0])).abs() < 1e-14 && (du1.lx[1] - (dq.lx[1] + dd.lx[1])).abs() < 1e-14);
        let s = SumCost::new(vec![(1.0, Box::new(q2)), (3.0, Box::new(d2))]).unwrap();
        let dm = s.eval(&x, &u, 1, 2, 1).unwrap();
        assert!((dm.lxx[3] - (dq.lxx[3] + 3.0 * dd.lxx[3])).abs() < 1e-14);
    }

    #[test]
    fn conflicting_term_dims_are_an_error() {
        let a = QuadraticCost::diagonal(&[1.0, 2.0], &[0.5], &[0.0, 0.0], &[0.0]).unwrap();
        let b = QuadraticCost::diagonal(&[1.0; 3], &[0.5], &[0.0; 3], &[0.0]).unwrap();
        let e = SumCost::new(vec![(1.0, Box::new(a)), (1.0, Box::new(b))]).unwrap_err();
        assert!(e.to_string().contains("dX = 3") && e.to_string().contains("dX = 2"), "{e}");
    }
}
