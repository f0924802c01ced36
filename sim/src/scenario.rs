//! The Argoverse 2 motion-forecasting scenario: tracks of object states over 110 steps.
//!
//! The types mirror `av2.datasets.motion_forecasting.data_schema` of the Argoverse 2 API:
//! a [`Scenario`] holds [`Track`]s, each a list of [`ObjectState`]s (only the steps where
//! the track exists), an [`ObjectType`] and a [`TrackCategory`]. Steps `0..50` are the
//! observed part ([`OBSERVED_STEPS`]), steps `50..110` the future to predict.
//!
//! [`Scenario::to_scene`] turns the part of a scenario seen at a "now" step into a checked
//! [`lamp_shared::Scene`], and [`Scenario::ground_truth`] gives the future of its scored
//! agents, both keyed by the same numeric track id ([`track_id_to_u64`]).

use std::fmt;

use lamp_shared::{Agent, AgentState, AgentType, FUTURE_STEPS, HISTORY_STEPS, MAX_AGENTS, Scene};

/// Steps in an Argoverse 2 forecasting scenario (11 s at 10 Hz).
pub const SCENARIO_STEPS: usize = 110;
/// Observed steps at the start of a scenario (5 s); the last of them is the default "now".
pub const OBSERVED_STEPS: usize = 50;
/// The default "now" step: the last observed one.
pub const NOW_STEP: usize = OBSERVED_STEPS - 1;
/// Largest absolute coordinate of a state that becomes part of a [`Scene`], metres (the
/// map's bound, `lamp_map::bounds::MAX_COORDINATE_M`).
pub const MAX_STATE_COORDINATE_M: f64 = 1.0e7;
/// Largest absolute velocity component of a state that becomes part of a [`Scene`], m/s.
pub const MAX_STATE_SPEED_MPS: f64 = 1.0e3;
/// Largest absolute heading of a state that becomes part of a [`Scene`], radians.
pub const MAX_STATE_HEADING_RAD: f64 = 1.0e3;

/// Argoverse 2 object types (`object_type` column).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ObjectType {
    /// `vehicle`.
    Vehicle,
    /// `pedestrian`.
    Pedestrian,
    /// `motorcyclist`.
    Motorcyclist,
    /// `cyclist`.
    Cyclist,
    /// `bus`.
    Bus,
    /// `static`.
    Static,
    /// `background`.
    Background,
    /// `construction`.
    Construction,
    /// `riderless_bicycle`.
    RiderlessBicycle,
    /// `unknown`.
    Unknown,
}

impl ObjectType {
    /// Every type, in the order of the Argoverse 2 API.
    pub const ALL: [ObjectType; 10] = [
        ObjectType::Vehicle,
        ObjectType::Pedestrian,
        ObjectType::Motorcyclist,
        ObjectType::Cyclist,
        ObjectType::Bus,
        ObjectType::Static,
        ObjectType::Background,
        ObjectType::Construction,
        ObjectType::RiderlessBicycle,
        ObjectType::Unknown,
    ];

    /// The string stored in the `object_type` column.
    pub fn as_str(self) -> &'static str {
        match self {
            ObjectType::Vehicle => "vehicle",
            ObjectType::Pedestrian => "pedestrian",
            ObjectType::Motorcyclist => "motorcyclist",
            ObjectType::Cyclist => "cyclist",
            ObjectType::Bus => "bus",
            ObjectType::Static => "static",
            ObjectType::Background => "background",
            ObjectType::Construction => "construction",
            ObjectType::RiderlessBicycle => "riderless_bicycle",
            ObjectType::Unknown => "unknown",
        }
    }

    /// The type for an `object_type` string, or `None` when it is not an AV2 type.
    pub fn parse(name: &str) -> Option<ObjectType> {
        Self::ALL.iter().copied().find(|t| t.as_str() == name)
    }

    /// The wire agent type of this object type.
    pub fn agent_type(self) -> AgentType {
        AgentType::from_av2_name(self.as_str())
    }

    /// Whether the object moves on its own (AV2's dynamic types: the first five).
    pub fn is_dynamic(self) -> bool {
        matches!(
            self,
            ObjectType::Vehicle
                | ObjectType::Pedestrian
                | ObjectType::Motorcyclist
                | ObjectType::Cyclist
                | ObjectType::Bus
        )
    }
}

