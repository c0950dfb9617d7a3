//! The LQR passes of GPS's `TrajOptLQRPython`: the backward pass on the KL- and
//! entropy-augmented cost, and the forward pass giving the state-action marginals.

use faer::reborrow::IntoConst;
use nalgebra::{DMatrix, DVector};

use crate::cost::TrajCost;
use crate::dynamics::LinearGaussianDynamics;
use crate::error::{Error, Result};
use crate::linalg::{
    Strided, cholesky_in_place, cholesky_inverse, copy_transpose, fblock, fm, fm_mut, mm, small_mm, symmetrize,
};
use crate::policy::LinearGaussianPolicy;

/// Gaussian state-action marginals `[x_t; u_t] ~ N(mu[t], sigma[t])` of a policy under
/// linear-Gaussian dynamics.
///
/// # Shapes
/// `mu[t]` `[dX+dU]`, `sigma[t]` `[dX+dU, dX+dU]`, `t < T`.
#[derive(Clone, Debug, PartialEq)]
pub struct Marginals {
    /// Means.
    pub mu: Vec<DVector<f64>>,
    /// Covariances.
    pub sigma: Vec<DMatrix<f64>>,
}

impl Marginals {
    /// Zeroed buffers.
    pub fn zeros(horizon: usize, dx: usize, du: usize) -> Self {
        Marginals { mu: vec![DVector::zeros(dx + du); horizon], sigma: vec![DMatrix::zeros(dx + du, dx + du); horizon] }
    }
}

/// Preallocated buffers for [`backward`] and [`forward`], sized once for (T, dX, dU).
///
/// The backward pass keeps each quadratic form beside its linear term in one column-major
/// buffer, so that one product updates both (instead of a product plus a matrix-vector
/// product, which nalgebra runs in SSE2 code): `Q` and `q` as `[Q_{:,x} | q | Q_{:,u}]`
/// (`[dX+dU, dX+dU+1]`, so `[Q_ux | q_u]` and `[Q_xx | q_x]` are contiguous blocks), `V` and `v`
/// as `[V | v]`, the gain and bias as `[K | k]`.
#[derive(Clone, Debug)]
pub struct LqrWorkspace {
    dx: usize,
    du: usize,
    /// `[Q_{:,x} | q | Q_{:,u}]`, `[dX+dU, dX+dU+1]`, for even and odd steps.
    qa: [DMatrix<f64>; 2],
    /// `[F_x | f | F_u]`, `[dX, dX+dU+1]`.
    fa: DMatrix<f64>,
    /// `V · fa + [0 | v | 0]` = `[V F_x | V f + v | V F_u]`, `[dX, dX+dU+1]`.
    w: DMatrix<f64>,
    /// `[K | k]`, `[dU, dX+1]`.
    kk: DMatrix<f64>,
    luu: DMatrix<f64>,
    scratch_uu: DMatrix<f64>,
    kx: DMatrix<f64>,
    fs: DMatrix<f64>,
    sx: DMatrix<f64>,
    mx: DVector<f64>,
    /// `A = F_x + F_u K`, `A Σx` (`[dX, dX]`), `F_u Σ_u` (`[dX, dU]`), `K μx + k` (`[dU]`) and
    /// the next `μx`: the state-only forward pass.
    ax: DMatrix<f64>,
    asx: DMatrix<f64>,
    fus: DMatrix<f64>,
    mu: DVector<f64>,
    mx_next: DVector<f64>,
    /// Per step, `−log p̂(u|x)` quadratized, laid out like `qa`: quadratic part
    /// `[K̂ᵀP̂K̂, −K̂ᵀP̂; −P̂K̂, P̂]`, linear part `[K̂ᵀP̂k̂; −P̂k̂]`.
    prior_qa: Vec<DMatrix<f64>>,
    /// `Q_uu` of each step of the last successful backward pass (the policy's precision).
    pub(crate) quu: Vec<DMatrix<f64>>,
}

