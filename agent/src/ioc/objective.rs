//! The sample-based MaxEnt IOC objective (paper Algorithm 2, eq. 3) with its regularizers, as a
//! differentiable burn graph and as a plain `f64` reference.
//!
//! For a demo batch D̂ and the background batch D̂ ∪ Ŝ (M trajectories; the demos must be in
//! it, or nothing bounds the objective from below):
//!
//! ```text
//! L(θ) = (1/|D̂|) Σ_{τ∈D̂} c_θ(τ) + log (1/M) Σ_{τ∈D̂∪Ŝ} z_τ exp(−c_θ(τ))
//!        + w_lcr · mean_{τ∈D̂∪Ŝ} g_lcr(τ) + w_mono · mean_{τ∈D̂} g_mono(τ)
//! c_θ(τ) = Σ_{t<T} c_θ(x_t, u_t),   log z_τ = −log q(τ)   (q: the fused density, see weights)
//! g_lcr(τ)  = Σ_t [(c_{t+1} − c_t) − (c_t − c_{t−1})]²
//! g_mono(τ) = Σ_t max(0, c_t − c_{t−1} + margin)²
//! ```
//!
//! `c_t` in the regularizers is the learned state part `‖A f_θ(x_t) + b‖²`: the action term is
//! fixed and has no place in a statement about how the learned cost changes along a path.
//! The log-sum-exp subtracts its (detached) maximum, so costs and log densities of hundreds
//! over 100 steps neither overflow nor lose the gradient.

use burn::tensor::{DType, Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::cost::neural::{NeuralCostParams, state_cost_tensor};
use crate::error::{Error, Result};
use crate::linalg::logsumexp;

/// One trajectory as the objective sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct IocTrajectory {
    /// `x_0 … x_{T−1}` `[T, dX]` row-major.
    pub states: Vec<f64>,
    /// `w_u Σ_t ‖u_t‖²`: the fixed part of `c_θ(τ)`.
    pub action_cost: f64,
    /// `log q(τ)` under the fused density; 0 without importance weights (`z = 1`).
    pub log_q: f64,
    /// The run condition τ belongs to, which groups it under per-condition partition
    /// functions; `None` for a demo of a condition that is not trained.
    pub condition: Option<usize>,
}

/// The regularizers' weights (paper Sec. 5). `mono_margin` −1 is the paper's formula
/// (increases of the cost along a demo by more than 1 per step are penalized); +1 is the GPS
/// code's (every step of a demo must lower the cost by at least 1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Regularization {
    /// Weight of the local constant rate term on demos and samples.
    pub lcr_weight: f64,
    /// Weight of the monotonic term on demos.
    pub mono_weight: f64,
    /// `margin` in `max(0, c_t − c_{t−1} + margin)²`.
    pub mono_margin: f64,
}

impl Default for Regularization {
    fn default() -> Self {
        Regularization { lcr_weight: 0.01, mono_weight: 1.0, mono_margin: -1.0 }
    }
}

/// The objective's terms at one θ.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LossTerms {
    /// `(1/|D̂|) Σ c_θ(τ)` over the demos.
    pub demo_cost: f64,
    /// `log (1/M) Σ z exp(−c_θ)` over the background batch.
    pub log_partition: f64,
    /// `mean g_lcr` (unweighted).
    pub lcr: f64,
    /// `mean g_mono` over the demos (unweighted).
    pub mono: f64,
    /// `L(θ)`.
    pub total: f64,
}

impl LossTerms {
    fn from_parts(demo_cost: f64, log_partition: f64, lcr: f64, mono: f64, reg: &Regularization) -> Self {
        let total = demo_cost + log_partition + reg.lcr_weight * lcr + reg.mono_weight * mono;
        LossTerms { demo_cost, log_partition, lcr, mono, total }
    }

