//! Summaries of repeated runs for the pre-training study: mean, sample standard deviation and
//! a 95% percentile-bootstrap interval of a metric over seeds, and the same of paired
//! differences (the runs of two arms share their seed's data and chains, so arm A minus arm B
//! is taken seed by seed).

use gr1_sim::SimRng;
use serde::{Deserialize, Serialize};

/// Bootstrap resamples per interval.
pub const RESAMPLES: usize = 10_000;

/// A metric over `n` runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Runs.
    pub n: usize,
    /// Their mean.
    pub mean: f64,
    /// Sample standard deviation (n - 1; 0 for one run).
    pub std: f64,
    /// Lower end of the 95% percentile-bootstrap interval of the mean.
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
}

impl Summary {
    /// Whether the interval lies wholly above or wholly below zero.
    pub fn excludes_zero(&self) -> bool {
        self.lo > 0.0 || self.hi < 0.0
    }
}

/// Mean, standard deviation and the 95% bootstrap interval of `values`, resampled with `seed`
/// (the same values and seed, the same interval). `None` for no values.
pub fn summarize(values: &[f64], seed: u64) -> Option<Summary> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let std = if n > 1 {
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    let mut rng = SimRng::new(seed);
    let mut means: Vec<f64> = (0..RESAMPLES)
        .map(|_| (0..n).map(|_| values[rng.below(n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * RESAMPLES as f64) as usize).min(RESAMPLES - 1)];
    Some(Summary {
        n,
        mean,
        std,
        lo: at(0.025),
        hi: at(0.975),
    })
}

/// [`summarize`] of the differences `a[i] - b[i]` of runs paired by seed. `None` when the
/// lengths differ or there are none.
pub fn paired(a: &[f64], b: &[f64], seed: u64) -> Option<Summary> {
    if a.len() != b.len() {
        return None;
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    summarize(&d, seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summaries_of_known_values() {
        let s = summarize(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0], 1).unwrap();
        assert_eq!(s.n, 8);
        assert!((s.mean - 5.0).abs() < 1e-12);
        assert!((s.std - (32.0f64 / 7.0).sqrt()).abs() < 1e-12);
        assert!(s.lo < s.mean && s.mean < s.hi, "{s:?}");
        // The bootstrap interval of a mean of 8 is about 2 standard errors each side.
        let se = s.std / 8f64.sqrt();
        assert!(
            (s.hi - s.lo) > 2.5 * se && (s.hi - s.lo) < 5.0 * se,
            "{s:?}"
        );
        assert_eq!(
            summarize(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0], 1),
            Some(s)
        );
        // One value, or equal values: no spread.
        let one = summarize(&[3.5], 0).unwrap();
        assert_eq!((one.std, one.lo, one.hi), (0.0, 3.5, 3.5));
        assert_eq!(summarize(&[], 0), None);
    }

    #[test]
    fn paired_differences_see_what_unpaired_spreads_hide() {
        // Seeds differ a lot; arm A beats arm B by about 0.1 on every seed.
        let b = [1.0, 2.5, 1.7, 3.1, 2.2];
        let a: Vec<f64> = b
            .iter()
            .zip([0.12, 0.08, 0.1, 0.11, 0.09])
            .map(|(x, d)| x + d)
            .collect();
        let (sa, sb) = (summarize(&a, 7).unwrap(), summarize(&b, 7).unwrap());
        assert!(sa.lo < sb.hi, "the arms' own intervals overlap");
        let d = paired(&a, &b, 7).unwrap();
        assert!(d.excludes_zero() && d.lo > 0.07 && d.hi < 0.13, "{d:?}");
        // No effect: the interval holds zero.
        let noise: Vec<f64> = b
            .iter()
            .zip([0.1, -0.1, 0.05, -0.05, 0.0])
            .map(|(x, d)| x + d)
            .collect();
        let same = paired(&noise, &b, 7).unwrap();
        assert!(!same.excludes_zero());
        assert_eq!(paired(&a, &b[..4], 0), None);
    }
}
