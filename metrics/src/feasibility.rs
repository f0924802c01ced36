//! DAC and FR: which modes of a forecast are feasible on the map, judged with the lane
//! graph of lamp-map.
//!
//! - DAC: every one of the `FUTURE_STEPS` points of the mode is in the drivable area
//!   ([`LaneGraph::in_drivable_area`]).
//! - FR: the mode passes DAC and lamp-map's lane rules
//!   ([`TrajectoryLaneMatch::follows_lane_rules`](lamp_map::TrajectoryLaneMatch::follows_lane_rules)):
//!   its first point lies on a lane reachable from the agent's current pose, every point
//!   is matched to a lane within that lane's width, consecutive matched lanes are
//!   connected in the graph (successors and same-direction left/right neighbours), and
//!   no step drives against its lane's direction (heading difference over 90 degrees;
//!   the direction of travel is judged over displacements of at least a metre, so the
//!   tracker jitter of a standing agent is not driving backwards).
//!
//! The same definition applies to every agent type (DESIGN.md section 7); for people on
//! foot and on bicycles, who need not keep to lanes, the figure of the `vehicles`
//! subset is the meaningful one.

use crate::aggregate::{Feasibility, FrFailure};
use crate::forecast::Modes;
use lamp_map::{Isometry2, LaneGraph, Point2, TrajectoryLaneMatch, TrajectoryMatchConfig, Vector2};
use lamp_shared::{AgentState, MODES};

/// Distance (metres) added to the longest mode's path length for the reachable-lane
/// budget, as [`LaneGraph::match_trajectory`] does for one trajectory.
pub const REACHABLE_MARGIN_M: f64 = 10.0;

/// The pose of an agent's state (position and heading) in lamp-map's types.
pub fn pose_of(state: &AgentState) -> Isometry2<f64> {
    Isometry2::new(
        Vector2::new(f64::from(state.x), f64::from(state.y)),
        f64::from(state.heading),
    )
}

/// Judges DAC and FR for each mode of a forecast made at `current_pose` (the agent's
/// pose at the current time; the modes start 0.1 s later).
///
/// One reachable set serves all modes: its budget is the longest mode's path length
/// from the pose plus [`REACHABLE_MARGIN_M`] (what [`LaneGraph::match_trajectory`] uses
/// for a single trajectory); each mode is then matched with lamp-map's default
/// [`TrajectoryMatchConfig`]. Modes should be finite ([`crate::check_modes`]): a
/// non-finite point is outside the drivable area.
pub fn feasibility(graph: &LaneGraph, current_pose: &Isometry2<f64>, modes: &Modes) -> Feasibility {
    let start = Point2::from(current_pose.translation.vector);
    let points: Vec<Vec<Point2<f64>>> = modes
        .iter()
        .map(|m| {
            m.iter()
                .map(|p| Point2::new(f64::from(p[0]), f64::from(p[1])))
                .collect()
        })
        .collect();
    let mut in_drivable_area = [false; MODES];
    let mut longest = 0.0f64;
    for (k, mode) in points.iter().enumerate() {
        in_drivable_area[k] = mode
            .iter()
            .all(|p| p.x.is_finite() && p.y.is_finite() && graph.in_drivable_area(p));
        if in_drivable_area[k] {
            let mut length = 0.0;
            let mut prev = start;
            for p in mode {
                length += (p - prev).norm();
                prev = *p;
            }
            longest = longest.max(length);
        }
    }
    let mut failures = [Some(FrFailure::OutsideDrivableArea); MODES];
    if in_drivable_area.iter().any(|&d| d) {
        let reachable = graph.reachable_lanes(current_pose, longest + REACHABLE_MARGIN_M);
        let config = TrajectoryMatchConfig::default();
        for (k, mode) in points.iter().enumerate() {
            if in_drivable_area[k] {
                failures[k] = lane_rule_failure(&reachable.match_trajectory(mode, &config));
            }
        }
    }
    Feasibility::from_failures(failures)
}

