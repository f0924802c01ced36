//! Lane following: the lane graph alone predicts where an agent goes.
//!
//! The agent's current lanes are matched by distance and heading; every route along
//! successor links (and, with a lower weight, from a same-direction neighbour: a lane
//! change, where the agent is fast enough to join it no steeper than about 17 degrees)
//! gives one mode, driven with the agent's speed profile (its current speed with
//! its recent acceleration fading out) while its lateral offset from the centerline
//! decays. A route's weight is its start lane's match quality times one over the number
//! of choices at each fork. Routes that end within a metre of each other merge; when
//! fewer than [`MODES`] remain, slower and faster variants of the likeliest routes pad
//! the set. Probabilities sum to 1. Everything is in the world frame. Agents with no
//! lane near get the kinematic prediction instead.

use crate::{PredictError, Predictor};
use lamp_map::{Isometry2, LaneGraph, LaneMatch, LaneType, Point2, ReachableConfig, Vector2};
use lamp_shared::limits::{FUTURE_STEPS, MODES, STEP_SECONDS};
use lamp_shared::{Agent, AgentPrediction, AgentStatus, AgentType, Scene};
use std::sync::Arc;

/// Model id of the lane-following predictor.
pub const LANE_FOLLOWING_MODEL_ID: &str = "lane-following-v1";

/// Time constant of the decay of the lateral offset from the centerline, seconds.
const OFFSET_DECAY_S: f64 = 1.5;
/// Time constant of the fading of the observed acceleration, seconds.
const ACCEL_FADE_S: f64 = 2.0;
/// Highest speed a mode reaches, m/s.
const MAX_SPEED: f64 = 40.0;
/// Routes whose end points are closer than this (metres) are one mode.
const MERGE_DISTANCE: f64 = 1.0;
/// Steepest a mode may close its start offset from a route that the agent is not on,
/// as lateral metres per metre travelled at the start (about 17 degrees): a route whose
/// offset, closing with [`OFFSET_DECAY_S`], would need more at the agent's speed is left
/// out. A standing or slow car does not change lanes sideways.
const MAX_JOIN_SLOPE: f64 = 0.3;
/// A route whose start offset is within this (metres) of the nearest route's is one the
/// agent is on, kept at any speed.
const ON_ROUTE_MARGIN_M: f64 = 1.0;
/// Weight factor of a route that starts with a lane change.
const LANE_CHANGE_WEIGHT: f64 = 0.2;
/// Speed factors of the padding variants and their weight factors.
const SPEED_VARIANTS: [(f64, f64); 4] = [(0.75, 0.3), (1.25, 0.3), (0.5, 0.15), (1.5, 0.15)];

/// The lane-following predictor over a shared lane graph.
#[derive(Debug, Clone)]
pub struct LaneFollowingPredictor {
    graph: Arc<LaneGraph>,
}

impl LaneFollowingPredictor {
    /// A predictor on this graph.
    pub fn new(graph: Arc<LaneGraph>) -> LaneFollowingPredictor {
        LaneFollowingPredictor { graph }
    }

    /// The graph it predicts on.
    pub fn graph(&self) -> &Arc<LaneGraph> {
        &self.graph
    }
}

impl Predictor for LaneFollowingPredictor {
    fn model_id(&self) -> &str {
        LANE_FOLLOWING_MODEL_ID
    }

    /// Agents with a lane near get a lane-following prediction (status `Ok`); others the
    /// kinematic prediction of [`crate::kinematic::predict_agent`] (status
    /// `FallbackKinematic`).
    fn predict(
        &mut self,
        scene: &Scene,
        out: &mut Vec<AgentPrediction>,
    ) -> Result<(), PredictError> {
        for agent in scene.agents.iter().filter(|a| a.predict) {
            let p = match predict_agent(&self.graph, agent) {
                Some(p) => p,
                None => match crate::kinematic::predict_agent(agent) {
                    Some(mut p) => {
                        p.status = AgentStatus::FallbackKinematic;
                        p
                    }
                    None => AgentPrediction::empty(agent.track_id, AgentStatus::NoValidHistory),
                },
            };
            out.push(p);
        }
        Ok(())
    }
}

