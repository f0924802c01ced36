//! Non-maximum suppression of predicted modes on their endpoints: the one NMS of the project,
//! the mixture of two predictors' modes through it, and the other rules that shape the
//! served set of modes (route coverage, the hold of a standing agent).

use lamp_shared::limits::{FUTURE_STEPS, MODES};
use lamp_shared::{AgentPrediction, AgentState};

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

/// The hold of a standing agent: the mode of `prediction` that ends nearest `position`
/// (the agent's current one, in the modes' frame), where it ends within `radius` metres
/// of it (any distance for an infinite radius), becomes `position` held for the whole
/// future; its probability stays. Returns the mode replaced, or `None` (nothing changed)
/// when no mode ends that near, for a NaN radius or for a position that is not finite.
///
/// A learned decoder regresses a standing agent's "it stays" mode with some decimetres
/// of creep; a parked car stays exactly where it is. Only the one mode moves, so the
/// set's other hypotheses (starting off along a lane) are left as they are.
pub fn hold_standing(
    prediction: &mut AgentPrediction,
    position: [f32; 2],
    radius: f32,
) -> Option<usize> {
    if radius.is_nan() || !position.iter().all(|v| v.is_finite()) {
        return None;
    }
    let from = |m: &[[f32; 2]; FUTURE_STEPS]| {
        let end = m[FUTURE_STEPS - 1];
        crate::fast_math::length(end[0] - position[0], end[1] - position[1])
    };
    let (nearest, distance) = prediction
        .modes
        .iter()
        .map(from)
        .enumerate()
        .filter(|(_, d)| d.is_finite())
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    if distance >= radius {
        return None;
    }
    prediction.modes[nearest] = [position; FUTURE_STEPS];
    Some(nearest)
}

/// Whether an agent has stayed within `radius` metres of `position` (its current one)
/// at every valid step of `history`: standing since it was first seen, as a parked car
/// or one queued since the tracker found it. `false` without a valid step or for a
/// radius or position that is not finite.
pub fn stood_still(history: &[AgentState], position: [f32; 2], radius: f32) -> bool {
    if !(radius.is_finite() && position.iter().all(|v| v.is_finite())) {
        return false;
    }
    let mut valid = history.iter().filter(|s| s.valid).peekable();
    valid.peek().is_some()
        && valid.all(|s| crate::fast_math::length(s.x - position[0], s.y - position[1]) < radius)
}

/// Distance (metres) under which a mode covers a route: a route of lane following counts
/// as covered when a kept mode ends this close to the second half of the route's path,
/// or the route ends this close to the second half of the kept mode's (so a slower or
/// faster mode along the same route covers it, and so does one in the next lane; one
/// that stops short of a fork covers none of its branches).
pub const COVER_DISTANCE: f32 = 4.0;

/// The slot that gives up least when freed: of the two modes that end nearest each
/// other (at least one of them not `placed`), the less probable one not placed (ties:
/// the least probable such). So the extremes of a spread, the fastest and the slowest
/// along a route, stay.
fn most_redundant(prediction: &AgentPrediction, placed: &[bool; MODES]) -> Option<usize> {
    let end = |k: usize| prediction.modes[k][FUTURE_STEPS - 1];
    let mut best: Option<(f32, usize)> = None;
    for i in 0..MODES {
        for j in i + 1..MODES {
            let candidate = match (placed[i], placed[j]) {
                (true, true) => continue,
                (false, true) => i,
                (true, false) => j,
                (false, false) => {
                    if prediction.probs[j].total_cmp(&prediction.probs[i]).is_le() {
                        j
                    } else {
                        i
                    }
                }
            };
            let (a, b) = (end(i), end(j));
            let d = crate::fast_math::length(a[0] - b[0], a[1] - b[1]);
            let closer = best.is_none_or(|(nearest, slot)| {
                d < nearest
                    || (d == nearest && prediction.probs[candidate] < prediction.probs[slot])
            });
            if closer {
                best = Some((d, candidate));
            }
        }
    }
    best.map(|(_, slot)| slot)
}

