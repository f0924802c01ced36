//! Synthetic traffic on a lane graph at 10 Hz.
//!
//! Lane agents (cars, buses, motorcyclists, cyclists) follow lane centerlines:
//! - car following with the Intelligent Driver Model (IDM) behind the nearest agent
//!   ahead on the lane and on the lanes of the route already chosen;
//! - a speed limit per lane from its curvature (`sqrt(a_lat / kappa)`), approached
//!   with a comfortable deceleration;
//! - at intersections, a stop (full stop at the line) or a yield (slow approach)
//!   control per approach lane, and entry only when no conflicting intersection lane
//!   (crossing or merging centerline) is occupied or reserved;
//! - a route chosen at random among the allowed successors only when the agent comes
//!   within a few seconds of the fork, so two agents with the same past can take
//!   different successors;
//! - lane changes to a same-direction neighbour when the gaps allow, either to pass a
//!   slower leader or now and then at random, with a smooth lateral motion.
//!
//! Pedestrians walk between the ends of pedestrian crossings (or near lane edges on
//! maps without crossings) with pauses and heading noise. Agents that reach a map
//! edge leave; new ones enter at lanes with no predecessor.
//!
//! [`Traffic`] is the simulation (cheap to clone, deterministic for a seed); the true
//! states it produces are what [`crate::generate`] observes with tracker noise.

use std::sync::Arc;

use lamp_map::{LaneGraph, LaneType, Point2};
use lamp_shared::AgentType;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Time step of the simulation, seconds.
pub const DT: f64 = 0.1;

/// Parameters of the traffic simulation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrafficConfig {
    /// Lane agents kept on the map (cars, buses, motorcyclists, cyclists).
    pub lane_agents: usize,
    /// Pedestrians on the map.
    pub pedestrians: usize,
    /// Share of lane agents that are buses.
    pub bus_share: f64,
    /// Share of lane agents that are cyclists.
    pub cyclist_share: f64,
    /// Share of lane agents that are motorcyclists.
    pub motorcyclist_share: f64,
    /// Speed limit on straight lanes, m/s.
    pub speed_limit: f64,
    /// Most lateral acceleration in curves, m/s^2 (sets the curve speed).
    pub max_lateral_accel: f64,
    /// Share of intersection approaches with a stop.
    pub stop_share: f64,
    /// Share of intersection approaches with the right of way (a major road, or a green
    /// light): agents keep their speed and enter when the junction is clear, braking
    /// only when it is not. The rest (`1 - stop_share - priority_share`) yield.
    pub priority_share: f64,
    /// Random lane changes per agent per second (besides those to pass).
    pub lane_change_rate: f64,
    /// Seconds before a fork at which the route is chosen.
    pub decision_seconds: f64,
    /// Fastest an agent may approach a yield line and go on, m/s.
    pub yield_speed: f64,
    /// Arc length over which a lane's curvature is measured, metres (longer windows
    /// read less of a real centerline's digitising noise as curvature).
    pub curvature_window: f64,
    /// Spread of the pace of a simulated log: each log drives at its own factor, drawn
    /// uniformly in `1 +- speed_spread`, on every desired speed (slow city centres to
    /// arterial roads; real logs move up to 17 m/s and more). 0: every log alike.
    pub speed_spread: f64,
    /// Parked vehicles per kilometre of curb: standing for a whole log beside the right
    /// edge of the rightmost vehicle lanes outside junctions, where no other lane is
    /// ([`TrafficMap::parked_vehicles`]; real recordings are full of them: EXPERIMENTS.md,
    /// "Dense traffic, parked vehicles and the NMS threshold"). They are context, never
    /// scored, and moving traffic passes them. 0: none.
    pub parked_per_km: f64,
    /// Factor on every lane agent's IDM acceleration and comfortable deceleration
    /// (vehicles draw 1.2 to 2.0 and 1.8 to 2.5 m/s^2 at 1). Real traffic speeds up and
    /// slows down more gently than those textbook values: `lamp-sim stats`' acceleration
    /// rows and fast vehicles' 6 s speed change measure it. In (0, 2].
    pub accel_scale: f64,
}

impl Default for TrafficConfig {
    fn default() -> Self {
        TrafficConfig {
            lane_agents: 25,
            pedestrians: 8,
            bus_share: 0.05,
            cyclist_share: 0.05,
            motorcyclist_share: 0.03,
            // Calibrated against real AV2 and nuScenes recordings with `lamp-sim stats`
            // (README, "Synthetic traffic against real traffic"); the values before are
            // in `configs/sim/uncalibrated.toml`.
            speed_limit: 15.0,
            max_lateral_accel: 4.0,
            stop_share: 0.15,
            priority_share: 0.6,
            lane_change_rate: 0.04,
            decision_seconds: 3.0,
            yield_speed: 9.0,
            curvature_window: 8.0,
            speed_spread: 0.0,
            parked_per_km: 0.0,
            accel_scale: 1.0,
        }
    }
}

/// Ids of parked vehicles start here (above any id of moving traffic).
pub const PARKED_ID_BASE: u64 = 1 << 40;

/// Most parked vehicles per kilometre of curb (one every 6 m).
pub const MAX_PARKED_PER_KM: f64 = 1000.0 / 6.0;

/// Why traffic cannot run on a map.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TrafficError {
    /// The map has no lane long enough to place an agent.
    #[error("map has no lane segment to drive on ({lanes} lanes)")]
    NoLanes {
        /// Lanes in the map.
        lanes: usize,
    },
    /// A configuration value is out of range.
    #[error("traffic config: {field} = {value} is out of range")]
    BadConfig {
        /// Field name.
        field: &'static str,
        /// Its value.
        value: f64,
    },
}

/// The intersection control of an approach lane.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Control {
    Stop,
    Yield,
    Priority,
}

/// Per-lane data precomputed from the lane graph.
#[derive(Debug)]
struct LaneInfo {
    /// The lane segment's id in the graph.
    id: u64,
    length: f64,
    width: f64,
    lane_type: LaneType,
    is_intersection: bool,
    successors: Vec<u32>,
    has_predecessor: bool,
    left: Option<u32>,
    right: Option<u32>,
    speed_limit: f64,
    /// Intersection lanes whose centerline crosses or merges with this one.
    conflicts: Vec<u32>,
    /// Control when this lane leads into an intersection.
    control: Control,
    /// Longest route length ahead, capped (small near map-edge exits).
    forward: f64,
    /// The centerline segments, in order (one, at the first point, when the centerline
    /// has fewer than two points): all that placing an agent on the lane needs, side by
    /// side in memory.
    segments: Vec<Segment>,
}

/// One centerline segment of a lane.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    /// Station of its first point, metres.
    start: f64,
    /// Its first point.
    base: Point2<f64>,
    /// Unit direction (cos, sin).
    dir: [f64; 2],
    /// Heading, radians.
    heading: f64,
}

/// The segments of a centerline (see [`LaneInfo::segments`]).
fn lane_segments(centerline: &[Point2<f64>], stations: &[f64]) -> Vec<Segment> {
    let mut segments: Vec<Segment> = (0..centerline.len().saturating_sub(1))
        .map(|k| {
            let heading = lamp_map::geometry::segment_heading(centerline, k);
            Segment {
                start: stations.get(k).copied().unwrap_or(0.0),
                base: centerline[k],
                dir: [heading.cos(), heading.sin()],
                heading,
            }
        })
        .collect();
    if segments.is_empty() {
        segments.push(Segment {
            start: stations.first().copied().unwrap_or(0.0),
            base: centerline.first().copied().unwrap_or(Point2::origin()),
            dir: [1.0, 0.0],
            heading: 0.0,
        });
    }
    segments
}

