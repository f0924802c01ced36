//! Paired comparison of two predictors over the agents both scored, with a bootstrap
//! interval: how far a difference measured on a few dozen real agents can be trusted.
//!
//! A quality gate such as "within 5 % of the baseline's minFDE6" is a ratio of two means
//! over the same agents. On a small real set one agent can move it by several percent,
//! so [`compare`] gives, beside the ratio, a percentile bootstrap interval: the agents are
//! drawn with replacement `draws` times (the same draw for both predictors, so the pairing
//! stays), the statistic is recomputed on each draw, and the interval holds the central
//! `level` share of the draws. The draws come from a fixed seed: the same scores give the
//! same interval.
//!
//! ```
//! use lamp_metrics::paired::{PairedScore, compare};
//!
//! // The second predictor's error is 10 % above the first's on every agent.
//! let first: Vec<PairedScore> = (1..=20)
//!     .map(|i| PairedScore { min_fde: i as f64, fr: Some(1.0), dwf: Some(10.0) })
//!     .collect();
//! let second: Vec<PairedScore> = first
//!     .iter()
//!     .map(|s| PairedScore { min_fde: s.min_fde * 1.1, ..*s })
//!     .collect();
//! let c = compare(&first, &second, 0.9, 2000, 7).unwrap();
//! assert!((c.min_fde_ratio.estimate - 1.1).abs() < 1e-12);
//! assert!((c.min_fde_ratio.low - 1.1).abs() < 1e-9 && (c.min_fde_ratio.high - 1.1).abs() < 1e-9);
//! ```

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Draws of the bootstrap that `lampd eval` uses.
pub const DEFAULT_DRAWS: usize = 2000;

/// Central share of the draws that `lampd eval`'s interval holds.
pub const DEFAULT_LEVEL: f64 = 0.9;

/// Seed of `lampd eval`'s draws.
pub const DEFAULT_SEED: u64 = 0x9a1e_d0b5;

/// What one predictor scored on one agent, for a paired comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairedScore {
    /// minFDE6, metres.
    pub min_fde: f64,
    /// FR of the agent's modes (share feasible), where a map judged them.
    pub fr: Option<f64>,
    /// DwF, where a map judged the modes.
    pub dwf: Option<f64>,
}

/// A statistic and its bootstrap interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// The statistic on all the agents.
    pub estimate: f64,
    /// Lower end of the interval.
    pub low: f64,
    /// Upper end of the interval.
    pub high: f64,
}

/// The second predictor against the first over the same agents: the three figures of a
/// quality gate, each with its interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// Agents compared.
    pub agents: usize,
    /// Mean minFDE6 of the second over the first's.
    pub min_fde_ratio: Interval,
    /// Mean FR of the second minus the first's (agents judged by a map for both).
    pub fr_difference: Option<Interval>,
    /// Mean DwF of the second over the first's (the same agents).
    pub dwf_ratio: Option<Interval>,
    /// Central share of the draws each interval holds.
    pub level: f64,
    /// Bootstrap draws.
    pub draws: usize,
}

/// One line of `lampd eval`'s paired table (and of its JSON's `paired` list): a
/// predictor against the first one evaluated, over one subset of the agents both scored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedRow {
    /// The predictor compared.
    pub predictor: String,
    /// The predictor it is compared with (the first evaluated).
    pub baseline: String,
    /// The agents compared.
    pub subset: crate::Subset,
    /// Within the subset, the band of future travel compared (a
    /// [`crate::TravelBucket::name`]); absent for the whole subset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bucket: Option<String>,
    /// The comparison.
    #[serde(flatten)]
    pub comparison: Comparison,
}

/// Why two predictors' scores cannot be compared.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PairedError {
    /// The two score lists are not over the same agents.
    #[error("the scores are not paired: {first} agents against {second}")]
    NotPaired {
        /// Agents of the first list.
        first: usize,
        /// Agents of the second.
        second: usize,
    },
    /// Too few agents for an interval.
    #[error("{agents} agents: a paired comparison needs at least 2")]
    TooFewAgents {
        /// Agents given.
        agents: usize,
    },
    /// The first predictor's mean minFDE6 is zero (or a score is not finite): no ratio.
    #[error("the first predictor's minFDE6 scores sum to {sum}: no ratio")]
    NoRatio {
        /// Their sum.
        sum: f64,
    },
    /// `level` is not in (0, 1) or `draws` is 0.
    #[error("a bootstrap of {draws} draws at level {level}: needs draws >= 1 and 0 < level < 1")]
    BadBootstrap {
        /// Draws asked for.
        draws: usize,
        /// Level asked for.
        level: f64,
    },
}

