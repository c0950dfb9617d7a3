//! Timing of one IOC step (the cost update's inner loop): the loss of a 5-demo + 5-sample
//! minibatch of T = 100 through burn with autodiff, its gradient and the Adam update, for the
//! paper's 2D-navigation network (dX = 4, 2×40 hidden, 20 features) and its peg network
//! (dX = 26, 2×52, 100). `scripts/bench.sh gcl-ioc` runs the NumPy peer
//! (`scripts/bench_ioc_numpy.py`, hand-written backpropagation) on the same inputs beside it.
//!
//! # Files
//! With `write_inputs`, each size gets a folder with `header.json` (`dx`, `horizon`,
//! `n_demos`, `n_samples`, `layers` as `(out, in)`, `features`, the regularizer weights, the
//! array table, `results` with the loss terms and `rust` with the timings) and raw
//! little-endian row-major `f64` arrays: `theta` `[N]`, `states` `[B, T, dX]`, `action_cost`
//! `[B]`, `log_q` `[B]`, `out_grad` `[N]` (demos first in every batch array).

use std::path::Path;
use std::time::Instant;

use burn::tensor::DType;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use serde_json::json;

use crate::cost::neural::{CostInit, NeuralCostConfig, NeuralCostParams};
use crate::error::{Error, Result};
use crate::ioc::adam::{Adam, AdamConfig};
use crate::ioc::objective::{IocBatch, IocTrajectory, Regularization, loss_tensor};
use crate::ioc::{Precision, device};

/// One size's timing.
#[derive(Clone, Debug, Serialize)]
pub struct IocStepTiming {
    /// Which network.
    pub name: String,
    /// dX
    pub dx: usize,
    /// Parameters in θ.
    pub parameters: usize,
    /// Float type of the loss.
    pub precision: Precision,
    /// Median seconds of a full step (loss, gradient, Adam).
    pub step_seconds_median: f64,
    /// Minimum seconds.
    pub step_seconds_min: f64,
    /// Steps per second at the median.
    pub steps_per_second: f64,
}

/// Times both sizes, `repeats` steps each after 20 warm-ups; writes their inputs under
/// `write_inputs/{nav2d,peg}` when given.
pub fn run(repeats: usize, write_inputs: Option<&Path>) -> Result<Vec<IocStepTiming>> {
    let mut out = Vec::new();
    // The sizes Nav2D-v0 and gymwire/PegInsertion-v0 publish as their `cost_network`.
    for (name, dx, hidden, features) in [("nav2d", 4, 40, 20), ("peg", 26, 52, 100)] {
        let (t, nd, ns) = (100, 5, 5);
        let network = gymwire_proto::CostNetwork { hidden: vec![hidden; 2], features };
        let config =
            NeuralCostConfig { init: CostInit::Random, ..NeuralCostConfig::for_task(Some(&network), dx, 0.01) };
        let params = NeuralCostParams::init(&config, dx, 1)?;
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let trajs: Vec<IocTrajectory> = (0..nd + ns)
            .map(|_| IocTrajectory {
                states: (0..t * dx).map(|_| 0.5 * normal()).collect(),
                action_cost: 1.0 + normal().abs(),
                log_q: -50.0 + 5.0 * normal(),
                condition: Some(0),
            })
            .collect();
        let (demos, samples): (Vec<&IocTrajectory>, Vec<&IocTrajectory>) =
            (trajs[..nd].iter().collect(), trajs[nd..].iter().collect());
        let reg = Regularization::default();
        let dev = device();
        let (loss0, grad0) = {
            let tensors = params.to_tensors(&dev, DType::F64);
            let (loss, terms) = loss_tensor(
                &tensors,
                dx,
                IocBatch { demos: &demos, samples: &samples, horizon: t },
                &reg,
                &dev,
                DType::F64,
            )?;
            (terms, params.gradient(&tensors, &loss.backward())?)
        };
        let theta0 = params.theta().to_vec();
        let adam_config = AdamConfig::default();
        for precision in [Precision::F64, Precision::F32] {
            let dtype = precision.dtype();
            let mut params = NeuralCostParams::from_theta(&config, dx, theta0.clone())?;
            let mut adam = Adam::new(theta0.len());
            let mut step = || -> Result<()> {
                let tensors = params.to_tensors(&dev, dtype);
                let (loss, _) = loss_tensor(
                    &tensors,
                    dx,
                    IocBatch { demos: &demos, samples: &samples, horizon: t },
                    &reg,
                    &dev,
                    dtype,
                )?;
                let g = params.gradient(&tensors, &loss.backward())?;
                adam.step(&adam_config, params.theta_mut(), &g);
                Ok(())
            };
            for _ in 0..20 {
                step()?;
            }
            let mut times = Vec::with_capacity(repeats.max(1));
            for _ in 0..repeats.max(1) {
                let t0 = Instant::now();
                step()?;
                times.push(t0.elapsed().as_secs_f64());
            }
            times.sort_by(f64::total_cmp);
            let timing = IocStepTiming {
                name: name.into(),
                dx,
                parameters: theta0.len(),
                precision,
                step_seconds_median: times[times.len() / 2],
                step_seconds_min: times[0],
                steps_per_second: 1.0 / times[times.len() / 2],
            };
            // The peer computes in f64: its inputs carry the f64 timing.
            if let (Some(root), Precision::F64) = (write_inputs, precision) {
                let p0 = NeuralCostParams::from_theta(&config, dx, theta0.clone())?;
                let problem = IocProblem { params: &p0, trajs: &trajs, demos: nd, horizon: t, reg: &reg };
                write(&root.join(name), &problem, &loss0, &grad0, &timing)?;
            }
            out.push(timing);
        }
    }
    Ok(out)
}