/// The lane graph prepared for traffic: shared by every [`Traffic`] on one map.
#[derive(Debug)]
pub struct TrafficMap {
    graph: Arc<LaneGraph>,
    lanes: Vec<LaneInfo>,
    entries: Vec<u32>,
    drivable: Vec<u32>,
    crossings: Vec<(Point2<f64>, Point2<f64>)>,
}

fn polylines_cross(a: &[Point2<f64>], b: &[Point2<f64>]) -> bool {
    let orient = |p: &Point2<f64>, q: &Point2<f64>, r: &Point2<f64>| {
        (q.x - p.x) * (r.y - p.y) - (q.y - p.y) * (r.x - p.x)
    };
    for sa in a.windows(2) {
        for sb in b.windows(2) {
            let d1 = orient(&sa[0], &sa[1], &sb[0]);
            let d2 = orient(&sa[0], &sa[1], &sb[1]);
            let d3 = orient(&sb[0], &sb[1], &sa[0]);
            let d4 = orient(&sb[0], &sb[1], &sa[1]);
            if d1 * d2 < 0.0 && d3 * d4 < 0.0 {
                return true;
            }
        }
    }
    false
}

const FORWARD_CAP: f64 = 400.0;

impl TrafficMap {
    /// Prepares a lane graph for traffic.
    pub fn new(graph: Arc<LaneGraph>, config: &TrafficConfig, seed: u64) -> TrafficMap {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a11_c0de);
        let segs = graph.lanes();
        let index: std::collections::HashMap<u64, u32> = segs
            .iter()
            .enumerate()
            .map(|(i, l)| (l.id, i as u32))
            .collect();
        let ids = |v: Vec<u64>| -> Vec<u32> {
            v.iter().filter_map(|id| index.get(id).copied()).collect()
        };
        let mut lanes: Vec<LaneInfo> = segs
            .iter()
            .map(|l| {
                let (left, right) = graph.lane_change_neighbors(l.id);
                // Curvature: heading change over arc length, over windows of
                // `curvature_window`.
                let mut kappa: f64 = 0.0;
                let n = l.centerline.len();
                let mut j = 0;
                for i in 0..n {
                    while j + 1 < n && l.stations[j] - l.stations[i] < config.curvature_window {
                        j += 1;
                    }
                    if j <= i + 1 || j + 1 > n {
                        continue;
                    }
                    let ds = l.stations[j] - l.stations[i];
                    if ds < 0.5 * config.curvature_window {
                        continue;
                    }
                    let h0 = l.heading_at(l.stations[i] + 0.01);
                    let h1 = l.heading_at(l.stations[j] - 0.01);
                    let dh = lamp_map::geometry::heading_difference(h0, h1);
                    kappa = kappa.max(dh / ds);
                }
                let curve = if kappa > 1e-6 {
                    (config.max_lateral_accel / kappa).sqrt()
                } else {
                    f64::INFINITY
                };
                LaneInfo {
                    id: l.id,
                    length: l.length(),
                    width: l.width,
                    lane_type: l.lane_type,
                    is_intersection: l.is_intersection,
                    successors: ids(graph.successors_in_graph(l.id)),
                    has_predecessor: !graph.predecessors_in_graph(l.id).is_empty(),
                    left: left.and_then(|id| index.get(&id).copied()),
                    right: right.and_then(|id| index.get(&id).copied()),
                    speed_limit: curve.clamp(3.0, config.speed_limit),
                    conflicts: Vec::new(),
                    control: match rng.random::<f64>() {
                        r if r < config.stop_share => Control::Stop,
                        r if r < config.stop_share + config.priority_share => Control::Priority,
                        _ => Control::Yield,
                    },
                    forward: 0.0,
                    segments: lane_segments(&l.centerline, &l.stations),
                }
            })
            .collect();
        // Conflicts between intersection lanes: crossing or merging, not diverging.
        let inter: Vec<usize> = (0..lanes.len())
            .filter(|&i| lanes[i].is_intersection)
            .collect();
        let boxes: Vec<([f64; 2], [f64; 2])> = segs
            .iter()
            .map(|l| {
                lamp_map::geometry::bounding_box(&l.centerline).unwrap_or(([0.0; 2], [0.0; 2]))
            })
            .collect();
        for (k, &a) in inter.iter().enumerate() {
            for &b in &inter[k + 1..] {
                let (amin, amax) = boxes[a];
                let (bmin, bmax) = boxes[b];
                if amax[0] < bmin[0] || bmax[0] < amin[0] || amax[1] < bmin[1] || bmax[1] < amin[1]
                {
                    continue;
                }
                let same_origin = segs[a]
                    .predecessors
                    .iter()
                    .any(|p| segs[b].predecessors.contains(p));
                let merge = lanes[a]
                    .successors
                    .iter()
                    .any(|s| lanes[b].successors.contains(s));
                let cross =
                    !same_origin && polylines_cross(&segs[a].centerline, &segs[b].centerline);
                if merge || cross {
                    lanes[a].conflicts.push(b as u32);
                    lanes[b].conflicts.push(a as u32);
                }
            }
        }
        // Longest route ahead, capped: relax until stable (cycles reach the cap).
        for _ in 0..64 {
            let mut changed = false;
            for i in 0..lanes.len() {
                let best = lanes[i]
                    .successors
                    .iter()
                    .map(|&s| lanes[s as usize].forward)
                    .fold(0.0f64, f64::max);
                let f = (lanes[i].length + best).min(FORWARD_CAP);
                if f > lanes[i].forward + 1e-9 {
                    lanes[i].forward = f;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        let drivable: Vec<u32> = (0..lanes.len() as u32)
            .filter(|&i| lanes[i as usize].length > 2.0 && !lanes[i as usize].is_intersection)
            .collect();
        let entries: Vec<u32> = drivable
            .iter()
            .copied()
            .filter(|&i| !lanes[i as usize].has_predecessor)
            .collect();
        let crossings = graph
            .pedestrian_crossings()
            .iter()
            .filter_map(|c| {
                // The crossing's two ends: the ends of its edges, averaged.
                let (a0, a1) = (c.edge1.first()?, c.edge1.last()?);
                let (b0, b1) = (c.edge2.first()?, c.edge2.last()?);
                Some((
                    Point2::new(0.5 * (a0.x + b0.x), 0.5 * (a0.y + b0.y)),
                    Point2::new(0.5 * (a1.x + b1.x), 0.5 * (a1.y + b1.y)),
                ))
            })
            .collect();
        TrafficMap {
            graph,
            lanes,
            entries,
            drivable,
            crossings,
        }
    }

    /// The lane graph.
    pub fn graph(&self) -> &Arc<LaneGraph> {
        &self.graph
    }

    /// Parked vehicles for one log (seeded by `seed`), `per_km` per kilometre of curb on
    /// average: along each vehicle lane outside junctions with no lane to its right,
    /// 8 m or more from its ends, one every `1000 / per_km` metres give or take half
    /// (at least 6 m apart), their middle 0.6 to 1.4 m beyond the lane's right edge and
    /// their heading the lane's (within 0.05 rad), standing. A spot within half a width
    /// and a metre of another lane's centerline (a lane the map does not link as a
    /// neighbour) is left empty, so no parked car stands where traffic drives. Ids from
    /// [`PARKED_ID_BASE`]. Empty for `per_km` of 0 (or not finite).
    pub fn parked_vehicles(&self, per_km: f64, seed: u64) -> Vec<TrueState> {
        if !(per_km.is_finite() && per_km > 0.0) {
            return Vec::new();
        }
        const END_CLEARANCE_M: f64 = 8.0;
        let spacing = 1000.0 / per_km.min(MAX_PARKED_PER_KM);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9a4c_ed00);
        let mut out = Vec::new();
        for info in &self.lanes {
            if info.lane_type != LaneType::Vehicle || info.is_intersection || info.right.is_some() {
                continue;
            }
            let mut station = END_CLEARANCE_M + rng.random_range(0.0..spacing);
            while station + END_CLEARANCE_M <= info.length {
                let seg = info.segments[segment_hint(&info.segments, station, 0)];
                let along = station - seg.start;
                let [c, sn] = seg.dir;
                let lateral = -(info.width / 2.0 + rng.random_range(0.6..1.4));
                let at = Point2::new(
                    seg.base.x + along * c - lateral * sn,
                    seg.base.y + along * sn + lateral * c,
                );
                let heading = seg.heading + rng.random_range(-0.05..0.05);
                station += (spacing * rng.random_range(0.5..1.5)).max(6.0);
                let in_another_lane = self.graph.lanes_within(&at, 6.0).iter().any(|p| {
                    p.lane_id != info.id
                        && self
                            .graph
                            .lane(p.lane_id)
                            .is_some_and(|l| p.distance < l.width / 2.0 + 1.0)
                });
                if in_another_lane {
                    continue;
                }
                out.push(TrueState {
                    id: PARKED_ID_BASE + out.len() as u64,
                    agent_type: AgentType::Vehicle,
                    x: at.x,
                    y: at.y,
                    heading: lamp_map::geometry::wrap_angle(heading),
                    vx: 0.0,
                    vy: 0.0,
                    lane: None,
                });
            }
        }
        out
    }
}

/// The centerline segment holding `station`, searched forward from `hint` (stations
/// only grow along a lane), or from the start when the hint is past it.
fn segment_hint(segments: &[Segment], station: f64, hint: usize) -> usize {
    let last = segments.len().saturating_sub(1);
    let mut k = if segments.get(hint).is_some_and(|s| s.start <= station) {
        hint
    } else {
        0
    };
    while k < last && segments[k + 1].start <= station {
        k += 1;
    }
    k
}

/// IDM parameters of one agent.
#[derive(Debug, Clone, Copy)]
struct Idm {
    /// Desired speed as a share of the lane limit.
    speed_factor: f64,
    /// Time headway, s.
    headway: f64,
    /// Maximum acceleration, m/s^2.
    accel: f64,
    /// Comfortable deceleration, m/s^2.
    decel: f64,
    /// Jam distance, m.
    jam: f64,
    /// Body length, m.
    length: f64,
    /// Speed cap, m/s (cyclists).
    max_speed: f64,
}

#[derive(Debug, Clone)]
struct LaneMotion {
    lane: u32,
    station: f64,
    speed: f64,
    /// Lanes chosen ahead, next first.
    route: Vec<u32>,
    /// Lateral offset from the centerline, metres (left positive), during a lane change.
    lateral: f64,
    idm: Idm,
    /// `2 sqrt(accel decel)` of `idm`, the scale of the IDM's braking term (computed
    /// once: it sat on every step's critical path).
    brake: f64,
    /// Cleared to enter the intersection lane that follows.
    cleared: bool,
    /// Has come to a stop at the current stop line.
    stopped: bool,
    /// Holds a reservation on this intersection lane.
    reserved: Option<u32>,
    /// Seconds before another lane change may start.
    change_cooldown: f64,
    /// Centerline segment the station was on last step (a search hint).
    segment: usize,
}

#[derive(Debug, Clone)]
struct Walk {
    pos: Point2<f64>,
    heading: f64,
    speed: f64,
    target: Point2<f64>,
    pause: f64,
    /// The other end to walk to next.
    other: Point2<f64>,
}

#[derive(Debug, Clone)]
enum Motion {
    Lane(LaneMotion),
    Walk(Walk),
}

/// The true state of one simulated agent at the current step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrueState {
    /// Agent id, unique within the simulation.
    pub id: u64,
    /// What kind of road user it is.
    pub agent_type: AgentType,
    /// Position, world metres.
    pub x: f64,
    /// Position, world metres.
    pub y: f64,
    /// Heading, radians.
    pub heading: f64,
    /// Velocity, m/s.
    pub vx: f64,
    /// Velocity, m/s.
    pub vy: f64,
    /// Lane the agent is on (lane agents).
    pub lane: Option<u64>,
}

