//! Motion statistics of a data set in the AV2 layout: what `lamp-sim stats` prints, so
//! the gap between synthetic and real traffic is measured, not guessed.
//!
//! [`DatasetStats::collect`] reads every scenario of a [`Dataset`] (or the first N) and
//! gathers samples of each [`Quantity`]: speeds, accelerations, yaw rates, time
//! headways, free-flow speeds by lane type, speeds and turning speeds in junctions, how
//! far scored vehicles travel in the 6 s future, lane changes, how often vehicles stand,
//! and the tracker's noise (position and heading jitter, velocity against the positions'
//! own differences). [`DatasetStats::summary`] gives percentiles; [`stats_markdown`]
//! prints one data set, or several side by side.
//!
//! Kinematics are taken from the tracks' states as recorded (positions, headings,
//! velocities at 10 Hz), over steps where a track is observed at every step a
//! quantity's window needs; nothing is smoothed first, so tracker noise shows where it
//! is. Lane-relative quantities match a state to the nearest lane within
//! [`LANE_MATCH_M`] whose direction agrees within [`LANE_MATCH_RAD`], every
//! [`MAP_STRIDE`] steps (a half second).

use std::collections::BTreeMap;

use lamp_map::geometry::wrap_angle;
use lamp_map::{Isometry2, Vector2};
use lamp_map::{LaneGraph, LaneType};
use lamp_shared::AgentType;

use crate::dataset::{Dataset, DatasetError};
use crate::scenario::{NOW_STEP, ObjectState, SCENARIO_STEPS, Scenario, Track, TrackCategory};

/// Time step of the recordings, seconds.
const DT: f64 = 0.1;
/// Steps of the windows that accelerations and yaw rates are taken over (0.5 s).
const RATE_WINDOW: usize = 5;
/// Steps of the windows that path speeds are taken over, from positions alone (1 s).
const PATH_WINDOW: usize = 10;
/// A vehicle at least this fast over the future's first second (30 m in 6 s) counts as
/// fast for [`Quantity::FastSpeedChange`], m/s.
const FAST_MPS: f64 = 5.0;
/// Steps between two lane matches of a track (0.5 s).
pub const MAP_STRIDE: usize = 5;
/// Farthest a state may lie from a lane's centerline to be matched to it, metres.
pub const LANE_MATCH_M: f64 = 2.5;
/// Largest heading difference to a matched lane, radians.
pub const LANE_MATCH_RAD: f64 = 0.6;
/// Below this speed a vehicle stands, m/s.
pub const STANDING_MPS: f64 = 0.5;
/// Speeds below this are left out of yaw rates and headways (heading is noise there).
const MOVING_MPS: f64 = 2.0;
/// A leader is searched this far ahead, metres, within [`LEADER_LATERAL_M`] sideways.
const LEADER_RANGE_M: f64 = 80.0;
const LEADER_LATERAL_M: f64 = 1.8;
/// Without a leader this close, a vehicle drives at its free-flow speed, metres.
const FREE_FLOW_GAP_M: f64 = 60.0;
/// Yaw rate above which a junction lane's vehicle is taken to be turning, rad/s.
const TURNING_RAD_S: f64 = 0.1;

/// What a data set's statistics are gathered of: one distribution each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Quantity {
    /// Speed of vehicles at every observed step, m/s.
    VehicleSpeed,
    /// Speed of moving vehicles (at least [`STANDING_MPS`]), m/s.
    MovingSpeed,
    /// Longitudinal acceleration of vehicles over 0.5 s, m/s^2.
    Acceleration,
    /// Longitudinal acceleration of moving vehicles from their positions alone: the
    /// change between two consecutive 1 s path speeds (distance over a second), m/s^2.
    /// The recorded velocities' noise does not enter it, so it shows how traffic
    /// speeds up and slows down where [`Quantity::Acceleration`] also shows the
    /// tracker.
    PathAcceleration,
    /// For vehicles observed through the whole future and fast enough to travel 30 m in
    /// 6 s over its first second: the path speed of the future's last second over that
    /// of its first (1: steady; under 1: slowing down; over 1: speeding up).
    FastSpeedChange,
    /// Yaw rate of moving vehicles over 0.5 s, rad/s (absolute).
    YawRate,
    /// Time headway to the vehicle ahead in the same lane corridor, s.
    Headway,
    /// Speed of lane agents without a leader within 60 m, outside junctions, on
    /// vehicle lanes, m/s.
    FreeFlowVehicleLane,
    /// The same on bus lanes.
    FreeFlowBusLane,
    /// The same on bike lanes.
    FreeFlowBikeLane,
    /// Speed of vehicles on junction lanes, m/s.
    JunctionSpeed,
    /// Speed of vehicles turning on junction lanes (yaw rate over 0.1 rad/s), m/s.
    TurningSpeed,
    /// How far scored vehicles travel in the 6 s future (straight line, current
    /// position to the last valid point), m.
    ScoredVehicleTravel,
    /// Position jitter of vehicles: distance of a position from the mean of its five
    /// neighbouring steps, m.
    PositionJitter,
    /// Heading jitter of standing vehicles: difference from the mean of the five
    /// neighbouring steps, rad (absolute).
    StandingHeadingJitter,
    /// Difference between a moving vehicle's recorded velocity and the central
    /// difference of its positions, m/s.
    VelocityError,
}

