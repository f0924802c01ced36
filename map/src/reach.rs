//! Reachable lanes from a pose, and lane routes along successors.

use crate::geometry::distance_to_polyline_part;
use crate::graph::{LaneGraph, LaneId};
use crate::query::LaneMatch;
use nalgebra::{Isometry2, Point2};
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

/// How the current lanes of a pose are matched and how far the walk goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReachableConfig {
    /// Distance budget along the lanes from the pose, metres.
    pub budget: f64,
    /// A lane matches the pose when the pose is within half the lane's width plus this
    /// margin of its centerline (metres) ...
    pub match_margin: f64,
    /// ... and when no lane matches that way, the nearest lane within this distance
    /// (metres) is taken.
    pub max_match_distance: f64,
    /// Largest heading difference between the pose and a matched lane, radians.
    pub max_heading_difference: f64,
    /// Most lanes matched as current lanes.
    pub max_start_lanes: usize,
    /// Whether the walk may change to a same-direction left/right neighbour.
    pub lane_changes: bool,
    /// Budget a lane change costs, metres.
    pub lane_change_cost: f64,
}

impl Default for ReachableConfig {
    fn default() -> Self {
        ReachableConfig {
            budget: 100.0,
            match_margin: 0.5,
            max_match_distance: 4.0,
            max_heading_difference: std::f64::consts::FRAC_PI_3,
            max_start_lanes: 4,
            lane_changes: true,
            lane_change_cost: 0.0,
        }
    }
}

impl ReachableConfig {
    /// The default config with another budget.
    pub fn with_budget(budget: f64) -> ReachableConfig {
        ReachableConfig {
            budget,
            ..ReachableConfig::default()
        }
    }

    /// A budget for an agent at `speed` m/s over `horizon_s` seconds: 1.5 times the
    /// distance at constant speed, plus 10 m (so slow agents still see the lanes ahead).
    pub fn for_speed(speed: f64, horizon_s: f64) -> ReachableConfig {
        let speed = if speed.is_finite() { speed.abs() } else { 0.0 };
        Self::with_budget(1.5 * speed * horizon_s.max(0.0) + 10.0)
    }
}

/// One lane of a reachable set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReachableLane {
    /// The lane segment.
    pub lane_id: LaneId,
    /// Distance along lanes from the pose to this lane's start: `entry_distance -
    /// from_station` (negative for a lane the pose is on: minus its station).
    pub cost_to_start: f64,
    /// Start of the reachable stretch of the centerline (station, metres).
    pub from_station: f64,
    /// End of the reachable stretch of the centerline (station, metres).
    pub to_station: f64,
    /// Distance along lanes from the pose to `from_station` (0 for a start lane).
    pub entry_distance: f64,
    /// Lane changes on the way here.
    pub lane_changes: u32,
    /// Whether this is a lane the pose was matched to.
    pub is_start: bool,
    /// The lane this one was reached from (`None` for a start lane).
    pub reached_from: Option<LaneId>,
}

/// The lanes reachable from a pose within a distance budget along the lanes.
///
/// Borrows the graph it was computed on.
#[derive(Debug, Clone)]
pub struct ReachableSet<'g> {
    pub(crate) graph: &'g LaneGraph,
    pub(crate) pose: Isometry2<f64>,
    pub(crate) start_matches: Vec<LaneMatch>,
    /// Sorted by lane id.
    pub(crate) lanes: Vec<ReachableLane>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct HeapItem {
    cost: f64,
    lane: u32,
}
impl Eq for HeapItem {}
impl Ord for HeapItem {
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .cost
            .total_cmp(&self.cost)
            .then(other.lane.cmp(&self.lane))
    }
}
impl PartialOrd for HeapItem {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl<'g> ReachableSet<'g> {
    /// The pose the set was computed from.
    pub fn pose(&self) -> &Isometry2<f64> {
        &self.pose
    }

    /// The lanes the pose was matched to (its current lanes), best first.
    pub fn start_lanes(&self) -> &[LaneMatch] {
        &self.start_matches
    }

    /// Every reachable lane, sorted by lane id.
    pub fn lanes(&self) -> &[ReachableLane] {
        &self.lanes
    }

    /// Whether no lane is reachable (the pose matched no lane).
    pub fn is_empty(&self) -> bool {
        self.lanes.is_empty()
    }

    /// Number of reachable lanes.
    pub fn len(&self) -> usize {
        self.lanes.len()
    }

