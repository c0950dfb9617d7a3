//! Sample-based MaxEnt inverse optimal control (paper Algorithm 2): the cost update of guided
//! cost learning.
//!
//! - [`objective`]: the loss with the demos inside the background batch and the lcr and mono
//!   regularizers, as a burn graph and as an `f64` reference.
//! - [`weights`]: the log importance weights under the fused density.
//! - [`adam`]: Adam on the flat θ.
//!
//! [`Ioc::update`] takes K minibatch steps from the current θ (warm start across outer
//! iterations): each step draws `demo_batch` demos and `sample_batch` background samples
//! without replacement, evaluates the loss and its gradient with burn's reverse-mode autodiff
//! on the CPU backend, and takes an Adam step.

pub mod adam;
pub mod objective;
pub mod weights;

use std::time::Instant;

use burn::tensor::{DType, Device};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::cost::neural::NeuralCostParams;
use crate::error::{Error, Result};
use adam::{Adam, AdamConfig};
use objective::{IocBatch, IocTrajectory, LossTerms, Regularization, loss_tensor};

/// Settings of the cost update.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IocConfig {
    /// Minibatch steps K per outer iteration.
    pub steps: usize,
    /// Demos per minibatch (GPS: 5).
    pub demo_batch: usize,
    /// Background samples per minibatch, besides the demos (GPS: 5).
    pub sample_batch: usize,
    /// Adam.
    pub adam: AdamConfig,
    /// The regularizers.
    pub regularization: Regularization,
    /// `false`: every `z = 1` (the "no importance weights" ablation).
    pub importance_weights: bool,
    /// Float type of the loss and its gradient (θ and Adam stay `f64`); default `f32`, three
    /// times faster here (docs/bench.md).
    pub precision: Precision,
    /// One partition function for all conditions, or one per condition.
    pub partition: Partition,
}

/// Which trajectories share a partition function.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Partition {
    /// One `Z` over every condition's demos and samples: one MaxEnt model of all demos.
    Pooled,
    /// One `Z_m` per run condition, from its own demos and samples, as the paper's "four runs of
    /// IOC on four different initial conditions" sharing one cost: a level the cost cannot
    /// reach from one condition to another (the experts' sharpness differs by start) goes into
    /// `Z_m` instead of into the cost. Each minibatch is one condition's, drawn in proportion to
    /// its demos; demos of conditions without samples take no part.
    PerCondition,
}

/// Float type of the IOC tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// Double: the loss agrees with the `f64` reference to round-off (tests, the NumPy peer).
    F64,
    /// Single: about twice as fast; the loss to ~1e-6 relative, ample for Adam's noisy steps.
    F32,
}

impl Precision {
    /// burn's dtype.
    pub fn dtype(self) -> DType {
        match self {
            Precision::F64 => DType::F64,
            Precision::F32 => DType::F32,
        }
    }
}

impl Default for IocConfig {
    fn default() -> Self {
        IocConfig {
            steps: 200,
            demo_batch: 5,
            sample_batch: 5,
            adam: AdamConfig::default(),
            regularization: Regularization::default(),
            importance_weights: true,
            precision: Precision::F32,
            partition: Partition::Pooled,
        }
    }
}

impl IocConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        self.adam.validate()?;
        if self.demo_batch == 0 {
            return Err(Error::InvalidArgument("ioc.demo_batch must be ≥ 1".into()));
        }
        let r = &self.regularization;
        let finite = r.lcr_weight.is_finite() && r.mono_weight.is_finite() && r.mono_margin.is_finite();
        if !(finite && r.lcr_weight >= 0.0 && r.mono_weight >= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "ioc.regularization needs finite weights ≥ 0 and a finite margin, got {r:?}"
            )));
        }
        Ok(())
    }
}

/// What one [`Ioc::update`] did.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct IocReport {
    /// The loss terms of the first minibatch, before its step.
    pub first: LossTerms,
    /// The loss terms of the last minibatch, before its step.
    pub last: LossTerms,
    /// Steps taken.
    pub steps: usize,
    /// Wall time.
    pub seconds: f64,
}

/// The learned cost and its optimizer.
#[derive(Clone, Debug, PartialEq)]
pub struct Ioc {
    /// θ.
    pub params: NeuralCostParams,
    /// Adam's state.
    pub adam: Adam,
}