impl Quantity {
    /// Every quantity, in table order.
    pub const ALL: [Quantity; 16] = [
        Quantity::VehicleSpeed,
        Quantity::MovingSpeed,
        Quantity::Acceleration,
        Quantity::PathAcceleration,
        Quantity::FastSpeedChange,
        Quantity::YawRate,
        Quantity::Headway,
        Quantity::FreeFlowVehicleLane,
        Quantity::FreeFlowBusLane,
        Quantity::FreeFlowBikeLane,
        Quantity::JunctionSpeed,
        Quantity::TurningSpeed,
        Quantity::ScoredVehicleTravel,
        Quantity::PositionJitter,
        Quantity::StandingHeadingJitter,
        Quantity::VelocityError,
    ];

    /// Its name in tables and plots.
    pub fn name(self) -> &'static str {
        match self {
            Quantity::VehicleSpeed => "vehicle speed",
            Quantity::MovingSpeed => "moving speed",
            Quantity::Acceleration => "acceleration",
            Quantity::PathAcceleration => "acceleration from positions",
            Quantity::FastSpeedChange => "fast vehicles' 6 s speed change",
            Quantity::YawRate => "yaw rate",
            Quantity::Headway => "time headway",
            Quantity::FreeFlowVehicleLane => "free flow, vehicle lanes",
            Quantity::FreeFlowBusLane => "free flow, bus lanes",
            Quantity::FreeFlowBikeLane => "free flow, bike lanes",
            Quantity::JunctionSpeed => "junction speed",
            Quantity::TurningSpeed => "turning speed",
            Quantity::ScoredVehicleTravel => "scored vehicle 6 s travel",
            Quantity::PositionJitter => "position jitter",
            Quantity::StandingHeadingJitter => "heading jitter, standing",
            Quantity::VelocityError => "velocity vs positions",
        }
    }

    /// Its unit.
    pub fn unit(self) -> &'static str {
        match self {
            Quantity::Acceleration | Quantity::PathAcceleration => "m/s^2",
            Quantity::FastSpeedChange => "ratio",
            Quantity::YawRate => "rad/s",
            Quantity::StandingHeadingJitter => "rad",
            Quantity::Headway => "s",
            Quantity::ScoredVehicleTravel | Quantity::PositionJitter => "m",
            _ => "m/s",
        }
    }
}

/// Percentiles and mean of one quantity's samples.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Samples.
    pub n: usize,
    /// Mean.
    pub mean: f64,
    /// 10th percentile.
    pub p10: f64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
}

impl Summary {
    /// The summary of `samples` (sorted in place), or `None` when there are none.
    pub fn of(samples: &mut [f64]) -> Option<Summary> {
        if samples.is_empty() {
            return None;
        }
        samples.sort_by(f64::total_cmp);
        let q = |p: f64| samples[((samples.len() - 1) as f64 * p).round() as usize];
        Some(Summary {
            n: samples.len(),
            mean: samples.iter().sum::<f64>() / samples.len() as f64,
            p10: q(0.1),
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
        })
    }
}