/// The agent's current pose, speed (m/s) and acceleration (m/s^2) from its history.
fn motion(agent: &Agent) -> Option<(Isometry2<f64>, f64, f64)> {
    let (idx, s) = agent.last_valid()?;
    let speed = (s.vx as f64).hypot(s.vy as f64);
    let pose = Isometry2::new(Vector2::new(s.x as f64, s.y as f64), s.heading as f64);
    if !(speed.is_finite() && pose.translation.vector.iter().all(|v| v.is_finite())) {
        return None;
    }
    // Acceleration over the last second (or what of it is observed).
    let mut accel = 0.0;
    for back in (3..=10).rev() {
        if idx >= back
            && let Some(e) = agent.history.get(idx - back).filter(|e| e.valid)
        {
            let v0 = (e.vx as f64).hypot(e.vy as f64);
            accel = (speed - v0) / (back as f64 * STEP_SECONDS as f64);
            break;
        }
    }
    let accel = if accel.is_finite() {
        accel.clamp(-4.0, 3.0)
    } else {
        0.0
    };
    Some((pose, speed, accel))
}

/// Distance travelled by time `t` with speed `v0`, acceleration `a` fading with
/// [`ACCEL_FADE_S`], speed kept in `[0, MAX_SPEED]` (integrated per step).
fn travel_profile(v0: f64, a: f64, factor: f64) -> [f64; FUTURE_STEPS] {
    let dt = STEP_SECONDS as f64;
    let fade = accel_fade();
    let mut out = [0.0; FUTURE_STEPS];
    let mut s = 0.0;
    for (k, o) in out.iter_mut().enumerate() {
        let v = ((v0 + a * ACCEL_FADE_S * fade[k]) * factor).clamp(0.0, MAX_SPEED);
        s += v * dt;
        *o = s;
    }
    out
}

/// A route an agent can follow from its pose: the route's centerline (world frame), its
/// cumulative stations, the agent's lateral offset from it at the start (metres, left
/// positive) and its weight (the start lane's match quality times one over the number of
/// choices at each fork; lower for a lane change).
#[derive(Debug, Clone, PartialEq)]
pub struct RouteLine {
    /// Centerline points from the agent's start station, world frame.
    pub line: Vec<Point2<f64>>,
    /// Cumulative length along `line` at each point, metres.
    pub stations: Vec<f64>,
    /// The agent's lateral offset from the centerline at the start, metres.
    pub offset: f64,
    /// The route's weight (unnormalised).
    pub weight: f64,
}

impl RouteLine {
    /// The centerline's point `travel` metres along the route and its direction there;
    /// past the route's end, straight on.
    pub fn centerline_at(&self, travel: f64) -> (Point2<f64>, Vector2<f64>) {
        let total = self.stations.last().copied().unwrap_or(0.0);
        let n = self.line.len();
        let (base, seg) =
            lamp_map::geometry::point_at_station(&self.line, &self.stations, travel.min(total));
        let seg = seg.min(n.saturating_sub(2));
        let dir = match (self.line.get(seg), self.line.get(seg + 1)) {
            (Some(a), Some(b)) => lamp_map::geometry::direction(a, b, Vector2::x()),
            _ => Vector2::x(),
        };
        (base + dir * (travel - total).max(0.0), dir)
    }

    /// The centerline's points at each of `travels` (metres along the route, in
    /// nondecreasing order), as [`RouteLine::centerline_at`] places each: the points of
    /// [`RouteLine::centerline_along`].
    pub fn centerline_points(&self, travels: impl IntoIterator<Item = f64>) -> Vec<Point2<f64>> {
        self.centerline_along(travels)
            .into_iter()
            .map(|(point, _)| point)
            .collect()
    }