impl LqrWorkspace {
    /// Buffers for horizon T, state dX, action dU.
    pub fn new(horizon: usize, dx: usize, du: usize) -> Self {
        let dz = dx + du;
        LqrWorkspace {
            dx,
            du,
            qa: [DMatrix::zeros(dz, dz + 1), DMatrix::zeros(dz, dz + 1)],
            fa: DMatrix::zeros(dx, dz + 1),
            w: DMatrix::zeros(dx, dz + 1),
            kk: DMatrix::zeros(du, dx + 1),
            luu: DMatrix::zeros(du, du),
            scratch_uu: DMatrix::zeros(du, du),
            kx: DMatrix::zeros(du, dx),
            fs: DMatrix::zeros(dx, dz),
            sx: DMatrix::zeros(dx, dx),
            mx: DVector::zeros(dx),
            ax: DMatrix::zeros(dx, dx),
            asx: DMatrix::zeros(dx, dx),
            fus: DMatrix::zeros(dx, du),
            mu: DVector::zeros(du),
            mx_next: DVector::zeros(dx),
            prior_qa: vec![DMatrix::zeros(dz, dz + 1); horizon],
            quu: vec![DMatrix::zeros(du, du); horizon],
        }
    }

    /// `Q_uu` at step `t` of the last successful backward pass.
    pub fn quu(&self, t: usize) -> &DMatrix<f64> {
        &self.quu[t]
    }

    /// Quadratizes `−log p̂(u|x) = ½ (u − K̂x − k̂)ᵀ P̂ (u − K̂x − k̂) + const` for every step
    /// (independent of η, so done once per policy step).
    pub(crate) fn set_prior(&mut self, prev: &LinearGaussianPolicy) {
        let (dx, du) = (self.dx, self.du);
        // `kk` holds [K̂ | k̂] and `w`'s first dX+1 columns (rows 0..dU) [P̂K̂ | P̂k̂] meanwhile.
        for t in 0..prev.horizon() {
            let (k, kb, p) = (&prev.gain[t], &prev.bias[t], &prev.inv_covar[t]);
            let kk = self.kk.as_mut_slice();
            kk[..du * dx].copy_from_slice(k.as_slice());
            kk[du * dx..].copy_from_slice(kb.as_slice());
            let q = &mut self.prior_qa[t];
            // −[P̂K̂ | P̂k̂] straight into its block, then K̂ᵀ[P̂K̂ | P̂k̂] = −K̂ᵀ·(that block).
            let dst = Strided { data: &mut q.as_mut_slice()[dx..], ld: dx + du };
            small_mm(dst, du, p.as_slice(), Strided { data: self.kk.as_slice(), ld: du }, dx + 1, -1.0);
            let (top, bottom) = fm_mut(q).split_at_row_mut(dx);
            mm(
                top.submatrix_mut(0, 0, dx, dx + 1),
                false,
                -1.0,
                fm(k).transpose(),
                bottom.into_const().submatrix(0, 0, du, dx + 1),
            );
            for i in 0..du {
                for j in 0..dx {
                    q[(j, dx + 1 + i)] = q[(dx + i, j)]; // −K̂ᵀP̂ = (−P̂K̂)ᵀ
                }
            }
            q.view_mut((dx, dx + 1), (du, du)).copy_from(p);
        }
    }
}

/// Checks that the policy, dynamics and cost model agree on (T, dX, dU).
pub(crate) fn check_problem(
    policy: &LinearGaussianPolicy,
    dynamics: &LinearGaussianDynamics,
    cost: Option<&TrajCost>,
) -> Result<()> {
    let want = (policy.horizon(), policy.dx(), policy.du());
    let got = (dynamics.horizon(), dynamics.dx(), dynamics.du());
    if got != want {
        return Err(Error::InvalidArgument(format!("dynamics are for (T, dX, dU) = {got:?}, the policy for {want:?}")));
    }
    if let Some(c) = cost {
        let dz = want.1 + want.2;
        if c.horizon() != want.0 || c.cv.iter().any(|v| v.len() != dz) || c.cm.iter().any(|m| m.shape() != (dz, dz)) {
            return Err(Error::InvalidArgument(format!(
                "cost model has T = {} (expected {}) or a block that is not [dX+dU] = [{dz}]",
                c.horizon(),
                want.0
            )));
        }
    }
    Ok(())
}

