//! Non-maximum suppression of predicted modes on their endpoints: the one NMS of the project.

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
}
