//! Adam (Kingma & Ba 2015) on a flat parameter vector.
//!
//! Kept here rather than taken from `burn::optim` because its whole state (two moment vectors
//! and the step count) then lives in our checkpoint as plain `f64`, so a resumed run continues
//! bit for bit; burn's optimizer keys its state by parameter ids that a reload renews.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Adam's hyperparameters (PyTorch's defaults but the learning rate, GPS's 1e-3).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    /// Step size α.
    pub learning_rate: f64,
    /// β₁.
    pub beta1: f64,
    /// β₂.
    pub beta2: f64,
    /// ε.
    pub epsilon: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig { learning_rate: 1e-3, beta1: 0.9, beta2: 0.999, epsilon: 1e-8 }
    }
}

impl AdamConfig {
    /// Checks the ranges: α > 0, β ∈ [0, 1), ε > 0.
    pub fn validate(&self) -> Result<()> {
        let ok = self.learning_rate > 0.0
            && self.learning_rate.is_finite()
            && (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2)
            && self.epsilon > 0.0
            && self.epsilon.is_finite();
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidArgument(format!(
                "Adam needs learning_rate > 0, beta1 and beta2 in [0, 1), epsilon > 0; got {self:?}"
            )))
        }
    }
}

/// Adam's state for a vector of `len` parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    /// First moments.
    pub m: Vec<f64>,
    /// Second moments.
    pub v: Vec<f64>,
    /// Steps taken.
    pub t: u64,
}

impl Adam {
    /// Zero moments.
    pub fn new(len: usize) -> Self {
        Adam { m: vec![0.0; len], v: vec![0.0; len], t: 0 }
    }

    /// One step `θ ← θ − α m̂ / (√v̂ + ε)` with bias-corrected moments.
    pub fn step(&mut self, config: &AdamConfig, theta: &mut [f64], grad: &[f64]) {
        self.t += 1;
        let (b1, b2) = (config.beta1, config.beta2);
        let c1 = 1.0 - b1.powf(self.t as f64);
        let c2 = 1.0 - b2.powf(self.t as f64);
        for i in 0..theta.len() {
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * grad[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * grad[i] * grad[i];
            theta[i] -= config.learning_rate * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + config.epsilon);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_each_parameter_by_the_learning_rate_against_the_gradient_sign() {
        // With bias correction, m̂ = g and v̂ = g², so the first step is −α·sign(g) (up to ε).
        let c = AdamConfig::default();
        let mut a = Adam::new(3);
        let mut th = vec![1.0, 2.0, 3.0];
        a.step(&c, &mut th, &[0.5, -4.0, 1e-3]);
        for (x, want) in th.iter().zip([1.0 - 1e-3, 2.0 + 1e-3, 3.0 - 1e-3]) {
            assert!((x - want).abs() < 1e-8, "{x} vs {want}");
        }
    }

    #[test]
    fn minimizes_a_quadratic() {
        let c = AdamConfig { learning_rate: 0.05, ..AdamConfig::default() };
        let mut a = Adam::new(2);
        let mut th = vec![3.0, -2.0];
        for _ in 0..2000 {
            let g = [2.0 * (th[0] - 1.0), 20.0 * (th[1] + 0.5)];
            a.step(&c, &mut th, &g);
        }
        assert!((th[0] - 1.0).abs() < 1e-3 && (th[1] + 0.5).abs() < 1e-3, "{th:?}");
    }
}