/// Compares `second` with `first` (`first[i]` and `second[i]` the same agent): minFDE6
/// ratio, FR difference and DwF ratio, each with a percentile bootstrap interval holding
/// the central `level` of `draws` draws of the agents (seeded by `seed`). FR and DwF use
/// the agents judged by a map for both and are `None` without two of them (or, for the
/// DwF ratio, where the first's DwF sums to zero).
pub fn compare(
    first: &[PairedScore],
    second: &[PairedScore],
    level: f64,
    draws: usize,
    seed: u64,
) -> Result<Comparison, PairedError> {
    if first.len() != second.len() {
        return Err(PairedError::NotPaired {
            first: first.len(),
            second: second.len(),
        });
    }
    if first.len() < 2 {
        return Err(PairedError::TooFewAgents {
            agents: first.len(),
        });
    }
    if draws == 0 || !(level > 0.0 && level < 1.0) {
        return Err(PairedError::BadBootstrap { draws, level });
    }
    let fde: Vec<(f64, f64)> = first
        .iter()
        .zip(second)
        .map(|(a, b)| (a.min_fde, b.min_fde))
        .collect();
    let sum: f64 = fde.iter().map(|p| p.0).sum();
    if !(sum > 0.0 && sum.is_finite() && fde.iter().all(|p| p.1.is_finite())) {
        return Err(PairedError::NoRatio { sum });
    }
    let judged = |get: fn(&PairedScore) -> Option<f64>| -> Vec<(f64, f64)> {
        first
            .iter()
            .zip(second)
            .filter_map(|(a, b)| Some((get(a)?, get(b)?)))
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .collect()
    };
    let fr = judged(|s| s.fr);
    let dwf = judged(|s| s.dwf);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let min_fde_ratio = bootstrap(&fde, ratio_of_means, level, draws, &mut rng);
    let fr_difference = (fr.len() >= 2)
        .then(|| bootstrap(&fr, difference_of_means, level, draws, &mut rng))
        .filter(|i| i.estimate.is_finite());
    let dwf_ratio = (dwf.len() >= 2 && dwf.iter().map(|p| p.0).sum::<f64>() > 0.0)
        .then(|| bootstrap(&dwf, ratio_of_means, level, draws, &mut rng));
    Ok(Comparison {
        agents: first.len(),
        min_fde_ratio,
        fr_difference,
        dwf_ratio,
        level,
        draws,
    })
}

/// Mean of the second values over the mean of the first (NaN where the first sum to 0).
fn ratio_of_means(pairs: &mut dyn Iterator<Item = (f64, f64)>) -> f64 {
    let (a, b) = pairs.fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
    if a > 0.0 { b / a } else { f64::NAN }
}

/// Mean of the second values minus the mean of the first.
fn difference_of_means(pairs: &mut dyn Iterator<Item = (f64, f64)>) -> f64 {
    let (n, d) = pairs.fold((0usize, 0.0), |(n, d), (x, y)| (n + 1, d + (y - x)));
    if n > 0 { d / n as f64 } else { f64::NAN }
}