/// One backward pass at fixed η on the cost `(c − η log p̂(u|x)) / (η + ν)` (GPS
/// `compute_costs` + `backward`):
///
/// - `Q_t = C_t/(η+ν) + η/(η+ν) · quad(−log p̂_t) + F_tᵀ V_{t+1} F_t` (with the linear terms
///   `q_t = c_t/(η+ν) + … + F_tᵀ (v_{t+1} + V_{t+1} f_t)`), symmetrized;
/// - `K_t = −Q_uu⁻¹ Q_ux`, `k_t = −Q_uu⁻¹ q_u`, `Σ_t = Q_uu⁻¹`;
/// - `V_t = Q_xx + Q_xu K_t`, `v_t = q_x + Q_xu k_t`.
///
/// Because the whole cost is divided by η + ν, `Σ_t = Q_uu⁻¹` is the covariance of
/// `p ∝ exp(−Q)`, the maximizer of `−E[c] + η E[log p̂] + (η+ν) H(p)`: ν = 1 gives the MaxEnt
/// policy, ν = 0 the "no MaxEnt" ablation whose covariance shrinks as η → 0. The mean (K, k)
/// does not depend on the division.
///
/// If some Q_uu is not positive definite the pass is repeated with `η = η0 + δ`, δ starting at
/// `del0` and doubling (GPS), until η reaches `max_eta`, which is an error naming the step.
/// Returns the η used. `out` is overwritten; `ws` must be sized for the problem and have had
/// `set_prior(prev)` called (done by [`backward`]'s callers in this crate).
pub(crate) fn backward_into(
    dynamics: &LinearGaussianDynamics,
    cost: &TrajCost,
    eta: f64,
    opts: BackwardOptions,
    ws: &mut LqrWorkspace,
    out: &mut LinearGaussianPolicy,
) -> Result<f64> {
    let BackwardOptions { nu, del0, max_eta } = opts;
    if !(eta >= 0.0 && nu >= 0.0 && eta + nu > 0.0 && eta.is_finite() && nu.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "backward pass needs finite η ≥ 0, ν ≥ 0 with η + ν > 0; got η = {eta}, ν = {nu}"
        )));
    }
    let eta0 = eta;
    let mut eta = eta;
    let mut del = del0;
    loop {
        match backward_once(dynamics, cost, eta, nu, ws, out) {
            Ok(()) => return Ok(eta),
            Err(t) => {
                eta = eta0 + del;
                del *= 2.0;
                if eta >= max_eta || !eta.is_finite() {
                    return Err(Error::IndefiniteQuu { t, eta, max_eta });
                }
            }
        }
    }
}

/// The entropy weight ν of the backward pass and its fix for an indefinite Q_uu (η raised by
/// `del0`, doubling, up to `max_eta`), from [`super::TrajOptConfig`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct BackwardOptions {
    pub(crate) nu: f64,
    pub(crate) del0: f64,
    pub(crate) max_eta: f64,
}

impl From<super::TrajOptConfig> for BackwardOptions {
    fn from(c: super::TrajOptConfig) -> Self {
        BackwardOptions { nu: c.nu, del0: c.del0, max_eta: c.max_eta }
    }
}