impl fmt::Display for ObjectType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Argoverse 2 track categories (`object_category` column).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum TrackCategory {
    /// 0: a short or broken track, not scored.
    TrackFragment = 0,
    /// 1: a track of full length in the observed part, not scored.
    UnscoredTrack = 1,
    /// 2: a track scored in the multi-agent task.
    ScoredTrack = 2,
    /// 3: the focal track, scored in the single-agent task.
    FocalTrack = 3,
}

impl TrackCategory {
    /// The category for an `object_category` code, or `None` for another number.
    pub fn from_code(code: i64) -> Option<TrackCategory> {
        match code {
            0 => Some(TrackCategory::TrackFragment),
            1 => Some(TrackCategory::UnscoredTrack),
            2 => Some(TrackCategory::ScoredTrack),
            3 => Some(TrackCategory::FocalTrack),
            _ => None,
        }
    }

    /// The `object_category` code.
    pub fn code(self) -> i64 {
        self as i64
    }

    /// Whether tracks of this category are scored (scored and focal).
    pub fn is_scored(self) -> bool {
        self >= TrackCategory::ScoredTrack
    }
}

/// Which tracks of a scenario are predicted and scored at a step.
///
/// The Argoverse 2 benchmark scores only its scored and focal tracks, a few per
/// scenario. A small real set scores more agents when every fully observed road user
/// counts: the parked and far-off vehicles the benchmark leaves out.
///
/// The same names serve `lampd eval --targets`, `lampd plot scene --targets` and a
/// training config's `[[mix]] targets`.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Targets {
    /// The scored and focal tracks with a state at the step (the benchmark's agents).
    #[default]
    Scored,
    /// Those, and every other road user's track (vehicle, pedestrian, motorcyclist,
    /// cyclist or bus: `ObjectType::is_dynamic`) with a state at the step and at each of
    /// the 60 future steps after it.
    FullTracks,
}

impl Targets {
    /// Whether `track` is predicted and scored at step `now`.
    pub fn includes(self, track: &Track, now: usize) -> bool {
        if track.state_at(now).is_none() {
            return false;
        }
        match self {
            Targets::Scored => track.category.is_scored(),
            Targets::FullTracks => {
                track.category.is_scored()
                    || (track.object_type.is_dynamic()
                        && (now + 1..=now + FUTURE_STEPS).all(|t| track.state_at(t).is_some()))
            }
        }
    }

    /// The name `lampd eval --targets` takes.
    pub fn as_str(self) -> &'static str {
        match self {
            Targets::Scored => "scored",
            Targets::FullTracks => "full-tracks",
        }
    }
}

/// One state of a track at one step (one row of the scenario parquet).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectState {
    /// Whether the step is in the observed part of the scenario.
    pub observed: bool,
    /// Step index, `0..num_timestamps`.
    pub timestep: usize,
    /// Position (x, y), city frame, metres.
    pub position: [f64; 2],
    /// Heading, radians, counter-clockwise from the city x axis.
    pub heading: f64,
    /// Velocity (x, y), city frame, metres per second.
    pub velocity: [f64; 2],
}

/// One track: the states of one object, by increasing step.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// The tracker's id (a number as a string, or `AV` for the ego car).
    pub track_id: String,
    /// What the object is.
    pub object_type: ObjectType,
    /// How the track is scored.
    pub category: TrackCategory,
    /// The states, only at steps where the track exists, by increasing `timestep`.
    pub object_states: Vec<ObjectState>,
}

