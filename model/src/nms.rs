//! Non-maximum suppression of predicted modes on their endpoints: the one NMS of the project,
//! and the mixture of two predictors' modes through it.

use lamp_shared::AgentPrediction;
use lamp_shared::limits::{FUTURE_STEPS, MODES};

/// Greedy NMS: takes modes by decreasing probability, skipping any whose endpoint lies
/// within `threshold` metres of an endpoint already taken, until `modes` are taken; if
/// fewer survive, the most probable suppressed ones fill the rest. Returns the chosen
/// indices and their probabilities renormalised to sum to 1 (uniform when they sum to 0).
///
/// `endpoints[i]` and `probs[i]` describe mode i; NaN probabilities count as 0.
pub fn nms_endpoints(
    endpoints: &[[f32; 2]],
    probs: &[f32],
    threshold: f32,
    modes: usize,
) -> (Vec<usize>, Vec<f32>) {
    let n = endpoints.len().min(probs.len());
    let p = |i: usize| {
        if probs[i].is_finite() {
            probs[i].max(0.0)
        } else {
            0.0
        }
    };
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| p(b).total_cmp(&p(a)).then(a.cmp(&b)));
    let mut chosen: Vec<usize> = Vec::with_capacity(modes);
    let mut suppressed: Vec<usize> = Vec::new();
    for &i in &order {
        if chosen.len() == modes {
            break;
        }
        let near = chosen.iter().any(|&j| {
            let dx = endpoints[i][0] - endpoints[j][0];
            let dy = endpoints[i][1] - endpoints[j][1];
            (dx * dx + dy * dy).sqrt() < threshold
        });
        if near {
            suppressed.push(i);
        } else {
            chosen.push(i);
        }
    }
    for i in suppressed {
        if chosen.len() == modes {
            break;
        }
        chosen.push(i);
    }
    let total: f32 = chosen.iter().map(|&i| p(i)).sum();
    let renormalised = if total > 0.0 {
        chosen.iter().map(|&i| p(i) / total).collect()
    } else {
        vec![1.0 / chosen.len().max(1) as f32; chosen.len()]
    };
    (chosen, renormalised)
}