/// The dynamic programming sweep; `Err(t)` when Q_uu at step `t` is not positive definite.
fn backward_once(
    dynamics: &LinearGaussianDynamics,
    cost: &TrajCost,
    eta: f64,
    nu: f64,
    ws: &mut LqrWorkspace,
    out: &mut LinearGaussianPolicy,
) -> Result<(), usize> {
    let (horizon, dx, du) = (dynamics.horizon(), dynamics.dx(), dynamics.du());
    let dz = dx + du;
    let scale = 1.0 / (eta + nu);
    let prior_w = eta / (eta + nu);
    for t in (0..horizon).rev() {
        // `cur` receives this step's Q; `next` holds [V | v] of step t + 1 in its first dX rows.
        let [even, odd] = &mut ws.qa;
        let (cur, next) = if t % 2 == 0 { (even, &*odd) } else { (odd, &*even) };
        // [Q_{:,x} | q | Q_{:,u}] ← (C, c)/(η+ν) + η/(η+ν)·quad(−log p̂), one pass per part.
        let (cm, cv, pq) = (cost.cm[t].as_slice(), cost.cv[t].as_slice(), ws.prior_qa[t].as_slice());
        let (qx, rest) = cur.as_mut_slice().split_at_mut(dz * dx);
        let (qv, qu) = rest.split_at_mut(dz);
        let (px, rest) = pq.split_at(dz * dx);
        let (pv, pu) = rest.split_at(dz);
        let (cx, cu) = cm.split_at(dz * dx);
        for (parts, (c, p)) in [(qx, (cx, px)), (qv, (cv, pv)), (qu, (cu, pu))] {
            for (q, (c, p)) in parts.iter_mut().zip(c.iter().zip(p)) {
                *q = scale * c + prior_w * p;
            }
        }
        if t + 1 < horizon {
            // [Q | q] += Fᵀ [V F_x | V f + v | V F_u]: both terms in one product each.
            let (f, fv) = (dynamics.fm[t].as_slice(), dynamics.fv[t].as_slice());
            let fa = ws.fa.as_mut_slice();
            fa[..dx * dx].copy_from_slice(&f[..dx * dx]);
            fa[dx * dx..dx * (dx + 1)].copy_from_slice(fv);
            fa[dx * (dx + 1)..].copy_from_slice(&f[dx * dx..]);
            mm(fm_mut(&mut ws.w), false, 1.0, fblock(next, (0, 0), (dx, dx)), fm(&ws.fa));
            for (w, v) in ws.w.column_mut(dx).iter_mut().zip(next.column(dx).rows(0, dx).iter()) {
                *w += v;
            }
            mm(fm_mut(cur), true, 1.0, fm(&dynamics.fm[t]).transpose(), fm(&ws.w));
        }
        // Symmetrize the blocks used as they stand (Q_ux, Q_uu); Q_xx only enters V, which is
        // symmetrized below, and sym(Q_xx + Q_xu K) = sym(Q_xx) + sym(Q_xu K).
        let q = cur.as_mut_slice();
        for i in 0..du {
            for j in 0..dx {
                let (a, b) = (j * dz + dx + i, (dx + 1 + i) * dz + j);
                let v = 0.5 * (q[a] + q[b]);
                q[a] = v;
                q[b] = v;
            }
            for j in 0..i {
                let (a, b) = ((dx + 1 + j) * dz + dx + i, (dx + 1 + i) * dz + dx + j);
                let v = 0.5 * (q[a] + q[b]);
                q[a] = v;
                q[b] = v;
            }
        }
        for j in 0..du {
            let c = &q[(dx + 1 + j) * dz + dx..(dx + 2 + j) * dz];
            ws.luu.column_mut(j).as_mut_slice().copy_from_slice(c);
            ws.quu[t].column_mut(j).as_mut_slice().copy_from_slice(c);
        }
        if !cholesky_in_place(&mut ws.luu) {
            return Err(t);
        }
        out.inv_covar[t].copy_from(&ws.quu[t]);
        cholesky_inverse(&ws.luu, &mut ws.scratch_uu, &mut out.covar[t]);
        out.chol[t].copy_from(&out.covar[t]);
        if !cholesky_in_place(&mut out.chol[t]) {
            return Err(t);
        }
        // [K | k] = −Q_uu⁻¹ [Q_ux | q_u] with the inverse just formed (one small product
        // instead of 2·(dX+1) triangular solves; same result to rounding for a PD Q_uu).
        let dst = Strided { data: ws.kk.as_mut_slice(), ld: du };
        small_mm(dst, du, out.covar[t].as_slice(), Strided { data: &q[dx..], ld: dz }, dx + 1, -1.0);
        let kk = ws.kk.as_slice();
        out.gain[t].as_mut_slice().copy_from_slice(&kk[..du * dx]);
        out.bias[t].as_mut_slice().copy_from_slice(&kk[du * dx..]);
        // [V | v] = [Q_xx | q_x] + Q_xu [K | k], over [Q_xx | q_x] (columns disjoint from Q_xu).
        let (left, right) = fm_mut(cur).split_at_col_mut(dx + 1);
        let qxu = right.into_const().submatrix(0, 0, dx, du);
        mm(left.submatrix_mut(0, 0, dx, dx + 1), true, 1.0, qxu, fm(&ws.kk));
        let v = cur.as_mut_slice();
        for j in 0..dx {
            for i in j + 1..dx {
                let s = 0.5 * (v[j * dz + i] + v[i * dz + j]);
                v[j * dz + i] = s;
                v[i * dz + j] = s;
            }
        }
    }
    Ok(())
}