/// Shares and rates of a data set that are one number each.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Rates {
    /// Vehicle tracks seen (any length).
    pub vehicle_tracks: usize,
    /// Share of observed vehicle steps below [`STANDING_MPS`].
    pub standing_step_share: f64,
    /// Share of full-length vehicle tracks that move less than 1 m over the scenario.
    pub standing_track_share: f64,
    /// Share of scored vehicles that travel less than 2 m in the 6 s future.
    pub scored_under_2m_share: f64,
    /// Share of scored vehicles that travel 30 m or more in the 6 s future.
    pub scored_over_30m_share: f64,
    /// Lane changes (to a left or right neighbour) per minute of moving vehicle time.
    pub lane_changes_per_minute: f64,
    /// Share of tracks by type, every type seen (AV2 names).
    pub type_shares: BTreeMap<&'static str, f64>,
}

/// The samples of every [`Quantity`] of one data set, and its [`Rates`].
#[derive(Debug, Clone, Default)]
pub struct DatasetStats {
    /// Scenarios read.
    pub scenarios: usize,
    samples: BTreeMap<Quantity, Vec<f64>>,
    vehicle_tracks: usize,
    vehicle_steps: usize,
    standing_steps: usize,
    full_vehicle_tracks: usize,
    standing_full_tracks: usize,
    lane_changes: usize,
    moving_seconds: f64,
    type_counts: BTreeMap<&'static str, usize>,
}

impl DatasetStats {
    /// Gathers the statistics of the first `limit` scenarios of `dataset` (all of them
    /// with `None`).
    pub fn collect(dataset: &Dataset, limit: Option<usize>) -> Result<DatasetStats, DatasetError> {
        let mut stats = DatasetStats::default();
        for (i, item) in dataset.iter().enumerate() {
            if limit.is_some_and(|n| i >= n) {
                break;
            }
            let loaded = item?;
            stats.add_scenario(&loaded.scenario, &loaded.map);
        }
        Ok(stats)
    }

    /// Adds one scenario, with its map.
    pub fn add_scenario(&mut self, scenario: &Scenario, map: &LaneGraph) {
        self.scenarios += 1;
        // Observed states of every vehicle at each step, for the leader search.
        let mut by_step: Vec<Vec<(usize, [f64; 2])>> = vec![Vec::new(); SCENARIO_STEPS];
        for (k, track) in scenario.tracks.iter().enumerate() {
            *self
                .type_counts
                .entry(track.object_type.agent_type().av2_name())
                .or_default() += 1;
            if lane_agent(track) {
                for s in &track.object_states {
                    if s.timestep < SCENARIO_STEPS {
                        by_step[s.timestep].push((k, s.position));
                    }
                }
            }
        }
        for (k, track) in scenario.tracks.iter().enumerate() {
            let states = dense(track);
            let agent_type = track.object_type.agent_type();
            if agent_type == AgentType::Vehicle {
                self.add_vehicle_track(track, &states);
            }
            if lane_agent(track) {
                self.add_lane_quantities(k, agent_type, &states, &by_step, map);
            }
        }
    }

    fn push(&mut self, q: Quantity, v: f64) {
        if v.is_finite() {
            self.samples.entry(q).or_default().push(v);
        }
    }