    /// Whether a lane is in the set.
    pub fn contains(&self, lane_id: LaneId) -> bool {
        self.get(lane_id).is_some()
    }

    /// The reachable lane with this id.
    pub fn get(&self, lane_id: LaneId) -> Option<&ReachableLane> {
        self.lanes
            .binary_search_by_key(&lane_id, |l| l.lane_id)
            .ok()
            .map(|i| &self.lanes[i])
    }

    /// The graph the set was computed on.
    pub fn graph(&self) -> &'g LaneGraph {
        self.graph
    }

    /// Distance from a point to the nearest reachable stretch of centerline (each
    /// reachable lane between its `from_station` and `to_station`); infinite when the
    /// set is empty. What the intention selector's teacher measures for primitive
    /// endpoints.
    pub fn distance_to(&self, p: &Point2<f64>) -> f64 {
        self.distance_to_beyond(p, 0.0)
    }

    /// Distance from `p` to the reachable stretches that lie at least `min_travel` metres
    /// along the lanes from the pose (where an agent that cannot stop sooner may be);
    /// infinite when there are none.
    pub fn distance_to_beyond(&self, p: &Point2<f64>, min_travel: f64) -> f64 {
        let mut best = f64::INFINITY;
        for r in &self.lanes {
            let from = r.from_station + (min_travel - r.entry_distance).max(0.0);
            if from > r.to_station {
                continue;
            }
            let Some(&i) = self.graph.index.get(&r.lane_id) else {
                continue;
            };
            let (lo, hi) = self.graph.lane_boxes[i as usize];
            let dx = (lo[0] - p.x).max(p.x - hi[0]).max(0.0);
            let dy = (lo[1] - p.y).max(p.y - hi[1]).max(0.0);
            if dx * dx + dy * dy >= best * best {
                continue;
            }
            let l = &self.graph.lanes[i as usize];
            let d = distance_to_polyline_part(&l.centerline, &l.stations, from, r.to_station, p);
            best = best.min(d);
        }
        best
    }
}

impl LaneGraph {
    /// The lanes a pose is on: those within half their width plus
    /// `config.match_margin` whose heading is within `config.max_heading_difference`,
    /// best (nearest) first; when there are none, the nearest lane within
    /// `config.max_match_distance` whose heading agrees. Empty when none is near.
    pub fn match_pose(&self, pose: &Isometry2<f64>, config: &ReachableConfig) -> Vec<LaneMatch> {
        let reach = config
            .max_match_distance
            .max(config.match_margin + 0.5 * self.max_lane_width());
        let mut candidates: Vec<LaneMatch> = self
            .nearest_lanes(pose, config.max_start_lanes.max(1) * 3, reach)
            .into_iter()
            .filter(|m| m.heading_difference <= config.max_heading_difference)
            .collect();
        let within: Vec<LaneMatch> = candidates
            .iter()
            .filter(|m| {
                let w = self.lane(m.lane_id).map_or(0.0, |l| l.width_at(m.station));
                m.distance <= 0.5 * w + config.match_margin
            })
            .copied()
            .take(config.max_start_lanes)
            .collect();
        if !within.is_empty() {
            return within;
        }
        candidates.retain(|m| m.distance <= config.max_match_distance);
        candidates.truncate(1);
        candidates
    }

    /// Widest mean lane width of the graph (metres), 0 when empty.
    pub(crate) fn max_lane_width(&self) -> f64 {
        self.max_width
    }