    /// The first non-finite term, named as in the formula.
    pub fn check_finite(&self, at: impl FnOnce() -> String) -> Result<()> {
        for (what, v) in [
            ("demo cost term", self.demo_cost),
            ("log-partition term (log Σ z·exp(−c))", self.log_partition),
            ("lcr regularizer", self.lcr),
            ("mono regularizer", self.mono),
            ("total", self.total),
        ] {
            if !v.is_finite() {
                return Err(Error::NonFinite { what: format!("IOC loss {what}"), at: at(), value: v });
            }
        }
        Ok(())
    }
}

fn check_batch(demos: &[&IocTrajectory], samples: &[&IocTrajectory], horizon: usize, dx: usize) -> Result<()> {
    if demos.is_empty() {
        return Err(Error::TooFewSamples { what: "the IOC demo batch".into(), got: 0, need: 1 });
    }
    if horizon == 0 {
        return Err(Error::InvalidArgument("IOC trajectories need T ≥ 1".into()));
    }
    for (i, t) in demos.iter().chain(samples).enumerate() {
        if t.states.len() != horizon * dx {
            return Err(Error::dim(format!("IOC trajectory {i} state entries (T·dX)"), t.states.len(), horizon * dx));
        }
    }
    Ok(())
}

/// The objective in plain `f64`, term by term as the formula reads (tests, diagnostics).
pub fn loss_reference(
    params: &NeuralCostParams,
    demos: &[&IocTrajectory],
    samples: &[&IocTrajectory],
    horizon: usize,
    reg: &Regularization,
) -> Result<LossTerms> {
    let dx = params.dx();
    check_batch(demos, samples, horizon, dx)?;
    let cost = params.cost();
    let per_step = |t: &IocTrajectory| -> Vec<f64> {
        let mut c = vec![0.0; horizon];
        cost.state_costs_into(&t.states[..horizon * dx], &mut c);
        c
    };
    let lcr =
        |c: &[f64]| (1..c.len().saturating_sub(1)).map(|t| (c[t + 1] - 2.0 * c[t] + c[t - 1]).powi(2)).sum::<f64>();
    let mono = |c: &[f64]| (1..c.len()).map(|t| (c[t] - c[t - 1] + reg.mono_margin).max(0.0).powi(2)).sum::<f64>();
    let (mut demo_cost, mut lcr_sum, mut mono_sum, mut z) = (0.0, 0.0, 0.0, Vec::new());
    for t in demos {
        let c = per_step(t);
        let total = c.iter().sum::<f64>() + t.action_cost;
        demo_cost += total;
        lcr_sum += lcr(&c);
        mono_sum += mono(&c);
        z.push(-total - t.log_q);
    }
    for t in samples {
        let c = per_step(t);
        lcr_sum += lcr(&c);
        z.push(-(c.iter().sum::<f64>() + t.action_cost) - t.log_q);
    }
    let (nd, m) = (demos.len() as f64, z.len() as f64);
    Ok(LossTerms::from_parts(demo_cost / nd, logsumexp(&z) - m.ln(), lcr_sum / m, mono_sum / nd, reg))
}

/// How well the importance-weighted background set estimates the partition function at one θ:
/// with `w_τ = z_τ exp(−c_θ(τ))` over demos and samples, the effective sample size
/// `(Σ w)² / Σ w²` is 1 when one trajectory carries the estimate, and the number of
/// trajectories when all weigh alike. An ESS near 1 means the cost learns from that one
/// trajectory alone: nothing pushes the samples' cost up or gives it a slope towards the demos.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PartitionStats {
    /// Trajectories in the background set (demos and samples).
    pub trajectories: usize,
    /// Effective sample size over the whole background set.
    pub ess: f64,
    /// Effective sample size over the samples alone.
    pub ess_samples: f64,
    /// Share of `Σ w` that the demos carry.
    pub demo_weight: f64,
    /// Largest single share of `Σ w`.
    pub max_weight: f64,
    /// Smallest and largest `log q` of a demo under its fused density.
    pub demo_log_q: [f64; 2],
    /// Largest `c_θ(τ)` of a demo and of a sample.
    pub max_cost: [f64; 2],
    /// Per run condition with samples (in order), the effective sample size of its own demos
    /// and samples: what each partition function rests on when there is one per condition.
    pub ess_per_condition: Vec<f64>,
}

