//! Synthetic Argoverse 2 scenarios: traffic observed from an ego car through a
//! tracker-like sensor model.
//!
//! A [`ScenarioGenerator`] runs one simulated sensor log: [`Traffic`] on one map, warmed
//! up, then cut into consecutive 11 s windows, each one [`Scenario`]. In each window
//! the ego car (track `AV`) is a vehicle likely to stay on the map; an agent is observed
//! at a step when it is within sensor range of the ego and not in a tracker dropout, so
//! tracks start and end as in real data. Observations carry correlated position,
//! heading and velocity noise. Categories follow AV2: scored tracks are dynamic agents
//! observed over all 110 steps near the ego; one of them (a moving vehicle where there is
//! one) is the focal track; tracks seen at the last observed step with enough history
//! are unscored; the rest are fragments; the ego track is unscored.

use std::sync::Arc;

use lamp_shared::AgentType;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::scenario::{
    NOW_STEP, OBSERVED_STEPS, ObjectState, ObjectType, SCENARIO_STEPS, Scenario, Track,
    TrackCategory,
};
use crate::traffic::{Traffic, TrafficConfig, TrafficError, TrafficMap, TrueState};

/// What the sensor model uses of a true state (smaller than [`TrueState`]: a window
/// holds thousands of them).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Pose {
    x: f64,
    y: f64,
    heading: f64,
    vx: f64,
    vy: f64,
}

impl From<&TrueState> for Pose {
    fn from(s: &TrueState) -> Pose {
        Pose {
            x: s.x,
            y: s.y,
            heading: s.heading,
            vx: s.vx,
            vy: s.vy,
        }
    }
}

/// The true poses of one agent over a scenario window, from the first step it exists
/// (`None` at steps it is missing after that).
#[derive(Debug, Clone, Default)]
struct Window {
    first: usize,
    states: Vec<Option<Pose>>,
}

impl Window {
    /// Empties the window, keeping its storage.
    fn clear(&mut self) {
        self.first = 0;
        self.states.clear();
    }

    /// Records the state at step `t` (steps only grow).
    fn push(&mut self, t: usize, state: Pose) {
        if self.states.is_empty() {
            self.first = t;
        }
        let k = t - self.first;
        if self.states.len() < k {
            self.states.resize(k, None);
        }
        self.states.push(Some(state));
    }

    /// The state at step `t`.
    fn at(&self, t: usize) -> Option<Pose> {
        t.checked_sub(self.first)
            .and_then(|k| self.states.get(k).copied().flatten())
    }
}

/// One agent seen during a scenario window.
#[derive(Debug, Clone, Default)]
struct AgentTruth {
    id: u64,
    agent_type: AgentType,
    /// A parked vehicle ([`TrafficConfig::parked_per_km`]): context, never scored.
    parked: bool,
    window: Window,
}

/// The index of agent `id` in `truth`, searched from `cursor` on, then before it (the
/// agents come in the same order at every step, so the search is short).
fn find_agent(truth: &[AgentTruth], cursor: usize, id: u64) -> Option<usize> {
    let cursor = cursor.min(truth.len());
    truth[cursor..]
        .iter()
        .position(|a| a.id == id)
        .map(|i| cursor + i)
        .or_else(|| truth[..cursor].iter().position(|a| a.id == id))
}

/// Nanoseconds per step (10 Hz).
const STEP_NS: i64 = 100_000_000;

