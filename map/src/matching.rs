//! Lane matching of a whole trajectory: the lanes it follows, whether each step stays
//! connected in the lane graph and whether it drives against the lane direction.
//! The lane-rule half of the FR metric (DESIGN.md section 7).

use crate::geometry::heading_difference;
use crate::graph::{LaneGraph, LaneId};
use crate::reach::{ReachableConfig, ReachableSet};
use nalgebra::{Isometry2, Point2};
use std::collections::HashMap;

/// How a trajectory is matched to lanes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryMatchConfig {
    /// A point matches a lane when it is within half the lane's local width plus this
    /// margin (metres) of its centerline.
    pub width_margin: f64,
    /// Most links (successor or same-direction neighbour) between the lanes of two
    /// consecutive matched steps for them to count as connected.
    pub max_hops: usize,
    /// The direction of travel is judged over displacements of at least this length
    /// (metres): a point takes the heading of its displacement from the last point where
    /// the heading was judged once that displacement is this long, and keeps the
    /// previous heading until then. Tracker jitter of a standing agent (centimetres per
    /// step, back and forth) says nothing about its direction.
    pub min_displacement: f64,
    /// Most candidate lanes considered per step.
    pub max_candidates: usize,
}

impl Default for TrajectoryMatchConfig {
    fn default() -> Self {
        TrajectoryMatchConfig {
            width_margin: 0.0,
            max_hops: 3,
            min_displacement: 1.0,
            max_candidates: 6,
        }
    }
}

/// The lane match of one trajectory step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepLaneMatch {
    /// The lane the point was matched to, `None` when no lane is within its width.
    pub lane_id: Option<LaneId>,
    /// Distance from the point to that lane's centerline (infinite when unmatched).
    pub distance: f64,
    /// Heading difference between the step's direction and the lane (0 when unmatched).
    pub heading_difference: f64,
    /// Whether the lane is the previous matched step's lane, or reached from it by
    /// successor and same-direction neighbour links. True for the first matched step.
    pub connected: bool,
    /// Whether the step drives against the lane's direction (heading difference over 90
    /// degrees).
    pub against_direction: bool,
}

/// The lane match of a whole trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryLaneMatch {
    /// One entry per trajectory point.
    pub steps: Vec<StepLaneMatch>,
    /// Whether the first step's lane is in the reachable set of the start pose.
    pub start_lane_reachable: bool,
}

impl TrajectoryLaneMatch {
    /// Whether every point was matched to a lane within its width.
    pub fn all_matched(&self) -> bool {
        self.steps.iter().all(|s| s.lane_id.is_some())
    }

    /// Whether every step's lane is connected to the previous step's.
    pub fn all_connected(&self) -> bool {
        self.steps.iter().all(|s| s.connected)
    }

    /// Whether some step drives against its lane's direction.
    pub fn any_against_direction(&self) -> bool {
        self.steps.iter().any(|s| s.against_direction)
    }

    /// The lane rules of FR: starts on a reachable lane, every point on a lane, every
    /// step connected, never against the lane direction. (FR also needs DAC, which
    /// [`LaneGraph::in_drivable_area`] decides.)
    pub fn follows_lane_rules(&self) -> bool {
        !self.steps.is_empty()
            && self.start_lane_reachable
            && self.all_matched()
            && self.all_connected()
            && !self.any_against_direction()
    }

    /// The lanes followed, in order, each once per visit.
    pub fn lane_sequence(&self) -> Vec<LaneId> {
        let mut out: Vec<LaneId> = Vec::new();
        for id in self.steps.iter().filter_map(|s| s.lane_id) {
            if out.last() != Some(&id) {
                out.push(id);
            }
        }
        out
    }
}

#[derive(Debug, Clone, Copy)]
struct Candidate {
    lane: u32,
    distance: f64,
    heading_difference: f64,
}

/// Penalties of the lattice search, in metres of centerline distance.
const PENALTY_DISCONNECTED: f64 = 50.0;
const PENALTY_AGAINST: f64 = 100.0;
const PENALTY_UNREACHABLE_START: f64 = 50.0;
const PENALTY_LANE_SWITCH: f64 = 0.01;

