//! The inputs of every metric: a forecast (six modes with probabilities) and the ground
//! truth of one scored agent, with their checks.

use lamp_shared::{FUTURE_STEPS, MODES};

/// One predicted trajectory: `FUTURE_STEPS` (x, y) points, world frame, metres; the
/// first point is 0.1 s after the current time.
pub type Trajectory = [[f32; 2]; FUTURE_STEPS];

/// The `MODES` trajectories of one forecast.
pub type Modes = [Trajectory; MODES];

/// Largest distance of the probability sum from 1 that is taken as "sums to 1"; a sum
/// further off is rescaled by [`normalised_probs`].
pub const PROB_SUM_TOLERANCE: f64 = 1e-4;

/// Why the metrics of one agent cannot be computed from its inputs.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    /// A predicted point is NaN or infinite.
    #[error("mode {mode} step {step} of the forecast is not finite")]
    NonFiniteMode {
        /// Which mode.
        mode: usize,
        /// Which future step (0-based).
        step: usize,
    },
    /// A mode probability is negative, NaN or infinite.
    #[error("probability of mode {mode} is {value}: it must be finite and not negative")]
    BadProbability {
        /// Which mode.
        mode: usize,
        /// The value given.
        value: f32,
    },
    /// The probabilities sum to 0, so they cannot be normalised.
    #[error("the mode probabilities sum to 0: they cannot be normalised")]
    ZeroProbabilitySum,
    /// The ground truth has no valid step, so nothing can be scored.
    #[error("the ground truth has no valid step")]
    NoValidGroundTruth,
    /// A ground-truth step marked valid holds a non-finite number.
    #[error("ground-truth step {step} is marked valid but is not finite")]
    NonFiniteGroundTruth {
        /// Which future step (0-based).
        step: usize,
    },
}

/// The ground-truth future of one scored agent: `FUTURE_STEPS` points with a validity
/// flag each (a track may be lost for some steps).
///
/// Convention for gaps (the masked convention of the Argoverse 2 multi-agent and Waymo
/// evaluations): displacement averages run over the valid steps only, and the final
/// displacement is taken at the **last valid step**, against the prediction at that same
/// step. An agent with no valid future step is not scored.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Positions, world frame, metres; meaningless where `valid` is false.
    pub points: Trajectory,
    /// Whether each step was observed.
    pub valid: [bool; FUTURE_STEPS],
}

impl GroundTruth {
    /// A ground truth observed at every step.
    pub fn full(points: Trajectory) -> GroundTruth {
        GroundTruth {
            points,
            valid: [true; FUTURE_STEPS],
        }
    }

    /// The last valid step, or `None` when no step is valid.
    pub fn last_valid(&self) -> Option<usize> {
        self.valid.iter().rposition(|&v| v)
    }

    /// How many steps are valid.
    pub fn valid_count(&self) -> usize {
        self.valid.iter().filter(|&&v| v).count()
    }

    /// Checks that a valid step exists and that every valid step is finite; returns the
    /// last valid step.
    pub fn check(&self) -> Result<usize, MetricsError> {
        for (step, (p, &v)) in self.points.iter().zip(self.valid.iter()).enumerate() {
            if v && !(p[0].is_finite() && p[1].is_finite()) {
                return Err(MetricsError::NonFiniteGroundTruth { step });
            }
        }
        self.last_valid().ok_or(MetricsError::NoValidGroundTruth)
    }
}

/// Checks that every predicted point is finite.
pub fn check_modes(modes: &Modes) -> Result<(), MetricsError> {
    for (mode, trajectory) in modes.iter().enumerate() {
        for (step, p) in trajectory.iter().enumerate() {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return Err(MetricsError::NonFiniteMode { mode, step });
            }
        }
    }
    Ok(())
}