/// [`PartitionStats`] of `params` on `demos` and `samples` (whole sets, not a minibatch).
pub fn partition_stats(
    params: &NeuralCostParams,
    demos: &[IocTrajectory],
    samples: &[IocTrajectory],
    horizon: usize,
) -> Result<PartitionStats> {
    let dx = params.dx();
    let dr: Vec<&IocTrajectory> = demos.iter().collect();
    let sr: Vec<&IocTrajectory> = samples.iter().collect();
    check_batch(&dr, &sr, horizon, dx)?;
    let cost = params.cost();
    let total = |t: &IocTrajectory| -> f64 { cost.state_cost_sum(&t.states, horizon) + t.action_cost };
    let (cd, cs): (Vec<f64>, Vec<f64>) = (demos.iter().map(total).collect(), samples.iter().map(total).collect());
    let log_w = |c: &[f64], t: &[IocTrajectory]| -> Vec<f64> { c.iter().zip(t).map(|(c, t)| -c - t.log_q).collect() };
    let (wd, ws) = (log_w(&cd, demos), log_w(&cs, samples));
    let all: Vec<f64> = wd.iter().chain(&ws).copied().collect();
    let ess = |lw: &[f64]| -> f64 {
        if lw.is_empty() {
            return 0.0;
        }
        let sq: Vec<f64> = lw.iter().map(|v| 2.0 * v).collect();
        (2.0 * logsumexp(lw) - logsumexp(&sq)).exp()
    };
    let lse = logsumexp(&all);
    let max = |v: &[f64]| v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let log_q: Vec<f64> = demos.iter().map(|t| t.log_q).collect();
    let mut conditions: Vec<usize> = samples.iter().filter_map(|t| t.condition).collect();
    conditions.sort_unstable();
    conditions.dedup();
    let ess_per_condition = conditions
        .iter()
        .map(|&m| {
            let of = |w: &[f64], t: &[IocTrajectory]| -> Vec<f64> {
                w.iter().zip(t).filter(|(_, t)| t.condition == Some(m)).map(|(w, _)| *w).collect()
            };
            let mut lw = of(&wd, demos);
            lw.extend(of(&ws, samples));
            ess(&lw)
        })
        .collect();
    let stats = PartitionStats {
        trajectories: all.len(),
        ess: ess(&all),
        ess_samples: ess(&ws),
        demo_weight: (logsumexp(&wd) - lse).exp(),
        max_weight: (max(&all) - lse).exp(),
        demo_log_q: [min(&log_q), max(&log_q)],
        max_cost: [max(&cd), max(&cs)],
        ess_per_condition,
    };
    Ok(stats)
}

/// One minibatch of the objective: demos and samples, each `[T, dX]` states with their action
/// cost and `log q`.
#[derive(Clone, Copy, Debug)]
pub struct IocBatch<'a> {
    /// The demos of the batch.
    pub demos: &'a [&'a IocTrajectory],
    /// The samples of the batch.
    pub samples: &'a [&'a IocTrajectory],
    /// T of every trajectory.
    pub horizon: usize,
}