impl Track {
    /// The state at a step, if the track exists there.
    pub fn state_at(&self, timestep: usize) -> Option<&ObjectState> {
        self.object_states
            .binary_search_by_key(&timestep, |s| s.timestep)
            .ok()
            .map(|i| &self.object_states[i])
    }
}

/// One Argoverse 2 motion-forecasting scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Unique id of the scenario (a UUID in AV2).
    pub scenario_id: String,
    /// City name (`austin`, `pittsburgh`, ... ; synthetic scenarios name their map).
    pub city: String,
    /// Track id of the focal track.
    pub focal_track_id: String,
    /// Time of step 0, nanoseconds. The file stores it as a double, so values above
    /// 2^53 keep only the precision of a double (multiples of 64 ns near AV2's times).
    pub start_timestamp: i64,
    /// Time of the last step, nanoseconds (stored as a double, as `start_timestamp`).
    pub end_timestamp: i64,
    /// Number of steps (110 in AV2).
    pub num_timestamps: usize,
    /// Id of the map of the sensor log the scenario was cut from, when known.
    pub map_id: Option<u64>,
    /// Id of the log slice the scenario was cut from, when known.
    pub slice_id: Option<String>,
    /// The tracks.
    pub tracks: Vec<Track>,
}

/// What is wrong with a scenario that cannot become a checked [`Scene`].
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SceneConversionError {
    /// The requested "now" step is outside the scenario.
    #[error("scenario {scenario_id}: now step {now} is outside its {num_timestamps} steps")]
    NowOutOfRange {
        /// Scenario id.
        scenario_id: String,
        /// Requested step.
        now: usize,
        /// Steps in the scenario.
        num_timestamps: usize,
    },
    /// A state of a track holds a non-finite number.
    #[error("scenario {scenario_id}: track {track_id} has a non-finite state at step {timestep}")]
    NonFinite {
        /// Scenario id.
        scenario_id: String,
        /// Track id string.
        track_id: String,
        /// Step of the bad state.
        timestep: usize,
    },
    /// A state of a track holds a finite number beyond the bounds
    /// ([`MAX_STATE_COORDINATE_M`], [`MAX_STATE_SPEED_MPS`], [`MAX_STATE_HEADING_RAD`]).
    #[error(
        "scenario {scenario_id}: track {track_id} at step {timestep}: {field} {value:e} is beyond +-{max:e}"
    )]
    OutOfRange {
        /// Scenario id.
        scenario_id: String,
        /// Track id string.
        track_id: String,
        /// Step of the bad state.
        timestep: usize,
        /// Which value: `position`, `velocity`, `heading`.
        field: &'static str,
        /// The value.
        value: f64,
        /// The bound.
        max: f64,
    },
    /// Two tracks map to the same numeric track id.
    #[error("scenario {scenario_id}: tracks {first} and {second} map to the same numeric id {id}")]
    DuplicateTrackId {
        /// Scenario id.
        scenario_id: String,
        /// First track id string.
        first: String,
        /// Second track id string.
        second: String,
        /// The shared numeric id.
        id: u64,
    },
}

/// The numeric track id used on the wire for an AV2 track id string.
///
/// Decimal ids (`"138951"`) are their number, below 2^63; any other string (`"AV"`)
/// hashes deterministically (64-bit FNV-1a) to a number with the top bit set, so it
/// never collides with a decimal id.
pub fn track_id_to_u64(track_id: &str) -> u64 {
    if !track_id.is_empty()
        && track_id.bytes().all(|b| b.is_ascii_digit())
        && let Ok(n) = track_id.parse::<u64>()
        && n < (1 << 63)
    {
        return n;
    }
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for b in track_id.bytes() {
        hash ^= u64::from(b);
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
    }
    hash | (1 << 63)
}