    /// The centerline's point and direction at each of `travels` (metres along the route,
    /// in nondecreasing order), as [`RouteLine::centerline_at`] gives each, in one pass
    /// along the line instead of a search per point, each segment's direction computed
    /// once. A travel below the one before it starts the pass again, so any order is
    /// answered correctly, if more slowly.
    pub fn centerline_along(
        &self,
        travels: impl IntoIterator<Item = f64>,
    ) -> Vec<(Point2<f64>, Vector2<f64>)> {
        let total = self.stations.last().copied().unwrap_or(0.0);
        let n = self.line.len();
        let mut segment_end = 1;
        let mut previous = f64::NEG_INFINITY;
        let mut direction: Option<(usize, Vector2<f64>)> = None;
        // Past the end the line goes straight on from its last point: that point and
        // its direction found once (a reference line reaches far past a short route).
        let mut end: Option<(Point2<f64>, Vector2<f64>)> = None;
        travels
            .into_iter()
            .map(|travel| {
                if travel >= total && total > 0.0 && n >= 2 {
                    let (point, dir) = *end.get_or_insert_with(|| self.centerline_at(total));
                    return (point + dir * (travel - total), dir);
                }
                if !(travel > 0.0 && travel < total && n >= 2) || travel < previous {
                    segment_end = 1;
                    previous = f64::NEG_INFINITY;
                    return self.centerline_at(travel);
                }
                previous = travel;
                // The first vertex past `travel`, as `point_at_station` finds it; within
                // the line the straight-on term of `centerline_at` is zero.
                while segment_end < n - 1 && self.stations[segment_end] <= travel {
                    segment_end += 1;
                }
                let i = segment_end;
                let (s0, s1) = (self.stations[i - 1], self.stations[i]);
                let t = if s1 > s0 {
                    (travel - s0) / (s1 - s0)
                } else {
                    0.0
                };
                let (a, b) = (self.line[i - 1], self.line[i]);
                let dir = match direction {
                    Some((segment, dir)) if segment == i - 1 => dir,
                    _ => {
                        let dir = lamp_map::geometry::direction(&a, &b, Vector2::x());
                        direction = Some((i - 1, dir));
                        dir
                    }
                };
                (a + (b - a) * t, dir)
            })
            .collect()
    }

    /// The agent's offset from the centerline (left positive) `t` seconds from now: the
    /// start offset decaying with a time constant of 1.5 s.
    pub fn offset_at(&self, t: f64) -> f64 {
        self.offset * offset_decay_at(t)
    }

    /// [`RouteLine::offset_at`] at each future step (step `k` at `(k + 1)` steps from
    /// now), from the decay factors computed once.
    pub fn offsets(&self) -> [f64; FUTURE_STEPS] {
        let decay = offset_decay();
        std::array::from_fn(|k| self.offset * decay[k])
    }

    /// The point `travel` metres along the route at `t` seconds, offset from the
    /// centerline by [`RouteLine::offset_at`]; past the route's end, straight on.
    pub fn point_at(&self, travel: f64, t: f64) -> Point2<f64> {
        self.point_offset(travel, self.offset_at(t))
    }

    /// The point `travel` metres along the route, `offset` metres left of the centerline.
    fn point_offset(&self, travel: f64, offset: f64) -> Point2<f64> {
        let (p, dir) = self.centerline_at(travel);
        p + Vector2::new(-dir.y, dir.x) * offset
    }

    /// The points along the route at the travelled distances `travel` (one per future
    /// step).
    pub fn along(&self, travel: &[f64; FUTURE_STEPS]) -> [[f32; 2]; FUTURE_STEPS] {
        let offsets = self.offsets();
        let mut out = [[0.0f32; 2]; FUTURE_STEPS];
        let centerline = self.centerline_along(travel.iter().copied());
        for (k, (o, (p, dir))) in out.iter_mut().zip(centerline).enumerate() {
            // `point_at` at t = (k + 1) steps.
            let p = p + Vector2::new(-dir.y, dir.x) * offsets[k];
            *o = [p.x as f32, p.y as f32];
        }
        out
    }
}

/// How much of the observed acceleration has acted by each future step,
/// `1 - exp(-t / ACCEL_FADE_S)`, computed once.
fn accel_fade() -> &'static [f64; FUTURE_STEPS] {
    static FADE: std::sync::OnceLock<[f64; FUTURE_STEPS]> = std::sync::OnceLock::new();
    FADE.get_or_init(|| std::array::from_fn(|k| 1.0 - (-step_time(k) / ACCEL_FADE_S).exp()))
}