/// The sensor and tracker model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObservationConfig {
    /// Range at which lane agents are tracked, metres from the ego.
    pub range: f64,
    /// Range at which pedestrians are tracked.
    pub pedestrian_range: f64,
    /// Tracks scored when within this distance of the ego at the last observed step.
    pub scored_radius: f64,
    /// Chance per step that a track drops out for a while.
    pub dropout_rate: f64,
    /// Longest dropout, steps.
    pub max_dropout: usize,
    /// Position noise, metres (standard deviation, correlated over time).
    pub position_noise: f64,
    /// Heading noise, radians.
    pub heading_noise: f64,
    /// Factor on the heading noise of agents slower than 0.5 m/s (real trackers hold a
    /// standing car's heading steady: AV2's jitter there is under 0.005 rad).
    pub standing_heading_scale: f64,
    /// Velocity noise, m/s.
    pub velocity_noise: f64,
    /// Steps of warm-up before the first scenario of a log.
    pub warmup_steps: usize,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        ObservationConfig {
            range: 70.0,
            pedestrian_range: 40.0,
            scored_radius: 35.0,
            dropout_rate: 0.004,
            max_dropout: 12,
            // Calibrated against real AV2 tracks with `lamp-sim stats` (README); the
            // values before are in `configs/sim/uncalibrated.toml`.
            position_noise: 0.03,
            heading_noise: 0.01,
            standing_heading_scale: 0.3,
            velocity_noise: 0.3,
            warmup_steps: 150,
        }
    }
}

/// Identity of one simulated sensor log.
#[derive(Debug, Clone, PartialEq)]
pub struct LogInfo {
    /// Log id (written as the scenarios' `slice_id`).
    pub log_id: String,
    /// City name written into the scenarios (the map's name for synthetic maps).
    pub city: String,
    /// Map id written into the scenarios.
    pub map_id: Option<u64>,
    /// Time of the first step of the first scenario, nanoseconds (a multiple of 1 ms,
    /// so it is exact as a double in the parquet file).
    pub start_timestamp: i64,
}

/// Cuts scenarios out of one simulated log.
#[derive(Debug, Clone)]
pub struct ScenarioGenerator {
    traffic: Traffic,
    obs: ObservationConfig,
    rng: ChaCha8Rng,
    log: LogInfo,
    produced: usize,
    /// Storage of the true states of a window, kept from one scenario to the next.
    truth: Vec<AgentTruth>,
    /// The log's parked vehicles ([`TrafficMap::parked_vehicles`]), each standing at
    /// every step of a window: built once, the same in every window.
    parked: Vec<AgentTruth>,
}

/// AR(1) noise with a given standard deviation and correlation per step.
#[derive(Debug, Clone, Copy, Default)]
struct Ar1 {
    value: f64,
}

impl Ar1 {
    fn next(&mut self, rng: &mut ChaCha8Rng, sd: f64, rho: f64) -> f64 {
        let e: f64 = StandardNormal.sample(rng);
        self.value = rho * self.value + (1.0 - rho * rho).sqrt() * sd * e;
        self.value
    }
}

fn object_type(t: AgentType) -> ObjectType {
    match t {
        AgentType::Vehicle => ObjectType::Vehicle,
        AgentType::Pedestrian => ObjectType::Pedestrian,
        AgentType::Cyclist => ObjectType::Cyclist,
        AgentType::Motorcyclist => ObjectType::Motorcyclist,
        AgentType::Bus => ObjectType::Bus,
        AgentType::Static => ObjectType::Static,
        AgentType::Unknown => ObjectType::Unknown,
    }
}

/// A random UUID (version 4 layout) from a seeded generator.
pub fn random_uuid(rng: &mut impl Rng) -> String {
    let mut b: [u8; 16] = rng.random();
    b[6] = (b[6] & 0x0f) | 0x40;
    b[8] = (b[8] & 0x3f) | 0x80;
    let h: String = b.iter().map(|x| format!("{x:02x}")).collect();
    format!(
        "{}-{}-{}-{}-{}",
        &h[0..8],
        &h[8..12],
        &h[12..16],
        &h[16..20],
        &h[20..32]
    )
}