/// The ground-truth future of one scored agent after a "now" step.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Numeric track id, as in the scene ([`track_id_to_u64`]).
    pub track_id: u64,
    /// The AV2 track id string.
    pub track_id_str: String,
    /// Wire agent type.
    pub agent_type: AgentType,
    /// Track category (scored or focal).
    pub category: TrackCategory,
    /// `FUTURE_STEPS` positions (x, y), city frame; step `now + 1 + i` at index `i`.
    pub points: [[f32; 2]; FUTURE_STEPS],
    /// Whether each point was observed (false past the end of the track or scenario).
    pub valid: [bool; FUTURE_STEPS],
}

impl Scenario {
    /// The time of a step, nanoseconds (steps evenly spaced from start to end, as the
    /// AV2 API's `np.linspace` does).
    pub fn timestamp_ns(&self, timestep: usize) -> i64 {
        if self.num_timestamps < 2 {
            return self.start_timestamp;
        }
        let span = (self.end_timestamp - self.start_timestamp) as i128;
        let offset = span * timestep as i128 / (self.num_timestamps as i128 - 1);
        self.start_timestamp + offset as i64
    }

    /// The focal track, if the scenario has it.
    pub fn focal_track(&self) -> Option<&Track> {
        self.tracks
            .iter()
            .find(|t| t.track_id == self.focal_track_id)
    }

    /// The scene seen at step `now`: every track with a state in the `HISTORY_STEPS`
    /// steps ending at `now`, as a checked [`Scene`].
    ///
    /// Agents are marked for prediction when their track is scored or focal and has a
    /// state at `now` ([`Targets::Scored`]; [`Scenario::to_scene_for`] takes the rule).
    /// When more than `MAX_AGENTS` tracks qualify, the scene keeps those
    /// to predict first, then the nearest to the focal agent (or to the first agent).
    /// `sequence` is set to `now`, `capture_time_ns` to the time of step `now` (clamped
    /// at zero), `map_id` to the argument.
    pub fn to_scene(&self, now: usize, map_id: u32) -> Result<Scene, SceneConversionError> {
        self.to_scene_for(now, map_id, Targets::Scored)
    }