/// One timed IOC step's inputs: θ, the trajectories (the first `demos` of them demos), T and
/// the regularizers.
struct IocProblem<'a> {
    params: &'a NeuralCostParams,
    trajs: &'a [IocTrajectory],
    demos: usize,
    horizon: usize,
    reg: &'a Regularization,
}

/// Writes `problem`, the loss terms and gradient it gave and the step's timing into `dir`
/// (`header.json` and one `NAME.f64` per array) for `scripts/bench_ioc_numpy.py`.
fn write(
    dir: &Path,
    problem: &IocProblem<'_>,
    terms: &crate::ioc::objective::LossTerms,
    grad: &[f64],
    timing: &IocStepTiming,
) -> Result<()> {
    let IocProblem { params, trajs, demos: nd, horizon: t, reg } = *problem;
    let err = |e: std::io::Error| Error::InvalidArgument(format!("bench inputs {}: {e}", dir.display()));
    std::fs::create_dir_all(dir).map_err(err)?;
    let dx = params.dx();
    let c = params.config();
    let mut layers = Vec::new();
    let mut fan_in = dx;
    for &h in c.hidden.iter().chain(std::iter::once(&c.features)) {
        layers.push([h, fan_in]);
        fan_in = h;
    }
    let b = trajs.len();
    let arrays: Vec<(&str, Vec<usize>, Vec<f64>)> = vec![
        ("theta", vec![params.theta().len()], params.theta().to_vec()),
        ("states", vec![b, t, dx], trajs.iter().flat_map(|x| x.states.iter().copied()).collect()),
        ("action_cost", vec![b], trajs.iter().map(|x| x.action_cost).collect()),
        ("log_q", vec![b], trajs.iter().map(|x| x.log_q).collect()),
        ("out_grad", vec![grad.len()], grad.to_vec()),
    ];
    let mut table = serde_json::Map::new();
    for (name, shape, v) in &arrays {
        let file = format!("{name}.f64");
        std::fs::write(dir.join(&file), v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()).map_err(err)?;
        table.insert(name.to_string(), json!({"file": file, "shape": shape}));
    }
    let header = json!({
        "dx": dx, "horizon": t, "n_demos": nd, "n_samples": b - nd, "layers": layers, "features": c.features,
        "lcr_weight": reg.lcr_weight, "mono_weight": reg.mono_weight, "mono_margin": reg.mono_margin,
        "arrays": table,
        "results": {"loss": terms.total, "demo_cost": terms.demo_cost, "log_partition": terms.log_partition,
                    "lcr": terms.lcr, "mono": terms.mono},
        "rust": timing,
    });
    std::fs::write(dir.join("header.json"), serde_json::to_string_pretty(&header).unwrap_or_default()).map_err(err)
}