    fn add_vehicle_track(&mut self, track: &Track, states: &[Option<&ObjectState>]) {
        self.vehicle_tracks += 1;
        for s in states.iter().flatten() {
            let v = speed(s);
            self.vehicle_steps += 1;
            self.push(Quantity::VehicleSpeed, v);
            if v < STANDING_MPS {
                self.standing_steps += 1;
            } else {
                self.push(Quantity::MovingSpeed, v);
            }
        }
        if let (Some(Some(first)), Some(Some(last))) = (states.first(), states.last())
            && states.iter().all(Option::is_some)
        {
            self.full_vehicle_tracks += 1;
            if distance(first.position, last.position) < 1.0 {
                self.standing_full_tracks += 1;
            }
        }
        for t in 0..states.len() {
            if let (Some(a), Some(b)) = (at(states, t), at(states, t + RATE_WINDOW)) {
                let dt = RATE_WINDOW as f64 * DT;
                self.push(Quantity::Acceleration, (speed(b) - speed(a)) / dt);
                if speed(a) >= MOVING_MPS && speed(b) >= MOVING_MPS {
                    self.push(
                        Quantity::YawRate,
                        (wrap_angle(b.heading - a.heading) / dt).abs(),
                    );
                }
            }
            // Jitter: against the mean of the two steps on each side.
            if t >= 2 {
                let window: Option<Vec<&ObjectState>> =
                    (t - 2..=t + 2).map(|u| at(states, u)).collect();
                if let Some(w) = window {
                    let c = w[2];
                    let others = [w[0], w[1], w[3], w[4]];
                    let mx = others.iter().map(|s| s.position[0]).sum::<f64>() / 4.0;
                    let my = others.iter().map(|s| s.position[1]).sum::<f64>() / 4.0;
                    self.push(Quantity::PositionJitter, distance(c.position, [mx, my]));
                    if speed(c) < STANDING_MPS {
                        let (sn, cs) = others.iter().fold((0.0, 0.0), |(sn, cs), s| {
                            (sn + s.heading.sin(), cs + s.heading.cos())
                        });
                        let mean = sn.atan2(cs);
                        self.push(
                            Quantity::StandingHeadingJitter,
                            wrap_angle(c.heading - mean).abs(),
                        );
                    } else if speed(c) >= MOVING_MPS {
                        let dx = (w[3].position[0] - w[1].position[0]) / (2.0 * DT);
                        let dy = (w[3].position[1] - w[1].position[1]) / (2.0 * DT);
                        let e = (c.velocity[0] - dx).hypot(c.velocity[1] - dy);
                        self.push(Quantity::VelocityError, e);
                    }
                }
            }
        }
        // Path speed over the second from each step (`None` where either end is missing).
        let window = PATH_WINDOW as f64 * DT;
        let path_speeds: Vec<Option<f64>> = (0..states.len())
            .map(|t| {
                let (a, b) = (at(states, t)?, at(states, t + PATH_WINDOW)?);
                Some(distance(a.position, b.position) / window)
            })
            .collect();
        for pair in path_speeds.iter().zip(&path_speeds[PATH_WINDOW..]) {
            if let (Some(v0), Some(v1)) = pair
                && v0.max(*v1) >= STANDING_MPS
            {
                self.push(Quantity::PathAcceleration, (v1 - v0) / window);
            }
        }
        if states[NOW_STEP..].iter().all(Option::is_some)
            && let (Some(first), Some(last)) = (
                path_speeds[NOW_STEP],
                path_speeds[SCENARIO_STEPS - 1 - PATH_WINDOW],
            )
            && first >= FAST_MPS
        {
            self.push(Quantity::FastSpeedChange, last / first);
        }
        if track.category.is_scored() || track.category == TrackCategory::FocalTrack {
            let now = at(states, NOW_STEP);
            let last = (NOW_STEP + 1..states.len())
                .rev()
                .find_map(|t| at(states, t));
            if let (Some(now), Some(last)) = (now, last) {
                self.push(
                    Quantity::ScoredVehicleTravel,
                    distance(now.position, last.position),
                );
            }
        }
    }

    fn add_lane_quantities(
        &mut self,
        k: usize,
        agent_type: AgentType,
        states: &[Option<&ObjectState>],
        by_step: &[Vec<(usize, [f64; 2])>],
        map: &LaneGraph,
    ) {
        let mut previous_lane: Option<lamp_map::LaneId> = None;
        for t in (0..states.len()).step_by(MAP_STRIDE) {
            let Some(s) = at(states, t) else {
                previous_lane = None;
                continue;
            };
            let v = speed(s);
            let pose = Isometry2::new(Vector2::new(s.position[0], s.position[1]), s.heading);
            let matched = map
                .nearest_lanes(&pose, 4, LANE_MATCH_M)
                .into_iter()
                .find(|m| m.heading_difference <= LANE_MATCH_RAD);
            let Some(m) = matched else {
                previous_lane = None;
                continue;
            };
            let Some(lane) = map.lane(m.lane_id) else {
                continue;
            };
            // Lane changes: the matched lane becomes a left or right neighbour of the last.
            if agent_type == AgentType::Vehicle && v >= MOVING_MPS {
                self.moving_seconds += MAP_STRIDE as f64 * DT;
                if let Some(prev) = previous_lane
                    && prev != m.lane_id
                    && map.lane(prev).is_some_and(|p| {
                        p.left_neighbor == Some(m.lane_id) || p.right_neighbor == Some(m.lane_id)
                    })
                {
                    self.lane_changes += 1;
                }
            }
            previous_lane = Some(m.lane_id);
            // The nearest lane agent ahead within the corridor.
            let (sin, cos) = s.heading.sin_cos();
            let ahead = by_step[t]
                .iter()
                .filter(|(j, _)| *j != k)
                .filter_map(|(_, p)| {
                    let dx = p[0] - s.position[0];
                    let dy = p[1] - s.position[1];
                    let lon = dx * cos + dy * sin;
                    let lat = -dx * sin + dy * cos;
                    (lon > 0.0 && lon < LEADER_RANGE_M && lat.abs() < LEADER_LATERAL_M)
                        .then_some(lon)
                })
                .min_by(f64::total_cmp);
            if agent_type == AgentType::Vehicle {
                if lane.is_intersection {
                    self.push(Quantity::JunctionSpeed, v);
                    let turning = at(states, t + RATE_WINDOW).is_some_and(|b| {
                        (wrap_angle(b.heading - s.heading) / (RATE_WINDOW as f64 * DT)).abs()
                            > TURNING_RAD_S
                    });
                    if turning && v >= MOVING_MPS {
                        self.push(Quantity::TurningSpeed, v);
                    }
                }
                if let Some(gap) = ahead
                    && v >= MOVING_MPS
                {
                    self.push(Quantity::Headway, (gap - 4.5).max(0.0) / v);
                }
            }
            if !lane.is_intersection
                && ahead.is_none_or(|g| g > FREE_FLOW_GAP_M)
                && v >= STANDING_MPS
            {
                let q = match lane.lane_type {
                    LaneType::Vehicle => Quantity::FreeFlowVehicleLane,
                    LaneType::Bus => Quantity::FreeFlowBusLane,
                    LaneType::Bike => Quantity::FreeFlowBikeLane,
                };
                self.push(q, v);
            }
        }
    }