    /// The lanes reachable from a pose within `budget_m` metres along the lanes, with
    /// the default [`ReachableConfig`] otherwise.
    pub fn reachable_lanes(&self, pose: &Isometry2<f64>, budget_m: f64) -> ReachableSet<'_> {
        self.reachable_lanes_with(pose, &ReachableConfig::with_budget(budget_m))
    }

    /// The lanes reachable from a pose: its current lanes are matched by distance and
    /// heading ([`LaneGraph::match_pose`]), then successors and same-direction
    /// left/right neighbours are walked (shortest distance first) while the distance
    /// along the lanes from the pose stays within the budget. A lane change happens at
    /// the station where the walk entered the lane and costs
    /// `config.lane_change_cost`; each lane keeps the entry reached with the least
    /// distance.
    pub fn reachable_lanes_with(
        &self,
        pose: &Isometry2<f64>,
        config: &ReachableConfig,
    ) -> ReachableSet<'_> {
        let start_matches = self.match_pose(pose, config);
        let budget = if config.budget.is_finite() {
            config.budget.max(0.0)
        } else {
            0.0
        };
        let mut best: HashMap<u32, ReachableLane> = HashMap::new();
        let mut heap = BinaryHeap::new();
        let entry = |lane: u32, travelled: f64, from: f64, changes: u32, parent: Option<LaneId>| {
            ReachableLane {
                lane_id: self.lanes[lane as usize].id,
                cost_to_start: travelled - from,
                from_station: from,
                to_station: 0.0,
                entry_distance: travelled,
                lane_changes: changes,
                is_start: parent.is_none(),
                reached_from: parent,
            }
        };
        for m in &start_matches {
            let Some(&i) = self.index.get(&m.lane_id) else {
                continue;
            };
            if let std::collections::hash_map::Entry::Vacant(v) = best.entry(i) {
                v.insert(entry(i, 0.0, m.station, 0, None));
                heap.push(HeapItem { cost: 0.0, lane: i });
            }
        }
        while let Some(HeapItem { cost, lane }) = heap.pop() {
            let Some(cur) = best.get(&lane).copied() else {
                continue;
            };
            if cost > cur.entry_distance {
                continue;
            }
            let l = &self.lanes[lane as usize];
            let mut relax = |j: u32,
                             travelled: f64,
                             from: f64,
                             changes: u32,
                             heap: &mut BinaryHeap<HeapItem>| {
                if travelled >= budget {
                    return;
                }
                if best.get(&j).is_none_or(|r| travelled < r.entry_distance) {
                    best.insert(j, entry(j, travelled, from, changes, Some(l.id)));
                    heap.push(HeapItem {
                        cost: travelled,
                        lane: j,
                    });
                }
            };
            let to_end = cur.entry_distance + (l.length() - cur.from_station).max(0.0);
            for &s in &self.successors[lane as usize] {
                relax(s, to_end, 0.0, cur.lane_changes, &mut heap);
            }
            if config.lane_changes {
                let here = l.point_at(cur.from_station);
                for n in [
                    self.left_same[lane as usize],
                    self.right_same[lane as usize],
                ]
                .into_iter()
                .flatten()
                {
                    let nl = &self.lanes[n as usize];
                    let from =
                        crate::geometry::project_on_polyline(&nl.centerline, &nl.stations, &here)
                            .station;
                    relax(
                        n,
                        cur.entry_distance + config.lane_change_cost,
                        from,
                        cur.lane_changes + 1,
                        &mut heap,
                    );
                }
            }
        }
        let mut lanes: Vec<ReachableLane> = best
            .into_iter()
            .map(|(i, mut r)| {
                let len = self.lanes[i as usize].length();
                r.from_station = r.from_station.clamp(0.0, len);
                r.to_station =
                    (r.from_station + budget - r.entry_distance).clamp(r.from_station, len);
                r
            })
            .collect();
        lanes.sort_by_key(|r| r.lane_id);
        ReachableSet {
            graph: self,
            pose: *pose,
            start_matches,
            lanes,
        }
    }
}

/// A sequence of lanes joined by successor links, from a start station on the first.
#[derive(Debug, Clone, PartialEq)]
pub struct LaneRoute {
    /// The lanes, in driving order.
    pub lanes: Vec<LaneId>,
    /// Station on the first lane where the route starts, metres.
    pub start_station: f64,
    /// Length of the route from the start station to the end of its last lane, metres.
    pub length: f64,
    /// Whether the route stops short of the length asked for (a map edge or a lane
    /// without successors in the graph).
    pub ends_at_map_edge: bool,
}

impl LaneRoute {
    /// The route's centerline from its start station to its end, as one polyline.
    pub fn centerline(&self, graph: &LaneGraph) -> Vec<Point2<f64>> {
        let mut out: Vec<Point2<f64>> = Vec::new();
        for (k, id) in self.lanes.iter().enumerate() {
            let Some(l) = graph.lane(*id) else { break };
            if k == 0 {
                out.push(l.point_at(self.start_station));
                for (p, s) in l.centerline.iter().zip(&l.stations) {
                    if *s > self.start_station + 1e-6 {
                        out.push(*p);
                    }
                }
            } else {
                for p in &l.centerline {
                    if out.last().is_none_or(|q| (q - p).norm() > 1e-6) {
                        out.push(*p);
                    }
                }
            }
        }
        out
    }
}