/// The objective as a burn graph on `device`, differentiable in `tensors` (from
/// [`NeuralCostParams::to_tensors`] on the same device, of `dtype`). Returns `L(θ)` `[1]` and its
/// terms.
pub fn loss_tensor(
    tensors: &[(Tensor<2>, Tensor<2>)],
    dx: usize,
    batch: IocBatch<'_>,
    reg: &Regularization,
    device: &Device,
    dtype: DType,
) -> Result<(Tensor<1>, LossTerms)> {
    let IocBatch { demos, samples, horizon } = batch;
    check_batch(demos, samples, horizon, dx)?;
    let (nd, b) = (demos.len(), demos.len() + samples.len());
    let mut x = Vec::with_capacity(b * horizon * dx);
    let (mut fixed, mut log_q) = (Vec::with_capacity(b), Vec::with_capacity(b));
    for t in demos.iter().chain(samples) {
        x.extend_from_slice(&t.states);
        fixed.push(t.action_cost);
        log_q.push(t.log_q);
    }
    let data = |v: Vec<f64>, shape: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, shape), (device, dtype));
    let x = data(x, [b * horizon, dx]);
    // c_t per trajectory and step [B, T].
    let c = state_cost_tensor(tensors, x).reshape([b, horizon]);
    let traj = c.clone().sum_dim(1) + data(fixed, [b, 1]);
    let demo_cost = traj.clone().slice([0..nd, 0..1]).mean();
    let z = (traj + data(log_q, [b, 1])).neg();
    let z_max = read_scalar(z.clone().max().detach())?;
    let z_max = if z_max.is_finite() { z_max } else { 0.0 };
    let log_partition = z.sub_scalar(z_max).exp().sum().log().add_scalar(z_max - (b as f64).ln());
    let mut total = demo_cost.clone() + log_partition.clone();
    let lcr = if horizon >= 3 {
        let d2 = c.clone().slice([0..b, 2..horizon]) - c.clone().slice([0..b, 1..horizon - 1]).mul_scalar(2.0)
            + c.clone().slice([0..b, 0..horizon - 2]);
        Some(d2.square().sum_dim(1).mean())
    } else {
        None
    };
    let mono = if horizon >= 2 {
        let d1 = c.clone().slice([0..nd, 1..horizon]) - c.slice([0..nd, 0..horizon - 1]);
        Some(d1.add_scalar(reg.mono_margin).clamp_min(0.0).square().sum_dim(1).mean())
    } else {
        None
    };
    if let Some(l) = &lcr {
        total = total + l.clone().mul_scalar(reg.lcr_weight);
    }
    if let Some(m) = &mono {
        total = total + m.clone().mul_scalar(reg.mono_weight);
    }
    // One read of the four terms.
    let zero = || Tensor::<1>::from_data(TensorData::new(vec![0.0f64], [1]), (device, dtype));
    let terms =
        Tensor::cat(vec![demo_cost, log_partition, lcr.unwrap_or_else(zero), mono.unwrap_or_else(zero)], 0).detach();
    let v = read_vec(terms)?;
    Ok((total, LossTerms::from_parts(v[0], v[1], v[2], v[3], reg)))
}

fn read_vec<const D: usize>(t: Tensor<D>) -> Result<Vec<f64>> {
    t.into_data()
        .convert::<f64>()
        .try_into_vec::<f64>()
        .map_err(|e| Error::InvalidArgument(format!("reading a burn tensor: {e:?}")))
}