    /// [`Scenario::to_scene`] with the agents that `targets` includes marked for
    /// prediction.
    pub fn to_scene_for(
        &self,
        now: usize,
        map_id: u32,
        targets: Targets,
    ) -> Result<Scene, SceneConversionError> {
        if now >= self.num_timestamps {
            return Err(SceneConversionError::NowOutOfRange {
                scenario_id: self.scenario_id.clone(),
                now,
                num_timestamps: self.num_timestamps,
            });
        }
        let first_step = (now + 1).saturating_sub(HISTORY_STEPS);
        // Index of history slot for step s: s + HISTORY_STEPS - 1 - now.
        let mut agents: Vec<(u64, &str, Agent)> = Vec::new();
        for track in &self.tracks {
            let mut history = vec![AgentState::default(); HISTORY_STEPS];
            let mut any = false;
            for state in &track.object_states {
                if state.timestep < first_step || state.timestep > now {
                    continue;
                }
                let values = [
                    state.position[0],
                    state.position[1],
                    state.heading,
                    state.velocity[0],
                    state.velocity[1],
                ];
                let narrow = values.map(|v| v as f32);
                if narrow.iter().any(|v| !v.is_finite()) {
                    return Err(SceneConversionError::NonFinite {
                        scenario_id: self.scenario_id.clone(),
                        track_id: track.track_id.clone(),
                        timestep: state.timestep,
                    });
                }
                const LIMITS: [(&str, f64); 5] = [
                    ("position", MAX_STATE_COORDINATE_M),
                    ("position", MAX_STATE_COORDINATE_M),
                    ("heading", MAX_STATE_HEADING_RAD),
                    ("velocity", MAX_STATE_SPEED_MPS),
                    ("velocity", MAX_STATE_SPEED_MPS),
                ];
                if let Some(((field, max), value)) = LIMITS
                    .iter()
                    .zip(values)
                    .find(|((_, max), v)| v.abs() > *max)
                {
                    return Err(SceneConversionError::OutOfRange {
                        scenario_id: self.scenario_id.clone(),
                        track_id: track.track_id.clone(),
                        timestep: state.timestep,
                        field,
                        value,
                        max: *max,
                    });
                }
                let slot = state.timestep + HISTORY_STEPS - 1 - now;
                history[slot] = AgentState {
                    x: narrow[0],
                    y: narrow[1],
                    heading: narrow[2],
                    vx: narrow[3],
                    vy: narrow[4],
                    valid: true,
                };
                any = true;
            }
            if !any {
                continue;
            }
            let predict = targets.includes(track, now);
            let id = track_id_to_u64(&track.track_id);
            if let Some((_, other, _)) = agents.iter().find(|(i, _, _)| *i == id) {
                return Err(SceneConversionError::DuplicateTrackId {
                    scenario_id: self.scenario_id.clone(),
                    first: other.to_string(),
                    second: track.track_id.clone(),
                    id,
                });
            }
            agents.push((
                id,
                &track.track_id,
                Agent {
                    track_id: id,
                    agent_type: track.object_type.agent_type(),
                    predict,
                    history,
                },
            ));
        }
        if agents.len() > MAX_AGENTS {
            let focal_id = track_id_to_u64(&self.focal_track_id);
            let centre = agents
                .iter()
                .find(|(id, _, _)| *id == focal_id)
                .or(agents.first())
                .and_then(|(_, _, a)| a.last_valid().map(|(_, s)| (s.x, s.y)))
                .unwrap_or((0.0, 0.0));
            let distance = |a: &Agent| {
                a.last_valid()
                    .map(|(_, s)| (s.x - centre.0).hypot(s.y - centre.1))
                    .unwrap_or(f32::INFINITY)
            };
            agents.sort_by(|(_, _, a), (_, _, b)| {
                b.predict
                    .cmp(&a.predict)
                    .then(distance(a).total_cmp(&distance(b)))
            });
            agents.truncate(MAX_AGENTS);
        }
        Ok(Scene {
            sequence: now as u64,
            capture_time_ns: self.timestamp_ns(now).max(0) as u64,
            map_id,
            agents: agents.into_iter().map(|(_, _, a)| a).collect(),
        })
    }

    /// The ground-truth futures (`FUTURE_STEPS` steps after `now`) of the scored and focal
    /// tracks that have a state at `now`, in track order ([`Targets::Scored`];
    /// [`Scenario::ground_truth_for`] takes the rule).
    pub fn ground_truth(&self, now: usize) -> Vec<GroundTruth> {
        self.ground_truth_for(now, Targets::Scored)
    }