/// One backward pass (see [`backward_into`]) against the previous policy `prev`, allocating
/// its own workspace. Returns the new policy and the η used (raised if Q_uu was indefinite).
///
/// `del0` and `max_eta` default to GPS's 1e-4 and 1e16 in [`super::TrajOptConfig`].
pub fn backward(
    prev: &LinearGaussianPolicy,
    dynamics: &LinearGaussianDynamics,
    cost: &TrajCost,
    eta: f64,
    nu: f64,
) -> Result<(LinearGaussianPolicy, f64)> {
    check_problem(prev, dynamics, Some(cost))?;
    let (horizon, dx, du) = (prev.horizon(), prev.dx(), prev.du());
    let mut ws = LqrWorkspace::new(horizon, dx, du);
    ws.set_prior(prev);
    let mut out = LinearGaussianPolicy::zeroed(horizon, dx, du);
    let opts = BackwardOptions { nu, ..BackwardOptions::from(super::TrajOptConfig::default()) };
    let eta = backward_into(dynamics, cost, eta, opts, &mut ws, &mut out)?;
    Ok((out, eta))
}

/// Which blocks of the marginals a forward pass fills.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Blocks {
    /// The whole state-action marginals (GPS `forward`).
    Joint,
    /// The state blocks only, `mu[t][..dX]` and `sigma[t][..dX, ..dX]` (the action blocks are
    /// left as they were): all the KL reads, for the η search's repeated passes. It propagates
    /// `Σx' = A Σx Aᵀ + F_u Σ^pol F_uᵀ + Σ^dyn` with `A = F_x + F_u K` (algebraically the joint
    /// form below) and never forms the `[dX+dU]²` joint: square `dX` products instead of
    /// `dX × (dX+dU)` ones.
    State,
}

