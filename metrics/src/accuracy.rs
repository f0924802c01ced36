//! Displacement accuracy: minADE6, minFDE6, miss rate and their brier variants.

use crate::forecast::{GroundTruth, MetricsError, Modes, check_modes, distance, normalised_probs};
use lamp_shared::MODES;

/// A forecast misses when the final displacement of its best mode exceeds this, metres.
pub const MISS_THRESHOLD_M: f64 = 2.0;

/// The accuracy of one forecast against one ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Accuracy {
    /// The best mode k*: the smallest final displacement; on a tie, the lowest index
    /// (numpy `argmin`, as the Argoverse evaluation does).
    pub best_mode: usize,
    /// minADE6: the average displacement of the best mode, metres.
    pub min_ade: f64,
    /// minFDE6: the final displacement of the best mode, metres.
    pub min_fde: f64,
    /// Whether `min_fde` exceeds [`MISS_THRESHOLD_M`].
    pub miss: bool,
    /// brier-minADE6: `min_ade + (1 - p_k*)^2`, with the normalised probability of k*.
    pub brier_min_ade: f64,
    /// brier-minFDE6: `min_fde + (1 - p_k*)^2`.
    pub brier_min_fde: f64,
    /// The normalised probability of the best mode.
    pub best_prob: f64,
}

/// Average displacement of one mode over the valid steps of the ground truth.
fn average_displacement(trajectory: &crate::Trajectory, gt: &GroundTruth) -> f64 {
    let mut sum = 0.0;
    let mut n = 0usize;
    for ((p, g), &v) in trajectory.iter().zip(gt.points.iter()).zip(gt.valid.iter()) {
        if v {
            sum += distance(*p, *g);
            n += 1;
        }
    }
    // `n > 0`: callers check the ground truth first.
    sum / n.max(1) as f64
}