/// Route coverage after [`mix_modes`]: for each of `lane`'s modes, likeliest first, that
/// no mode of `mixed` covers ([`COVER_DISTANCE`]), the most redundant mode of `mixed`
/// that is not a route put in here (the less probable of the two that end nearest each
/// other) gives its slot to it, at most `routes` times, with
/// the route's pooled probability (its own times `weight`, as in the mixture); the
/// probabilities are then renormalised and the modes sorted by them. So every branch
/// the agent can take at a junction keeps a mode as long as there are slots, even when
/// the model's modes all go another way. `routes = 0`, a weight of 0 or a `lane` with no
/// probability leave `mixed` unchanged.
pub fn cover_routes(
    mixed: &AgentPrediction,
    lane: &AgentPrediction,
    weight: f32,
    routes: usize,
) -> AgentPrediction {
    let weight = if weight.is_finite() {
        weight.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let routes = routes.min(MODES - 1);
    if routes == 0 || weight == 0.0 {
        return mixed.clone();
    }
    let last = FUTURE_STEPS - 1;
    // Only the second half of a path: a mode that stops short of a fork covers none
    // of its branches.
    let near_path = |point: &[f32; 2], path: &[[f32; 2]; FUTURE_STEPS]| {
        path[FUTURE_STEPS / 2..]
            .iter()
            .any(|q| crate::fast_math::length(q[0] - point[0], q[1] - point[1]) < COVER_DISTANCE)
    };
    let covers = |a: &[[f32; 2]; FUTURE_STEPS], b: &[[f32; 2]; FUTURE_STEPS]| {
        near_path(&a[last], b) || near_path(&b[last], a)
    };
    let mut order: Vec<usize> = (0..MODES)
        .filter(|&k| lane.probs[k].is_finite() && lane.probs[k] > 0.0)
        .collect();
    order.sort_by(|&a, &b| lane.probs[b].total_cmp(&lane.probs[a]));
    let mut out = mixed.clone();
    let mut placed = [false; MODES];
    let mut done = 0;
    for k in order {
        if done == routes {
            break;
        }
        let route = &lane.modes[k];
        if out.modes.iter().any(|m| covers(m, route)) {
            continue;
        }
        let Some(slot) = most_redundant(&out, &placed) else {
            break;
        };
        out.modes[slot] = *route;
        out.probs[slot] = lane.probs[k] * weight;
        placed[slot] = true;
        done += 1;
    }
    if done == 0 {
        return out;
    }
    let total: f32 = out.probs.iter().filter(|p| p.is_finite()).sum();
    let mut order: Vec<usize> = (0..MODES).collect();
    order.sort_by(|&a, &b| out.probs[b].total_cmp(&out.probs[a]));
    let (modes, probs) = (out.modes, out.probs);
    for (slot, &k) in order.iter().enumerate() {
        out.modes[slot] = modes[k];
        out.probs[slot] = if total > 0.0 && probs[k].is_finite() {
            probs[k] / total
        } else {
            1.0 / MODES as f32
        };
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
    fn a_standing_agents_nearest_mode_is_held_where_it_ends_near_enough() {
        let mut p = straight(
            3,
            [0.4, 5.0, -0.9, 12.0, 20.0, 30.0],
            [0.1, 0.3, 0.2, 0.2, 0.1, 0.1],
        );
        let before = p.clone();
        // Agent at (0.2, 0): the 0.4 m mode ends 0.2 m away, the nearest.
        assert_eq!(hold_standing(&mut p, [0.2, 0.0], 1.5), Some(0));
        assert!(p.modes[0].iter().all(|q| *q == [0.2, 0.0]));
        assert_eq!(p.probs, before.probs);
        assert_eq!(&p.modes[1..], &before.modes[1..]);
        // No mode ends within the radius: nothing changes.
        let mut q = before.clone();
        assert_eq!(hold_standing(&mut q, [100.0, 0.0], 1.5), None);
        assert_eq!(q, before);
        // An infinite radius holds the nearest mode wherever it ends.
        let mut q = before.clone();
        assert_eq!(hold_standing(&mut q, [100.0, 0.0], f32::INFINITY), Some(5));
        assert!(q.modes[5].iter().all(|p| *p == [100.0, 0.0]));
        // Bad radius or position: nothing changes.
        for (at, r) in [
            ([0.0, 0.0], f32::NAN),
            ([f32::NAN, 0.0], 1.5),
            ([0.0, 0.0], -1.0),
        ] {
            let mut q = before.clone();
            assert_eq!(hold_standing(&mut q, at, r), None);
            assert_eq!(q, before);
        }
        // A non-finite mode is never the nearest.
        let mut q = before.clone();
        q.modes[0][FUTURE_STEPS - 1] = [f32::NAN, 0.0];
        assert_eq!(hold_standing(&mut q, [-0.8, 0.0], 1.5), Some(2));
    }

    #[test]
    fn an_agent_stood_still_when_every_valid_step_is_near_where_it_is() {
        let at = |x: f32, y: f32, valid: bool| AgentState {
            x,
            y,
            valid,
            ..AgentState::default()
        };
        let parked = [at(0.2, 0.0, true), at(0.0, 0.3, true), at(0.0, 0.0, true)];
        assert!(stood_still(&parked, [0.0, 0.0], 1.5));
        assert!(!stood_still(&parked, [0.0, 0.0], 0.25));
        // A step far away counts only where it is valid.
        let arrived = [at(20.0, 0.0, true), at(0.5, 0.0, true), at(0.0, 0.0, true)];
        assert!(!stood_still(&arrived, [0.0, 0.0], 1.5));
        let unseen = [at(20.0, 0.0, false), at(0.5, 0.0, true), at(0.0, 0.0, true)];
        assert!(stood_still(&unseen, [0.0, 0.0], 1.5));
        // No valid step, or a bad radius or position: not standing.
        assert!(!stood_still(&[at(0.0, 0.0, false)], [0.0, 0.0], 1.5));
        assert!(!stood_still(&[], [0.0, 0.0], 1.5));
        assert!(!stood_still(&parked, [0.0, 0.0], f32::NAN));
        assert!(!stood_still(&parked, [0.0, 0.0], f32::INFINITY));
        assert!(!stood_still(&parked, [f32::NAN, 0.0], 1.5));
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

    /// A path bending off the x axis by `side` metres at its end (a branch at a fork).
    fn branch(track_id: u64, length: f32, side: f32, prob: f32) -> AgentPrediction {
        let mut p = AgentPrediction::empty(track_id, lamp_shared::AgentStatus::Ok);
        for t in 0..FUTURE_STEPS {
            let f = (t + 1) as f32 / FUTURE_STEPS as f32;
            p.modes[0][t] = [length * f, side * f * f];
        }
        p.probs[0] = prob;
        p
    }

    #[test]
    fn an_uncovered_route_takes_the_most_redundant_slot() {
        // The model: six modes along +x, all straight on.
        let model = straight(
            3,
            [10.0, 20.0, 30.0, 40.0, 50.0, 60.0],
            [0.3, 0.25, 0.2, 0.1, 0.1, 0.05],
        );
        // Lane following: straight on at 40 m (covered), a branch 30 m to the left
        // (not covered: the model's 10 and 20 m modes end near its first half only), a
        // slower variant of straight on at 30 m (covered), and a branch to the right,
        // less likely.
        let mut lane = straight(
            4,
            [40.0, 40.0, 30.0, 40.0, 40.0, 40.0],
            [0.4, 0.0, 0.2, 0.0, 0.0, 0.0],
        );
        let left = branch(4, 35.0, 30.0, 0.3);
        let right = branch(4, 35.0, -30.0, 0.1);
        lane.modes[1] = left.modes[0];
        lane.probs[1] = 0.3;
        lane.modes[3] = right.modes[0];
        lane.probs[3] = 0.1;
        assert_eq!(cover_routes(&model, &lane, 0.25, 0), model);
        assert_eq!(cover_routes(&model, &lane, 0.0, 2), model);
        let one = cover_routes(&model, &lane, 0.25, 1);
        assert!(one.modes.contains(&left.modes[0]));
        assert!(!one.modes.contains(&right.modes[0]));
        // All six end 10 m from their neighbours: the least probable of them (60 m)
        // gave its slot; the rest are the model's.
        let ends: Vec<f32> = one.modes.iter().map(|m| m[FUTURE_STEPS - 1][0]).collect();
        assert!(!ends.contains(&60.0), "{ends:?}");
        assert!((one.probs.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(
            one.probs.windows(2).all(|w| w[0] >= w[1]),
            "{:?}",
            one.probs
        );
        // The left branch's pooled probability 0.3 * 0.25 = 0.075 over the new total 1.025.
        let at = one.modes.iter().position(|m| *m == left.modes[0]).unwrap();
        assert!(
            (one.probs[at] - 0.075 / 1.025).abs() < 1e-5,
            "{:?}",
            one.probs
        );
        // Two: both branches, the second replacing one of the next least probable (50 m
        // or 40 m), never the left branch placed before it.
        let two = cover_routes(&model, &lane, 0.25, 2);
        assert!(two.modes.contains(&left.modes[0]) && two.modes.contains(&right.modes[0]));
        let ends: Vec<f32> = two.modes.iter().map(|m| m[FUTURE_STEPS - 1][0]).collect();
        assert_eq!(
            ends.iter()
                .filter(|&&x| x == 10.0 || x == 20.0 || x == 30.0)
                .count(),
            3
        );
        // Already covered: nothing changes but the order.
        let again = cover_routes(&two, &lane, 0.25, 2);
        assert_eq!(again.modes, two.modes);
    }
}