impl LaneGraph {
    /// Whether lane index `b` is `a` or reached from `a` within `max_hops` successor
    /// or same-direction neighbour links.
    pub(crate) fn connected_within(&self, a: u32, b: u32, max_hops: usize) -> bool {
        if a == b {
            return true;
        }
        let mut frontier = vec![a];
        let mut seen = vec![a];
        for _ in 0..max_hops {
            let mut next = Vec::new();
            for &x in &frontier {
                let nb = [self.left_same[x as usize], self.right_same[x as usize]];
                for y in self.successors[x as usize]
                    .iter()
                    .copied()
                    .chain(nb.into_iter().flatten())
                {
                    if y == b {
                        return true;
                    }
                    if !seen.contains(&y) {
                        seen.push(y);
                        next.push(y);
                    }
                }
            }
            if next.is_empty() {
                break;
            }
            frontier = next;
        }
        false
    }

    /// Whether lane `b` is lane `a` or reached from it within `max_hops` successor or
    /// same-direction neighbour links. False when either is not in the graph.
    pub fn lanes_connected(&self, a: LaneId, b: LaneId, max_hops: usize) -> bool {
        match (self.index.get(&a), self.index.get(&b)) {
            (Some(&i), Some(&j)) => self.connected_within(i, j, max_hops),
            _ => false,
        }
    }

    /// Lane matching of a trajectory that starts at `start_pose` (the agent's current
    /// pose; `points` are the following positions), with a reachable set of the
    /// trajectory's length plus 10 m and the default configs.
    pub fn match_trajectory(
        &self,
        start_pose: &Isometry2<f64>,
        points: &[Point2<f64>],
    ) -> TrajectoryLaneMatch {
        let mut length = 0.0;
        let mut prev = Point2::from(start_pose.translation.vector);
        for p in points {
            length += (p - prev).norm();
            prev = *p;
        }
        let reachable =
            self.reachable_lanes_with(start_pose, &ReachableConfig::with_budget(length + 10.0));
        reachable.match_trajectory(points, &TrajectoryMatchConfig::default())
    }
}