/// The accuracy metrics of DESIGN.md section 7 for one scored agent.
///
/// `probs` need not sum to 1: they are normalised first ([`normalised_probs`]).
/// Ground truth with gaps follows the convention of [`GroundTruth`]: ADE over the valid
/// steps, FDE at the last valid step.
pub fn accuracy(
    modes: &Modes,
    probs: &[f32; MODES],
    gt: &GroundTruth,
) -> Result<Accuracy, MetricsError> {
    check_modes(modes)?;
    let probs = normalised_probs(probs)?;
    let last = gt.check()?;
    let mut best_mode = 0;
    let mut min_fde = f64::INFINITY;
    for (k, trajectory) in modes.iter().enumerate() {
        let fde = distance(trajectory[last], gt.points[last]);
        if fde < min_fde {
            min_fde = fde;
            best_mode = k;
        }
    }
    let min_ade = average_displacement(&modes[best_mode], gt);
    let best_prob = probs[best_mode];
    let brier = (1.0 - best_prob).powi(2);
    Ok(Accuracy {
        best_mode,
        min_ade,
        min_fde,
        miss: min_fde > MISS_THRESHOLD_M,
        brier_min_ade: min_ade + brier,
        brier_min_fde: min_fde + brier,
        best_prob,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamp_shared::FUTURE_STEPS;

    /// A straight line along x at `speed` metres per step, offset `y` metres: point t is
    /// (speed * (t + 1), y).
    fn line(speed: f32, y: f32) -> crate::Trajectory {
        std::array::from_fn(|t| [speed * (t as f32 + 1.0), y])
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-6 // f32 inputs: 0.8f32 is 0.8 to 1e-8
    }

    #[test]
    fn best_mode_by_final_displacement_with_lateral_offsets() {
        // Ground truth: x = t + 1, y = 0. The modes are the same line offset laterally
        // by 3, 1, 0.5, 4, 5, 6 m. Every step of a mode is
        // off by its offset, so ADE_k = FDE_k = offset. Best: mode 2 (0.5 m).
        // minADE = minFDE = 0.5, no miss; p = 0.2 for mode 2 so brier adds
        // (1 - 0.2)^2 = 0.64: brier-minADE = brier-minFDE = 1.14.
        let gt = GroundTruth::full(line(1.0, 0.0));
        let offsets = [3.0, 1.0, 0.5, 4.0, 5.0, 6.0];
        let modes: Modes = std::array::from_fn(|k| line(1.0, offsets[k]));
        let probs = [0.3, 0.3, 0.2, 0.1, 0.05, 0.05];
        let a = accuracy(&modes, &probs, &gt).unwrap();
        assert_eq!(a.best_mode, 2);
        assert!(close(a.min_ade, 0.5));
        assert!(close(a.min_fde, 0.5));
        assert!(!a.miss);
        assert!((a.best_prob - 0.2).abs() < 1e-6);
        assert!((a.brier_min_ade - 1.14).abs() < 1e-6);
        assert!((a.brier_min_fde - 1.14).abs() < 1e-6);
    }

    #[test]
    fn best_by_fde_is_not_best_by_ade() {
        // Ground truth x = t + 1 (60 m at the end), y = 0.
        // Mode 0: exact until the last step, then 3 m off laterally: ADE = 3/60 = 0.05,
        //         FDE = 3.
        // Mode 1: 2.5 m off laterally everywhere: ADE = FDE = 2.5.
        // Others: 10 m off. The best by FDE is mode 1 although mode 0 has the lower ADE:
        // minADE = 2.5, minFDE = 2.5, a miss (2.5 > 2). Probabilities: mode 1 has 0.5, so
        // brier adds 0.25: brier-minFDE = 2.75, brier-minADE = 2.75.
        let gt = GroundTruth::full(line(1.0, 0.0));
        let mut mode0 = line(1.0, 0.0);
        mode0[FUTURE_STEPS - 1][1] = 3.0;
        let modes: Modes = [
            mode0,
            line(1.0, 2.5),
            line(1.0, 10.0),
            line(1.0, 10.0),
            line(1.0, 10.0),
            line(1.0, 10.0),
        ];
        let probs = [0.1, 0.5, 0.1, 0.1, 0.1, 0.1];
        let a = accuracy(&modes, &probs, &gt).unwrap();
        assert_eq!(a.best_mode, 1);
        assert!(close(a.min_ade, 2.5));
        assert!(close(a.min_fde, 2.5));
        assert!(a.miss);
        assert!((a.brier_min_fde - 2.75).abs() < 1e-6);
        assert!((a.brier_min_ade - 2.75).abs() < 1e-6);
    }

    #[test]
    fn longitudinal_error_grows_along_the_horizon() {
        // Ground truth x = t + 1; one mode at x = 1.1 (t + 1) (10 % too fast), the others
        // far away. Error at step t: 0.1 (t + 1). ADE = 0.1 * mean(1..=60) = 0.1 * 30.5
        // = 3.05; FDE = 0.1 * 60 = 6.0, a miss. p = 1 for that mode: no brier term.
        let gt = GroundTruth::full(line(1.0, 0.0));
        let mut modes: Modes = [line(1.0, 50.0); MODES];
        modes[3] = line(1.1, 0.0);
        let a = accuracy(&modes, &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0], &gt).unwrap();
        assert_eq!(a.best_mode, 3);
        assert!((a.min_ade - 3.05).abs() < 1e-4);
        assert!((a.min_fde - 6.0).abs() < 1e-4);
        assert!(a.miss);
        assert!((a.brier_min_fde - a.min_fde).abs() < 1e-12);
    }

    #[test]
    fn miss_threshold_is_strict() {
        // FDE exactly 2.0 m is not a miss ("miss if FDE > 2"); 2.01 m is.
        let gt = GroundTruth::full(line(1.0, 0.0));
        let at = |off: f32| -> Modes { [line(1.0, off); MODES] };
        let probs = [1.0 / 6.0; MODES];
        assert!(!accuracy(&at(2.0), &probs, &gt).unwrap().miss);
        assert!(accuracy(&at(2.01), &probs, &gt).unwrap().miss);
    }

    #[test]
    fn all_modes_identical() {
        // Six identical modes 1 m off laterally: every mode ties at FDE 1, the first
        // (mode 0) is k*. minADE = minFDE = 1. Its probability 0.1 gives brier term
        // (1 - 0.1)^2 = 0.81: brier-minFDE = 1.81.
        let gt = GroundTruth::full(line(1.0, 0.0));
        let modes: Modes = [line(1.0, 1.0); MODES];
        let probs = [0.1, 0.5, 0.1, 0.1, 0.1, 0.1];
        let a = accuracy(&modes, &probs, &gt).unwrap();
        assert_eq!(a.best_mode, 0);
        assert!(close(a.min_ade, 1.0));
        assert!(close(a.min_fde, 1.0));
        assert!((a.brier_min_fde - 1.81).abs() < 1e-6);
    }

    #[test]
    fn probabilities_not_summing_to_one_are_normalised_before_brier() {
        // Probabilities 2, 1, 1, 0, 0, 0 (sum 4) become 0.5, 0.25, 0.25, 0, 0, 0. The best
        // mode is mode 1 (0 m off): brier term (1 - 0.25)^2 = 0.5625; minFDE = 0 so
        // brier-minFDE = 0.5625. Unnormalised it would have been (1 - 1)^2 = 0.
        let gt = GroundTruth::full(line(1.0, 0.0));
        let offsets = [1.0, 0.0, 3.0, 3.0, 3.0, 3.0];
        let modes: Modes = std::array::from_fn(|k| line(1.0, offsets[k]));
        let a = accuracy(&modes, &[2.0, 1.0, 1.0, 0.0, 0.0, 0.0], &gt).unwrap();
        assert_eq!(a.best_mode, 1);
        assert!(close(a.best_prob, 0.25));
        assert!(close(a.brier_min_fde, 0.5625));
        assert!(close(a.brier_min_ade, 0.5625));
    }

    #[test]
    fn ground_truth_with_gaps() {
        // Ground truth valid at steps 0..=9 and 20..=39 only (30 steps; the last valid is
        // step 39, x = 40). Mode 0 is exact on steps 0..=29 and 1 m off laterally from
        // step 30 on: valid steps off are 30..=39 (10 steps), so ADE = 10 * 1 / 30 = 1/3
        // and FDE at step 39 = 1. Mode 1 is off by 0.8 m everywhere: ADE = FDE = 0.8,
        // so mode 1 is k* (0.8 < 1) although mode 0's final point (step 59) would be
        // just as far off as its step 39. minADE = minFDE = 0.8.
        // Mode 2 is exact on the valid steps and wildly off on the invalid ones
        // (100 m): ADE = FDE = 0: it is k* when present. Checked in the second call.
        let mut gt = GroundTruth::full(line(1.0, 0.0));
        for t in (10..20).chain(40..FUTURE_STEPS) {
            gt.valid[t] = false;
            gt.points[t] = [f32::NAN, f32::NAN];
        }
        let mut mode0 = line(1.0, 0.0);
        for p in mode0.iter_mut().skip(30) {
            p[1] = 1.0;
        }
        let mut modes: Modes = [
            mode0,
            line(1.0, 0.8),
            line(1.0, 9.0),
            line(1.0, 9.0),
            line(1.0, 9.0),
            line(1.0, 9.0),
        ];
        let probs = [1.0 / 6.0; MODES];
        let a = accuracy(&modes, &probs, &gt).unwrap();
        assert_eq!(a.best_mode, 1);
        assert!(close(a.min_ade, 0.8));
        assert!(close(a.min_fde, 0.8));
        // Mode 0 alone: ADE 1/3, FDE 1.
        modes[1] = line(1.0, 9.0);
        let a = accuracy(&modes, &probs, &gt).unwrap();
        assert_eq!(a.best_mode, 0);
        assert!((a.min_ade - 1.0 / 3.0).abs() < 1e-9);
        assert!(close(a.min_fde, 1.0));
        // Mode 2 exact on valid steps, 100 m off on the gaps.
        let mut mode2 = line(1.0, 0.0);
        for t in (10..20).chain(40..FUTURE_STEPS) {
            mode2[t][1] = 100.0;
        }
        modes[2] = mode2;
        let a = accuracy(&modes, &probs, &gt).unwrap();
        assert_eq!(a.best_mode, 2);
        assert!(close(a.min_ade, 0.0));
        assert!(close(a.min_fde, 0.0));
    }

    #[test]
    fn invalid_inputs_are_errors() {
        let gt = GroundTruth::full(line(1.0, 0.0));
        let mut modes: Modes = [line(1.0, 0.0); MODES];
        modes[5][0][0] = f32::NAN;
        assert_eq!(
            accuracy(&modes, &[1.0 / 6.0; MODES], &gt),
            Err(MetricsError::NonFiniteMode { mode: 5, step: 0 })
        );
        let modes: Modes = [line(1.0, 0.0); MODES];
        let empty = GroundTruth {
            points: line(1.0, 0.0),
            valid: [false; FUTURE_STEPS],
        };
        assert_eq!(
            accuracy(&modes, &[1.0 / 6.0; MODES], &empty),
            Err(MetricsError::NoValidGroundTruth)
        );
    }
}