/// GPS `forward`: the state-action marginals of `policy` under `dynamics`, into `out`:
/// `Σ_t = [Σx, Σx Kᵀ; K Σx, K Σx Kᵀ + Σ^pol]`, `μ_t = [μx; K μx + k]`,
/// `Σx' = F Σ_t Fᵀ + Σ^dyn`, `μx' = F μ_t + f`; with [`Blocks::State`], only the state blocks.
pub(crate) fn forward_into(
    policy: &LinearGaussianPolicy,
    dynamics: &LinearGaussianDynamics,
    ws: &mut LqrWorkspace,
    out: &mut Marginals,
    blocks: Blocks,
) {
    let (horizon, dx, du) = (policy.horizon(), policy.dx(), policy.du());
    ws.sx.copy_from(&dynamics.x0sigma);
    ws.mx.copy_from(&dynamics.x0mu);
    for t in 0..horizon {
        let (k, kb) = (&policy.gain[t], &policy.bias[t]);
        let f = &dynamics.fm[t];
        let last = t + 1 == horizon;
        if blocks == Blocks::State {
            out.sigma[t].view_mut((0, 0), (dx, dx)).copy_from(&ws.sx);
            out.mu[t].rows_mut(0, dx).copy_from(&ws.mx);
            if last {
                continue;
            }
            let fu = fblock(f, (0, dx), (dx, du));
            ws.ax.copy_from(&f.view((0, 0), (dx, dx)));
            mm(fm_mut(&mut ws.ax), true, 1.0, fu, fm(k));
            mm(fm_mut(&mut ws.asx), false, 1.0, fm(&ws.ax), fm(&ws.sx));
            mm(fm_mut(&mut ws.fus), false, 1.0, fu, fm(&policy.covar[t]));
            ws.sx.copy_from(&dynamics.dyn_covar[t]);
            mm(fm_mut(&mut ws.sx), true, 1.0, fm(&ws.asx), fm(&ws.ax).transpose());
            mm(fm_mut(&mut ws.sx), true, 1.0, fm(&ws.fus), fu.transpose());
            symmetrize(&mut ws.sx);
            ws.mu.copy_from(kb);
            ws.mu.gemv(1.0, k, &ws.mx, 1.0);
            ws.mx_next.copy_from(&dynamics.fv[t]);
            ws.mx_next.gemv(1.0, &f.view((0, 0), (dx, dx)), &ws.mx, 1.0);
            ws.mx_next.gemv(1.0, &f.view((0, dx), (dx, du)), &ws.mu, 1.0);
            std::mem::swap(&mut ws.mx, &mut ws.mx_next);
            continue;
        }
        let s = &mut out.sigma[t];
        mm(fm_mut(&mut ws.kx), false, 1.0, fm(k), fm(&ws.sx)); // K Σx
        s.view_mut((0, 0), (dx, dx)).copy_from(&ws.sx);
        s.view_mut((dx, 0), (du, dx)).copy_from(&ws.kx);
        copy_transpose(&mut s.view_mut((0, dx), (dx, du)), &ws.kx);
        s.view_mut((dx, dx), (du, du)).copy_from(&policy.covar[t]);
        mm(fm_mut(s).submatrix_mut(dx, dx, du, du), true, 1.0, fm(&ws.kx), fm(k).transpose());
        symmetrize(s);
        let m = &mut out.mu[t];
        m.rows_mut(0, dx).copy_from(&ws.mx);
        let mut mu_u = m.rows_mut(dx, du);
        mu_u.copy_from(kb);
        mu_u.gemv(1.0, k, &ws.mx, 1.0);
        if !last {
            mm(fm_mut(&mut ws.fs), false, 1.0, fm(f), fm(s));
            ws.sx.copy_from(&dynamics.dyn_covar[t]);
            mm(fm_mut(&mut ws.sx), true, 1.0, fm(&ws.fs), fm(f).transpose());
            symmetrize(&mut ws.sx);
            ws.mx.copy_from(&dynamics.fv[t]);
            ws.mx.gemv(1.0, f, &out.mu[t], 1.0);
        }
    }
}

/// The state-action marginals of `policy` under `dynamics` (see [`forward_into`]).
pub fn forward(policy: &LinearGaussianPolicy, dynamics: &LinearGaussianDynamics) -> Result<Marginals> {
    check_problem(policy, dynamics, None)?;
    let (horizon, dx, du) = (policy.horizon(), policy.dx(), policy.du());
    let mut ws = LqrWorkspace::new(horizon, dx, du);
    let mut out = Marginals::zeros(horizon, dx, du);
    forward_into(policy, dynamics, &mut ws, &mut out, Blocks::Joint);
    Ok(out)
}
