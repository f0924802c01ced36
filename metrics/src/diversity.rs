//! Diversity of a forecast: APD6, FPD6, and DwF (diversity among the feasible modes).

use crate::forecast::{Modes, distance};
use lamp_shared::{FUTURE_STEPS, MODES};

/// The diversity of one forecast's modes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Diversity {
    /// APD6: mean over ordered pairs i != j of the mean over the horizon of
    /// `||yhat_t^i - yhat_t^j||`, metres.
    pub apd: f64,
    /// FPD6: the same at the last step T only, metres.
    pub fpd: f64,
}

/// APD6 and FPD6 of a forecast (no ground truth needed).
///
/// Distance is symmetric, so the mean over the 30 ordered pairs equals the mean over
/// the 15 unordered pairs, which is what is summed.
pub fn diversity(modes: &Modes) -> Diversity {
    let mut apd = 0.0;
    let mut pairs = 0usize;
    for i in 0..MODES {
        for j in (i + 1)..MODES {
            let sum: f64 = modes[i]
                .iter()
                .zip(modes[j].iter())
                .map(|(a, b)| distance(*a, *b))
                .sum();
            apd += sum / FUTURE_STEPS as f64;
            pairs += 1;
        }
    }
    Diversity {
        apd: apd / pairs as f64,
        fpd: mean_pairwise_endpoint_distance(modes, &[true; MODES]),
    }
}

/// Mean endpoint distance (at the last step) over the ordered pairs i != j of the modes
/// with `include[k]` set; 0 where fewer than two modes are included.
pub fn mean_pairwise_endpoint_distance(modes: &Modes, include: &[bool; MODES]) -> f64 {
    let last = FUTURE_STEPS - 1;
    let mut sum = 0.0;
    let mut pairs = 0usize;
    for i in 0..MODES {
        for j in (i + 1)..MODES {
            if include[i] && include[j] {
                sum += distance(modes[i][last], modes[j][last]);
                pairs += 1;
            }
        }
    }
    if pairs == 0 { 0.0 } else { sum / pairs as f64 }
}

/// DwF: the mean pairwise endpoint distance over the FR-feasible modes (`feasible[k]`),
/// 0 where fewer than two are feasible.
pub fn diversity_within_feasible(modes: &Modes, feasible: &[bool; MODES]) -> f64 {
    mean_pairwise_endpoint_distance(modes, feasible)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Mode standing still at (x, y) for the whole horizon.
    fn still(x: f32, y: f32) -> crate::Trajectory {
        [[x, y]; FUTURE_STEPS]
    }

    #[test]
    fn identical_modes_have_no_diversity() {
        // Every pair is 0 m apart at every step: APD = FPD = DwF = 0.
        let modes: Modes = [std::array::from_fn(|t| [t as f32, 2.0 * t as f32]); MODES];
        let d = diversity(&modes);
        assert_eq!(d.apd, 0.0);
        assert_eq!(d.fpd, 0.0);
        assert_eq!(diversity_within_feasible(&modes, &[true; MODES]), 0.0);
    }

    #[test]
    fn modes_on_a_line() {
        // Modes standing still at x = 0, 1, 2, 3, 4, 5 (y = 0). Pair distances |i - j|:
        // over the 15 unordered pairs, the sum is 5*1 + 4*2 + 3*3 + 2*4 + 1*5 = 35,
        // so APD = FPD = 35 / 15 = 7/3 (the same over the 30 ordered pairs: 70 / 30).
        let modes: Modes = std::array::from_fn(|k| still(k as f32, 0.0));
        let d = diversity(&modes);
        assert!((d.apd - 7.0 / 3.0).abs() < 1e-12);
        assert!((d.fpd - 7.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn apd_averages_over_the_horizon_fpd_takes_the_end() {
        // Mode 0 drives x = t + 1; modes 1..=5 stand still at the origin. Pair (0, j):
        // distance t + 1 at step t, mean over t = 30.5, final 60. Pairs (i, j) with
        // i, j >= 1: 0. There are 5 pairs with mode 0 out of 15:
        // APD = 5 * 30.5 / 15 = 30.5 / 3; FPD = 5 * 60 / 15 = 20.
        let mut modes: Modes = [still(0.0, 0.0); MODES];
        modes[0] = std::array::from_fn(|t| [t as f32 + 1.0, 0.0]);
        let d = diversity(&modes);
        assert!((d.apd - 30.5 / 3.0).abs() < 1e-9);
        assert!((d.fpd - 20.0).abs() < 1e-9);
    }

    #[test]
    fn diversity_within_feasible_modes() {
        // Endpoints at (0,0), (3,4), (6,8), (100,0), (0,100), (50,50). Feasible: modes
        // 0, 1, 2. Pair distances 5, 10, 5: DwF = 20 / 3.
        let ends = [
            (0.0, 0.0),
            (3.0, 4.0),
            (6.0, 8.0),
            (100.0, 0.0),
            (0.0, 100.0),
            (50.0, 50.0),
        ];
        let modes: Modes = std::array::from_fn(|k| still(ends[k].0, ends[k].1));
        let feasible = [true, true, true, false, false, false];
        assert!((diversity_within_feasible(&modes, &feasible) - 20.0 / 3.0).abs() < 1e-9);
        // Only modes 0 and 1 feasible: one pair, 5 m.
        let feasible = [true, true, false, false, false, false];
        assert!((diversity_within_feasible(&modes, &feasible) - 5.0).abs() < 1e-9);
        // One feasible mode: fewer than two, DwF = 0.
        let feasible = [false, false, false, false, true, false];
        assert_eq!(diversity_within_feasible(&modes, &feasible), 0.0);
        // None feasible: 0.
        assert_eq!(diversity_within_feasible(&modes, &[false; MODES]), 0.0);
    }
}