/// burn's CPU backend with autodiff, the tensors in F64.
pub fn device() -> Device {
    Device::flex().autodiff()
}

impl Ioc {
    /// A fresh optimizer on `params`.
    pub fn new(params: NeuralCostParams) -> Self {
        let adam = Adam::new(params.theta().len());
        Ioc { params, adam }
    }

    /// K minibatch steps on `demos` and `samples` (the background set without the demos),
    /// minibatches drawn from `seed`. `iteration` only labels errors. On an error θ and Adam are
    /// as before the call.
    pub fn update(
        &mut self,
        config: &IocConfig,
        demos: &[IocTrajectory],
        samples: &[IocTrajectory],
        horizon: usize,
        seed: u64,
        iteration: usize,
    ) -> Result<IocReport> {
        config.validate()?;
        let start = Instant::now();
        let device = device();
        let mut next = self.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let groups = minibatch_groups(config.partition, demos, samples)?;
        let total_demos: usize = groups.iter().map(|g| g.0.len()).sum();
        let (mut first, mut last) = (None, None);
        for step in 0..config.steps {
            // One group (every trajectory when pooled: no draw, the stream as it always was).
            let (gd, gs) = if groups.len() == 1 {
                &groups[0]
            } else {
                let (mut r, mut k) = (rng.random_range(0..total_demos), 0);
                while r >= groups[k].0.len() {
                    r -= groups[k].0.len();
                    k += 1;
                }
                &groups[k]
            };
            let (nd, ns) = (gd.len().min(config.demo_batch), gs.len().min(config.sample_batch));
            let d: Vec<&IocTrajectory> =
                rand::seq::index::sample(&mut rng, gd.len(), nd).into_iter().map(|i| &demos[gd[i]]).collect();
            let s: Vec<&IocTrajectory> =
                rand::seq::index::sample(&mut rng, gs.len(), ns).into_iter().map(|i| &samples[gs[i]]).collect();
            let tensors = next.params.to_tensors(&device, config.precision.dtype());
            let (loss, terms) = loss_tensor(
                &tensors,
                next.params.dx(),
                IocBatch { demos: &d, samples: &s, horizon },
                &config.regularization,
                &device,
                config.precision.dtype(),
            )?;
            let at = || format!("GCL iteration {iteration}, IOC step {step}");
            terms.check_finite(at)?;
            let grad = next.params.gradient(&tensors, &loss.backward())?;
            if let Some(i) = grad.iter().position(|g| !g.is_finite()) {
                return Err(Error::NonFinite {
                    what: "IOC loss gradient".into(),
                    at: format!("{}, θ[{i}]", at()),
                    value: grad[i],
                });
            }
            first.get_or_insert(terms);
            last = Some(terms);
            next.adam.step(&config.adam, next.params.theta_mut(), &grad);
        }
        crate::error::check_finite("θ after the IOC update", next.params.theta())?;
        *self = next;
        let nan =
            LossTerms { demo_cost: f64::NAN, log_partition: f64::NAN, lcr: f64::NAN, mono: f64::NAN, total: f64::NAN };
        Ok(IocReport {
            first: first.unwrap_or(nan),
            last: last.unwrap_or(nan),
            steps: config.steps,
            seconds: start.elapsed().as_secs_f64(),
        })
    }
}