/// The first lane rule a matched trajectory breaks, in the order FR states them.
fn lane_rule_failure(m: &TrajectoryLaneMatch) -> Option<FrFailure> {
    if m.follows_lane_rules() {
        None
    } else if !m.start_lane_reachable {
        Some(FrFailure::StartLaneUnreachable)
    } else if m.steps.is_empty() || !m.all_matched() {
        Some(FrFailure::OffLane)
    } else if !m.all_connected() {
        Some(FrFailure::Disconnected)
    } else {
        Some(FrFailure::AgainstDirection)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{GroundTruth, agent_metrics};
    use lamp_map::{DrivableArea, LaneSegmentSpec};
    use lamp_shared::FUTURE_STEPS;

    fn line(x0: f64, x1: f64, y: f64) -> Vec<Point2<f64>> {
        vec![Point2::new(x0, y), Point2::new(x1, y)]
    }

    /// A 100 m road along x with three 3.5 m lanes:
    /// - lane 1, eastbound (+x), centerline y = 0;
    /// - lane 2, westbound (-x), centerline y = 3.5, lane 1's left neighbour (opposite
    ///   direction, so not a lane-change target);
    /// - lane 3, eastbound, centerline y = -3.5; lane 1's right neighbour only when
    ///   `linked`.
    ///
    /// The drivable area is the road, y in [-5.25, 5.25], x in [0, 100].
    fn road(linked: bool) -> LaneGraph {
        let lane1 = LaneSegmentSpec {
            id: 1,
            left_boundary: line(0.0, 100.0, 1.75),
            right_boundary: line(0.0, 100.0, -1.75),
            left_neighbor: Some(2),
            right_neighbor: linked.then_some(3),
            ..Default::default()
        };
        let lane2 = LaneSegmentSpec {
            id: 2,
            left_boundary: line(100.0, 0.0, 1.75),
            right_boundary: line(100.0, 0.0, 5.25),
            left_neighbor: Some(1),
            ..Default::default()
        };
        let lane3 = LaneSegmentSpec {
            id: 3,
            left_boundary: line(0.0, 100.0, -1.75),
            right_boundary: line(0.0, 100.0, -5.25),
            left_neighbor: linked.then_some(1),
            ..Default::default()
        };
        let area = DrivableArea {
            id: 10,
            boundary: vec![
                Point2::new(0.0, -5.25),
                Point2::new(100.0, -5.25),
                Point2::new(100.0, 5.25),
                Point2::new(0.0, 5.25),
            ],
        };
        LaneGraph::from_parts("test road", vec![lane1, lane2, lane3], vec![area], vec![]).unwrap()
    }

    /// Step t (0-based) of a mode is `f(t + 1)` for the step count `n = t + 1`.
    fn mode(f: impl Fn(f32) -> [f32; 2]) -> crate::Trajectory {
        std::array::from_fn(|t| f(t as f32 + 1.0))
    }

    /// The agent at (10, 0) heading east, on lane 1, and six modes:
    /// - A: 1 m per step east, ends (70, 0): in the area, on lane 1: DAC, FR.
    /// - B: 0.1 m per step west (reversing), ends (4, 0): in the area but against lane
    ///   1's direction: DAC, not FR.
    /// - C: east and 0.2 m per step south, ends (70, -12): leaves the area after step 26
    ///   (y = -5.4 < -5.25): not DAC, not FR.
    /// - D: east, drifting 0.2 m per step north up to y = 4 (inside lane 2, westbound):
    ///   in the area, but drives east on a westbound lane (and lane 2 is no lane-change
    ///   target of lane 1): DAC, not FR. Ends (70, 4).
    /// - E: standing still at (10, 0): DAC; displacements under 1 m keep the pose
    ///   heading, so it stays on lane 1 in its direction: FR. Ends (10, 0).
    /// - F: east, drifting 0.2 m per step south to y = -3.5 (lane 3's centerline): DAC;
    ///   FR only when lane 3 is lane 1's right neighbour. Ends (70, -3.5).
    fn modes() -> Modes {
        [
            mode(|n| [10.0 + n, 0.0]),
            mode(|n| [10.0 - 0.1 * n, 0.0]),
            mode(|n| [10.0 + n, -0.2 * n]),
            mode(|n| [10.0 + n, (0.2 * n).min(4.0)]),
            mode(|_| [10.0, 0.0]),
            mode(|n| [10.0 + n, (-0.2 * n).max(-3.5)]),
        ]
    }

    fn pose() -> Isometry2<f64> {
        pose_of(&AgentState {
            x: 10.0,
            y: 0.0,
            heading: 0.0,
            vx: 10.0,
            vy: 0.0,
            valid: true,
        })
    }

    #[test]
    fn lane_rules_without_the_lane_change_link() {
        // DAC: A, B, D, E, F = 5/6. FR: A, E = 2/6 (F changes to an unlinked lane).
        // DwF over {A, E}: one pair, |(70,0) - (10,0)| = 60.
        let graph = road(false);
        let f = feasibility(&graph, &pose(), &modes());
        assert_eq!(f.in_drivable_area, [true, true, false, true, true, true]);
        assert_eq!(f.feasible, [true, false, false, false, true, false]);
        assert!((f.dac() - 5.0 / 6.0).abs() < 1e-12);
        assert!((f.fr() - 2.0 / 6.0).abs() < 1e-12);
        // Why: B reverses, C leaves the area, D and F cross to lanes lane 1 has no link to.
        use FrFailure::*;
        assert_eq!(
            f.failures,
            [
                None,
                Some(AgainstDirection),
                Some(OutsideDrivableArea),
                Some(Disconnected),
                None,
                Some(Disconnected)
            ]
        );
        let gt = GroundTruth::full(modes()[0]);
        let m = agent_metrics(&modes(), &[1.0 / 6.0; MODES], &gt, Some(f)).unwrap();
        assert!((m.dwf.unwrap() - 60.0).abs() < 1e-6);
    }

    #[test]
    fn lane_change_to_a_linked_neighbour_is_feasible() {
        // As above, but lane 3 is lane 1's right neighbour: F is feasible too.
        // FR = 3/6. DwF over {A, E, F}: |A-E| = 60, |A-F| = 3.5,
        // |E-F| = sqrt(60^2 + 3.5^2) = 60.10200; mean (123.60200) / 3 = 41.20067.
        let graph = road(true);
        let f = feasibility(&graph, &pose(), &modes());
        assert_eq!(f.in_drivable_area, [true, true, false, true, true, true]);
        assert_eq!(f.feasible, [true, false, false, false, true, true]);
        let gt = GroundTruth::full(modes()[0]);
        let m = agent_metrics(&modes(), &[1.0 / 6.0; MODES], &gt, Some(f)).unwrap();
        let expected = (60.0 + 3.5 + (60.0f64 * 60.0 + 3.5 * 3.5).sqrt()) / 3.0;
        assert!((m.dwf.unwrap() - expected).abs() < 1e-6);
    }

    #[test]
    fn one_feasible_mode() {
        // Mode A and five copies of C (leaving the road): DAC = FR = 1/6; with one
        // feasible mode DwF = 0, while FPD6 is not 0: pairs A-C are |(70,0)-(70,-12)| = 12
        // (5 pairs), C-C 0 (10 pairs): FPD6 = 60 / 15 = 4.
        let all = modes();
        let modes: Modes = [all[0], all[2], all[2], all[2], all[2], all[2]];
        let graph = road(false);
        let f = feasibility(&graph, &pose(), &modes);
        assert_eq!(f.feasible, [true, false, false, false, false, false]);
        assert!((f.dac() - 1.0 / 6.0).abs() < 1e-12);
        let gt = GroundTruth::full(modes[0]);
        let m = agent_metrics(&modes, &[1.0 / 6.0; MODES], &gt, Some(f)).unwrap();
        assert_eq!(m.dwf, Some(0.0));
        assert!((m.diversity.fpd - 4.0).abs() < 1e-6);
    }

    #[test]
    fn off_the_map_nothing_is_feasible() {
        // An agent 1 km away from the road: no point is in the drivable area.
        let far: Modes = [mode(|n| [1000.0 + n, 1000.0]); MODES];
        let graph = road(true);
        let p = Isometry2::new(Vector2::new(1000.0, 1000.0), 0.0);
        let f = feasibility(&graph, &p, &far);
        assert_eq!(f.in_drivable_area, [false; MODES]);
        assert_eq!(f.feasible, [false; MODES]);
        assert_eq!(FUTURE_STEPS, far[0].len());
    }
}
