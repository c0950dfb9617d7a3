//! KL divergence between trajectory distributions that share dynamics (GPS `traj_distr_kl`).

use nalgebra::{DMatrix, DVector};

use super::lqr::Marginals;
use crate::error::{Error, Result};
use crate::linalg::{cholesky_logdet, fblock, fm, fm_mut, mm};
use crate::policy::LinearGaussianPolicy;

/// Checks that `new`, `prev` and the marginals agree on (T, dX, dU).
fn check(marginals: &Marginals, new: &LinearGaussianPolicy, prev: &LinearGaussianPolicy) -> Result<()> {
    let a = (new.horizon(), new.dx(), new.du());
    let b = (prev.horizon(), prev.dx(), prev.du());
    if a != b {
        return Err(Error::InvalidArgument(format!(
            "KL between policies of (T, dX, dU) = {a:?} and {b:?}; expected equal"
        )));
    }
    let dz = a.1 + a.2;
    if marginals.mu.len() != a.0
        || marginals.sigma.len() != a.0
        || marginals.mu.iter().any(|m| m.len() != dz)
        || marginals.sigma.iter().any(|s| s.shape() != (dz, dz))
    {
        return Err(Error::InvalidArgument(format!(
            "marginals have {} steps (or blocks not of size dX+dU = {dz}); the policies have T = {}",
            marginals.mu.len(),
            a.0
        )));
    }
    Ok(())
}

/// `KL(p ‖ p̂)` per step for trajectory distributions with the same initial state and dynamics,
/// which cancel: `KL_t = E_{x_t ~ p}[KL(p(u|x_t) ‖ p̂(u|x_t))]`
/// `= ½ [log|Σ̂|/|Σ| − dU + tr(Σ̂⁻¹Σ) + E(Δ)ᵀ Σ̂⁻¹ E(Δ) + tr(ΔKᵀ Σ̂⁻¹ ΔK Σx)]` with
/// `Δ = ΔK x + Δk`, `ΔK = K̂ − K`, `Δk = k̂ − k` and `(μx, Σx)` the state marginal of `p`
/// (GPS `traj_distr_kl_alt`, algebraically equal to `traj_distr_kl`). Each step is clamped at 0,
/// as GPS does, against round-off.
pub fn traj_kl_per_step(
    marginals: &Marginals,
    new: &LinearGaussianPolicy,
    prev: &LinearGaussianPolicy,
) -> Result<Vec<f64>> {
    check(marginals, new, prev)?;
    Ok(kl_unchecked(marginals, new, prev))
}

/// [`traj_kl_per_step`] for inputs known to agree (the η search).
pub(crate) fn kl_unchecked(marginals: &Marginals, new: &LinearGaussianPolicy, prev: &LinearGaussianPolicy) -> Vec<f64> {
    let (dx, du) = (new.dx(), new.du());
    let mut dk = DMatrix::zeros(du, dx);
    let mut pdk = DMatrix::zeros(du, dx);
    let mut dks = DMatrix::zeros(du, dx);
    let mut m = DVector::zeros(du);
    let mut pm = DVector::zeros(du);
    (0..new.horizon())
        .map(|t| {
            let p = &prev.inv_covar[t];
            let logdet_prev = cholesky_logdet(&prev.chol[t]);
            let logdet_new = cholesky_logdet(&new.chol[t]);
            let tr_ps = p.dot(&new.covar[t]); // tr(P̂ Σ) for symmetric P̂
            dk.copy_from(&prev.gain[t]);
            dk -= &new.gain[t];
            let mu_x = marginals.mu[t].rows(0, dx);
            m.copy_from(&prev.bias[t]);
            m -= &new.bias[t];
            m.gemv(1.0, &dk, &mu_x, 1.0);
            pm.gemv(1.0, p, &m, 0.0);
            // tr(ΔKᵀ P̂ ΔK Σx) = ⟨P̂ ΔK, ΔK Σx⟩
            mm(fm_mut(&mut pdk), false, 1.0, fm(p), fm(&dk));
            mm(fm_mut(&mut dks), false, 1.0, fm(&dk), fblock(&marginals.sigma[t], (0, 0), (dx, dx)));
            let quad = m.dot(&pm) + pdk.dot(&dks);
            (0.5 * (logdet_prev - logdet_new - du as f64 + tr_ps + quad)).max(0.0)
        })
        .collect()
}

/// `Σ_t KL_t` (see [`traj_kl_per_step`]).
pub fn traj_kl(marginals: &Marginals, new: &LinearGaussianPolicy, prev: &LinearGaussianPolicy) -> Result<f64> {
    Ok(traj_kl_per_step(marginals, new, prev)?.iter().sum())
}
