//! Checkpoints of the policy-step loop, so that a killed run resumes where it stopped.
//!
//! A checkpoint is a safetensors file ([`crate::io::tensor_file`]) holding, per condition `m`
//! (tensor names prefixed `c{m}.`), everything [`ConditionState`] carries: the controller, η,
//! `step_mult`, the last iteration's controller, fitted dynamics and cost model, the dynamics
//! prior's trajectory buffer and its GMM. Matrices are stored row-major. Because sampling
//! seeds are derived from (seed, iteration, condition, sample), a resumed run draws the same
//! samples and computes the same controllers as one that was never interrupted.

use std::path::Path;

use nalgebra::{DMatrix, DVector};

use crate::algorithm::{AlgorithmConfig, ConditionState, TrajOptAlgorithm};
use crate::cost::TrajCost;
use crate::dynamics::{DynamicsPriorGmm, Gmm, LinearGaussianDynamics};
use crate::error::{Error, Result};
use crate::io::tensor_file::{TensorReader, TensorWriter};
use crate::policy::LinearGaussianPolicy;
use crate::sample::SampleSet;

/// The `format` metadata of a checkpoint.
pub const FORMAT: &str = "gymwire-gcl-checkpoint";

/// Writes the loop's state after `algorithm.iteration_count()` iterations, with `run_config`
/// (any string, e.g. the resolved config as JSON) to compare on resume. Atomic.
pub fn save(path: &Path, algorithm: &TrajOptAlgorithm, run_config: &str) -> Result<()> {
    let mut w = TensorWriter::new();
    w.meta("format", FORMAT).meta("version", "1").meta("config", run_config);
    write_algorithm(&mut w, algorithm)?;
    w.save(path)
}

/// Adds the loop's state (metadata `iteration`, `conditions`; tensors `c{m}.…`, `shared.…`).
pub(crate) fn write_algorithm(w: &mut TensorWriter, algorithm: &TrajOptAlgorithm) -> Result<()> {
    let conds = algorithm.conditions();
    w.meta("iteration", algorithm.iteration_count().to_string()).meta("conditions", conds.len().to_string());
    for (m, c) in conds.iter().enumerate() {
        let p = format!("c{m}.");
        put_policy(w, &format!("{p}policy."), &c.policy);
        w.f64(&format!("{p}eta_step_mult"), &[2], &[c.eta, c.step_mult]);
        if let Some((policy, dynamics, cost)) = &c.last {
            put_policy(w, &format!("{p}last.policy."), policy);
            put_mats(w, &format!("{p}last.fm"), &dynamics.fm);
            put_vecs(w, &format!("{p}last.fv"), &dynamics.fv);
            put_mats(w, &format!("{p}last.dyn_covar"), &dynamics.dyn_covar);
            put_vecs(w, &format!("{p}last.x0mu"), std::slice::from_ref(&dynamics.x0mu));
            put_mats(w, &format!("{p}last.x0sigma"), std::slice::from_ref(&dynamics.x0sigma));
            w.f64(&format!("{p}last.cc"), &[cost.cc.len()], &cost.cc);
            put_vecs(w, &format!("{p}last.cv"), &cost.cv);
            put_mats(w, &format!("{p}last.cm"), &cost.cm);
        }
        put_prior(w, &format!("{p}prior."), &c.prior)?;
    }
    if let Some(shared) = algorithm.shared_prior() {
        put_prior(w, "shared.prior.", shared)?;
    }
    Ok(())
}

/// Reads a checkpoint; returns the loop at the saved iteration and the saved `run_config`.
pub fn load(path: &Path, config: AlgorithmConfig) -> Result<(TrajOptAlgorithm, String)> {
    let r = TensorReader::open(path, FORMAT)?;
    if r.meta("version")? != "1" {
        return Err(r.bad(format!("checkpoint version {:?} is not supported; expected 1", r.meta("version")?)));
    }
    Ok((read_algorithm(&r, config)?, r.meta("config")?.to_string()))
}