#[derive(Debug, Clone)]
struct SimAgent {
    id: u64,
    agent_type: AgentType,
    motion: Motion,
    state: TrueState,
}

/// A running traffic simulation. Deterministic for a seed; clone it to branch.
#[derive(Debug, Clone)]
pub struct Traffic {
    map: Arc<TrafficMap>,
    config: TrafficConfig,
    agents: Vec<SimAgent>,
    rng: ChaCha8Rng,
    next_id: u64,
    steps: u64,
    /// Per lane, (station, agent index), sorted by station (ties in agent order). Like
    /// `busy` and `kin`, it describes the agents as they are between steps: rebuilt
    /// after the moves of a step and kept up to date by spawns.
    occupancy: Vec<Vec<(f64, u32)>>,
    /// Per lane, agents on or reserving it (intersection lanes).
    busy: Vec<u16>,
    /// Lanes whose `occupancy` or `busy` may be non-empty, each once (the lanes a
    /// rebuild has to clear).
    touched: Vec<u32>,
    /// Per lane, whether it is in `touched`.
    is_touched: Vec<bool>,
    /// The ego agent: its routes avoid map-edge exits.
    ego: Option<u64>,
    /// Per agent, (speed, body length) at the start of the step.
    kin: Vec<(f64, f64)>,
    /// Scratch: indices of the agents leaving the map this step.
    leaving: Vec<usize>,
    /// Scratch: per agent, its acceleration this step.
    accels: Vec<f64>,
    /// This log's factor on every desired speed ([`TrafficConfig::speed_spread`]).
    pace: f64,
}