impl LaneGraph {
    /// Every route along successor links from `station` on lane `start`, each as long as
    /// `length` metres or ending at a map edge, at most `max_routes` (depth first,
    /// successors in file order). Empty when `start` is not in the graph.
    pub fn lane_routes(
        &self,
        start: LaneId,
        station: f64,
        length: f64,
        max_routes: usize,
    ) -> Vec<LaneRoute> {
        let mut out = Vec::new();
        let Some(&i) = self.index.get(&start) else {
            return out;
        };
        let l0 = &self.lanes[i as usize];
        let station = station.clamp(0.0, l0.length());
        let mut path = vec![i];
        self.routes_dfs(
            &mut path,
            l0.length() - station,
            station,
            length,
            max_routes,
            &mut out,
        );
        out
    }

    fn routes_dfs(
        &self,
        path: &mut Vec<u32>,
        so_far: f64,
        start_station: f64,
        length: f64,
        max_routes: usize,
        out: &mut Vec<LaneRoute>,
    ) {
        if out.len() >= max_routes {
            return;
        }
        let last = *path.last().unwrap_or(&0);
        let succ: Vec<u32> = self.successors[last as usize]
            .iter()
            .copied()
            .filter(|s| !path.contains(s))
            .collect();
        if so_far >= length || succ.is_empty() || path.len() > 64 {
            out.push(LaneRoute {
                lanes: path.iter().map(|&j| self.lanes[j as usize].id).collect(),
                start_station,
                length: so_far,
                ends_at_map_edge: so_far < length,
            });
            return;
        }
        for s in succ {
            path.push(s);
            let len = self.lanes[s as usize].length();
            self.routes_dfs(path, so_far + len, start_station, length, max_routes, out);
            path.pop();
            if out.len() >= max_routes {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SyntheticMapConfig;
    use nalgebra::Vector2;

    #[test]
    fn budget_limits_the_walk_and_stretches() {
        let g = SyntheticMapConfig::default().generate(11).unwrap();
        let l = g
            .lanes()
            .iter()
            .find(|l| !l.is_intersection && l.length() > 10.0)
            .unwrap();
        let p = l.point_at(1.0);
        let pose = Isometry2::new(Vector2::new(p.x, p.y), l.heading_at(1.0));
        let small = g.reachable_lanes(&pose, 5.0);
        assert!(small.contains(l.id));
        let r = small.get(l.id).unwrap();
        assert!(r.is_start);
        assert!((r.from_station - 1.0).abs() < 1e-6 && (r.to_station - 6.0).abs() < 1e-6);
        // A point on the lane beyond the budget is farther than one inside it.
        assert!(small.distance_to(&l.point_at(3.0)) < 1e-6);
        assert!(small.distance_to(&l.point_at(9.0)) > 2.0);
        // Only the stretch at least 3 m along counts with a minimum travel of 3 m.
        assert!(small.distance_to_beyond(&l.point_at(5.0), 3.0) < 1e-6);
        let near = small.distance_to_beyond(&l.point_at(2.0), 3.0);
        assert!((near - 2.0).abs() < 1e-3, "{near}");
        assert!(
            small
                .distance_to_beyond(&l.point_at(2.0), 6.0)
                .is_infinite()
        );
        let big = g.reachable_lanes(&pose, 300.0);
        assert!(big.len() > small.len());
        for lane in small.lanes() {
            assert!(big.contains(lane.lane_id));
        }
        // Reversed heading: no start lane among the forward lanes here.
        let back = Isometry2::new(
            Vector2::new(p.x, p.y),
            l.heading_at(1.0) + std::f64::consts::PI,
        );
        assert!(!g.reachable_lanes(&back, 50.0).contains(l.id));
    }

    #[test]
    fn routes_follow_successors_and_cover_the_length() {
        let g = SyntheticMapConfig::default().generate(2).unwrap();
        for l in g.lanes().iter().take(30) {
            for r in g.lane_routes(l.id, 0.0, 80.0, 8) {
                assert_eq!(r.lanes[0], l.id);
                for w in r.lanes.windows(2) {
                    assert!(g.successors_in_graph(w[0]).contains(&w[1]));
                }
                assert!(r.ends_at_map_edge || r.length >= 80.0);
                let line = r.centerline(&g);
                assert!((crate::geometry::polyline_length(&line) - r.length).abs() < 1.0);
            }
        }
    }
}