/// The loop's state as [`write_algorithm`] wrote it.
pub(crate) fn read_algorithm(r: &TensorReader, config: AlgorithmConfig) -> Result<TrajOptAlgorithm> {
    let iteration = r.meta_usize("iteration")?;
    let n = r.meta_usize("conditions")?;
    let mut conditions = Vec::with_capacity(n);
    for m in 0..n {
        let p = format!("c{m}.");
        let policy = get_policy(r, &format!("{p}policy."))?;
        let (_, es) = r.f64(&format!("{p}eta_step_mult"), Some(&[2]))?;
        let last = if r.f64(&format!("{p}last.cc"), None).is_ok() {
            let dynamics = LinearGaussianDynamics::new(
                get_mats(r, &format!("{p}last.fm"))?,
                get_vecs(r, &format!("{p}last.fv"))?,
                get_mats(r, &format!("{p}last.dyn_covar"))?,
                one(get_vecs(r, &format!("{p}last.x0mu"))?, r)?,
                one(get_mats(r, &format!("{p}last.x0sigma"))?, r)?,
            )?;
            let cost = TrajCost {
                cc: r.f64(&format!("{p}last.cc"), None)?.1,
                cv: get_vecs(r, &format!("{p}last.cv"))?,
                cm: get_mats(r, &format!("{p}last.cm"))?,
            };
            Some((get_policy(r, &format!("{p}last.policy."))?, dynamics, cost))
        } else {
            None
        };
        let prior = get_prior(r, &format!("{p}prior."), config.prior, policy.du())?
            .unwrap_or_else(|| DynamicsPriorGmm::new(config.prior));
        conditions.push(ConditionState { policy, eta: es[0], step_mult: es[1], prior, last });
    }
    let mut shared_config = config.prior;
    shared_config.max_samples = shared_config.max_samples.saturating_mul(n);
    let du = conditions.first().map_or(1, |c: &ConditionState| c.policy.du());
    let shared = get_prior(r, "shared.prior.", shared_config, du)?;
    TrajOptAlgorithm::from_states(config, conditions, shared, iteration)
}

/// The prior's buffer and GMM under `prefix` (nothing while it holds no trajectory).
fn put_prior(w: &mut TensorWriter, prefix: &str, prior: &DynamicsPriorGmm) -> Result<()> {
    if prior.num_trajectories() == 0 {
        return Ok(());
    }
    let b = prior.buffer()?;
    let (n, t, dx, du) = (b.len(), b.horizon(), b.dx(), b.du());
    let states: Vec<f64> = (0..n).flat_map(|i| b.states(i).iter().copied()).collect();
    let actions: Vec<f64> = (0..n).flat_map(|i| b.actions(i).iter().copied()).collect();
    w.f64(&format!("{prefix}states"), &[n, t + 1, dx], &states);
    w.f64(&format!("{prefix}actions"), &[n, t, du], &actions);
    let g = prior.gmm();
    put_vecs(w, &format!("{prefix}gmm.mu"), g.means());
    put_mats(w, &format!("{prefix}gmm.sigma"), g.covariances());
    w.f64(&format!("{prefix}gmm.log_weights"), &[g.log_weights().len()], g.log_weights());
    w.i64(&format!("{prefix}gmm.n_fit"), &[1], &[g.num_points() as i64]);
    Ok(())
}

/// The prior saved under `prefix`, if any.
fn get_prior(
    r: &TensorReader,
    prefix: &str,
    config: crate::dynamics::DynamicsPriorGmmConfig,
    du: usize,
) -> Result<Option<DynamicsPriorGmm>> {
    if r.f64(&format!("{prefix}states"), None).is_err() {
        return Ok(None);
    }
    let (ss, states) = r.f64(&format!("{prefix}states"), None)?;
    let (_, actions) = r.f64(&format!("{prefix}actions"), None)?;
    if ss.len() != 3 || ss[1] == 0 {
        return Err(r.bad(format!("{prefix}states has shape {ss:?}; expected [N, T+1, dX]")));
    }
    let buffer = SampleSet::new(ss[0], ss[1] - 1, ss[2], du, states, actions)?;
    let (_, nfit) = r.i64(&format!("{prefix}gmm.n_fit"))?;
    let gmm = Gmm::from_parts(
        get_vecs(r, &format!("{prefix}gmm.mu"))?,
        get_mats(r, &format!("{prefix}gmm.sigma"))?,
        r.f64(&format!("{prefix}gmm.log_weights"), None)?.1,
        nfit.first().copied().unwrap_or(0).max(0) as usize,
    )?;
    Ok(Some(DynamicsPriorGmm::from_parts(config, &buffer, gmm)?))
}