impl ReachableSet<'_> {
    /// Lane matching of a trajectory that starts at this set's pose: each point is
    /// matched to a lane within its width; among the candidates the sequence is chosen
    /// that is connected, agrees with the lane direction and starts on a reachable lane
    /// wherever it can (a small Viterbi search), then each step is judged.
    pub fn match_trajectory(
        &self,
        points: &[Point2<f64>],
        config: &TrajectoryMatchConfig,
    ) -> TrajectoryLaneMatch {
        let g = self.graph;
        // Step headings, judged over displacements of at least `min_displacement`.
        let mut heading = self.pose.rotation.angle();
        let mut anchor = Point2::from(self.pose.translation.vector);
        let mut headings = Vec::with_capacity(points.len());
        for p in points {
            let d = p - anchor;
            if d.norm() >= config.min_displacement {
                heading = d.y.atan2(d.x);
                anchor = *p;
            }
            headings.push(heading);
        }
        // Candidates per step.
        let search = g.max_lane_width() * 0.5 + config.width_margin.max(0.0);
        let cands: Vec<Vec<Candidate>> = points
            .iter()
            .zip(&headings)
            .map(|(p, &h)| {
                let mut within = g.projections_within(p, search);
                within.truncate(config.max_candidates);
                within
                    .into_iter()
                    .filter(|(i, pr)| {
                        let w = g.lanes[*i as usize].width_at(pr.station);
                        pr.distance <= 0.5 * w + config.width_margin
                    })
                    .map(|(i, pr)| Candidate {
                        lane: i,
                        distance: pr.distance,
                        heading_difference: heading_difference(h, pr.lane_heading),
                    })
                    .collect()
            })
            .collect();
        let against = |c: &Candidate| c.heading_difference > std::f64::consts::FRAC_PI_2;
        let unary = |c: &Candidate| c.distance + if against(c) { PENALTY_AGAINST } else { 0.0 };

        // Viterbi over the matched steps.
        let matched: Vec<usize> = (0..points.len())
            .filter(|&t| !cands[t].is_empty())
            .collect();
        let mut connected_cache: HashMap<(u32, u32), bool> = HashMap::new();
        let mut connected = |a: u32, b: u32| -> bool {
            *connected_cache
                .entry((a, b))
                .or_insert_with(|| g.connected_within(a, b, config.max_hops))
        };
        let mut cost: Vec<Vec<f64>> = Vec::with_capacity(matched.len());
        let mut back: Vec<Vec<usize>> = Vec::with_capacity(matched.len());
        for (k, &t) in matched.iter().enumerate() {
            let mut row = Vec::with_capacity(cands[t].len());
            let mut brow = Vec::with_capacity(cands[t].len());
            for c in &cands[t] {
                if k == 0 {
                    let start_pen = if self.contains(g.lanes[c.lane as usize].id) {
                        0.0
                    } else {
                        PENALTY_UNREACHABLE_START
                    };
                    row.push(unary(c) + start_pen);
                    brow.push(0);
                } else {
                    let pt = matched[k - 1];
                    let mut best = (f64::INFINITY, 0);
                    for (j, pc) in cands[pt].iter().enumerate() {
                        let trans = if pc.lane == c.lane {
                            0.0
                        } else if connected(pc.lane, c.lane) {
                            PENALTY_LANE_SWITCH
                        } else {
                            PENALTY_DISCONNECTED
                        };
                        let v = cost[k - 1][j] + trans;
                        if v < best.0 {
                            best = (v, j);
                        }
                    }
                    row.push(best.0 + unary(c));
                    brow.push(best.1);
                }
            }
            cost.push(row);
            back.push(brow);
        }
        let mut choice = vec![0usize; matched.len()];
        if let Some(last) = cost.last() {
            let mut j = last
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(b.1))
                .map_or(0, |(j, _)| j);
            for k in (0..matched.len()).rev() {
                choice[k] = j;
                j = back[k][j];
            }
        }

        let mut steps = vec![
            StepLaneMatch {
                lane_id: None,
                distance: f64::INFINITY,
                heading_difference: 0.0,
                connected: true,
                against_direction: false,
            };
            points.len()
        ];
        let mut prev_lane: Option<u32> = None;
        for (k, &t) in matched.iter().enumerate() {
            let c = cands[t][choice[k]];
            steps[t] = StepLaneMatch {
                lane_id: Some(g.lanes[c.lane as usize].id),
                distance: c.distance,
                heading_difference: c.heading_difference,
                connected: prev_lane.is_none_or(|p| connected(p, c.lane)),
                against_direction: against(&c),
            };
            prev_lane = Some(c.lane);
        }
        let start_lane_reachable = steps
            .first()
            .and_then(|s| s.lane_id)
            .is_some_and(|id| self.contains(id));
        TrajectoryLaneMatch {
            steps,
            start_lane_reachable,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SyntheticMapConfig;
    use nalgebra::Vector2;

    fn graph() -> LaneGraph {
        SyntheticMapConfig {
            min_lanes: 2,
            max_lanes: 2,
            ..SyntheticMapConfig::default()
        }
        .generate(5)
        .unwrap()
    }

    /// A lane with a successor, not in an intersection, at least 20 m long.
    fn road_lane(g: &LaneGraph) -> &crate::LaneSegment {
        g.lanes()
            .iter()
            .find(|l| {
                !l.is_intersection && l.length() > 20.0 && !g.successors_in_graph(l.id).is_empty()
            })
            .unwrap()
    }

    fn pose_on(l: &crate::LaneSegment, s: f64) -> Isometry2<f64> {
        let p = l.point_at(s);
        Isometry2::new(Vector2::new(p.x, p.y), l.heading_at(s))
    }

    #[test]
    fn driving_along_a_lane_and_into_its_successor_follows_the_rules() {
        let g = graph();
        let l = road_lane(&g);
        let route = g.lane_routes(l.id, 1.0, 60.0, 1).remove(0);
        let line = route.centerline(&g);
        let st = crate::geometry::cumulative_lengths(&line);
        let pts: Vec<Point2<f64>> = (1..=60)
            .map(|t| crate::geometry::point_at_station(&line, &st, t as f64 * 0.8).0)
            .collect();
        let m = g.match_trajectory(&pose_on(l, 1.0), &pts);
        assert!(m.follows_lane_rules(), "{:?}", m.steps);
        assert!(m.lane_sequence().len() >= 2);
        assert_eq!(m.lane_sequence()[0], l.id);
    }

    #[test]
    fn driving_backwards_is_against_the_direction() {
        let g = graph();
        let l = road_lane(&g);
        let s0 = l.length() - 2.0;
        let pts: Vec<Point2<f64>> = (1..=10).map(|t| l.point_at(s0 - t as f64)).collect();
        // The agent faces backwards too, so its pose matches no lane with heading.
        let back = Isometry2::new(
            pose_on(l, s0).translation.vector,
            l.heading_at(s0) + std::f64::consts::PI,
        );
        let m = g.match_trajectory(&back, &pts);
        assert!(m.any_against_direction() || !m.start_lane_reachable);
        assert!(!m.follows_lane_rules());
        // Starting on the lane facing forward then reversing: against the direction.
        let m2 = g.match_trajectory(&pose_on(l, s0), &pts);
        assert!(m2.any_against_direction());
    }

    #[test]
    fn a_standing_agent_s_jitter_is_not_against_the_direction() {
        let g = graph();
        let l = road_lane(&g);
        let pose = pose_on(l, 10.0);
        let c = l.point_at(10.0);
        // Tracker jitter: back and forth by up to 12 cm along and across the lane.
        let jitter = |t: usize| {
            let a = (t as f64 * 2.3).sin() * 0.12;
            let b = (t as f64 * 1.7).cos() * 0.06;
            Point2::new(c.x + a, c.y + b)
        };
        let pts: Vec<Point2<f64>> = (1..=60).map(jitter).collect();
        let m = g.match_trajectory(&pose, &pts);
        assert!(m.follows_lane_rules(), "{:?}", m.steps);
        // Creeping back 3 m at 5 cm per step is judged as driving backwards.
        let creep: Vec<Point2<f64>> = (1..=60)
            .map(|t| l.point_at(10.0 - 0.05 * t as f64))
            .collect();
        let m = g.match_trajectory(&pose, &creep);
        assert!(m.any_against_direction(), "{:?}", m.steps);
    }

    #[test]
    fn leaving_the_lanes_is_unmatched() {
        let g = graph();
        let l = road_lane(&g);
        let pose = pose_on(l, 2.0);
        let side = Vector2::new(-l.heading_at(2.0).sin(), l.heading_at(2.0).cos());
        let pts: Vec<Point2<f64>> = (1..=20)
            .map(|t| l.point_at(2.0) + side * (t as f64 * 2.0))
            .collect();
        let m = g.match_trajectory(&pose, &pts);
        assert!(!m.all_matched());
        assert!(!m.follows_lane_rules());
    }

    #[test]
    fn jumping_to_an_unconnected_lane_is_not_connected() {
        let g = graph();
        let l = road_lane(&g);
        // A far lane that l cannot reach in three links.
        let far = g
            .lanes()
            .iter()
            .find(|o| !g.lanes_connected(l.id, o.id, 3) && o.length() > 10.0)
            .unwrap();
        let mut pts: Vec<Point2<f64>> = (1..=5).map(|t| l.point_at(2.0 + t as f64)).collect();
        let fs = far.length() / 2.0;
        let heading = (far.point_at(fs) - pts[4])
            .y
            .atan2((far.point_at(fs) - pts[4]).x);
        let _ = heading;
        pts.extend((0..5).map(|t| far.point_at(fs + t as f64 * 0.5)));
        let m = g.match_trajectory(&pose_on(l, 2.0), &pts);
        assert!(!m.all_connected(), "{:?}", m.steps);
        assert!(!m.follows_lane_rules());
    }

    #[test]
    fn changing_to_a_same_direction_neighbour_is_connected() {
        let g = graph();
        let l = g
            .lanes()
            .iter()
            .find(|l| l.length() > 20.0 && g.lane_change_neighbors(l.id).1.is_some())
            .unwrap();
        let right = g.lane(g.lane_change_neighbors(l.id).1.unwrap()).unwrap();
        let pose = pose_on(l, 2.0);
        let mut pts: Vec<Point2<f64>> = (1..=5).map(|t| l.point_at(2.0 + t as f64)).collect();
        let target =
            crate::geometry::project_on_polyline(&right.centerline, &right.stations, &pts[4]);
        pts.extend((1..=5).map(|t| right.point_at(target.station + t as f64)));
        let m = g.match_trajectory(&pose, &pts);
        assert!(m.follows_lane_rules(), "{:?}", m.steps);
        assert!(m.lane_sequence().contains(&right.id));
    }
}