/// The factor by which the start offset has decayed at each future step (what
/// [`RouteLine::offset_at`] multiplies by), computed once.
fn offset_decay() -> &'static [f64; FUTURE_STEPS] {
    static DECAY: std::sync::OnceLock<[f64; FUTURE_STEPS]> = std::sync::OnceLock::new();
    DECAY.get_or_init(|| std::array::from_fn(|k| offset_decay_at(step_time(k))))
}

/// The factor by which the start offset has decayed after `t` seconds.
fn offset_decay_at(t: f64) -> f64 {
    (-t / OFFSET_DECAY_S).exp()
}

/// The time of future step `k` (0-based), seconds from now.
fn step_time(k: usize) -> f64 {
    (k + 1) as f64 * STEP_SECONDS as f64
}

/// Every route an agent of type `agent_type` at `pose` can follow for `length` metres:
/// from each lane its pose matches (lanes of its kind when any match), and, weighted
/// lower, from their same-direction neighbours (lane changes); up to 8 routes from each
/// start. Empty when no lane matches the pose.
pub fn route_lines(
    graph: &LaneGraph,
    agent_type: AgentType,
    pose: &Isometry2<f64>,
    length: f64,
) -> Vec<RouteLine> {
    let mut starts: Vec<LaneMatch> = graph.match_pose(pose, &ReachableConfig::default());
    let fits = |m: &LaneMatch| {
        let t = graph.lane(m.lane_id).map(|l| l.lane_type);
        match agent_type {
            AgentType::Cyclist => true,
            AgentType::Bus => t != Some(LaneType::Bike),
            _ => t == Some(LaneType::Vehicle) || t == Some(LaneType::Bus),
        }
    };
    if starts.iter().any(fits) {
        starts.retain(fits);
    }
    let position = Point2::from(pose.translation.vector);
    // Start points: each matched lane, and its same-direction neighbours (lane changes).
    let mut origins: Vec<(lamp_map::LaneId, f64, f64, f64)> = Vec::new(); // lane, station, offset, weight
    for m in &starts {
        let w = (-0.5 * (m.distance / 1.5).powi(2)).exp()
            * (-0.5 * (m.heading_difference / 0.5).powi(2)).exp();
        origins.push((m.lane_id, m.station, m.offset, w.max(1e-6)));
    }
    for m in &starts {
        let (left, right) = graph.lane_change_neighbors(m.lane_id);
        for n in [left, right].into_iter().flatten() {
            if origins.iter().any(|o| o.0 == n) {
                continue;
            }
            let Some(l) = graph.lane(n) else { continue };
            let pr = lamp_map::geometry::project_on_polyline(&l.centerline, &l.stations, &position);
            origins.push((n, pr.station, pr.offset, LANE_CHANGE_WEIGHT * 0.5));
        }
    }
    let mut out = Vec::new();
    for (lane, station, offset, w) in origins {
        for r in graph.lane_routes(lane, station, length, 8) {
            // One over the number of choices at each fork.
            let mut prior = 1.0;
            for id in &r.lanes[..r.lanes.len().saturating_sub(1)] {
                prior /= graph.successors_in_graph(*id).len().max(1) as f64;
            }
            let line = r.centerline(graph);
            if line.len() < 2 {
                continue;
            }
            let stations = lamp_map::geometry::cumulative_lengths(&line);
            out.push(RouteLine {
                line,
                stations,
                offset,
                weight: w * prior,
            });
        }
    }
    out
}

/// A mode candidate: its points and weight.
struct Mode {
    points: [[f32; 2]; FUTURE_STEPS],
    weight: f64,
}