fn one<T>(mut v: Vec<T>, r: &TensorReader) -> Result<T> {
    if v.len() != 1 {
        return Err(r.bad(format!("expected one initial-state block, found {}", v.len())));
    }
    Ok(v.remove(0))
}

pub(crate) fn put_policy(w: &mut TensorWriter, prefix: &str, p: &LinearGaussianPolicy) {
    let t = p.horizon();
    put_mats(w, &format!("{prefix}gain"), &(0..t).map(|i| p.gain(i).clone()).collect::<Vec<_>>());
    put_vecs(w, &format!("{prefix}bias"), &(0..t).map(|i| p.bias(i).clone()).collect::<Vec<_>>());
    put_mats(w, &format!("{prefix}covar"), &(0..t).map(|i| p.covar(i).clone()).collect::<Vec<_>>());
    // Σ⁻¹ is stored as computed (it is Q_uu, not the inverse of the stored Σ), so a resumed run
    // computes bit-for-bit what the uninterrupted one would.
    put_mats(w, &format!("{prefix}inv_covar"), &(0..t).map(|i| p.inv_covar(i).clone()).collect::<Vec<_>>());
}

pub(crate) fn get_policy(r: &TensorReader, prefix: &str) -> Result<LinearGaussianPolicy> {
    let mut p = LinearGaussianPolicy::new(
        get_mats(r, &format!("{prefix}gain"))?,
        get_vecs(r, &format!("{prefix}bias"))?,
        get_mats(r, &format!("{prefix}covar"))?,
    )?;
    let inv = get_mats(r, &format!("{prefix}inv_covar"))?;
    if inv.len() != p.horizon() || inv.iter().any(|m| m.shape() != (p.du(), p.du())) {
        return Err(r.bad(format!("{prefix}inv_covar does not match the policy's [T, dU, dU]")));
    }
    p.inv_covar = inv;
    Ok(p)
}

/// Equal-shaped matrices as one `[K, R, C]` row-major tensor.
fn put_mats(w: &mut TensorWriter, name: &str, ms: &[DMatrix<f64>]) {
    let (r, c) = ms.first().map_or((0, 0), |m| m.shape());
    let v: Vec<f64> = ms.iter().flat_map(|m| m.transpose().as_slice().to_vec()).collect();
    w.f64(name, &[ms.len(), r, c], &v);
}

fn get_mats(r: &TensorReader, name: &str) -> Result<Vec<DMatrix<f64>>> {
    let (s, v) = r.f64(name, None)?;
    if s.len() != 3 {
        return Err(r.bad(format!("{name} has shape {s:?}; expected [K, R, C]")));
    }
    let sz = s[1] * s[2];
    Ok((0..s[0]).map(|k| DMatrix::from_row_slice(s[1], s[2], &v[k * sz..(k + 1) * sz])).collect())
}

/// Equal-length vectors as one `[K, N]` tensor.
fn put_vecs(w: &mut TensorWriter, name: &str, vs: &[DVector<f64>]) {
    let n = vs.first().map_or(0, |v| v.len());
    let v: Vec<f64> = vs.iter().flat_map(|x| x.iter().copied()).collect();
    w.f64(name, &[vs.len(), n], &v);
}

fn get_vecs(r: &TensorReader, name: &str) -> Result<Vec<DVector<f64>>> {
    let (s, v) = r.f64(name, None)?;
    if s.len() != 2 {
        return Err(r.bad(format!("{name} has shape {s:?}; expected [K, N]")));
    }
    Ok((0..s[0]).map(|k| DVector::from_column_slice(&v[k * s[1]..(k + 1) * s[1]])).collect())
}

/// Loads `path` when it exists, else `None`; an existing file that cannot be read is an error.
pub fn load_if_present(path: &Path, config: AlgorithmConfig) -> Result<Option<(TrajOptAlgorithm, String)>> {
    if !path.exists() {
        return Ok(None);
    }
    load(path, config).map(Some).map_err(|e| match e {
        Error::File { path, reason } => Error::File {
            path,
            reason: format!("{reason} (the checkpoint cannot be resumed; delete it or use another --run-dir)"),
        },
        other => other,
    })
}
