//! Order statistics shared by every stage's reports.

use serde::{Deserialize, Serialize};

/// The `q`-quantile (0..1) of sorted values by the nearest rank `round((n - 1) q)`; NaN when empty.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    sorted[i]
}

/// Sorts `v` (NaN last) and returns it.
pub fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

/// The median of `v` (nearest rank); NaN when empty.
pub fn median(v: Vec<f64>) -> f64 {
    quantile_sorted(&sorted(v), 0.5)
}

/// The mean of `v`; NaN when empty.
pub fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// A 95 % moving-block bootstrap interval of the mean of `v` (a series whose neighbours are
/// correlated): each resample joins blocks of `block` consecutive values starting at random
/// positions until it has `v.len()` values; the interval is the 2.5 and 97.5 percentiles of the
/// resampled means. Deterministic for a seed; `(NaN, NaN)` when `v` is empty.
pub fn block_bootstrap_mean(v: &[f64], block: usize, resamples: usize, seed: u64) -> (f64, f64) {
    let n = v.len();
    if n == 0 || resamples == 0 {
        return (f64::NAN, f64::NAN);
    }
    let block = block.clamp(1, n);
    let starts = n - block + 1;
    // splitmix64: a small fixed generator, so the interval does not change with a crate version.
    let mut state = seed;
    let mut next = || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let mut means = Vec::with_capacity(resamples);
    for _ in 0..resamples {
        let (mut sum, mut k) = (0.0, 0);
        while k < n {
            let s = (next() % starts as u64) as usize;
            for x in &v[s..(s + block).min(s + n - k)] {
                sum += x;
                k += 1;
            }
        }
        means.push(sum / n as f64);
    }
    let m = sorted(means);
    (quantile_sorted(&m, 0.025), quantile_sorted(&m, 0.975))
}

/// Median, 95th percentile and maximum of a set of errors.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub median: f64,
    pub p95: f64,
    pub max: f64,
}

impl Stats {
    /// The statistics of `v`; all zero when `v` is empty (no error measured).
    pub fn of(v: Vec<f64>) -> Stats {
        if v.is_empty() {
            return Stats::default();
        }
        let s = sorted(v);
        Stats {
            median: quantile_sorted(&s, 0.5),
            p95: quantile_sorted(&s, 0.95),
            max: s[s.len() - 1],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_quantiles() {
        let s = Stats::of((1..=21).rev().map(f64::from).collect());
        assert_eq!(s.median, 11.0);
        assert_eq!(s.p95, 20.0);
        assert_eq!(s.max, 21.0);
        assert_eq!(Stats::of(Vec::new()), Stats::default());
        assert!(median(Vec::new()).is_nan());
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
    }

    /// A constant series has a zero-width interval at its value; an alternating series with
    /// blocks of two (each block sums to the mean) too; a noisy one brackets its mean, and the
    /// result is the same for the same seed.
    #[test]
    fn block_bootstrap_by_hand() {
        let close = |(lo, hi): (f64, f64), v: f64| (lo - v).abs() < 1e-12 && (hi - v).abs() < 1e-12;
        assert!(close(block_bootstrap_mean(&[0.3; 40], 5, 200, 1), 0.3));
        let alt: Vec<f64> = (0..40)
            .map(|i| if i % 2 == 0 { 1.0 } else { 0.0 })
            .collect();
        assert!(
            close(block_bootstrap_mean(&alt, 40, 100, 1), 0.5),
            "one block of all values"
        );
        let noisy: Vec<f64> = (0..200).map(|i| ((i * 37 % 101) as f64) / 100.0).collect();
        let m = mean(&noisy);
        let (lo, hi) = block_bootstrap_mean(&noisy, 10, 1000, 7);
        assert!(lo < m && m < hi && hi - lo < 0.2, "{lo} {m} {hi}");
        assert_eq!(block_bootstrap_mean(&noisy, 10, 1000, 7), (lo, hi));
        assert!(block_bootstrap_mean(&[], 10, 10, 1).0.is_nan());
    }
}