    /// The samples of one quantity (unsorted until [`DatasetStats::summary`] is called).
    pub fn samples(&self, q: Quantity) -> &[f64] {
        self.samples.get(&q).map_or(&[], Vec::as_slice)
    }

    /// The percentiles of one quantity, or `None` without samples.
    pub fn summary(&mut self, q: Quantity) -> Option<Summary> {
        self.samples.get_mut(&q).and_then(|s| Summary::of(s))
    }

    /// The one-number shares and rates.
    pub fn rates(&self) -> Rates {
        let share = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let travel = self.samples(Quantity::ScoredVehicleTravel);
        let tracks: usize = self.type_counts.values().sum();
        Rates {
            vehicle_tracks: self.vehicle_tracks,
            standing_step_share: share(self.standing_steps, self.vehicle_steps),
            standing_track_share: share(self.standing_full_tracks, self.full_vehicle_tracks),
            scored_under_2m_share: share(travel.iter().filter(|&&d| d < 2.0).count(), travel.len()),
            scored_over_30m_share: share(
                travel.iter().filter(|&&d| d >= 30.0).count(),
                travel.len(),
            ),
            lane_changes_per_minute: if self.moving_seconds > 0.0 {
                self.lane_changes as f64 / (self.moving_seconds / 60.0)
            } else {
                0.0
            },
            type_shares: self
                .type_counts
                .iter()
                .map(|(k, &n)| (*k, share(n, tracks)))
                .collect(),
        }
    }
}

/// Whether a track drives on lanes (vehicles, buses, motorcyclists, cyclists).
fn lane_agent(track: &Track) -> bool {
    let t = track.object_type.agent_type();
    t.is_vehicle_like() || t == AgentType::Cyclist
}

/// The track's observed states by step (`None` where it has none).
fn dense(track: &Track) -> Vec<Option<&ObjectState>> {
    let mut out = vec![None; SCENARIO_STEPS];
    for s in &track.object_states {
        let finite =
            s.position.iter().chain(&s.velocity).all(|v| v.is_finite()) && s.heading.is_finite();
        if s.timestep < SCENARIO_STEPS && finite {
            out[s.timestep] = Some(s);
        }
    }
    out
}

fn at<'a>(states: &[Option<&'a ObjectState>], t: usize) -> Option<&'a ObjectState> {
    states.get(t).copied().flatten()
}