/// The mode probabilities as they are scored: checked (finite, not negative, not all
/// zero) and, when their sum is off 1 by more than [`PROB_SUM_TOLERANCE`], divided by
/// their sum so that they sum to 1. Within the tolerance they are returned unchanged.
pub fn normalised_probs(probs: &[f32; MODES]) -> Result<[f64; MODES], MetricsError> {
    let mut out = [0.0f64; MODES];
    for (mode, (&p, o)) in probs.iter().zip(out.iter_mut()).enumerate() {
        if !p.is_finite() || p < 0.0 {
            return Err(MetricsError::BadProbability { mode, value: p });
        }
        *o = f64::from(p);
    }
    let sum: f64 = out.iter().sum();
    if sum <= 0.0 {
        return Err(MetricsError::ZeroProbabilitySum);
    }
    if (sum - 1.0).abs() > PROB_SUM_TOLERANCE {
        for o in &mut out {
            *o /= sum;
        }
    }
    Ok(out)
}

/// Euclidean distance between two points, in f64.
pub(crate) fn distance(a: [f32; 2], b: [f32; 2]) -> f64 {
    let dx = f64::from(a[0]) - f64::from(b[0]);
    let dy = f64::from(a[1]) - f64::from(b[1]);
    dx.hypot(dy)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn probabilities_summing_to_one_are_kept() {
        // 0.5 + 0.25 + 0.125 * 2 + 0 * 2 = 1 exactly: nothing to rescale.
        let p = normalised_probs(&[0.5, 0.25, 0.125, 0.125, 0.0, 0.0]).unwrap();
        assert_eq!(p, [0.5, 0.25, 0.125, 0.125, 0.0, 0.0]);
    }

    #[test]
    fn probabilities_not_summing_to_one_are_rescaled() {
        // Sum 2 + 1 + 1 = 4: divided by 4 gives 0.5, 0.25, 0.25.
        let p = normalised_probs(&[2.0, 1.0, 1.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(p, [0.5, 0.25, 0.25, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn bad_probabilities_are_errors() {
        assert_eq!(
            normalised_probs(&[0.5, -0.1, 0.6, 0.0, 0.0, 0.0]),
            Err(MetricsError::BadProbability {
                mode: 1,
                value: -0.1
            })
        );
        assert!(matches!(
            normalised_probs(&[0.5, 0.5, f32::NAN, 0.0, 0.0, 0.0]),
            Err(MetricsError::BadProbability { mode: 2, .. })
        ));
        assert_eq!(
            normalised_probs(&[0.0; MODES]),
            Err(MetricsError::ZeroProbabilitySum)
        );
    }

    #[test]
    fn ground_truth_checks() {
        let mut gt = GroundTruth::full([[1.0, 2.0]; FUTURE_STEPS]);
        assert_eq!(gt.check(), Ok(FUTURE_STEPS - 1));
        gt.valid[FUTURE_STEPS - 1] = false;
        gt.valid[FUTURE_STEPS - 2] = false;
        assert_eq!(gt.check(), Ok(FUTURE_STEPS - 3));
        assert_eq!(gt.valid_count(), FUTURE_STEPS - 2);
        // A NaN on an invalid step does not matter, on a valid one it does.
        gt.points[FUTURE_STEPS - 1] = [f32::NAN, 0.0];
        assert_eq!(gt.check(), Ok(FUTURE_STEPS - 3));
        gt.points[3] = [f32::INFINITY, 0.0];
        assert_eq!(
            gt.check(),
            Err(MetricsError::NonFiniteGroundTruth { step: 3 })
        );
        let none = GroundTruth {
            points: [[0.0; 2]; FUTURE_STEPS],
            valid: [false; FUTURE_STEPS],
        };
        assert_eq!(none.check(), Err(MetricsError::NoValidGroundTruth));
    }

    #[test]
    fn non_finite_modes_are_found() {
        let mut modes = [[[0.0f32; 2]; FUTURE_STEPS]; MODES];
        assert_eq!(check_modes(&modes), Ok(()));
        modes[4][17][1] = f32::NEG_INFINITY;
        assert_eq!(
            check_modes(&modes),
            Err(MetricsError::NonFiniteMode { mode: 4, step: 17 })
        );
    }
}