/// The lane-following prediction of one agent, or `None` when it has no valid state,
/// is not a road vehicle or cyclist, or no lane matches its pose. Status is `Ok`; a
/// caller using it as a fallback sets its own status.
pub fn predict_agent(graph: &LaneGraph, agent: &Agent) -> Option<AgentPrediction> {
    if !(agent.agent_type.is_vehicle_like() || agent.agent_type == AgentType::Cyclist) {
        return None;
    }
    let (pose, speed, accel) = motion(agent)?;
    let travel = travel_profile(speed, accel, 1.0);
    let needed = travel[FUTURE_STEPS - 1] * SPEED_VARIANTS[3].0 + 5.0;
    let mut routes = route_lines(graph, agent.agent_type, &pose, needed);
    keep_joinable(&mut routes, speed);
    let mut modes: Vec<Mode> = Vec::new();
    for r in &routes {
        push_merged(&mut modes, r.along(&travel), r.weight);
    }
    if modes.is_empty() {
        return None;
    }
    modes.sort_by(|a, b| b.weight.total_cmp(&a.weight));
    modes.truncate(MODES);
    // Pad with speed variants of the likeliest routes.
    routes.sort_by(|a, b| b.weight.total_cmp(&a.weight));
    'pad: for &(factor, wf) in &SPEED_VARIANTS {
        for r in &routes {
            if modes.len() >= MODES {
                break 'pad;
            }
            let points = r.along(&travel_profile(speed, accel, factor));
            let before = modes.len();
            push_merged(&mut modes, points, r.weight * wf);
            if modes.len() > before {
                break;
            }
        }
    }
    // Still short (a standing agent: every variant is the same point): repeat the best.
    while modes.len() < MODES {
        let points = modes[0].points;
        modes.push(Mode {
            points,
            weight: 0.0,
        });
    }
    let total: f64 = modes.iter().map(|m| m.weight).sum();
    let mut pred = AgentPrediction::empty(agent.track_id, AgentStatus::Ok);
    for (k, m) in modes.iter().enumerate() {
        pred.modes[k] = m.points;
        pred.probs[k] = if total > 0.0 {
            (m.weight / total) as f32
        } else {
            1.0 / MODES as f32
        };
    }
    let sum: f32 = pred.probs.iter().sum();
    if sum > 0.0 {
        for p in pred.probs.iter_mut() {
            *p /= sum;
        }
    }
    Some(pred)
}

/// Leaves out of `routes` those the agent, at `speed` m/s, is not on and could not join
/// at most [`MAX_JOIN_SLOPE`] steep: a start offset more than [`ON_ROUTE_MARGIN_M`]
/// beyond the nearest route's, closing at `offset / OFFSET_DECAY_S` m/s sideways, faster
/// than `MAX_JOIN_SLOPE * speed`.
fn keep_joinable(routes: &mut Vec<RouteLine>, speed: f64) {
    let nearest = routes
        .iter()
        .map(|r| r.offset.abs())
        .fold(f64::INFINITY, f64::min);
    routes.retain(|r| {
        let offset = r.offset.abs();
        offset <= nearest + ON_ROUTE_MARGIN_M || offset / OFFSET_DECAY_S <= MAX_JOIN_SLOPE * speed
    });
}

