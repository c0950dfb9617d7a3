//! Statistics over seeds, for the claims the experiments make: mean, standard deviation, the
//! 95% confidence interval of a mean (Student's t), and the paired comparison of two methods run
//! on the same seeds.
//!
//! A learning claim here rests on a handful of seeds (4 by default); with so few, the normal
//! approximation would understate the interval by a factor of 1.6, hence the t quantiles.

use serde::Serialize;

/// The 0.975 quantile of Student's t with `df` degrees of freedom (two-sided 95%).
pub fn t_975(df: usize) -> f64 {
    // Table values for df = 1..30 (to 3 decimals); beyond, the Cornish-Fisher series in 1/df,
    // within 1e-4 of the exact quantile there.
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::INFINITY,
        d if d <= 30 => T[d - 1],
        d => {
            let (z, n) = (1.959_964f64, d as f64);
            z + (z.powi(3) + z) / (4.0 * n) + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * n * n)
        }
    }
}

/// Mean, sample standard deviation and 95% interval of the finite values of a sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Summary {
    /// Finite values used.
    pub n: usize,
    /// Their mean (NaN when none).
    pub mean: f64,
    /// Their sample standard deviation (0 for one value).
    pub sd: f64,
    /// The 95% confidence interval of the mean (infinite for one value).
    pub ci95: [f64; 2],
}

impl Summary {
    /// Of `values`, skipping the non-finite ones (a run that produced no metric).
    pub fn of(values: &[f64]) -> Summary {
        let f: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        let n = f.len();
        if n == 0 {
            return Summary { n, mean: f64::NAN, sd: f64::NAN, ci95: [f64::NAN; 2] };
        }
        let mean = f.iter().sum::<f64>() / n as f64;
        let sd = if n > 1 { (f.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt() } else { 0.0 };
        let half = if n > 1 { t_975(n - 1) * sd / (n as f64).sqrt() } else { f64::INFINITY };
        Summary { n, mean, sd, ci95: [mean - half, mean + half] }
    }

    /// The interval lies wholly below `x`.
    pub fn below(&self, x: f64) -> bool {
        self.ci95[1] < x
    }

    /// The interval lies wholly above `x`.
    pub fn above(&self, x: f64) -> bool {
        self.ci95[0] > x
    }
}

/// `a − b` seed by seed over the seeds both have a finite value for (`a[i]` and `b[i]` from
/// seed i): the paired comparison, whose interval is narrower than two separate ones when the
/// seeds' difficulty is shared.
pub fn paired_difference(a: &[f64], b: &[f64]) -> Summary {
    let d: Vec<f64> = a.iter().zip(b).filter(|(x, y)| x.is_finite() && y.is_finite()).map(|(x, y)| x - y).collect();
    Summary::of(&d)
}

/// `a[i] / b[i]` seed by seed, as [`paired_difference`].
pub fn paired_ratio(a: &[f64], b: &[f64]) -> Summary {
    let r: Vec<f64> =
        a.iter().zip(b).filter(|(x, y)| x.is_finite() && y.is_finite() && **y != 0.0).map(|(x, y)| x / y).collect();
    Summary::of(&r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_quantiles_match_the_table_and_approach_the_normal() {
        assert_eq!(t_975(3), 3.182);
        assert!((t_975(31) - 2.0395).abs() < 2e-4 && (t_975(120) - 1.9799).abs() < 2e-4);
        assert!((t_975(100_000) - 1.960).abs() < 1e-3 && t_975(0).is_infinite());
        // Decreasing in df.
        assert!((1..200).all(|d| t_975(d + 1) < t_975(d)));
    }

    #[test]
    fn summary_of_a_hand_computed_sample() {
        // 1, 2, 3, 6: mean 3, sd √(14/3), half-width 3.182 · sd / 2.
        let s = Summary::of(&[1.0, 2.0, 3.0, 6.0, f64::NAN]);
        let sd = (14.0f64 / 3.0).sqrt();
        assert_eq!(s.n, 4);
        assert!((s.mean - 3.0).abs() < 1e-12 && (s.sd - sd).abs() < 1e-12);
        let half = 3.182 * sd / 2.0;
        assert!((s.ci95[0] - (3.0 - half)).abs() < 1e-12 && (s.ci95[1] - (3.0 + half)).abs() < 1e-12);
        assert!(s.below(6.5) && !s.below(5.0) && s.above(-0.5) && !s.above(1.0));
        let one = Summary::of(&[2.0]);
        assert!(one.ci95[1].is_infinite() && !one.below(1e9), "one seed proves nothing");
        assert!(Summary::of(&[]).mean.is_nan());
    }

    #[test]
    fn pairing_removes_the_shared_seed_effect() {
        // b = a + 1 exactly: unpaired intervals overlap, the paired one is the point −1.
        let a = [1.0, 5.0, 9.0, 2.0];
        let b = [2.0, 6.0, 10.0, 3.0];
        let d = paired_difference(&a, &b);
        assert!((d.mean + 1.0).abs() < 1e-12 && d.sd < 1e-12 && d.below(0.0));
        assert!(!Summary::of(&a).below(Summary::of(&b).ci95[0]));
        let r = paired_ratio(&[2.0, 3.0, f64::NAN], &[1.0, 1.5, 1.0]);
        assert_eq!(r.n, 2);
        assert!((r.mean - 2.0).abs() < 1e-12);
    }
}