impl ScenarioGenerator {
    /// Starts a log on a prepared map and warms its traffic up.
    pub fn new(
        map: Arc<TrafficMap>,
        traffic: TrafficConfig,
        obs: ObservationConfig,
        seed: u64,
        log: LogInfo,
    ) -> Result<ScenarioGenerator, TrafficError> {
        let per_km = traffic.parked_per_km;
        let mut t = Traffic::new(map, traffic, seed)?;
        let parked = t
            .map()
            .parked_vehicles(per_km, seed)
            .iter()
            .map(|p| {
                let mut window = Window::default();
                for step in 0..SCENARIO_STEPS {
                    window.push(step, p.into());
                }
                AgentTruth {
                    id: p.id,
                    agent_type: p.agent_type,
                    parked: true,
                    window,
                }
            })
            .collect();
        for _ in 0..obs.warmup_steps {
            t.step();
        }
        Ok(ScenarioGenerator {
            traffic: t,
            obs,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0b5e_7fed),
            log,
            produced: 0,
            truth: Vec::new(),
            parked,
        })
    }

    /// The traffic of the log (true states).
    pub fn traffic(&self) -> &Traffic {
        &self.traffic
    }

    /// Scenarios produced so far.
    pub fn produced(&self) -> usize {
        self.produced
    }

    fn choose_ego(&mut self) -> Option<u64> {
        let mut best: Vec<(f64, u64)> = self
            .traffic
            .states()
            .filter(|s| s.agent_type == AgentType::Vehicle)
            .map(|s| (self.traffic.forward_length(s.id), s.id))
            .collect();
        best.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        best.truncate(5);
        if best.is_empty() {
            return None;
        }
        Some(best[self.rng.random_range(0..best.len())].1)
    }

    /// Simulates the next 11 s of the log and returns them as a scenario.
    pub fn next_scenario(&mut self) -> Scenario {
        let ego = self.choose_ego();
        self.traffic.set_ego(ego);
        // True states per agent per step, agents in order of first appearance.
        let mut truth = std::mem::take(&mut self.truth);
        let mut seen = 0;
        let mut ego_states = Window::default();
        for t in 0..SCENARIO_STEPS {
            if t > 0 {
                self.traffic.step();
            }
            let mut cursor = 0;
            for s in self.traffic.states() {
                if Some(s.id) == ego {
                    ego_states.push(t, s.into());
                    continue;
                }
                let i = match find_agent(&truth[..seen], cursor, s.id) {
                    Some(i) => i,
                    None => {
                        if seen == truth.len() {
                            truth.push(AgentTruth::default());
                        }
                        let a = &mut truth[seen];
                        a.id = s.id;
                        a.agent_type = s.agent_type;
                        a.window.clear();
                        seen += 1;
                        seen - 1
                    }
                };
                truth[i].window.push(t, s.into());
                cursor = i + 1;
            }
        }
        let start =
            self.log.start_timestamp + self.produced as i64 * SCENARIO_STEPS as i64 * STEP_NS;
        self.produced += 1;
        let scenario_id = random_uuid(&mut self.rng);
        let mut tracks = Vec::new();
        // The ego track: localisation, small noise.
        let ego_track =
            self.observe_track("AV".to_string(), AgentType::Vehicle, &ego_states, None, 0.3);
        let ego_at_now = ego_states.at(NOW_STEP);
        let mut focal_candidates = Vec::new();
        // Whether each track is a parked vehicle's. The parked vehicles come after the
        // moving agents; the sensor model decides which it sees.
        let mut parked = Vec::new();
        let parked_truth = std::mem::take(&mut self.parked);
        for agent in truth[..seen].iter().chain(&parked_truth) {
            let states = &agent.window;
            let Some(track) = self.observe_track(
                agent.id.to_string(),
                agent.agent_type,
                states,
                Some(&ego_states),
                1.0,
            ) else {
                continue;
            };
            let n = track.object_states.len();
            let seen_now = track.state_at(NOW_STEP).is_some();
            let observed = track.object_states.iter().filter(|s| s.observed).count();
            let near_now = match (ego_at_now, states.at(NOW_STEP)) {
                (Some(e), Some(s)) => (e.x - s.x).hypot(e.y - s.y) <= self.obs.scored_radius,
                _ => false,
            };
            let scorable = !agent.parked && track.object_type.is_dynamic();
            let category = if n == SCENARIO_STEPS && near_now && scorable {
                TrackCategory::ScoredTrack
            } else if seen_now && observed >= 10 {
                TrackCategory::UnscoredTrack
            } else {
                TrackCategory::TrackFragment
            };
            if category == TrackCategory::ScoredTrack {
                let first = track.object_states[0].position;
                let last = track.object_states[n - 1].position;
                let moved = (last[0] - first[0]).hypot(last[1] - first[1]);
                let vehicle = track.object_type == ObjectType::Vehicle;
                focal_candidates.push((tracks.len(), vehicle && moved > 10.0, moved > 2.0));
            }
            tracks.push(Track { category, ..track });
            parked.push(agent.parked);
        }
        self.truth = truth;
        self.parked = parked_truth;
        // The focal track: a moving vehicle if any, else a moving scored agent, else any
        // scored agent, else the longest track that is not a parked vehicle.
        let pick = |c: &[(usize, bool, bool)], f: fn(&(usize, bool, bool)) -> bool| -> Vec<usize> {
            c.iter().filter(|x| f(x)).map(|x| x.0).collect()
        };
        let mut pool = pick(&focal_candidates, |x| x.1);
        if pool.is_empty() {
            pool = pick(&focal_candidates, |x| x.2);
        }
        if pool.is_empty() {
            pool = focal_candidates.iter().map(|x| x.0).collect();
        }
        let focal = if pool.is_empty() {
            (0..tracks.len())
                .filter(|&i| !parked[i])
                .max_by_key(|&i| tracks[i].object_states.len())
        } else {
            Some(pool[self.rng.random_range(0..pool.len())])
        };
        let focal_track_id = match focal {
            Some(i) => {
                tracks[i].category = TrackCategory::FocalTrack;
                tracks[i].track_id.clone()
            }
            None => "AV".to_string(),
        };
        if let Some(mut ego_track) = ego_track {
            ego_track.category = TrackCategory::UnscoredTrack;
            tracks.push(ego_track);
        }
        Scenario {
            scenario_id,
            city: self.log.city.clone(),
            focal_track_id,
            start_timestamp: start,
            end_timestamp: start + (SCENARIO_STEPS as i64 - 1) * STEP_NS,
            num_timestamps: SCENARIO_STEPS,
            map_id: self.log.map_id,
            slice_id: Some(self.log.log_id.clone()),
            tracks,
        }
    }

    /// The observed track of one agent: visible steps (in range of the ego, outside
    /// dropouts) with noise; `None` when it is seen at fewer than two steps.
    fn observe_track(
        &mut self,
        track_id: String,
        agent_type: AgentType,
        states: &Window,
        ego: Option<&Window>,
        noise_scale: f64,
    ) -> Option<Track> {
        let range = if agent_type == AgentType::Pedestrian {
            self.obs.pedestrian_range
        } else {
            self.obs.range
        };
        let walker = if agent_type == AgentType::Pedestrian {
            2.0
        } else {
            1.0
        };
        let (mut nx, mut ny, mut nh, mut nvx, mut nvy) = (
            Ar1::default(),
            Ar1::default(),
            Ar1::default(),
            Ar1::default(),
            Ar1::default(),
        );
        let mut dropout = 0usize;
        let mut object_states = Vec::with_capacity(states.states.len());
        // Steps before `states.first` have no state: nothing to observe, no noise drawn.
        for (t, s) in (states.first..).zip(&states.states) {
            let Some(s) = s else { continue };
            if let Some(ego) = ego {
                let Some(e) = ego.at(t) else { continue };
                let (dx, dy) = (e.x - s.x, e.y - s.y);
                if dx * dx + dy * dy > range * range {
                    continue;
                }
                if dropout > 0 {
                    dropout -= 1;
                    continue;
                }
                if self.rng.random::<f64>() < self.obs.dropout_rate {
                    dropout = self.rng.random_range(1..=self.obs.max_dropout.max(1));
                    continue;
                }
            }
            let rng = &mut self.rng;
            let sp = self.obs.position_noise * noise_scale * walker;
            let speed = s.vx.hypot(s.vy);
            let sh = self.obs.heading_noise
                * noise_scale
                * if speed < 0.5 {
                    self.obs.standing_heading_scale
                } else {
                    1.0
                }
                * walker;
            let sv = self.obs.velocity_noise * noise_scale * walker;
            object_states.push(ObjectState {
                observed: t < OBSERVED_STEPS,
                timestep: t,
                position: [s.x + nx.next(rng, sp, 0.9), s.y + ny.next(rng, sp, 0.9)],
                heading: lamp_map::geometry::wrap_angle(s.heading + nh.next(rng, sh, 0.8)),
                velocity: [s.vx + nvx.next(rng, sv, 0.7), s.vy + nvy.next(rng, sv, 0.7)],
            });
        }
        if object_states.len() < 2 {
            return None;
        }
        Some(Track {
            track_id,
            object_type: object_type(agent_type),
            category: TrackCategory::TrackFragment,
            object_states,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamp_map::{LaneGraph, Point2};

    fn generator(seed: u64) -> ScenarioGenerator {
        generator_with(TrafficConfig::default(), seed)
    }

    fn generator_with(traffic: TrafficConfig, seed: u64) -> ScenarioGenerator {
        let graph = Arc::new(LaneGraph::default_map());
        let map = Arc::new(TrafficMap::new(graph, &traffic, 1));
        ScenarioGenerator::new(
            map,
            traffic,
            ObservationConfig::default(),
            seed,
            LogInfo {
                log_id: "log".into(),
                city: "synthetic".into(),
                map_id: Some(1),
                start_timestamp: 1_704_067_200_000_000_000,
            },
        )
        .unwrap()
    }

    #[test]
    fn parked_vehicles_stand_beside_the_lanes_unscored_in_every_window() {
        let traffic = TrafficConfig {
            parked_per_km: 40.0,
            ..TrafficConfig::default()
        };
        let mut g = generator_with(traffic, 9);
        let parked: Vec<(u64, Pose)> = g
            .parked
            .iter()
            .map(|a| (a.id, a.window.at(0).unwrap()))
            .collect();
        assert!(parked.len() >= 10, "{} parked", parked.len());
        let graph = g.traffic().map().graph().clone();
        for (id, p) in &parked {
            assert!(*id >= crate::traffic::PARKED_ID_BASE);
            assert!(
                g.parked
                    .iter()
                    .all(|a| a.window.states.len() == SCENARIO_STEPS)
            );
            // Beside a lane, not on one: its nearest centerline is farther than half that
            // lane's width.
            let at = Point2::new(p.x, p.y);
            let nearest = graph.nearest_lane(&at, 20.0).unwrap();
            let width = graph.lane(nearest.lane_id).unwrap().width;
            assert!(nearest.distance > width / 2.0, "{p:?} {nearest:?}");
            assert!(nearest.distance < width / 2.0 + 1.5, "{p:?} {nearest:?}");
        }
        let mut seen_parked = 0;
        for _ in 0..4 {
            let s = g.next_scenario();
            for t in &s.tracks {
                let id: u64 = t.track_id.parse().unwrap_or(0);
                if id < crate::traffic::PARKED_ID_BASE {
                    continue;
                }
                seen_parked += 1;
                // Neither scored nor focal, even in a window with no scored track.
                assert!(
                    !t.category.is_scored(),
                    "parked {} is {:?}",
                    t.track_id,
                    t.category
                );
                assert_ne!(s.focal_track_id, t.track_id);
                let (_, truth) = parked.iter().find(|(p, _)| *p == id).unwrap();
                for o in &t.object_states {
                    // Standing where it parked, up to the tracker's noise.
                    let d = (o.position[0] - truth.x).hypot(o.position[1] - truth.y);
                    assert!(d < 0.3, "{d}");
                }
            }
        }
        assert!(seen_parked > 0);
        // None by default, and the same log without them otherwise.
        assert!(generator(9).parked.is_empty());
    }

    #[test]
    fn scenarios_have_av2_categories_and_convert_to_scenes() {
        let mut g = generator(9);
        let mut fragments = 0;
        let mut partial = 0;
        // Calibrated traffic is sparse enough that a window can hold no scored track near
        // the ego (its focal track is then the longest one); most windows hold one.
        let mut with_scored = 0;
        for k in 0..8 {
            let s = g.next_scenario();
            assert_eq!(s.num_timestamps, SCENARIO_STEPS);
            assert_eq!(
                s.start_timestamp,
                1_704_067_200_000_000_000 + k * 110 * STEP_NS
            );
            let focal: Vec<&Track> = s
                .tracks
                .iter()
                .filter(|t| t.category == TrackCategory::FocalTrack)
                .collect();
            assert_eq!(focal.len(), 1);
            assert_eq!(focal[0].track_id, s.focal_track_id);
            let scored = s
                .tracks
                .iter()
                .any(|t| t.category == TrackCategory::ScoredTrack)
                || focal[0].object_states.len() == SCENARIO_STEPS;
            if scored {
                with_scored += 1;
                assert_eq!(focal[0].object_states.len(), SCENARIO_STEPS);
            }
            let av = s.tracks.iter().find(|t| t.track_id == "AV").unwrap();
            assert_eq!(av.category, TrackCategory::UnscoredTrack);
            for t in &s.tracks {
                if t.category.is_scored() && scored {
                    assert_eq!(t.object_states.len(), SCENARIO_STEPS);
                    assert!(t.object_type.is_dynamic());
                }
                if t.category == TrackCategory::UnscoredTrack {
                    assert!(t.state_at(NOW_STEP).is_some());
                }
                for st in &t.object_states {
                    assert_eq!(st.observed, st.timestep < OBSERVED_STEPS);
                }
            }
            assert!(s.tracks.len() > 5);
            fragments += s
                .tracks
                .iter()
                .filter(|t| t.category == TrackCategory::TrackFragment)
                .count();
            partial += s
                .tracks
                .iter()
                .filter(|t| t.object_states.len() < SCENARIO_STEPS)
                .count();
            let scene = s.to_scene(NOW_STEP, 1).unwrap();
            if scored {
                assert!(scene.agents.iter().any(|a| a.predict));
                assert!(!s.ground_truth(NOW_STEP).is_empty());
            }
        }
        assert!(
            with_scored >= 5,
            "{with_scored} of 8 windows have a scored track"
        );
        assert!(fragments > 0 && partial > fragments, "tracks start and end");
    }

    #[test]
    fn observed_vehicles_stay_in_the_drivable_area() {
        let mut g = generator(21);
        let graph = g.traffic().map().graph().clone();
        let mut checked = 0;
        for _ in 0..3 {
            let s = g.next_scenario();
            for t in s.tracks.iter().filter(|t| {
                matches!(
                    t.object_type,
                    ObjectType::Vehicle | ObjectType::Bus | ObjectType::Motorcyclist
                )
            }) {
                for st in &t.object_states {
                    let p = Point2::new(st.position[0], st.position[1]);
                    assert!(
                        graph.in_drivable_area(&p),
                        "track {} at step {} is off the drivable area",
                        t.track_id,
                        st.timestep
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 1000);
    }

    #[test]
    fn a_log_is_deterministic_for_its_seed() {
        let a: Vec<Scenario> = {
            let mut g = generator(4);
            (0..2).map(|_| g.next_scenario()).collect()
        };
        let b: Vec<Scenario> = {
            let mut g = generator(4);
            (0..2).map(|_| g.next_scenario()).collect()
        };
        assert_eq!(a, b);
        let c = generator(5).next_scenario();
        assert_ne!(a[0], c);
    }
}