fn speed(s: &ObjectState) -> f64 {
    s.velocity[0].hypot(s.velocity[1])
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Data sets' statistics side by side (one column group per set, `names[i]` naming
/// `stats[i]`), as markdown: per quantity, samples, p10, median, p90 and mean of each;
/// then the shares and rates. Names past the sets are ignored; sets past the names are
/// named by their place.
pub fn stats_markdown(names: &[&str], stats: &mut [DatasetStats]) -> String {
    let names: Vec<String> = (0..stats.len())
        .map(|i| {
            names
                .get(i)
                .map_or_else(|| format!("set {}", i + 1), |n| n.to_string())
        })
        .collect();
    let mut out = String::from("| quantity | unit |");
    for name in &names {
        out.push_str(&format!(
            " {name} n | {name} p10 / p50 / p90 | {name} mean |"
        ));
    }
    out.push_str("\n|---|---|");
    out.push_str(&"---:|---:|---:|".repeat(names.len()));
    out.push('\n');
    let cell = |s: Option<Summary>| match s {
        Some(s) => format!(
            " {} | {:.2} / {:.2} / {:.2} | {:.2} |",
            s.n, s.p10, s.p50, s.p90, s.mean
        ),
        None => " 0 | - | - |".to_string(),
    };
    for q in Quantity::ALL {
        out.push_str(&format!("| {} | {} |", q.name(), q.unit()));
        for s in stats.iter_mut() {
            out.push_str(&cell(s.summary(q)));
        }
        out.push('\n');
    }
    let rates: Vec<Rates> = stats.iter().map(|s| s.rates()).collect();
    out.push_str("\n| share or rate |");
    for name in &names {
        out.push_str(&format!(" {name} |"));
    }
    out.push_str("\n|---|");
    out.push_str(&"---:|".repeat(names.len()));
    out.push('\n');
    let mut row = |name: &str, values: Vec<String>| {
        out.push_str(&format!("| {name} |"));
        for v in values {
            out.push_str(&format!(" {v} |"));
        }
        out.push('\n');
    };
    let share = |f: fn(&Rates) -> f64| -> Vec<String> {
        rates.iter().map(|r| format!("{:.3}", f(r))).collect()
    };
    row(
        "vehicle steps standing (< 0.5 m/s)",
        share(|r| r.standing_step_share),
    );
    row(
        "full vehicle tracks standing (< 1 m in 11 s)",
        share(|r| r.standing_track_share),
    );
    row(
        "scored vehicles travelling < 2 m in 6 s",
        share(|r| r.scored_under_2m_share),
    );
    row(
        "scored vehicles travelling >= 30 m in 6 s",
        share(|r| r.scored_over_30m_share),
    );
    row(
        "lane changes per moving vehicle-minute",
        share(|r| r.lane_changes_per_minute),
    );
    let mut types: Vec<&str> = rates
        .iter()
        .flat_map(|r| r.type_shares.keys().copied())
        .collect();
    types.sort_unstable();
    types.dedup();
    for t in types {
        row(
            &format!("share of tracks: {t}"),
            rates
                .iter()
                .map(|r| format!("{:.3}", r.type_shares.get(t).copied().unwrap_or(0.0)))
                .collect(),
        );
    }
    row(
        "scenarios read",
        stats.iter().map(|s| s.scenarios.to_string()).collect(),
    );
    row(
        "vehicle tracks",
        rates.iter().map(|r| r.vehicle_tracks.to_string()).collect(),
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ObjectType;

    fn track(id: &str, object_type: ObjectType, category: TrackCategory, speed: f64) -> Track {
        Track {
            track_id: id.to_string(),
            object_type,
            category,
            object_states: (0..SCENARIO_STEPS)
                .map(|t| ObjectState {
                    observed: t < 50,
                    timestep: t,
                    position: [speed * t as f64 * DT, 0.0],
                    heading: 0.0,
                    velocity: [speed, 0.0],
                })
                .collect(),
        }
    }

    /// A scenario of `tracks`, the first of them focal.
    fn scenario(tracks: Vec<Track>) -> Scenario {
        Scenario {
            scenario_id: "s".into(),
            city: "c".into(),
            focal_track_id: tracks[0].track_id.clone(),
            start_timestamp: 0,
            end_timestamp: 0,
            num_timestamps: SCENARIO_STEPS,
            map_id: None,
            slice_id: None,
            tracks,
        }
    }

    #[test]
    fn a_steady_vehicle_and_a_standing_one() {
        let scenario = scenario(vec![
            track("a", ObjectType::Vehicle, TrackCategory::FocalTrack, 10.0),
            track("b", ObjectType::Vehicle, TrackCategory::ScoredTrack, 0.0),
        ]);
        let map = LaneGraph::from_parts("test", Vec::new(), Vec::new(), Vec::new()).unwrap();
        let mut stats = DatasetStats::default();
        stats.add_scenario(&scenario, &map);
        let travel = stats.summary(Quantity::ScoredVehicleTravel).unwrap();
        assert_eq!(travel.n, 2);
        // 60 steps of 1 m, and none.
        assert!((travel.p99 - 60.0).abs() < 1e-9, "{travel:?}");
        assert!(travel.p10.abs() < 1e-9);
        let accel = stats.summary(Quantity::Acceleration).unwrap();
        assert!(accel.p99.abs() < 1e-9 && accel.p10.abs() < 1e-9);
        // From positions: the moving one only, steady; the standing one is left out.
        let path = stats.summary(Quantity::PathAcceleration).unwrap();
        assert_eq!(path.n, SCENARIO_STEPS - 2 * PATH_WINDOW);
        assert!(path.p99.abs() < 1e-9 && path.p10.abs() < 1e-9, "{path:?}");
        let change = stats.summary(Quantity::FastSpeedChange).unwrap();
        assert_eq!(change.n, 1);
        assert!((change.p50 - 1.0).abs() < 1e-9, "{change:?}");
        // A straight, steady track has no jitter and its velocity matches its positions.
        assert!(stats.summary(Quantity::PositionJitter).unwrap().p99 < 1e-9);
        assert!(stats.summary(Quantity::VelocityError).unwrap().p99 < 1e-9);
        let rates = stats.rates();
        assert!((rates.standing_step_share - 0.5).abs() < 1e-9);
        assert!((rates.standing_track_share - 0.5).abs() < 1e-9);
        assert!((rates.scored_over_30m_share - 0.5).abs() < 1e-9);
        assert!((rates.scored_under_2m_share - 0.5).abs() < 1e-9);
        let text = stats_markdown(&["x", "y"], &mut [stats.clone(), stats.clone()]);
        assert!(
            text.contains("| scored vehicle 6 s travel | m | 2 |"),
            "{text}"
        );
        assert!(text.contains("| quantity | unit | x n |") && text.contains(" y mean |"));
        assert!(text.contains("| vehicle tracks | 2 | 2 |"), "{text}");
        // One set: its columns alone, no empty second set.
        let alone = stats_markdown(&["x"], &mut [stats]);
        assert!(alone.contains("| vehicle tracks | 2 |\n"), "{alone}");
        assert!(
            alone.contains("| share or rate | x |\n|---|---:|\n"),
            "{alone}"
        );
        assert!(!alone.contains(" y "));
    }

    #[test]
    fn a_vehicle_braking_through_the_future() {
        // 10 m/s until now, then braking at 5/6 m/s^2 to 5 m/s at the last step.
        let decel = 5.0 / 6.0;
        let now = NOW_STEP as f64 * DT;
        let mut braking = track("a", ObjectType::Vehicle, TrackCategory::FocalTrack, 10.0);
        for s in &mut braking.object_states {
            let t = s.timestep as f64 * DT;
            let after = (t - now).max(0.0);
            s.position = [10.0 * t - 0.5 * decel * after * after, 0.0];
            s.velocity = [10.0 - decel * after, 0.0];
        }
        let mut too_slow = braking.clone();
        too_slow.track_id = "b".into();
        for s in &mut too_slow.object_states {
            s.position[0] *= 0.4;
            s.position[1] = 50.0;
        }
        // A fast one not observed through the whole future does not count.
        let mut lost = track("c", ObjectType::Vehicle, TrackCategory::ScoredTrack, 10.0);
        lost.object_states.truncate(100);
        let scenario = scenario(vec![braking, too_slow, lost]);
        let map = LaneGraph::from_parts("test", Vec::new(), Vec::new(), Vec::new()).unwrap();
        let mut stats = DatasetStats::default();
        stats.add_scenario(&scenario, &map);
        let change = stats.summary(Quantity::FastSpeedChange).unwrap();
        assert_eq!(change.n, 1, "{change:?}");
        // Path speeds over the future's first and last seconds: 10 - a/2 and 10 - 5.5 a.
        let expected = (10.0 - 5.5 * decel) / (10.0 - 0.5 * decel);
        assert!(
            (change.p50 - expected).abs() < 1e-9,
            "{change:?} {expected}"
        );
        // Seconds wholly inside the braking differ by the deceleration.
        let path = stats.summary(Quantity::PathAcceleration).unwrap();
        assert!((path.p10 + decel).abs() < 1e-9, "{path:?}");
        assert!(path.p99.abs() < 1e-9, "{path:?}");
    }
}