/// The statistic on `pairs` and its percentile interval over `draws` resamples; draws
/// where the statistic is not finite (a resample of zero errors) are left out.
fn bootstrap(
    pairs: &[(f64, f64)],
    statistic: fn(&mut dyn Iterator<Item = (f64, f64)>) -> f64,
    level: f64,
    draws: usize,
    rng: &mut ChaCha8Rng,
) -> Interval {
    let n = pairs.len();
    let estimate = statistic(&mut pairs.iter().copied());
    let mut values: Vec<f64> = (0..draws)
        .map(|_| statistic(&mut (0..n).map(|_| pairs[rng.random_range(0..n)])))
        .filter(|v| v.is_finite())
        .collect();
    if values.is_empty() {
        return Interval {
            estimate,
            low: estimate,
            high: estimate,
        };
    }
    values.sort_by(f64::total_cmp);
    let tail = (1.0 - level) / 2.0;
    let at = |q: f64| {
        let i = (q * (values.len() - 1) as f64).round() as usize;
        values[i.min(values.len() - 1)]
    };
    Interval {
        estimate,
        low: at(tail),
        high: at(1.0 - tail),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scores(fde: &[f64]) -> Vec<PairedScore> {
        fde.iter()
            .map(|&f| PairedScore {
                min_fde: f,
                fr: Some(1.0),
                dwf: Some(10.0),
            })
            .collect()
    }

    #[test]
    fn identical_predictors_compare_as_one_with_no_spread() {
        let a = scores(&[1.0, 2.0, 5.0, 0.5]);
        let c = compare(&a, &a, 0.9, 500, 1).unwrap();
        for i in [
            c.min_fde_ratio,
            c.fr_difference.unwrap(),
            c.dwf_ratio.unwrap(),
        ] {
            assert_eq!(i.low, i.estimate);
            assert_eq!(i.high, i.estimate);
        }
        assert_eq!(c.min_fde_ratio.estimate, 1.0);
        assert_eq!(c.fr_difference.unwrap().estimate, 0.0);
        assert_eq!(c.agents, 4);
    }

    #[test]
    fn one_outlier_agent_widens_the_interval_around_the_ratio() {
        // 24 agents alike, one where the second predictor is 10 m worse.
        let a = scores(&[2.0; 25]);
        let mut fde = vec![2.0; 25];
        fde[7] = 12.0;
        let b = scores(&fde);
        let c = compare(&a, &b, 0.9, 2000, 3).unwrap();
        let r = c.min_fde_ratio;
        assert!((r.estimate - 60.0 / 50.0).abs() < 1e-12);
        // The interval reaches 1 (draws without the outlier) and goes above the
        // estimate (draws with it twice or more).
        assert_eq!(r.low, 1.0);
        assert!(r.high > r.estimate, "{r:?}");
        assert!(r.low <= r.estimate && r.estimate <= r.high);
    }

    #[test]
    fn the_same_seed_gives_the_same_interval_and_another_seed_may_not() {
        let a = scores(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let b = scores(&[1.5, 1.0, 3.5, 6.0, 4.0, 7.0]);
        let x = compare(&a, &b, 0.9, 1000, 11).unwrap();
        let y = compare(&a, &b, 0.9, 1000, 11).unwrap();
        assert_eq!(x, y);
        let z = compare(&a, &b, 0.9, 1000, 12).unwrap();
        assert_eq!(x.min_fde_ratio.estimate, z.min_fde_ratio.estimate);
    }

    #[test]
    fn fr_and_dwf_use_the_agents_judged_for_both() {
        let mut a = scores(&[1.0, 1.0, 1.0]);
        let mut b = scores(&[1.0, 1.0, 1.0]);
        a[0].fr = None;
        b[1].fr = Some(0.5);
        b[2].fr = Some(0.5);
        a[0].dwf = None;
        a[1].dwf = None;
        let c = compare(&a, &b, 0.9, 200, 5).unwrap();
        assert_eq!(c.fr_difference.unwrap().estimate, -0.5);
        // DwF judged for both on one agent only: no ratio.
        assert_eq!(c.dwf_ratio, None);
    }

    #[test]
    fn unusable_inputs_are_refused_with_what_was_wrong() {
        let a = scores(&[1.0, 2.0]);
        assert_eq!(
            compare(&a, &a[..1], 0.9, 10, 1),
            Err(PairedError::NotPaired {
                first: 2,
                second: 1
            })
        );
        assert_eq!(
            compare(&a[..1], &a[..1], 0.9, 10, 1),
            Err(PairedError::TooFewAgents { agents: 1 })
        );
        let zero = scores(&[0.0, 0.0]);
        assert_eq!(
            compare(&zero, &a, 0.9, 10, 1),
            Err(PairedError::NoRatio { sum: 0.0 })
        );
        assert!(matches!(
            compare(&a, &a, 1.0, 10, 1),
            Err(PairedError::BadBootstrap { .. })
        ));
        assert!(matches!(
            compare(&a, &a, 0.9, 0, 1),
            Err(PairedError::BadBootstrap { .. })
        ));
        let nan = scores(&[f64::NAN, 1.0]);
        assert!(matches!(
            compare(&a, &nan, 0.9, 10, 1),
            Err(PairedError::NoRatio { .. })
        ));
    }
}