/// Adds a mode, or merges its weight into an existing one that ends within
/// [`MERGE_DISTANCE`] and stays close all along.
fn push_merged(modes: &mut Vec<Mode>, points: [[f32; 2]; FUTURE_STEPS], weight: f64) {
    let dist = |a: &[f32; 2], b: &[f32; 2]| ((a[0] - b[0]).hypot(a[1] - b[1])) as f64;
    let last = FUTURE_STEPS - 1;
    for m in modes.iter_mut() {
        if dist(&m.points[last], &points[last]) < MERGE_DISTANCE
            && dist(&m.points[last / 2], &points[last / 2]) < MERGE_DISTANCE
        {
            m.weight += weight;
            return;
        }
    }
    modes.push(Mode { points, weight });
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamp_map::SyntheticMapConfig;
    use lamp_shared::AgentState;
    use lamp_shared::limits::HISTORY_STEPS;

    #[test]
    fn centerline_points_are_centerline_at_each_travel() {
        // A bent line with a zero-length segment, its stations cumulative.
        let line: Vec<Point2<f64>> = [(0.0, 0.0), (3.0, 0.0), (3.0, 0.0), (5.0, 2.0), (5.5, 7.0)]
            .iter()
            .map(|&(x, y)| Point2::new(x, y))
            .collect();
        let mut stations = vec![0.0];
        for w in line.windows(2) {
            stations.push(stations[stations.len() - 1] + (w[1] - w[0]).norm());
        }
        let route = RouteLine {
            line,
            stations,
            offset: 0.3,
            weight: 1.0,
        };
        // In order (through the start, the repeated vertex, and past the end), then
        // out of order.
        let travels: Vec<f64> = (0..40)
            .map(|j| j as f64 * 0.5)
            .chain([3.0, 1.0, 30.0, 0.0, -1.0, 4.2])
            .collect();
        let points = route.centerline_points(travels.iter().copied());
        let along = route.centerline_along(travels.iter().copied());
        assert_eq!((points.len(), along.len()), (travels.len(), travels.len()));
        for ((&travel, p), (_, dir)) in travels.iter().zip(&points).zip(&along) {
            let (q, expected) = route.centerline_at(travel);
            assert!((p - q).norm() < 1e-12, "{travel}: {p} against {q}");
            assert!(
                (dir - expected).norm() < 1e-12,
                "{travel}: {dir} against {expected}"
            );
        }
        for (k, offset) in route.offsets().iter().enumerate() {
            assert_eq!(*offset, route.offset_at(step_time(k)), "step {k}");
        }
        // The points of a travel profile, offset, as point by point.
        let travel: [f64; FUTURE_STEPS] = std::array::from_fn(|k| (k as f64 * 0.4).min(17.0));
        let decay = offset_decay();
        for (k, p) in route.along(&travel).iter().enumerate() {
            let q = route.point_offset(travel[k], route.offset * decay[k]);
            assert_eq!(*p, [q.x as f32, q.y as f32], "step {k}");
        }
    }

    /// An agent driving along `lane` at `speed`, arriving at `station` now.
    fn agent_on(graph: &LaneGraph, lane: lamp_map::LaneId, station: f64, speed: f64) -> Agent {
        let l = graph.lane(lane).unwrap();
        let history = (0..HISTORY_STEPS)
            .map(|k| {
                let back = (HISTORY_STEPS - 1 - k) as f64 * STEP_SECONDS as f64 * speed;
                let s = (station - back).max(0.0);
                let p = l.point_at(s);
                let h = l.heading_at(s);
                AgentState {
                    x: p.x as f32,
                    y: p.y as f32,
                    heading: h as f32,
                    vx: (speed * h.cos()) as f32,
                    vy: (speed * h.sin()) as f32,
                    valid: true,
                }
            })
            .collect();
        Agent {
            track_id: 7,
            agent_type: AgentType::Vehicle,
            predict: true,
            history,
        }
    }

    fn graph() -> LaneGraph {
        SyntheticMapConfig::default().generate(3).unwrap()
    }

    #[test]
    fn modes_follow_lanes_and_probabilities_sum_to_one() {
        let g = graph();
        // A road lane leading into an intersection with several ways out.
        let lane = g
            .lanes()
            .iter()
            .find(|l| {
                !l.is_intersection && l.length() > 15.0 && g.successors_in_graph(l.id).len() >= 2
            })
            .unwrap();
        let agent = agent_on(&g, lane.id, lane.length() - 10.0, 8.0);
        let p = predict_agent(&g, &agent).unwrap();
        assert_eq!(p.status, AgentStatus::Ok);
        let sum: f32 = p.probs.iter().sum();
        assert!((sum - 1.0).abs() < 1e-5);
        // Several distinct routes: end points spread apart.
        let ends: Vec<[f32; 2]> = p.modes.iter().map(|m| m[FUTURE_STEPS - 1]).collect();
        let spread = ends
            .iter()
            .flat_map(|a| ends.iter().map(move |b| (a[0] - b[0]).hypot(a[1] - b[1])))
            .fold(0.0f32, f32::max);
        assert!(spread > 10.0, "modes do not spread: {ends:?}");
        // The likeliest modes stay on lanes: every point in the drivable area and
        // matched to lanes by the graph's own lane rules.
        let start = agent.last_valid().unwrap().1;
        let pose = Isometry2::new(
            Vector2::new(start.x as f64, start.y as f64),
            start.heading as f64,
        );
        for k in 0..MODES {
            if p.probs[k] < 0.05 {
                continue;
            }
            let pts: Vec<Point2<f64>> = p.modes[k]
                .iter()
                .map(|q| Point2::new(q[0] as f64, q[1] as f64))
                .collect();
            assert!(
                pts.iter().all(|q| g.in_drivable_area(q)),
                "mode {k} leaves the road"
            );
            let m = g.match_trajectory(&pose, &pts);
            assert!(m.follows_lane_rules(), "mode {k}: {:?}", m.steps);
        }
        // Travelled distance is near speed times horizon for the base modes.
        let d = ((ends[0][0] - start.x).hypot(ends[0][1] - start.y)) as f64;
        assert!(d > 0.5 * 8.0 * 6.0 && d < 1.5 * 8.0 * 6.0, "travelled {d}");
    }

    #[test]
    fn a_slow_agent_is_not_slid_onto_a_lane_it_is_not_on_and_a_fast_one_may_join_it() {
        let g = graph();
        // A lane with a same-direction neighbour, long enough for both to be matched.
        let (lane, _) = g
            .lanes()
            .iter()
            .filter(|l| !l.is_intersection && l.length() > 30.0)
            .find_map(|l| {
                let (left, right) = g.lane_change_neighbors(l.id);
                left.or(right).map(|n| (l, n))
            })
            .unwrap();
        // Its routes include one from the neighbour, a lane's width away.
        let crawling = agent_on(&g, lane.id, 10.0, 0.5);
        let (pose, _, _) = motion(&crawling).unwrap();
        let routes = route_lines(&g, AgentType::Vehicle, &pose, 60.0);
        assert!(
            routes.iter().any(|r| r.offset.abs() > 2.5),
            "no lane change"
        );
        // At 0.5 m/s it keeps only the routes it is on: no mode moves sideways.
        let mut kept = routes.clone();
        keep_joinable(&mut kept, 0.5);
        assert!(!kept.is_empty() && kept.iter().all(|r| r.offset.abs() < 1.0));
        let p = predict_agent(&g, &crawling).unwrap();
        let start = crawling.last_valid().unwrap().1;
        let (sin, cos) = start.heading.sin_cos();
        for m in &p.modes {
            let e = m[FUTURE_STEPS - 1];
            let sideways = -(e[0] - start.x) * sin + (e[1] - start.y) * cos;
            assert!(sideways.abs() < 1.0, "{e:?} is {sideways} m to the side");
        }
        // At 15 m/s the lane change stays among its routes.
        let mut fast = routes.clone();
        keep_joinable(&mut fast, 15.0);
        assert_eq!(fast.len(), routes.len());
    }

    #[test]
    fn standing_agent_stays_put() {
        let g = graph();
        let lane = g.lanes().iter().find(|l| l.length() > 10.0).unwrap();
        let agent = agent_on(&g, lane.id, 5.0, 0.0);
        let p = predict_agent(&g, &agent).unwrap();
        let s = agent.last_valid().unwrap().1;
        for m in &p.modes {
            let e = m[FUTURE_STEPS - 1];
            assert!((e[0] - s.x).hypot(e[1] - s.y) < 1.0);
        }
        assert!((p.probs.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn off_map_agents_fall_back_to_the_kinematic_prediction() {
        let g = Arc::new(graph());
        let mut agent = agent_on(&g, g.lanes()[0].id, 5.0, 5.0);
        for s in agent.history.iter_mut() {
            s.x += 10_000.0;
        }
        assert!(predict_agent(&g, &agent).is_none());
        let mut pedestrian = agent_on(&g, g.lanes()[0].id, 5.0, 1.0);
        pedestrian.agent_type = AgentType::Pedestrian;
        pedestrian.track_id = 8;
        assert!(predict_agent(&g, &pedestrian).is_none());
        let scene = Scene {
            agents: vec![agent.clone(), pedestrian],
            ..Scene::default()
        };
        let mut predictor = LaneFollowingPredictor::new(g);
        let mut out = Vec::new();
        predictor.predict(&scene, &mut out).unwrap();
        assert_eq!(out.len(), 2);
        assert!(
            out.iter()
                .all(|p| p.status == AgentStatus::FallbackKinematic)
        );
        let kinematic = crate::kinematic::predict_agent(&agent).unwrap();
        assert_eq!(out[0].modes, kinematic.modes);
        assert!((out[0].probs.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert_eq!(predictor.model_id(), LANE_FOLLOWING_MODEL_ID);
    }
}