fn read_scalar(t: Tensor<1>) -> Result<f64> {
    read_vec(t)?
        .first()
        .copied()
        .ok_or_else(|| Error::InvalidArgument("an empty burn tensor where a scalar was expected".into()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::neural::{CostInit, NeuralCostConfig};
    use crate::ioc::device;

    const T: usize = 4;
    const DX: usize = 2;

    fn params() -> NeuralCostParams {
        let c = NeuralCostConfig { hidden: vec![5, 4], features: 3, action_weight: 0.1, init: CostInit::Random };
        NeuralCostParams::init(&c, DX, 5).unwrap()
    }

    fn traj(seed: usize, log_q: f64) -> IocTrajectory {
        let states = (0..T * DX).map(|i| (((i + 3 * seed) * 7919 % 23) as f64 - 11.0) * 0.09).collect();
        IocTrajectory { states, action_cost: 0.05 * seed as f64, log_q, condition: Some(seed % 2) }
    }

    fn batch() -> (Vec<IocTrajectory>, Vec<IocTrajectory>) {
        (vec![traj(1, -3.0), traj(2, 1.5)], vec![traj(3, -7.0), traj(4, 0.0), traj(5, 2.5)])
    }

    fn refs(v: &[IocTrajectory]) -> Vec<&IocTrajectory> {
        v.iter().collect()
    }

    fn reg() -> Regularization {
        Regularization { lcr_weight: 0.7, mono_weight: 1.3, mono_margin: 0.2 }
    }

    #[test]
    fn loss_matches_a_direct_evaluation_of_the_formula() {
        let p = params();
        let (d, s) = batch();
        // c_t = ‖A f(x_t) + b‖², written out from the features.
        let ct = |t: &IocTrajectory| -> Vec<f64> {
            let cost = p.cost();
            (0..T).map(|k| cost.state_cost(&t.states[k * DX..(k + 1) * DX])).collect()
        };
        let ctraj = |t: &IocTrajectory| ct(t).iter().sum::<f64>() + t.action_cost;
        let demo = (ctraj(&d[0]) + ctraj(&d[1])) / 2.0;
        let all: Vec<&IocTrajectory> = d.iter().chain(&s).collect();
        let z: f64 = all.iter().map(|t| (-t.log_q).exp() * (-ctraj(t)).exp()).sum::<f64>() / 5.0;
        let lcr = |c: &[f64]| (c[2] - 2.0 * c[1] + c[0]).powi(2) + (c[3] - 2.0 * c[2] + c[1]).powi(2);
        let mono = |c: &[f64]| (1..T).map(|k| (c[k] - c[k - 1] + 0.2).max(0.0).powi(2)).sum::<f64>();
        let lcr_mean = all.iter().map(|t| lcr(&ct(t))).sum::<f64>() / 5.0;
        let mono_mean = (mono(&ct(&d[0])) + mono(&ct(&d[1]))) / 2.0;
        let want = demo + z.ln() + 0.7 * lcr_mean + 1.3 * mono_mean;

        let r = loss_reference(&p, &refs(&d), &refs(&s), T, &reg()).unwrap();
        assert!((r.total - want).abs() < 1e-12, "reference {} vs formula {want}", r.total);
        let dev = device();
        let (loss, terms) = loss_tensor(
            &p.to_tensors(&dev, DType::F64),
            DX,
            IocBatch { demos: &refs(&d), samples: &refs(&s), horizon: T },
            &reg(),
            &dev,
            DType::F64,
        )
        .unwrap();
        let v = loss.into_data().convert::<f64>().try_into_vec::<f64>().unwrap()[0];
        assert!((v - want).abs() < 1e-10, "burn {v} vs formula {want}");
        assert!((terms.total - want).abs() < 1e-10 && (terms.mono - mono_mean).abs() < 1e-10);
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let p = params();
        let (d, s) = batch();
        let dev = device();
        let tensors = p.to_tensors(&dev, DType::F64);
        let (loss, _) = loss_tensor(
            &tensors,
            DX,
            IocBatch { demos: &refs(&d), samples: &refs(&s), horizon: T },
            &reg(),
            &dev,
            DType::F64,
        )
        .unwrap();
        let g = p.gradient(&tensors, &loss.backward()).unwrap();
        let h = 1e-6;
        let mut checked = 0;
        for i in 0..p.theta().len() {
            let at = |delta: f64| {
                let mut q = p.clone();
                q.theta_mut()[i] += delta;
                loss_reference(&q, &refs(&d), &refs(&s), T, &reg()).unwrap().total
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            assert!((fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()), "θ[{i}]: autodiff {} vs fd {fd}", g[i]);
            checked += usize::from(g[i] != 0.0);
        }
        // Most parameters matter here; an all-zero gradient would pass the loop above.
        assert!(checked > p.theta().len() / 2, "{checked} nonzero of {}", p.theta().len());
    }

    #[test]
    fn single_precision_agrees_with_double_to_its_round_off() {
        let p = params();
        let (d, s) = batch();
        let dev = device();
        let run = |dtype: DType| {
            let tensors = p.to_tensors(&dev, dtype);
            let (loss, terms) = loss_tensor(
                &tensors,
                DX,
                IocBatch { demos: &refs(&d), samples: &refs(&s), horizon: T },
                &reg(),
                &dev,
                dtype,
            )
            .unwrap();
            (terms.total, p.gradient(&tensors, &loss.backward()).unwrap())
        };
        let ((l64, g64), (l32, g32)) = (run(DType::F64), run(DType::F32));
        assert!((l32 - l64).abs() < 1e-5 * (1.0 + l64.abs()), "{l32} vs {l64}");
        let scale = g64.iter().fold(1.0f64, |m, g| m.max(g.abs()));
        for (a, b) in g32.iter().zip(&g64) {
            assert!((a - b).abs() < 1e-4 * scale, "{a} vs {b}");
        }
    }

    #[test]
    fn log_partition_survives_large_costs_and_densities() {
        let p = params();
        let (mut d, mut s) = batch();
        for t in d.iter_mut().chain(s.iter_mut()) {
            t.log_q -= 5000.0;
            t.action_cost += 3000.0;
        }
        let dev = device();
        let (_, terms) = loss_tensor(
            &p.to_tensors(&dev, DType::F64),
            DX,
            IocBatch { demos: &refs(&d), samples: &refs(&s), horizon: T },
            &reg(),
            &dev,
            DType::F64,
        )
        .unwrap();
        let r = loss_reference(&p, &refs(&d), &refs(&s), T, &reg()).unwrap();
        assert!(terms.total.is_finite() && (terms.total - r.total).abs() < 1e-8 * r.total.abs());
    }

    #[test]
    fn effective_sample_size_is_one_for_a_dominant_weight_and_m_for_equal_ones() {
        let p = params();
        let (d, s) = batch();
        let cost = |t: &IocTrajectory| {
            let c = p.cost();
            (0..T).map(|k| c.state_cost(&t.states[k * DX..(k + 1) * DX])).sum::<f64>() + t.action_cost
        };
        // log q = −c makes every w = 1: ESS = M.
        let flat = |v: &[IocTrajectory]| -> Vec<IocTrajectory> {
            v.iter().map(|t| IocTrajectory { log_q: -cost(t), ..t.clone() }).collect()
        };
        let st = partition_stats(&p, &flat(&d), &flat(&s), T).unwrap();
        assert!((st.ess - 5.0).abs() < 1e-9 && (st.ess_samples - 3.0).abs() < 1e-9, "{st:?}");
        assert!((st.demo_weight - 0.4).abs() < 1e-12 && (st.max_weight - 0.2).abs() < 1e-12);
        // One demo 1000 nats likelier under z than the rest: it carries the estimate alone.
        let mut skew = flat(&d);
        skew[0].log_q -= 1000.0;
        let st = partition_stats(&p, &skew, &flat(&s), T).unwrap();
        assert!((st.ess - 1.0).abs() < 1e-9 && (st.demo_weight - 1.0).abs() < 1e-12, "{st:?}");
        assert_eq!(st.demo_log_q[0], skew[0].log_q);
        // The formula on hand-picked weights 1, 2, 3 (samples only): 36 / 14.
        let w = [1.0f64, 2.0, 3.0];
        let s3: Vec<IocTrajectory> =
            s.iter().zip(w).map(|(t, w)| IocTrajectory { log_q: -cost(t) - w.ln(), ..t.clone() }).collect();
        let st = partition_stats(&p, &flat(&d), &s3, T).unwrap();
        assert!((st.ess_samples - 36.0 / 14.0).abs() < 1e-9, "{st:?}");
    }

    #[test]
    fn empty_demo_batch_and_wrong_shapes_are_errors() {
        let p = params();
        let (d, s) = batch();
        assert!(loss_reference(&p, &[], &refs(&s), T, &reg()).is_err());
        let short = IocTrajectory { states: vec![0.0; 3], action_cost: 0.0, log_q: 0.0, condition: None };
        let e = loss_reference(&p, &refs(&d), &[&short], T, &reg()).unwrap_err().to_string();
        assert!(e.contains("state entries"), "{e}");
    }

    #[test]
    fn non_finite_terms_name_the_term() {
        let t = LossTerms { demo_cost: 1.0, log_partition: f64::INFINITY, lcr: 0.0, mono: 0.0, total: f64::INFINITY };
        let e = t.check_finite(|| "GCL iteration 3, IOC step 7".into()).unwrap_err().to_string();
        assert!(e.contains("log-partition") && e.contains("iteration 3"), "{e}");
    }
}
