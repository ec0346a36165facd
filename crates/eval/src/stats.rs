//! Confidence intervals for benchmark means: the percentile bootstrap over routes (or clips),
//! seeded so that a report is reproducible, and its paired form for the difference of two
//! drivers on the same routes (DESIGN.md §7).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Bootstrap resamples behind every interval.
pub const RESAMPLES: usize = 2000;

/// The 95% percentile-bootstrap interval of the mean of `values` (`[NaN, NaN]` when empty).
pub fn bootstrap_mean_ci(values: &[f64], resamples: usize, seed: u64) -> [f64; 2] {
    if values.is_empty() || resamples == 0 {
        return [f64::NAN, f64::NAN];
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xb007_57ab);
    let n = values.len();
    let mut means: Vec<f64> =
        (0..resamples).map(|_| (0..n).map(|_| values[rng.random_range(0..n)]).sum::<f64>() / n as f64).collect();
    means.sort_by(f64::total_cmp);
    [quantile(&means, 0.025), quantile(&means, 0.975)]
}

/// Linear-interpolated quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// The mean per-route difference `a − b` of two drivers on the same routes, with its 95%
/// bootstrap interval (routes resampled together, so the pairing is kept).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PairedDifference {
    pub routes: usize,
    pub mean: f64,
    pub ci95: [f64; 2],
}

pub fn paired_difference(a: &[f64], b: &[f64], resamples: usize, seed: u64) -> PairedDifference {
    let diffs: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let mean = if diffs.is_empty() { f64::NAN } else { diffs.iter().sum::<f64>() / diffs.len() as f64 };
    PairedDifference { routes: diffs.len(), mean, ci95: bootstrap_mean_ci(&diffs, resamples, seed) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_constant_has_a_point_interval_and_a_spread_sample_a_wide_one() {
        assert_eq!(bootstrap_mean_ci(&[0.5; 40], 500, 0), [0.5, 0.5]);
        let spread: Vec<f64> = (0..100).map(|i| (i % 2) as f64).collect();
        let [lo, hi] = bootstrap_mean_ci(&spread, 2000, 1);
        // The mean 0.5 with σ/√n = 0.05: the interval is about ±0.1.
        assert!(lo < 0.5 && hi > 0.5 && (hi - lo - 0.196).abs() < 0.04, "[{lo}, {hi}]");
        assert!(bootstrap_mean_ci(&[], 100, 0)[0].is_nan());
    }

    #[test]
    fn pairing_removes_the_routes_shared_difficulty() {
        // Route difficulty varies a lot; the second driver is better by exactly 0.1 everywhere.
        let a: Vec<f64> = (0..50).map(|i| (i as f64 * 0.37).sin().abs() * 0.8).collect();
        let b: Vec<f64> = a.iter().map(|x| x + 0.1).collect();
        let d = paired_difference(&b, &a, 1000, 0);
        assert!((d.mean - 0.1).abs() < 1e-12 && (d.ci95[0] - 0.1).abs() < 1e-9 && (d.ci95[1] - 0.1).abs() < 1e-9);
        assert_eq!(d.routes, 50);
    }
}