impl Traffic {
    /// Starts traffic on a prepared map with its population placed at random.
    pub fn new(
        map: Arc<TrafficMap>,
        config: TrafficConfig,
        seed: u64,
    ) -> Result<Traffic, TrafficError> {
        for (field, value) in [
            ("bus_share", config.bus_share),
            ("cyclist_share", config.cyclist_share),
            ("motorcyclist_share", config.motorcyclist_share),
            ("stop_share", config.stop_share),
            ("priority_share", config.priority_share),
            (
                "stop_share + priority_share",
                config.stop_share + config.priority_share,
            ),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(TrafficError::BadConfig { field, value });
            }
        }
        if !(0.0..=MAX_PARKED_PER_KM).contains(&config.parked_per_km) {
            return Err(TrafficError::BadConfig {
                field: "parked_per_km",
                value: config.parked_per_km,
            });
        }
        if !(config.accel_scale > 0.0 && config.accel_scale <= 2.0) {
            return Err(TrafficError::BadConfig {
                field: "accel_scale",
                value: config.accel_scale,
            });
        }
        if !(0.0..0.9).contains(&config.speed_spread) {
            return Err(TrafficError::BadConfig {
                field: "speed_spread",
                value: config.speed_spread,
            });
        }
        // Drawn from a stream of its own, so a spread of 0 leaves every other draw as it
        // was before the spread existed.
        let pace = if config.speed_spread > 0.0 {
            let mut r = ChaCha8Rng::seed_from_u64(seed ^ 0x9ace_5eed);
            r.random_range(1.0 - config.speed_spread..=1.0 + config.speed_spread)
        } else {
            1.0
        };
        for (field, value) in [
            ("speed_limit", config.speed_limit),
            ("max_lateral_accel", config.max_lateral_accel),
            ("decision_seconds", config.decision_seconds),
            ("yield_speed", config.yield_speed),
            ("curvature_window", config.curvature_window),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(TrafficError::BadConfig { field, value });
            }
        }
        if map.drivable.is_empty() {
            return Err(TrafficError::NoLanes {
                lanes: map.lanes.len(),
            });
        }
        let n = map.lanes.len();
        let mut t = Traffic {
            map,
            config,
            agents: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            next_id: 0,
            steps: 0,
            occupancy: vec![Vec::new(); n],
            busy: vec![0; n],
            touched: Vec::new(),
            is_touched: vec![false; n],
            ego: None,
            kin: Vec::new(),
            leaving: Vec::new(),
            accels: Vec::new(),
            pace,
        };
        t.next_id = 10_000 + t.rng.random_range(0..100_000u64);
        t.rebuild_occupancy();
        for _ in 0..t.config.lane_agents * 4 {
            if t.lane_agent_count() >= t.config.lane_agents {
                break;
            }
            let lane = t.map.drivable[t.rng.random_range(0..t.map.drivable.len())];
            let len = t.map.lanes[lane as usize].length;
            let station = t.rng.random_range(0.0..len);
            t.try_spawn_lane_agent(lane, station);
        }
        for _ in 0..t.config.pedestrians {
            t.spawn_pedestrian();
        }
        Ok(t)
    }

    /// Picks a new random stream for every later random choice (route choices, lane
    /// changes, spawns): branches of one simulation then diverge from here.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// Makes an agent the ego: from now on its routes avoid map-edge exits where the
    /// map allows, so that it stays on the map.
    pub fn set_ego(&mut self, id: Option<u64>) {
        self.ego = id;
    }

    /// Steps simulated so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The prepared map.
    pub fn map(&self) -> &Arc<TrafficMap> {
        &self.map
    }

    /// True states of every agent now.
    pub fn states(&self) -> impl Iterator<Item = &TrueState> + '_ {
        self.agents.iter().map(|a| &a.state)
    }

    /// The true state of one agent, if it is still on the map.
    pub fn state(&self, id: u64) -> Option<&TrueState> {
        self.agents.iter().find(|a| a.id == id).map(|a| &a.state)
    }

    /// Remaining route length ahead of a lane agent (capped at a few hundred metres),
    /// used to pick an ego agent that will stay on the map.
    pub fn forward_length(&self, id: u64) -> f64 {
        self.agents
            .iter()
            .find(|a| a.id == id)
            .and_then(|a| match &a.motion {
                Motion::Lane(m) => {
                    let l = &self.map.lanes[m.lane as usize];
                    Some(l.forward - m.station)
                }
                Motion::Walk(_) => None,
            })
            .unwrap_or(0.0)
    }

    fn lane_agent_count(&self) -> usize {
        self.agents
            .iter()
            .filter(|a| matches!(a.motion, Motion::Lane(_)))
            .count()
    }

    fn allowed(agent_type: AgentType, lane_type: LaneType) -> bool {
        match agent_type {
            AgentType::Bus => lane_type != LaneType::Bike,
            AgentType::Cyclist => true,
            _ => lane_type == LaneType::Vehicle,
        }
    }

    fn random_lane_type(&mut self) -> (AgentType, Idm) {
        let r: f64 = self.rng.random();
        let c = &self.config;
        let jitter = |rng: &mut ChaCha8Rng, lo: f64, hi: f64| rng.random_range(lo..hi);
        if r < c.bus_share {
            let idm = Idm {
                speed_factor: jitter(&mut self.rng, 0.75, 0.9),
                headway: 1.8,
                accel: 0.9,
                decel: 1.5,
                jam: 3.0,
                length: 12.0,
                max_speed: 30.0,
            };
            (AgentType::Bus, idm)
        } else if r < c.bus_share + c.cyclist_share {
            let idm = Idm {
                speed_factor: 1.0,
                headway: 1.2,
                accel: 0.8,
                decel: 1.5,
                jam: 1.5,
                length: 1.8,
                max_speed: jitter(&mut self.rng, 3.5, 6.5),
            };
            (AgentType::Cyclist, idm)
        } else if r < c.bus_share + c.cyclist_share + c.motorcyclist_share {
            let idm = Idm {
                speed_factor: jitter(&mut self.rng, 0.95, 1.15),
                headway: 1.0,
                accel: 2.5,
                decel: 2.5,
                jam: 2.0,
                length: 2.2,
                max_speed: 30.0,
            };
            (AgentType::Motorcyclist, idm)
        } else {
            let idm = Idm {
                speed_factor: jitter(&mut self.rng, 0.8, 1.1),
                headway: jitter(&mut self.rng, 1.0, 1.8),
                accel: jitter(&mut self.rng, 1.2, 2.0),
                decel: jitter(&mut self.rng, 1.8, 2.5),
                jam: 2.0,
                length: jitter(&mut self.rng, 4.2, 5.2),
                max_speed: 30.0,
            };
            (AgentType::Vehicle, idm)
        }
    }

    /// Places a lane agent if the lane has room around `station`.
    fn try_spawn_lane_agent(&mut self, lane: u32, station: f64) -> bool {
        let (agent_type, mut idm) = self.random_lane_type();
        idm.speed_factor *= self.pace;
        idm.accel *= self.config.accel_scale;
        idm.decel *= self.config.accel_scale;
        let map = self.map.clone();
        let info = &map.lanes[lane as usize];
        if !Self::allowed(agent_type, info.lane_type) {
            return false;
        }
        let clear = self.occupancy[lane as usize]
            .iter()
            .all(|(s, _)| (s - station).abs() > 12.0 + idm.length);
        if !clear {
            return false;
        }
        let limit = (info.speed_limit * idm.speed_factor).min(idm.max_speed);
        let speed = limit * self.rng.random_range(0.5..1.0);
        let id = self.next_id;
        self.next_id += 1 + self.rng.random_range(0..20u64);
        let motion = LaneMotion {
            lane,
            station,
            speed,
            route: Vec::new(),
            lateral: 0.0,
            idm,
            brake: 2.0 * (idm.accel * idm.decel).sqrt(),
            cleared: false,
            stopped: false,
            reserved: None,
            change_cooldown: 2.0,
            segment: 0,
        };
        let mut motion = motion;
        motion.segment = segment_hint(&info.segments, station, 0);
        let state = self.lane_pose(id, agent_type, &motion, 0.0);
        self.occupancy[lane as usize].push((station, self.agents.len() as u32));
        self.occupancy[lane as usize].sort_by(|a, b| a.0.total_cmp(&b.0));
        self.touch(lane);
        self.kin.push((motion.speed, motion.idm.length));
        self.agents.push(SimAgent {
            id,
            agent_type,
            motion: Motion::Lane(motion),
            state,
        });
        true
    }

    fn spawn_pedestrian(&mut self) {
        let (a, b) = if !self.map.crossings.is_empty() {
            let (a, b) = self.map.crossings[self.rng.random_range(0..self.map.crossings.len())];
            if self.rng.random::<bool>() {
                (a, b)
            } else {
                (b, a)
            }
        } else {
            // Beside a random lane, outside its edge, walking along it.
            let map = self.map.clone();
            let lane = map.drivable[self.rng.random_range(0..map.drivable.len())];
            let seg = &map.graph.lanes()[lane as usize];
            let s = self.rng.random_range(0.0..seg.length());
            let h = seg.heading_at(s);
            let side = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
            let off = side * (0.5 * seg.width + 2.0);
            let p = seg.point_at(s);
            let a = Point2::new(p.x - off * h.sin(), p.y + off * h.cos());
            let b = Point2::new(a.x + 20.0 * h.cos(), a.y + 20.0 * h.sin());
            (a, b)
        };
        let t: f64 = self.rng.random();
        let pos = Point2::new(a.x + t * (b.x - a.x), a.y + t * (b.y - a.y));
        let walk = Walk {
            pos,
            heading: (b.y - a.y).atan2(b.x - a.x),
            speed: self.rng.random_range(1.0..1.6),
            target: b,
            pause: 0.0,
            other: a,
        };
        let id = self.next_id;
        self.next_id += 1 + self.rng.random_range(0..20u64);
        self.agents.push(SimAgent {
            id,
            agent_type: AgentType::Pedestrian,
            state: TrueState {
                id,
                agent_type: AgentType::Pedestrian,
                x: pos.x,
                y: pos.y,
                heading: walk.heading,
                vx: walk.speed * walk.heading.cos(),
                vy: walk.speed * walk.heading.sin(),
                lane: None,
            },
            motion: Motion::Walk(walk),
        });
        self.kin.push((0.0, 0.0));
    }

    /// The true state of a lane agent from its lane motion (inlined: it runs for every
    /// lane agent at every step).
    #[inline(always)]
    fn lane_pose(
        &self,
        id: u64,
        agent_type: AgentType,
        m: &LaneMotion,
        lateral_rate: f64,
    ) -> TrueState {
        let info = &self.map.lanes[m.lane as usize];
        // `segments` is never empty and `m.segment` within it (see `segment_hint`).
        let Segment {
            start: s0,
            base,
            dir: [c, sn],
            heading: h,
        } = info.segments[m.segment.min(info.segments.len() - 1)];
        let along = m.station - s0;
        let p = Point2::new(base.x + along * c, base.y + along * sn);
        let (x, y) = (p.x - m.lateral * sn, p.y + m.lateral * c);
        let (heading, dir) = if lateral_rate == 0.0 {
            (h, [c, sn])
        } else {
            let hh = lamp_map::geometry::wrap_angle(h + lateral_rate.atan2(m.speed.max(0.5)));
            (hh, [hh.cos(), hh.sin()])
        };
        TrueState {
            id,
            agent_type,
            x,
            y,
            heading,
            vx: m.speed * dir[0],
            vy: m.speed * dir[1],
            lane: Some(info.id),
        }
    }

    /// Marks a lane as holding occupancy or a busy count.
    fn touch(&mut self, lane: u32) {
        if !self.is_touched[lane as usize] {
            self.is_touched[lane as usize] = true;
            self.touched.push(lane);
        }
    }

    /// Recomputes `occupancy`, `busy` and `kin` from the agents.
    fn rebuild_occupancy(&mut self) {
        for &l in &self.touched {
            self.occupancy[l as usize].clear();
            self.busy[l as usize] = 0;
            self.is_touched[l as usize] = false;
        }
        self.touched.clear();
        self.kin.clear();
        self.kin.extend(self.agents.iter().map(|a| match &a.motion {
            Motion::Lane(m) => (m.speed, m.idm.length),
            Motion::Walk(_) => (0.0, 0.0),
        }));
        for i in 0..self.agents.len() {
            let Motion::Lane(m) = &self.agents[i].motion else {
                continue;
            };
            let (lane, station, reserved) = (m.lane, m.station, m.reserved);
            self.occupancy[lane as usize].push((station, i as u32));
            self.touch(lane);
            if self.map.lanes[lane as usize].is_intersection {
                self.busy[lane as usize] += 1;
            }
            if let Some(r) = reserved
                && r != lane
            {
                self.busy[r as usize] += 1;
                self.touch(r);
            }
        }
        for &l in &self.touched {
            self.occupancy[l as usize].sort_by(|a, b| a.0.total_cmp(&b.0));
        }
    }

    /// Chooses successors until the route reaches `horizon` metres ahead, stopping at a
    /// fork farther than `decide` metres ahead (decided later).
    fn extend_route(
        &mut self,
        map: &TrafficMap,
        m: &mut LaneMotion,
        agent_type: AgentType,
        decide: f64,
        ego_like: bool,
    ) {
        let lanes = &map.lanes;
        let mut dist = lanes[m.lane as usize].length - m.station;
        let mut last = m.lane;
        for &r in &m.route {
            dist += lanes[r as usize].length;
            last = r;
        }
        while dist < decide.max(5.0) && m.route.len() < 8 {
            let succ = &lanes[last as usize].successors;
            let mut options: Vec<u32> = succ
                .iter()
                .copied()
                .filter(|&s| Self::allowed(agent_type, lanes[s as usize].lane_type))
                .collect();
            if options.is_empty() {
                options = succ.clone();
            }
            if ego_like {
                let far: Vec<u32> = options
                    .iter()
                    .copied()
                    .filter(|&s| lanes[s as usize].forward >= FORWARD_CAP * 0.75)
                    .collect();
                if !far.is_empty() {
                    options = far;
                }
            }
            if options.is_empty() {
                break;
            }
            let next = options[self.rng.random_range(0..options.len())];
            m.route.push(next);
            dist += lanes[next as usize].length;
            last = next;
        }
    }

    /// The nearest agent ahead along the lane and the chosen route: (gap, its speed).
    fn leader(&self, me: usize, m: &LaneMotion, horizon: f64) -> Option<(f64, f64)> {
        let speed_of = |i: u32| self.kin[i as usize];
        for &(s, i) in &self.occupancy[m.lane as usize] {
            if i as usize != me && s > m.station {
                let (v, len) = speed_of(i);
                return Some((s - m.station - len, v));
            }
        }
        let mut dist = self.map.lanes[m.lane as usize].length - m.station;
        for &r in &m.route {
            if dist > horizon {
                break;
            }
            if let Some(&(s, i)) = self.occupancy[r as usize]
                .iter()
                .find(|(_, i)| *i as usize != me)
            {
                let (v, len) = speed_of(i);
                return Some((dist + s - len, v));
            }
            dist += self.map.lanes[r as usize].length;
        }
        None
    }

    /// Whether the lane the agent's route leaves the intersection by has room for it at
    /// its start (don't block the box): an agent that entered with its exit queued up
    /// would stop inside and hold the conflicting lanes, and queues would lock each other.
    fn room_after_intersection(&self, m: &LaneMotion) -> bool {
        let lanes = &self.map.lanes;
        let Some(at) = m
            .route
            .iter()
            .position(|&r| !lanes[r as usize].is_intersection)
        else {
            return true;
        };
        let need = m.idm.length + m.idm.jam + 1.0;
        let mut at = at;
        // A link too short to wait on between two intersections belongs to the box.
        while lanes[m.route[at] as usize].length < need
            && m.route
                .get(at + 1)
                .is_some_and(|&n| lanes[n as usize].is_intersection)
        {
            let Some(next) = m.route[at + 1..]
                .iter()
                .position(|&r| !lanes[r as usize].is_intersection)
            else {
                return true;
            };
            at += 1 + next;
        }
        let exit = m.route[at] as usize;
        // It may have to wait at the line of a next intersection close behind.
        let mut room = match m.route.get(at + 1) {
            Some(&n) if lanes[n as usize].is_intersection && lanes[exit].length >= need => {
                lanes[exit].length - 1.0
            }
            _ => f64::INFINITY,
        };
        // Free space up to the rear of the first agent ahead, along the route.
        let mut start = 0.0;
        for &r in &m.route[at..] {
            if start >= need {
                break;
            }
            if let Some(&(s, i)) = self.occupancy[r as usize].first() {
                room = room.min(start + s - self.kin[i as usize].1);
                break;
            }
            start += lanes[r as usize].length;
        }
        room >= need
    }

    fn idm_accel(idm: &Idm, brake: f64, v: f64, v0: f64, leader: Option<(f64, f64)>) -> f64 {
        let v0 = v0.max(0.1);
        let free = 1.0 - (v / v0).powi(4);
        let interaction = match leader {
            Some((gap, vl)) => {
                let gap = gap.max(0.1);
                let s_star = idm.jam + (v * idm.headway + v * (v - vl) / brake).max(0.0);
                (s_star / gap).powi(2)
            }
            None => 0.0,
        };
        idm.accel * (free - interaction)
    }

    /// Advances the simulation by one step of [`DT`].
    pub fn step(&mut self) {
        // `occupancy`, `busy` and `kin` already describe the agents (see their docs).
        let mut leaving = std::mem::take(&mut self.leaving);
        leaving.clear();
        let mut accels = std::mem::take(&mut self.accels);
        accels.clear();
        let mut agents = std::mem::take(&mut self.agents);
        let map = self.map.clone();
        // Two passes over the agents, the same work in the same order as one: every
        // decision and random draw first (agent order), then the moves. No agent reads
        // another's motion or state during a step (only the snapshots `occupancy` and
        // `kin`, and `busy`, which the decisions update in agent order as before), so
        // deferring the moves changes nothing, and the long arithmetic chain of each
        // agent's acceleration no longer holds up the next agent.
        for (i, a) in agents.iter_mut().enumerate() {
            let accel = match &mut a.motion {
                Motion::Lane(m) => self.plan_lane(&map, i, a.id, a.agent_type, m, &a.state),
                Motion::Walk(w) => {
                    self.step_walk(a.id, w, &mut a.state);
                    0.0
                }
            };
            accels.push(accel);
        }
        for ((i, a), &accel) in agents.iter_mut().enumerate().zip(&accels) {
            if let Motion::Lane(m) = &mut a.motion
                && !self.move_lane(&map, a.id, a.agent_type, m, accel, &mut a.state)
            {
                leaving.push(i);
            }
        }
        self.agents = agents;
        self.accels = accels;
        for &i in leaving.iter().rev() {
            self.agents.remove(i);
        }
        self.leaving = leaving;
        // Keep the population: enter at map-edge entry lanes (or anywhere if none).
        self.rebuild_occupancy();
        let missing = self
            .config
            .lane_agents
            .saturating_sub(self.lane_agent_count());
        for _ in 0..missing.min(2) {
            if self.rng.random::<f64>() > 0.3 {
                continue;
            }
            if self.map.entries.is_empty() {
                let lane = self.map.drivable[self.rng.random_range(0..self.map.drivable.len())];
                self.try_spawn_lane_agent(lane, 0.0);
            } else {
                let lane = self.map.entries[self.rng.random_range(0..self.map.entries.len())];
                self.try_spawn_lane_agent(lane, 0.0);
            }
        }
        self.steps += 1;
    }

    /// The decisions of a lane agent for this step (route, intersection clearance, lane
    /// change) and its acceleration (before the limits [`Self::move_lane`] applies).
    fn plan_lane(
        &mut self,
        map: &TrafficMap,
        me: usize,
        id: u64,
        agent_type: AgentType,
        m: &mut LaneMotion,
        here: &TrueState,
    ) -> f64 {
        let decide = m.speed * self.config.decision_seconds + 8.0;
        let ego_like = self.ego == Some(id);
        self.extend_route(map, m, agent_type, decide, ego_like);

        let lanes = &map.lanes;
        let info = &lanes[m.lane as usize];
        let v = m.speed;
        let v_cap = |lane: u32| {
            (lanes[lane as usize].speed_limit * m.idm.speed_factor).min(m.idm.max_speed)
        };
        let v0 = v_cap(m.lane);
        let leader = self.leader(me, m, 80.0);
        let mut accel = Self::idm_accel(&m.idm, m.brake, v, v0, leader);
        // Slow for curves and limits ahead on the route.
        let mut dist = info.length - m.station;
        for &r in &m.route {
            if dist > 60.0 {
                break;
            }
            let vl = v_cap(r);
            if vl < v {
                let need = (vl * vl - v * v) / (2.0 * dist.max(1.0));
                accel = accel.min(need.max(-m.idm.decel * 1.5));
            }
            dist += lanes[r as usize].length;
        }
        // An agent that took the junction ahead while first in its lane and has since
        // been cut in front of gives its reservation back: it could lock out the agent
        // now ahead of it at the line.
        if m.cleared && !info.is_intersection && m.reserved.is_some() {
            let first = self.occupancy[m.lane as usize]
                .iter()
                .all(|&(s, i)| i as usize == me || s <= m.station);
            if !first {
                m.cleared = false;
                m.reserved = None;
            }
        }
        // Intersection control before entering an intersection lane.
        let to_line = info.length - m.station;
        let next = m.route.first().copied();
        if let Some(n) = next
            && lanes[n as usize].is_intersection
            && !info.is_intersection
            && !m.cleared
        {
            if to_line < 4.0 && v < 0.3 {
                m.stopped = true;
            }
            let free = self.busy[n as usize] == 0
                && lanes[n as usize]
                    .conflicts
                    .iter()
                    .all(|&c| self.busy[c as usize] == 0)
                && self.room_after_intersection(m);
            // Only the first agent of the queue may take the intersection: a follower
            // that reserved it would lock out its own leader at the line.
            let first = self.occupancy[m.lane as usize]
                .iter()
                .all(|&(s, i)| i as usize == me || s <= m.station);
            let free = free && first;
            let may_go = match info.control {
                Control::Stop => m.stopped && free,
                Control::Yield => free && to_line < 12.0 && v < self.config.yield_speed,
                // Three seconds ahead: time to brake at the line if it is not clear.
                Control::Priority => free && to_line < (3.0 * v).max(12.0),
            };
            if may_go {
                m.cleared = true;
                m.reserved = Some(n);
                self.busy[n as usize] += 1;
                self.touch(n);
            } else {
                // A virtual stopped obstacle at the line.
                let stop = Self::idm_accel(
                    &m.idm,
                    m.brake,
                    v,
                    v0,
                    Some(((to_line - 1.0).max(0.0), 0.0)),
                );
                accel = accel.min(stop);
            }
        }
        // Lane change: to pass a slower leader, or now and then; never near or in
        // intersections, and only with room on the target lane.
        m.change_cooldown -= DT;
        let info = &lanes[m.lane as usize];
        if m.change_cooldown <= 0.0
            && m.lateral == 0.0
            && !info.is_intersection
            && !m.cleared
            && v > 3.0
        {
            let wants_pass = leader.is_some_and(|(gap, vl)| gap < 30.0 && vl < v0 - 2.0);
            let p_change = if wants_pass {
                0.05
            } else {
                self.config.lane_change_rate * DT
            };
            if self.rng.random::<f64>() < p_change {
                let sides: Vec<(u32, f64)> = [(info.left, 1.0), (info.right, -1.0)]
                    .into_iter()
                    .filter_map(|(l, sgn)| l.map(|l| (l, sgn)))
                    .filter(|(l, _)| Self::allowed(agent_type, lanes[*l as usize].lane_type))
                    .collect();
                if !sides.is_empty() {
                    let (target, sign) = sides[self.rng.random_range(0..sides.len())];
                    self.try_lane_change(m, here, target, sign);
                }
            }
        }
        accel
    }

    /// Moves a lane agent by one step at `accel` and writes its new state; false when
    /// it leaves the map.
    fn move_lane(
        &self,
        map: &TrafficMap,
        id: u64,
        agent_type: AgentType,
        m: &mut LaneMotion,
        accel: f64,
        state: &mut TrueState,
    ) -> bool {
        let lanes = &map.lanes;
        let v = m.speed;
        let accel = accel.clamp(-8.0, m.idm.accel);
        let v_new = (v + accel * DT).max(0.0);
        let ds = 0.5 * (v + v_new) * DT;
        m.speed = v_new;
        m.station += ds;
        let mut lateral_rate = 0.0;
        if m.lateral != 0.0 {
            // Lateral drift proportional to distance: a full lane in about 35 m.
            let w = lanes[m.lane as usize].width.max(2.5);
            let step = w / 35.0 * ds;
            let before = m.lateral;
            m.lateral = if m.lateral > 0.0 {
                (m.lateral - step).max(0.0)
            } else {
                (m.lateral + step).min(0.0)
            };
            lateral_rate = (m.lateral - before) / DT;
        }
        let mut alive = true;
        while m.station > lanes[m.lane as usize].length {
            let over = m.station - lanes[m.lane as usize].length;
            if m.route.is_empty() {
                alive = false;
                break;
            }
            let was_intersection = lanes[m.lane as usize].is_intersection;
            m.lane = m.route.remove(0);
            m.station = over;
            m.segment = 0;
            m.stopped = false;
            if lanes[m.lane as usize].is_intersection {
                m.cleared = false;
            } else if was_intersection || m.reserved.is_some() {
                m.reserved = None;
                m.cleared = false;
            }
        }
        if !alive {
            return false;
        }
        m.segment = segment_hint(&lanes[m.lane as usize].segments, m.station, m.segment);
        *state = self.lane_pose(id, agent_type, m, lateral_rate);
        true
    }

    fn try_lane_change(&mut self, m: &mut LaneMotion, here: &TrueState, target: u32, sign: f64) {
        let seg = &self.map.graph.lanes()[target as usize];
        let p = Point2::new(here.x, here.y);
        let pr = lamp_map::geometry::project_on_polyline(&seg.centerline, &seg.stations, &p);
        let len = self.map.lanes[target as usize].length;
        if pr.station < 3.0 || pr.station > len - 15.0 || pr.distance > 2.0 * seg.width + 1.0 {
            return;
        }
        let v = m.speed;
        let mut ok = true;
        for &(s, i) in &self.occupancy[target as usize] {
            let (vo, lo) = self.kin[i as usize];
            if s >= pr.station {
                if s - lo - pr.station < (5.0 + v * 0.8).max(8.0) {
                    ok = false;
                }
            } else if pr.station - m.idm.length - s < (5.0 + vo * 1.2).max(8.0) {
                ok = false;
            }
        }
        if !ok {
            return;
        }
        m.lane = target;
        m.station = pr.station;
        m.segment = pr.segment;
        // Where it is now, seen from the new lane: on the side it comes from.
        m.lateral = -sign * pr.distance.min(seg.width * 1.5);
        m.route.clear();
        m.change_cooldown = 6.0;
        m.cleared = false;
        m.stopped = false;
    }

    fn step_walk(&mut self, id: u64, w: &mut Walk, state: &mut TrueState) {
        let mut speed = w.speed;
        if w.pause > 0.0 {
            w.pause -= DT;
            speed = 0.0;
        } else {
            let to = w.target - w.pos;
            let d = to.norm();
            if d < 0.5 {
                std::mem::swap(&mut w.target, &mut w.other);
                w.pause = self.rng.random_range(0.0..6.0);
                speed = 0.0;
            } else {
                let want = to.y.atan2(to.x);
                let err = lamp_map::geometry::wrap_angle(want - w.heading);
                let noise: f64 = self.rng.random_range(-0.05..0.05);
                w.heading = lamp_map::geometry::wrap_angle(w.heading + 0.3 * err + noise);
                let step = (w.speed * DT).min(d);
                let (sin, cos) = w.heading.sin_cos();
                w.pos.x += step * cos;
                w.pos.y += step * sin;
            }
        }
        let (sin, cos) = w.heading.sin_cos();
        *state = TrueState {
            id,
            agent_type: AgentType::Pedestrian,
            x: w.pos.x,
            y: w.pos.y,
            heading: w.heading,
            vx: speed * cos,
            vy: speed * sin,
            lane: None,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn map() -> Arc<TrafficMap> {
        let graph = LaneGraph::default_map();
        Arc::new(TrafficMap::new(
            Arc::new(graph),
            &TrafficConfig::default(),
            1,
        ))
    }

    fn snapshot(t: &Traffic) -> Vec<TrueState> {
        t.states().copied().collect()
    }

    #[test]
    fn same_seed_same_traffic_other_seed_other_traffic() {
        let m = map();
        let mut a = Traffic::new(m.clone(), TrafficConfig::default(), 5).unwrap();
        let mut b = Traffic::new(m.clone(), TrafficConfig::default(), 5).unwrap();
        let mut c = Traffic::new(m, TrafficConfig::default(), 6).unwrap();
        for _ in 0..200 {
            a.step();
            b.step();
            c.step();
        }
        assert_eq!(snapshot(&a), snapshot(&b));
        assert_ne!(snapshot(&a), snapshot(&c));
        assert!(a.states().count() > 10);
    }

    /// Mean speed of the vehicles over a run of `steps`, on the default map with the
    /// intersection controls that `config` draws.
    fn mean_vehicle_speed(config: TrafficConfig, steps: usize) -> f64 {
        let m = Arc::new(TrafficMap::new(
            Arc::new(LaneGraph::default_map()),
            &config,
            1,
        ));
        let mut t = Traffic::new(m, config, 3).unwrap();
        let (mut sum, mut n) = (0.0, 0usize);
        for _ in 0..steps {
            t.step();
            for s in t.states().filter(|s| s.agent_type == AgentType::Vehicle) {
                sum += s.vx.hypot(s.vy);
                n += 1;
            }
        }
        sum / n.max(1) as f64
    }

    #[test]
    fn approaches_with_the_right_of_way_keep_traffic_moving() {
        let stops = TrafficConfig {
            stop_share: 1.0,
            priority_share: 0.0,
            ..TrafficConfig::default()
        };
        let priority = TrafficConfig {
            stop_share: 0.0,
            priority_share: 1.0,
            ..TrafficConfig::default()
        };
        let (a, b) = (
            mean_vehicle_speed(stops, 400),
            mean_vehicle_speed(priority, 400),
        );
        assert!(b > 1.2 * a, "all stops {a:.2} m/s, all priority {b:.2} m/s");
    }

    /// The 90th percentile of the vehicles' speed change over one second (absolute,
    /// m/s^2), over a run of `steps` on the default map.
    fn p90_vehicle_accel(config: TrafficConfig, steps: usize) -> f64 {
        let mut t = Traffic::new(map(), config, 3).unwrap();
        let speeds = |t: &Traffic| -> BTreeMap<u64, f64> {
            t.states()
                .filter(|s| s.agent_type == AgentType::Vehicle)
                .map(|s| (s.id, s.vx.hypot(s.vy)))
                .collect()
        };
        let mut accels = Vec::new();
        let mut before = speeds(&t);
        for step in 1..=steps {
            t.step();
            if step % 10 == 0 {
                let now = speeds(&t);
                accels.extend(
                    now.iter()
                        .filter_map(|(id, v)| before.get(id).map(|b| (v - b).abs())),
                );
                before = now;
            }
        }
        accels.sort_by(f64::total_cmp);
        accels[accels.len() * 9 / 10]
    }

    #[test]
    fn a_smaller_accel_scale_speeds_up_and_slows_down_more_gently() {
        let gentle = TrafficConfig {
            accel_scale: 0.5,
            ..TrafficConfig::default()
        };
        let (a, b) = (
            p90_vehicle_accel(TrafficConfig::default(), 600),
            p90_vehicle_accel(gentle, 600),
        );
        assert!(
            b < 0.8 * a,
            "scale 1: {a:.2} m/s^2, scale 0.5: {b:.2} m/s^2"
        );
    }

    #[test]
    fn a_log_pace_is_drawn_within_the_spread_and_bad_spreads_are_refused() {
        let m = map();
        let flat = Traffic::new(m.clone(), TrafficConfig::default(), 9).unwrap();
        assert_eq!(flat.pace, 1.0);
        let spread = TrafficConfig {
            speed_spread: 0.3,
            ..TrafficConfig::default()
        };
        let paces: Vec<f64> = (0..20)
            .map(|seed| Traffic::new(m.clone(), spread.clone(), seed).unwrap().pace)
            .collect();
        assert!(paces.iter().all(|p| (0.7..=1.3).contains(p)), "{paces:?}");
        assert!(paces.iter().any(|&p| p != paces[0]));
        for bad in [-0.1, 0.95, f64::NAN] {
            let config = TrafficConfig {
                speed_spread: bad,
                ..TrafficConfig::default()
            };
            assert!(matches!(
                Traffic::new(m.clone(), config, 1),
                Err(TrafficError::BadConfig {
                    field: "speed_spread",
                    ..
                })
            ));
        }
        let over = TrafficConfig {
            stop_share: 0.6,
            priority_share: 0.6,
            ..TrafficConfig::default()
        };
        assert!(Traffic::new(m, over, 1).is_err());
    }

    #[test]
    fn vehicles_stay_in_the_drivable_area_and_move() {
        let m = map();
        let mut t = Traffic::new(m.clone(), TrafficConfig::default(), 11).unwrap();
        let start: HashMap<u64, (f64, f64)> = t.states().map(|s| (s.id, (s.x, s.y))).collect();
        // Farthest each starting agent got from its start (agents leave at map edges,
        // so the end alone undercounts fast traffic).
        let mut farthest: HashMap<u64, f64> = HashMap::new();
        let mut checked = 0;
        for _ in 0..600 {
            t.step();
            for s in t.states() {
                if let Some(p) = start.get(&s.id) {
                    let d = (p.0 - s.x).hypot(p.1 - s.y);
                    let f = farthest.entry(s.id).or_default();
                    *f = f.max(d);
                }
                assert!(s.x.is_finite() && s.y.is_finite() && s.heading.is_finite());
                if s.agent_type.is_vehicle_like() {
                    assert!(
                        m.graph().in_drivable_area(&Point2::new(s.x, s.y)),
                        "agent {} ({:?}) left the drivable area at ({}, {}) on lane {:?}",
                        s.id,
                        s.agent_type,
                        s.x,
                        s.y,
                        s.lane
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 10_000);
        let moved = farthest.values().filter(|&&d| d > 20.0).count();
        assert!(moved > 5, "traffic flows ({moved} agents moved)");
    }

    use std::collections::HashMap;

    #[test]
    fn queues_at_intersections_never_lock_up() {
        // Six minutes on three synthetic maps, three seeds each: queues form at stops and
        // drain. A follower reserving the intersection ahead of its own leader, or an
        // agent entering a box it cannot leave, once locked whole maps (nine in ten lane
        // agents stopped after three minutes).
        for map_seed in 1..=3 {
            let graph = lamp_map::SyntheticMapConfig::default()
                .generate(map_seed)
                .unwrap();
            let m = Arc::new(TrafficMap::new(
                Arc::new(graph),
                &TrafficConfig::default(),
                7,
            ));
            for seed in 0..3 {
                let mut t = Traffic::new(m.clone(), TrafficConfig::default(), seed).unwrap();
                let (mut stopped, mut seen) = (0, 0);
                for step in 0..3600 {
                    t.step();
                    if step >= 2400 && step % 100 == 0 {
                        for s in t.states().filter(|s| s.lane.is_some()) {
                            seen += 1;
                            stopped += usize::from(s.vx.hypot(s.vy) < 0.3);
                        }
                    }
                }
                let share = stopped as f64 / seen as f64;
                assert!(
                    share < 0.5,
                    "map {map_seed} seed {seed}: {:.0} % of lane agents stopped in the sixth minute",
                    share * 100.0
                );
            }
        }
    }

    #[test]
    fn same_past_at_a_fork_can_take_different_successors() {
        let m = map();
        for sim_seed in [3, 4, 5] {
            let mut t = Traffic::new(m.clone(), TrafficConfig::default(), sim_seed).unwrap();
            for _ in 0..80 {
                t.step();
            }
            // Lane agents before a fork whose route there is not chosen yet (stepping on,
            // a second at a time, until there is one).
            let candidates_at = |t: &Traffic| -> Vec<(u64, u32)> {
                t.agents
                    .iter()
                    .filter_map(|a| match &a.motion {
                        Motion::Lane(mm)
                            if mm.route.is_empty()
                                && m.lanes[mm.lane as usize].successors.len() >= 2
                                && m.lanes[mm.lane as usize].length - mm.station > 10.0 =>
                        {
                            Some((a.id, mm.lane))
                        }
                        _ => None,
                    })
                    .collect()
            };
            for _ in 0..30 {
                if !candidates_at(&t).is_empty() {
                    break;
                }
                for _ in 0..10 {
                    t.step();
                }
            }
            let candidates = candidates_at(&t);
            assert!(!candidates.is_empty(), "some agent approaches a fork");
            let mut diverged = 0;
            for &(id, lane) in &candidates {
                // Branches share the whole past; only the random stream differs.
                let mut taken = std::collections::BTreeSet::new();
                for seed in 0..12 {
                    let mut branch = t.clone();
                    branch.reseed(1000 + seed);
                    for _ in 0..400 {
                        branch.step();
                        let Some(Motion::Lane(mm)) =
                            branch.agents.iter().find(|a| a.id == id).map(|a| &a.motion)
                        else {
                            break;
                        };
                        if mm.lane != lane {
                            if m.lanes[lane as usize].successors.contains(&mm.lane) {
                                taken.insert(mm.lane);
                            }
                            break;
                        }
                    }
                }
                if taken.len() >= 2 {
                    diverged += 1;
                }
            }
            assert!(
                diverged > 0,
                "seed {sim_seed}: no agent of {} took two different successors",
                candidates.len()
            );
        }
    }

    #[test]
    fn parked_vehicles_line_the_curbs_at_the_asked_density_and_repeat_for_a_seed() {
        let m = map();
        let curb_m: f64 = m
            .lanes
            .iter()
            .filter(|l| l.lane_type == LaneType::Vehicle && !l.is_intersection && l.right.is_none())
            .map(|l| (l.length - 16.0).max(0.0))
            .sum();
        let a = m.parked_vehicles(40.0, 3);
        assert_eq!(a, m.parked_vehicles(40.0, 3));
        assert_ne!(a, m.parked_vehicles(40.0, 4));
        // About one per 25 m of usable curb (a few hundred metres of it: a few dozen cars),
        // less the spots left empty beside other lanes.
        let per_km = a.len() as f64 / curb_m * 1000.0;
        assert!(
            (25.0..=60.0).contains(&per_km),
            "{per_km} per km over {curb_m} m"
        );
        assert!(
            a.iter()
                .all(|p| p.vx == 0.0 && p.vy == 0.0 && p.agent_type == AgentType::Vehicle)
        );
        assert!(m.parked_vehicles(0.0, 3).is_empty());
        assert!(m.parked_vehicles(f64::NAN, 3).is_empty());
    }

    #[test]
    fn bad_config_is_refused() {
        let config = TrafficConfig {
            bus_share: 2.0,
            ..TrafficConfig::default()
        };
        assert!(matches!(
            Traffic::new(map(), config, 1),
            Err(TrafficError::BadConfig {
                field: "bus_share",
                ..
            })
        ));
        let refused = |config: TrafficConfig, name: &str| {
            matches!(
                Traffic::new(map(), config, 1),
                Err(TrafficError::BadConfig { field, .. }) if field == name
            )
        };
        for parked in [-1.0, MAX_PARKED_PER_KM + 1.0, f64::NAN] {
            let config = TrafficConfig {
                parked_per_km: parked,
                ..TrafficConfig::default()
            };
            assert!(refused(config, "parked_per_km"), "{parked}");
        }
        for scale in [0.0, -0.5, 2.5, f64::NAN] {
            let config = TrafficConfig {
                accel_scale: scale,
                ..TrafficConfig::default()
            };
            assert!(refused(config, "accel_scale"), "{scale}");
        }
        let empty = Arc::new(TrafficMap::new(
            Arc::new(LaneGraph::empty()),
            &TrafficConfig::default(),
            1,
        ));
        assert!(matches!(
            Traffic::new(empty, TrafficConfig::default(), 1),
            Err(TrafficError::NoLanes { .. })
        ));
    }
}
