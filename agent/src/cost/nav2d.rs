//! The Nav2D true cost, rebuilt from the handshake's [`CostSpec::Nav2d`], quadratized by
//! Gauss-Newton.

use gymwire_proto::{CostSpec, Nav2dParams};

use super::{Cost, StepMut};

/// `c = w_goal ‖p − g‖² + w_obstacle max(0, R − ‖p − o‖)² + w_u ‖u‖²` on the state
/// `[px, py, vx, vy]` and action `[ax, ay]`, written as a sum of squared residuals
/// `r = [√w_goal (p − g); √w_obstacle max(0, R − ‖p − o‖); √w_u u]`.
///
/// The gradient `2 Jᵀ r` is exact wherever the cost is differentiable (everywhere except the
/// obstacle centre; the penetration term is C¹ across the boundary). The Hessian is the
/// Gauss-Newton `2 JᵀJ`: exact for the goal and action residuals, and for the obstacle residual
/// it drops `2 r ∇²r`, whose curvature along the boundary is negative — so the model stays PSD.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Nav2dCost {
    /// The env's parameters, and its formula for the value ([`Nav2dParams::cost`]).
    pub params: Nav2dParams,
}

impl Nav2dCost {
    /// The cost of a [`CostSpec::Nav2d`]; `None` for the other forms.
    pub fn from_spec(spec: &CostSpec) -> Option<Self> {
        match *spec {
            CostSpec::Nav2d(params) => Some(Nav2dCost { params }),
            _ => None,
        }
    }

    /// The residual vector `r` (`c = ‖r‖²`).
    pub fn residuals(&self, x: &[f64], u: &[f64]) -> [f64; 5] {
        let p = &self.params;
        let d = (x[0] - p.obstacle[0]).hypot(x[1] - p.obstacle[1]);
        [
            p.w_goal.sqrt() * (x[0] - p.goal[0]),
            p.w_goal.sqrt() * (x[1] - p.goal[1]),
            p.w_obstacle.sqrt() * (p.radius - d).max(0.0),
            p.action_weight.sqrt() * u[0],
            p.action_weight.sqrt() * u[1],
        ]
    }
}

impl Cost for Nav2dCost {
    fn dims(&self) -> (Option<usize>, Option<usize>) {
        (Some(4), Some(2))
    }

    fn eval_step(&self, _t: usize, x: &[f64], u: &[f64], out: &mut StepMut<'_>) {
        let c = &self.params;
        *out.l += c.cost(x, u);
        for i in 0..2 {
            out.lx[i] += 2.0 * c.w_goal * (x[i] - c.goal[i]);
            out.lxx[i * 4 + i] += 2.0 * c.w_goal;
            out.lu[i] += 2.0 * c.action_weight * u[i];
            out.luu[i * 2 + i] += 2.0 * c.action_weight;
        }
        let (dx, dy) = (x[0] - c.obstacle[0], x[1] - c.obstacle[1]);
        let dist = dx.hypot(dy);
        let pen = c.radius - dist;
        if pen > 0.0 && dist > 0.0 {
            // r = √w (R − ‖d‖), ∂r/∂p = −√w d/‖d‖.
            let n = [dx / dist, dy / dist];
            for i in 0..2 {
                out.lx[i] += -2.0 * c.w_obstacle * pen * n[i];
                for j in 0..2 {
                    out.lxx[i * 4 + j] += 2.0 * c.w_obstacle * n[i] * n[j];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::fd;

    /// The cost `Nav2D-v0` publishes in its handshake.
    fn nav2d() -> Nav2dCost {
        let env = gymwire_envs::registry().make("Nav2D-v0", None).unwrap();
        let spec = CostSpec::from_metadata(&env.spec().metadata).unwrap().unwrap();
        Nav2dCost::from_spec(&spec).unwrap()
    }

    fn split(z: &[f64]) -> ([f64; 4], [f64; 2]) {
        ([z[0], z[1], z[2], z[3]], [z[4], z[5]])
    }

    #[test]
    fn nav2d_derivatives_match_finite_differences() {
        let c = nav2d();
        let f = |z: &[f64]| {
            let (x, u) = split(z);
            c.params.cost(&x, &u)
        };
        // Inside the obstacle, outside it, and far away; none on the boundary or the centre.
        for z in [[0.1, 0.2, 0.3, -0.1, 0.5, -0.7], [-0.6, 0.1, 0.0, 0.2, 1.0, 0.0], [2.0, -1.5, 1.0, 1.0, -0.3, 0.2]] {
            let (x, u) = split(&z);
            let d = c.eval(&x, &u, 1, 4, 2).unwrap();
            let g = fd::grad(&f, &z, 1e-6);
            for i in 0..4 {
                assert!((d.lx[i] - g[i]).abs() < 1e-6 * (1.0 + g[i].abs()), "lx {:?} vs fd {g:?} at {z:?}", d.lx);
            }
            for i in 0..2 {
                assert!((d.lu[i] - g[4 + i]).abs() < 1e-6 * (1.0 + g[4 + i].abs()), "lu {:?} vs fd {g:?}", d.lu);
            }
            // Gauss-Newton Hessian = 2 JᵀJ with J the FD Jacobian of the residuals.
            let mut jac = [[0.0; 6]; 5];
            for k in 0..5 {
                let rk = |z: &[f64]| {
                    let (x, u) = split(z);
                    c.residuals(&x, &u)[k]
                };
                let gk = fd::grad(&rk, &z, 1e-6);
                jac[k].copy_from_slice(&gk);
            }
            let gn = |i: usize, j: usize| 2.0 * (0..5).map(|k| jac[k][i] * jac[k][j]).sum::<f64>();
            for i in 0..4 {
                for j in 0..4 {
                    assert!(
                        (d.lxx[i * 4 + j] - gn(i, j)).abs() < 1e-5 * (1.0 + gn(i, j).abs()),
                        "lxx {:?} at {z:?}",
                        d.lxx
                    );
                }
                for j in 0..2 {
                    assert!(d.lux[j * 4 + i].abs() < 1e-12 && gn(4 + j, i).abs() < 1e-8);
                }
            }
            for i in 0..2 {
                for j in 0..2 {
                    assert!((d.luu[i * 2 + j] - gn(4 + i, 4 + j)).abs() < 1e-6);
                }
            }
            // Outside the obstacle the cost is quadratic, so GN is the exact Hessian.
            let dist = (x[0] - c.params.obstacle[0]).hypot(x[1] - c.params.obstacle[1]);
            if dist > c.params.radius + 1e-3 {
                let h = fd::hessian(&f, &z, 1e-4);
                for i in 0..4 {
                    for j in 0..4 {
                        assert!((d.lxx[i * 4 + j] - h[i * 6 + j]).abs() < 1e-4, "lxx {:?} vs fd {h:?}", d.lxx);
                    }
                }
            }
        }
        assert!(
            (c.residuals(&[0.1, 0.2, 0.0, 0.0], &[0.5, -0.7]).iter().map(|r| r * r).sum::<f64>()
                - c.params.cost(&[0.1, 0.2, 0.0, 0.0], &[0.5, -0.7]))
            .abs()
                < 1e-12
        );
    }

    #[test]
    fn nav2d_rejects_other_dims() {
        let c = nav2d();
        let e = c.eval(&[0.0; 26], &[0.0; 7], 1, 26, 7).unwrap_err();
        assert!(e.to_string().contains("dX = 4") && e.to_string().contains("dX = 26"), "{e}");
    }
}
