//! The GCL loop's state on disk: a safetensors file ([`crate::io::tensor_file`], written atomically)
//! with the policy step's state (as [`crate::io::checkpoint`] stores it), θ, Adam's moments and step
//! count, every controller run so far and every background sample. With the rollout and
//! minibatch seeds derived from (seed, iteration, …), a run resumed from it computes what the
//! uninterrupted run would have, bit for bit.

use std::path::Path;

use crate::algorithm::AlgorithmConfig;
use crate::algorithm::gcl::Gcl;
use crate::cost::neural::{NeuralCostConfig, NeuralCostParams};
use crate::error::{Error, Result};
use crate::io::checkpoint::{get_policy, put_policy, read_algorithm, write_algorithm};
use crate::io::tensor_file::{TensorReader, TensorWriter};
use crate::ioc::Ioc;
use crate::ioc::adam::Adam;
use crate::sample::SampleSet;

/// The `format` metadata of a GCL checkpoint.
pub const FORMAT: &str = "gymwire-gcl-train-checkpoint";

/// Writes `gcl` and `run_config` (the resolved config, compared on resume) to `path`.
pub fn save(path: &Path, gcl: &Gcl, run_config: &str) -> Result<()> {
    let mut w = TensorWriter::new();
    w.meta("format", FORMAT).meta("version", "1").meta("config", run_config);
    write_algorithm(&mut w, &gcl.algorithm)?;
    let theta = gcl.ioc.params.theta();
    w.f64("theta", &[theta.len()], theta);
    w.f64("adam.m", &[theta.len()], &gcl.ioc.adam.m);
    w.f64("adam.v", &[theta.len()], &gcl.ioc.adam.v);
    w.i64("adam.t", &[1], &[gcl.ioc.adam.t as i64]);
    w.i64("history_len", &[gcl.history.len()], &gcl.history.iter().map(|h| h.len() as i64).collect::<Vec<_>>());
    for (m, (hist, sets)) in gcl.history.iter().zip(&gcl.background).enumerate() {
        for (i, p) in hist.iter().enumerate() {
            put_policy(&mut w, &format!("h{m}.{i}."), p);
        }
        for (i, s) in sets.iter().enumerate() {
            let (n, t, dx, du) = (s.len(), s.horizon(), s.dx(), s.du());
            let states: Vec<f64> = (0..n).flat_map(|k| s.states(k).iter().copied()).collect();
            let actions: Vec<f64> = (0..n).flat_map(|k| s.actions(k).iter().copied()).collect();
            let commanded: Vec<f64> = (0..n).flat_map(|k| s.commanded(k).iter().copied()).collect();
            w.f64(&format!("b{m}.{i}.states"), &[n, t + 1, dx], &states);
            w.f64(&format!("b{m}.{i}.actions"), &[n, t, du], &actions);
            w.f64(&format!("b{m}.{i}.commanded"), &[n, t, du], &commanded);
        }
    }
    w.save(path)
}

/// Reads a GCL checkpoint made with the same cost shape; returns the loop and the saved config.
/// A foreign, truncated or inconsistent file is an error naming what is wrong.
pub fn load(path: &Path, algorithm: AlgorithmConfig, cost: &NeuralCostConfig, dx: usize) -> Result<(Gcl, String)> {
    let r = TensorReader::open(path, FORMAT)?;
    if r.meta("version")? != "1" {
        return Err(r.bad(format!("checkpoint version {:?} is not supported; expected 1", r.meta("version")?)));
    }
    let alg = read_algorithm(&r, algorithm)?;
    let theta = r.f64("theta", None)?.1;
    let params = NeuralCostParams::from_theta(cost, dx, theta).map_err(|e| r.bad(format!("theta: {e}")))?;
    let len = params.theta().len();
    let m = r.f64("adam.m", Some(&[len]))?.1;
    let v = r.f64("adam.v", Some(&[len]))?.1;
    let t = r.i64("adam.t")?.1.first().copied().unwrap_or(-1);
    if t < 0 {
        return Err(r.bad(format!("adam.t is {t}; expected a step count ≥ 0")));
    }
    let lens = r.i64("history_len")?.1;
    let conds = alg.conditions().len();
    if lens.len() != conds || lens.iter().any(|&l| l < 0 || l as usize != alg.iteration_count()) {
        return Err(r.bad(format!(
            "history_len is {lens:?}; expected {} entries of {} (one controller per iteration and condition)",
            conds,
            alg.iteration_count()
        )));
    }
    let (mut history, mut background) = (Vec::with_capacity(conds), Vec::with_capacity(conds));
    for (mi, &l) in lens.iter().enumerate() {
        let mut hist = Vec::with_capacity(l as usize);
        let mut sets = Vec::with_capacity(l as usize);
        for i in 0..l as usize {
            hist.push(get_policy(&r, &format!("h{mi}.{i}."))?);
            let (ss, states) = r.f64(&format!("b{mi}.{i}.states"), None)?;
            let (sa, actions) = r.f64(&format!("b{mi}.{i}.actions"), None)?;
            let (_, commanded) = r.f64(&format!("b{mi}.{i}.commanded"), None)?;
            if ss.len() != 3 || sa.len() != 3 || ss[1] == 0 {
                return Err(r.bad(format!("b{mi}.{i} has shapes {ss:?}, {sa:?}; expected [N, T+1, dX], [N, T, dU]")));
            }
            sets.push(
                SampleSet::with_commanded(ss[0], ss[1] - 1, ss[2], sa[2], states, actions, commanded)
                    .map_err(|e| r.bad(format!("b{mi}.{i}: {e}")))?,
            );
        }
        history.push(hist);
        background.push(sets);
    }
    let ioc = Ioc { params, adam: Adam { m, v, t: t as u64 } };
    Ok((Gcl { algorithm: alg, ioc, history, background }, r.meta("config")?.to_string()))
}

/// [`load`] when `path` exists, else `None`; a file that exists but cannot be read is an error
/// that says so (it is never overwritten silently).
pub fn load_if_present(
    path: &Path,
    algorithm: AlgorithmConfig,
    cost: &NeuralCostConfig,
    dx: usize,
) -> Result<Option<(Gcl, String)>> {
    if !path.exists() {
        return Ok(None);
    }
    load(path, algorithm, cost, dx).map(Some).map_err(|e| match e {
        Error::File { path, reason } => Error::File {
            path,
            reason: format!("{reason} (the checkpoint cannot be resumed; delete it or use another run folder)"),
        },
        other => other,
    })
}