/// Mixes two sets of modes of one agent, `first` weighted `1 - weight` and `second`
/// weighted `weight` (each set's probabilities as given, times its weight), into one
/// set of `MODES` by [`nms_endpoints`] over the pooled modes with `threshold`.
///
/// This is how a learned model's modes take in the lane-following predictor's
/// (`lane_following_weight` of the model config): a mode of either set survives unless
/// a likelier pooled mode ends within `threshold` of it. `weight` is clamped to [0, 1];
/// at 0 `first` comes back unchanged. The result's status and track id are `first`'s.
pub fn mix_modes(
    first: &AgentPrediction,
    second: &AgentPrediction,
    weight: f32,
    threshold: f32,
) -> AgentPrediction {
    let weight = if weight.is_finite() {
        weight.clamp(0.0, 1.0)
    } else {
        0.0
    };
    if weight == 0.0 {
        return first.clone();
    }
    let pooled: Vec<&[[f32; 2]; FUTURE_STEPS]> =
        first.modes.iter().chain(second.modes.iter()).collect();
    let endpoints: Vec<[f32; 2]> = pooled.iter().map(|m| m[FUTURE_STEPS - 1]).collect();
    let probs: Vec<f32> = first
        .probs
        .iter()
        .map(|p| p * (1.0 - weight))
        .chain(second.probs.iter().map(|p| p * weight))
        .collect();
    let (chosen, renormalised) = nms_endpoints(&endpoints, &probs, threshold, MODES);
    let mut out = first.clone();
    for (mode, (&i, &p)) in chosen.iter().zip(&renormalised).enumerate() {
        out.modes[mode] = *pooled[i];
        out.probs[mode] = p;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_duplicates_are_suppressed() {
        // Modes 0 and 1 end 1 m apart: 1 is dropped; 2 is 3 m from 0: kept.
        let ends = [[10.0, 0.0], [11.0, 0.0], [13.0, 0.0], [0.0, 20.0]];
        let probs = [0.4, 0.3, 0.2, 0.1];
        let (idx, p) = nms_endpoints(&ends, &probs, 2.5, 3);
        assert_eq!(idx, vec![0, 2, 3]);
        let sum: f32 = p.iter().sum();
        assert!((sum - 1.0).abs() < 1e-6);
        assert!((p[0] - 0.4 / 0.7).abs() < 1e-6);
    }

    #[test]
    fn takes_the_most_probable_first_and_fills_from_suppressed() {
        // All within the threshold of the best one: one survives, the rest fill by probability.
        let ends = [
            [0.0, 0.0],
            [0.5, 0.0],
            [1.0, 0.0],
            [1.5, 0.0],
            [0.0, 1.0],
            [0.0, 0.5],
            [2.0, 0.0],
        ];
        let probs = [0.05, 0.3, 0.1, 0.2, 0.15, 0.12, 0.08];
        let (idx, p) = nms_endpoints(&ends, &probs, 2.5, 6);
        assert_eq!(idx[0], 1);
        assert_eq!(idx, vec![1, 3, 4, 5, 2, 6]);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn distinct_modes_keep_order_and_bad_probabilities_count_zero() {
        let ends: Vec<[f32; 2]> = (0..8).map(|i| [i as f32 * 10.0, 0.0]).collect();
        let probs = [0.1, f32::NAN, 0.3, 0.05, 0.2, 0.15, 0.12, 0.08];
        let (idx, p) = nms_endpoints(&ends, &probs, 2.5, 6);
        assert_eq!(idx, vec![2, 4, 5, 6, 0, 7]);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        let (_, zero) = nms_endpoints(&ends[..6], &[0.0; 6], 2.5, 6);
        assert!(zero.iter().all(|&v| (v - 1.0 / 6.0).abs() < 1e-6));
    }

    fn straight(track_id: u64, ends: [f32; MODES], probs: [f32; MODES]) -> AgentPrediction {
        let mut p = AgentPrediction::empty(track_id, lamp_shared::AgentStatus::Ok);
        for (k, &x) in ends.iter().enumerate() {
            for t in 0..FUTURE_STEPS {
                p.modes[k][t] = [x * (t + 1) as f32 / FUTURE_STEPS as f32, 0.0];
            }
        }
        p.probs = probs;
        p
    }

    #[test]
    fn mixing_pools_both_sets_by_weight_and_keeps_the_first_ones_identity() {
        let model = straight(
            7,
            [10.0, 20.0, 30.0, 40.0, 50.0, 60.0],
            [0.3, 0.25, 0.2, 0.1, 0.1, 0.05],
        );
        let mut lane = straight(
            8,
            [61.0, 100.0, 110.0, 120.0, 130.0, 140.0],
            [0.5, 0.3, 0.1, 0.05, 0.03, 0.02],
        );
        lane.status = lamp_shared::AgentStatus::FallbackLane;
        // Weight 0: the first set unchanged.
        assert_eq!(mix_modes(&model, &lane, 0.0, 2.5), model);
        assert_eq!(mix_modes(&model, &lane, f32::NAN, 2.5), model);
        // Weight 0.3: pooled 0.21 (10 m), 0.175 (20 m), 0.15 (lane, 61 m), 0.14 (30 m),
        // 0.09 (lane, 100 m), 0.07 (40 m and 50 m: the first listed wins the tie); the
        // lane's 61 m mode suppresses the model's 60 m one.
        let mixed = mix_modes(&model, &lane, 0.3, 2.5);
        assert_eq!(mixed.track_id, 7);
        assert_eq!(mixed.status, lamp_shared::AgentStatus::Ok);
        let ends: Vec<f32> = mixed.modes.iter().map(|m| m[FUTURE_STEPS - 1][0]).collect();
        assert_eq!(ends, [10.0, 20.0, 61.0, 30.0, 100.0, 40.0]);
        assert!((mixed.probs.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(
            mixed.probs.windows(2).all(|w| w[0] >= w[1]),
            "{:?}",
            mixed.probs
        );
        // Weight 1: only the second set's modes carry probability.
        let all_lane = mix_modes(&model, &lane, 1.0, 2.5);
        assert_eq!(all_lane.modes, lane.modes);
        assert_eq!(all_lane.track_id, 7);
    }
}
