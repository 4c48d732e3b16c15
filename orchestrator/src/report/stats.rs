//! Statistics over seeds, as Agarwal et al. (2021, "Deep RL at the Edge of the Statistical
//! Precipice") recommend reporting them: mean, median, interquartile mean, and percentile
//! bootstrap confidence intervals. One place for them: `orchestrator results` and the plot's
//! bands both use these.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;

/// Resamples of a bootstrap.
pub const RESAMPLES: usize = 10_000;

pub fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// Sample standard deviation (n − 1), NaN below two values.
pub fn std(xs: &[f64]) -> f64 {
    if xs.len() < 2 {
        return f64::NAN;
    }
    let m = mean(xs);
    (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (xs.len() - 1) as f64).sqrt()
}

fn sorted(xs: &[f64]) -> Vec<f64> {
    let mut s = xs.to_vec();
    s.sort_by(f64::total_cmp);
    s
}

pub fn median(xs: &[f64]) -> f64 {
    let s = sorted(xs);
    let n = s.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    }
}

/// Interquartile mean: the mean of the middle half, ⌊n/4⌋ values cut from each end (scipy's
/// `trim_mean(x, 0.25)`, which rliable uses).
pub fn iqm(xs: &[f64]) -> f64 {
    let s = sorted(xs);
    let cut = s.len() / 4;
    mean(&s[cut..s.len() - cut])
}

/// The 95% percentile bootstrap interval of `statistic` over `xs`: [`RESAMPLES`] resamples with
/// replacement from a fixed seed, so a table is reproducible. (NaN, NaN) for no values.
pub fn bootstrap_ci(xs: &[f64], statistic: fn(&[f64]) -> f64) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = Pcg64::seed_from_u64(0x0b00_7575);
    let mut sample = vec![0.0; xs.len()];
    let mut values: Vec<f64> = (0..RESAMPLES)
        .map(|_| {
            for s in sample.iter_mut() {
                *s = xs[rng.random_range(0..xs.len())];
            }
            statistic(&sample)
        })
        .collect();
    values.sort_by(f64::total_cmp);
    let at = |q: f64| values[((q * (RESAMPLES - 1) as f64).round() as usize).min(RESAMPLES - 1)];
    (at(0.025), at(0.975))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_summaries_agree_with_hand_computations() {
        let xs = [4.0, 1.0, 3.0, 2.0, 100.0, 5.0, 6.0, 7.0];
        assert_eq!(mean(&xs), 16.0);
        assert_eq!(median(&xs), 4.5);
        // Sorted 1 2 3 4 5 6 7 100; two cut from each end: 3 4 5 6.
        assert_eq!(iqm(&xs), 4.5);
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert!((std(&[1.0, 2.0, 3.0, 4.0]) - 1.290_994_448_7).abs() < 1e-9);
        assert!(std(&[1.0]).is_nan());
    }

    #[test]
    fn the_bootstrap_interval_covers_the_mean_and_narrows_with_more_seeds() {
        let few: Vec<f64> = (0..5).map(|i| i as f64).collect();
        let many: Vec<f64> = (0..80).map(|i| (i % 5) as f64).collect();
        let (lo, hi) = bootstrap_ci(&few, mean);
        assert!(lo < 2.0 && 2.0 < hi && lo >= 0.0 && hi <= 4.0, "{lo} {hi}");
        let (lo2, hi2) = bootstrap_ci(&many, mean);
        assert!(hi2 - lo2 < (hi - lo) / 2.0, "{lo2} {hi2} vs {lo} {hi}");
        // A constant sample has a point interval; the same input, the same interval.
        assert_eq!(bootstrap_ci(&[7.0; 6], iqm), (7.0, 7.0));
        assert_eq!(bootstrap_ci(&few, mean), (lo, hi));
    }
}