    /// [`Scenario::ground_truth`] of the tracks that `targets` includes: the agents that
    /// [`Scenario::to_scene_for`] marks for prediction with the same rule.
    pub fn ground_truth_for(&self, now: usize, targets: Targets) -> Vec<GroundTruth> {
        let mut out = Vec::new();
        for track in &self.tracks {
            if !targets.includes(track, now) {
                continue;
            }
            let mut points = [[0.0f32; 2]; FUTURE_STEPS];
            let mut valid = [false; FUTURE_STEPS];
            for state in &track.object_states {
                if state.timestep <= now || state.timestep > now + FUTURE_STEPS {
                    continue;
                }
                let i = state.timestep - now - 1;
                let p = [state.position[0] as f32, state.position[1] as f32];
                if p.iter()
                    .all(|v| v.is_finite() && f64::from(v.abs()) <= MAX_STATE_COORDINATE_M)
                {
                    points[i] = p;
                    valid[i] = true;
                }
            }
            out.push(GroundTruth {
                track_id: track_id_to_u64(&track.track_id),
                track_id_str: track.track_id.clone(),
                agent_type: track.object_type.agent_type(),
                category: track.category,
                points,
                valid,
            });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(id: &str, category: TrackCategory, steps: std::ops::Range<usize>) -> Track {
        Track {
            track_id: id.to_string(),
            object_type: ObjectType::Vehicle,
            category,
            object_states: steps
                .map(|t| ObjectState {
                    observed: t < OBSERVED_STEPS,
                    timestep: t,
                    position: [t as f64, 2.0],
                    heading: 0.0,
                    velocity: [10.0, 0.0],
                })
                .collect(),
        }
    }

    fn scenario(tracks: Vec<Track>) -> Scenario {
        Scenario {
            scenario_id: "s".into(),
            city: "c".into(),
            focal_track_id: "1".into(),
            start_timestamp: 1_000,
            end_timestamp: 1_000 + 109 * 100_000_000,
            num_timestamps: SCENARIO_STEPS,
            map_id: None,
            slice_id: None,
            tracks,
        }
    }

    #[test]
    fn track_ids_parse_or_hash_without_collisions() {
        assert_eq!(track_id_to_u64("138951"), 138951);
        let av = track_id_to_u64("AV");
        assert_eq!(av, track_id_to_u64("AV"));
        assert!(av >= 1 << 63);
        assert_ne!(av, track_id_to_u64("AW"));
        assert!(track_id_to_u64("") >= 1 << 63);
        assert!(track_id_to_u64("99999999999999999999") >= 1 << 63);
    }

    #[test]
    fn scene_holds_the_history_window_ending_at_now() {
        let s = scenario(vec![
            track("1", TrackCategory::FocalTrack, 0..110),
            track("AV", TrackCategory::UnscoredTrack, 0..110),
            track("7", TrackCategory::ScoredTrack, 10..40),
            track("8", TrackCategory::TrackFragment, 60..70),
        ]);
        let scene = s.to_scene(NOW_STEP, 3).unwrap();
        assert_eq!(scene.map_id, 3);
        assert_eq!(scene.capture_time_ns, 1_000 + 49 * 100_000_000);
        assert_eq!(
            scene.agents.len(),
            3,
            "the track starting at 60 is not seen yet"
        );
        let focal = &scene.agents[0];
        assert!(focal.predict);
        assert_eq!(focal.history[HISTORY_STEPS - 1].x, 49.0);
        assert_eq!(focal.history[0].x, 0.0);
        assert!(!scene.agents[1].predict, "unscored");
        let ended = &scene.agents[2];
        assert!(!ended.predict, "scored but gone at now");
        assert_eq!(ended.last_valid().unwrap().0, 39);
        assert!(!ended.history[9].valid && ended.history[10].valid);
        // A later now: the window slides.
        let later = s.to_scene(79, 0).unwrap();
        assert_eq!(later.agents[0].history[0].x, 30.0);
        assert_eq!(
            later.agents.len(),
            4,
            "tracks 7 (to 39) and 8 (from 60) are in it"
        );
        assert!(s.to_scene(110, 0).is_err());
    }

    #[test]
    fn non_finite_state_is_refused() {
        let mut t = track("1", TrackCategory::FocalTrack, 0..110);
        t.object_states[20].heading = f64::NAN;
        let s = scenario(vec![t]);
        assert!(matches!(
            s.to_scene(NOW_STEP, 0),
            Err(SceneConversionError::NonFinite { timestep: 20, .. })
        ));
    }

    #[test]
    fn too_many_tracks_keep_targets_and_nearest() {
        let mut tracks = vec![track("1", TrackCategory::FocalTrack, 0..110)];
        for i in 0..200 {
            let mut t = track(&(100 + i).to_string(), TrackCategory::UnscoredTrack, 0..50);
            for s in &mut t.object_states {
                s.position[1] = 10.0 * i as f64;
            }
            tracks.push(t);
        }
        let mut far_scored = track("5000", TrackCategory::ScoredTrack, 0..110);
        for s in &mut far_scored.object_states {
            s.position[1] = 1e5;
        }
        tracks.push(far_scored);
        let scene = scenario(tracks).to_scene(NOW_STEP, 0).unwrap();
        assert_eq!(scene.agents.len(), MAX_AGENTS);
        assert!(scene.agents.iter().any(|a| a.track_id == 5000));
        assert!(scene.agents.iter().any(|a| a.track_id == 100));
        assert!(!scene.agents.iter().any(|a| a.track_id == 299));
    }

    #[test]
    fn ground_truth_is_the_next_sixty_steps_of_scored_tracks() {
        let s = scenario(vec![
            track("1", TrackCategory::FocalTrack, 0..110),
            track("2", TrackCategory::ScoredTrack, 0..80),
            track("3", TrackCategory::UnscoredTrack, 0..110),
        ]);
        let gt = s.ground_truth(NOW_STEP);
        assert_eq!(gt.len(), 2);
        assert_eq!(gt[0].points[0], [50.0, 2.0]);
        assert_eq!(gt[0].points[59], [109.0, 2.0]);
        assert!(gt[0].valid.iter().all(|v| *v));
        assert_eq!(gt[1].valid.iter().filter(|v| **v).count(), 30);
    }

    #[test]
    fn full_tracks_add_every_fully_observed_road_user() {
        let mut parked = track("3", TrackCategory::UnscoredTrack, 0..110);
        parked
            .object_states
            .iter_mut()
            .for_each(|s| s.position = [5.0, 5.0]);
        let mut cone = track("4", TrackCategory::UnscoredTrack, 0..110);
        cone.object_type = ObjectType::Static;
        let mut walker = track("7", TrackCategory::TrackFragment, 20..110);
        walker.object_type = ObjectType::Pedestrian;
        let s = scenario(vec![
            track("1", TrackCategory::FocalTrack, 0..110),
            track("2", TrackCategory::ScoredTrack, 0..80),
            parked,
            cone,
            track("5", TrackCategory::UnscoredTrack, 0..109),
            track("6", TrackCategory::UnscoredTrack, 0..40),
            walker,
        ]);
        let ids = |targets: Targets| -> (Vec<String>, Vec<u64>) {
            let gt = s.ground_truth_for(NOW_STEP, targets);
            let scene = s.to_scene_for(NOW_STEP, 0, targets).unwrap();
            let predicted = scene
                .agents
                .iter()
                .filter(|a| a.predict)
                .map(|a| a.track_id)
                .collect();
            (gt.into_iter().map(|g| g.track_id_str).collect(), predicted)
        };
        assert_eq!(
            ids(Targets::Scored),
            (vec!["1".into(), "2".into()], vec![1, 2])
        );
        assert_eq!(
            s.ground_truth(NOW_STEP),
            s.ground_truth_for(NOW_STEP, Targets::Scored)
        );
        assert_eq!(
            s.to_scene(NOW_STEP, 0).unwrap(),
            s.to_scene_for(NOW_STEP, 0, Targets::Scored).unwrap()
        );
        // The scored track that ends early stays; the parked car and the pedestrian with a
        // whole future join; the static object, the track missing its last step and the
        // one gone before now do not.
        assert_eq!(
            ids(Targets::FullTracks),
            (
                vec!["1".into(), "2".into(), "3".into(), "7".into()],
                vec![1, 2, 3, 7]
            )
        );
        let full = s.ground_truth_for(NOW_STEP, Targets::FullTracks);
        assert!(full[2].valid.iter().all(|v| *v));
        assert_eq!(full[2].points[59], [5.0, 5.0]);
        // At a later step no track has a whole future left.
        assert!(
            s.ground_truth_for(60, Targets::FullTracks)
                .iter()
                .all(|g| g.category.is_scored())
        );
    }

    #[test]
    fn timestamps_are_evenly_spaced() {
        let s = scenario(vec![]);
        assert_eq!(s.timestamp_ns(0), 1_000);
        assert_eq!(s.timestamp_ns(109), 1_000 + 109 * 100_000_000);
        assert_eq!(s.timestamp_ns(10), 1_000 + 10 * 100_000_000);
    }
}