/// The index sets minibatches are drawn from: `(demos, samples)` per partition function.
fn minibatch_groups(
    partition: Partition,
    demos: &[IocTrajectory],
    samples: &[IocTrajectory],
) -> Result<Vec<(Vec<usize>, Vec<usize>)>> {
    match partition {
        Partition::Pooled => Ok(vec![((0..demos.len()).collect(), (0..samples.len()).collect())]),
        Partition::PerCondition => {
            let mut conditions: Vec<usize> = samples.iter().filter_map(|t| t.condition).collect();
            conditions.sort_unstable();
            conditions.dedup();
            let of = |v: &[IocTrajectory], m: usize| -> Vec<usize> {
                v.iter().enumerate().filter(|(_, t)| t.condition == Some(m)).map(|(i, _)| i).collect()
            };
            let groups: Vec<(Vec<usize>, Vec<usize>)> =
                conditions.iter().map(|&m| (of(demos, m), of(samples, m))).filter(|g| !g.0.is_empty()).collect();
            if groups.is_empty() {
                return Err(Error::TooFewSamples {
                    what: format!(
                        "per-condition partition functions: a condition with both demos and samples (samples on \
                         conditions {conditions:?})"
                    ),
                    got: 0,
                    need: 1,
                });
            }
            Ok(groups)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::neural::{CostInit, NeuralCostConfig};

    fn setup() -> (Ioc, Vec<IocTrajectory>, Vec<IocTrajectory>) {
        let c = NeuralCostConfig { hidden: vec![6], features: 3, action_weight: 0.1, init: CostInit::Identity };
        let ioc = Ioc::new(NeuralCostParams::init(&c, 2, 1).unwrap());
        let traj = |k: usize, log_q: f64| IocTrajectory {
            condition: Some(k % 2),
            states: (0..10).map(|i| ((i + k) % 5) as f64 * 0.2 - 0.4).collect(),
            action_cost: 0.3,
            log_q,
        };
        (ioc, vec![traj(0, -2.0), traj(1, -1.0)], vec![traj(2, -4.0), traj(3, -3.0), traj(4, -6.0)])
    }

    #[test]
    fn an_update_lowers_the_full_batch_loss_and_is_reproducible() {
        let (mut ioc, d, s) = setup();
        let config = IocConfig { steps: 100, demo_batch: 2, sample_batch: 3, ..IocConfig::default() };
        let reg = config.regularization;
        let dr: Vec<&IocTrajectory> = d.iter().collect();
        let sr: Vec<&IocTrajectory> = s.iter().collect();
        let before = objective::loss_reference(&ioc.params, &dr, &sr, 5, &reg).unwrap().total;
        let mut again = ioc.clone();
        ioc.update(&config, &d, &s, 5, 7, 0).unwrap();
        let after = objective::loss_reference(&ioc.params, &dr, &sr, 5, &reg).unwrap().total;
        assert!(after < before - 1e-3, "{before} → {after}");
        assert_eq!(ioc.adam.t, 100);
        // Same seed, same θ: bit for bit.
        again.update(&config, &d, &s, 5, 7, 0).unwrap();
        assert_eq!(again, ioc);
    }

    #[test]
    fn per_condition_minibatches_keep_to_one_condition() {
        let (_, d, s) = setup();
        let with = |v: &[IocTrajectory], c: &[Option<usize>]| -> Vec<IocTrajectory> {
            v.iter().zip(c).map(|(t, &c)| IocTrajectory { condition: c, ..t.clone() }).collect()
        };
        let demos = with(&[d[0].clone(), d[1].clone(), d[0].clone()], &[Some(0), Some(1), None]);
        let samples = with(&s, &[Some(1), Some(0), Some(2)]);
        let g = minibatch_groups(Partition::PerCondition, &demos, &samples).unwrap();
        // Condition 2 has no demos and the third demo no condition: neither takes part.
        assert_eq!(g, vec![(vec![0], vec![1]), (vec![1], vec![0])]);
        assert_eq!(
            minibatch_groups(Partition::Pooled, &demos, &samples).unwrap(),
            vec![(vec![0, 1, 2], vec![0, 1, 2])]
        );
        let orphans = with(&d, &[None, Some(7)]);
        let e = minibatch_groups(Partition::PerCondition, &orphans, &samples).unwrap_err().to_string();
        assert!(e.contains("per-condition partition functions"), "{e}");
        // An update on per-condition minibatches runs and is reproducible.
        let config = IocConfig { steps: 20, partition: Partition::PerCondition, ..IocConfig::default() };
        let (mut a, _, _) = setup();
        let mut b = a.clone();
        a.update(&config, &demos, &samples, 5, 3, 0).unwrap();
        b.update(&config, &demos, &samples, 5, 3, 0).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.params, setup().0.params);
    }

    #[test]
    fn a_nan_stops_the_update_naming_the_term_and_the_step_and_changes_nothing() {
        let (mut ioc, mut d, s) = setup();
        d[1].action_cost = f64::NAN;
        let before = ioc.clone();
        let config = IocConfig { steps: 5, ..IocConfig::default() };
        let e = ioc.update(&config, &d, &s, 5, 0, 3).unwrap_err().to_string();
        assert!(e.contains("IOC loss demo cost term") && e.contains("GCL iteration 3, IOC step 0"), "{e}");
        assert_eq!(ioc, before);
    }
}
