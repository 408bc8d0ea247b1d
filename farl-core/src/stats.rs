//! Summary statistics of repeated measurements: seeds of a benchmark cell, episodes of an
//! evaluation.

use serde::{Deserialize, Serialize};

/// Mean and sample standard deviation (n − 1 in the denominator, as the paper's "mean ± std over
/// three seeds"; 0 for a single value).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Arithmetic mean.
    pub mean: f64,
    /// Sample standard deviation.
    pub std: f64,
    /// Number of values.
    pub n: usize,
}

impl Stats {
    /// Statistics of `values`; `None` when empty.
    pub fn of(values: &[f64]) -> Option<Self> {
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let std = if n > 1 {
            let ss: f64 = values.iter().map(|v| (v - mean).powi(2)).sum();
            (ss / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        Some(Self { mean, std, n })
    }

    /// Half-width of the two-sided 95% confidence interval of the mean (Student's t with
    /// n − 1 degrees of freedom); infinite for a single value.
    pub fn ci95(&self) -> f64 {
        match self.n {
            0 | 1 => f64::INFINITY,
            n => t_975(n - 1) * self.std / (n as f64).sqrt(),
        }
    }

    /// The ratio of the means `self.mean / other.mean` and its 95% interval `[ratio, low,
    /// high]`: the delta method on the log scale, var(ln x̄) ≈ s² / (n x̄²), with Student's t
    /// at the smaller sample's n − 1 degrees of freedom. `None` when either mean is not
    /// positive or either sample holds a single value.
    pub fn ratio_ci95(&self, other: &Stats) -> Option<[f64; 3]> {
        if self.mean <= 0.0 || other.mean <= 0.0 || self.n < 2 || other.n < 2 {
            return None;
        }
        let rel_var = |s: &Stats| s.std * s.std / (s.n as f64 * s.mean * s.mean);
        let se = (rel_var(self) + rel_var(other)).sqrt();
        let half = t_975(self.n.min(other.n) - 1) * se;
        let ratio = self.mean / other.mean;
        Some([ratio, ratio * (-half).exp(), ratio * half.exp()])
    }
}

/// The 97.5% quantile of Student's t with `df` degrees of freedom (df ≥ 1).
fn t_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::INFINITY,
        1..=30 => TABLE[df - 1],
        31..=60 => 2.042 - (df - 30) as f64 * (2.042 - 2.000) / 30.0,
        61..=120 => 2.000 - (df - 60) as f64 * (2.000 - 1.980) / 60.0,
        _ => 1.960,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ci95_follows_students_t() {
        // Three values 1, 2, 3: std 1, t(2) = 4.303, half-width 4.303 / √3.
        let s = Stats::of(&[1.0, 2.0, 3.0]).unwrap();
        assert!((s.ci95() - 4.303 / 3f64.sqrt()).abs() < 1e-9);
        // Large samples approach the normal quantile.
        let many: Vec<f64> = (0..1000).map(|i| (i % 2) as f64).collect();
        let s = Stats::of(&many).unwrap();
        assert!((s.ci95() - 1.96 * s.std / 1000f64.sqrt()).abs() < 1e-9);
        assert!(Stats::of(&[5.0]).unwrap().ci95().is_infinite());
    }

    #[test]
    fn ratio_interval_is_symmetric_on_the_log_scale_and_widens_with_spread() {
        let a = Stats::of(&[20.0, 30.0, 40.0]).unwrap();
        let b = Stats::of(&[50.0, 60.0, 70.0]).unwrap();
        let [r, lo, hi] = a.ratio_ci95(&b).unwrap();
        assert!((r - 0.5).abs() < 1e-12);
        assert!(lo < r && r < hi);
        assert!(((r / lo).ln() - (hi / r).ln()).abs() < 1e-9);
        // se² = 10²/(3·30²) + 10²/(3·60²); half-width t(2)·se on the log scale.
        let se = (100.0 / 2700.0 + 100.0 / 10800.0f64).sqrt();
        assert!(((hi / r).ln() - 4.303 * se).abs() < 1e-9);
        let tight = Stats::of(&[29.0, 30.0, 31.0]).unwrap();
        let [_, tlo, thi] = tight.ratio_ci95(&b).unwrap();
        assert!(thi - tlo < hi - lo);
        let zero = Stats::of(&[0.0, 0.0]).unwrap();
        assert!(
            zero.ratio_ci95(&b).is_none() && a.ratio_ci95(&Stats::of(&[1.0]).unwrap()).is_none()
        );
    }
}
