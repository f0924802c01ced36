//! Checked, plain-Rust scene and prediction types.
//!
//! A [`Scene`] is what validation of a shared-memory snapshot produces, and what the
//! simulator and data-set readers produce for the observed part of a scenario. Every
//! number in it is finite and every count within the limits of [`crate::limits`].
//! All positions are in the world (map) frame, in metres; headings in radians.

use crate::limits::{FUTURE_STEPS, HISTORY_STEPS, MODES};

/// What kind of road user an agent is (the Argoverse 2 object types).
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum AgentType {
    /// A car, van or truck.
    Vehicle = 0,
    /// A person on foot.
    Pedestrian = 1,
    /// A person on a bicycle.
    Cyclist = 2,
    /// A person on a motorcycle.
    Motorcyclist = 3,
    /// A bus.
    Bus = 4,
    /// A static object (parked, construction).
    Static = 5,
    /// Anything else.
    #[default]
    Unknown = 6,
}

impl AgentType {
    /// All types, in wire-code order.
    pub const ALL: [AgentType; 7] = [
        AgentType::Vehicle,
        AgentType::Pedestrian,
        AgentType::Cyclist,
        AgentType::Motorcyclist,
        AgentType::Bus,
        AgentType::Static,
        AgentType::Unknown,
    ];

    /// The type for a wire code, or `None` for an unknown code.
    pub fn from_code(code: u8) -> Option<AgentType> {
        Self::ALL.get(code as usize).copied()
    }

    /// The wire code of this type.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// Whether this type drives on lanes (vehicle, bus, motorcyclist).
    pub fn is_vehicle_like(self) -> bool {
        matches!(
            self,
            AgentType::Vehicle | AgentType::Bus | AgentType::Motorcyclist
        )
    }

    /// The Argoverse 2 `object_type` string of this type.
    pub fn av2_name(self) -> &'static str {
        match self {
            AgentType::Vehicle => "vehicle",
            AgentType::Pedestrian => "pedestrian",
            AgentType::Cyclist => "cyclist",
            AgentType::Motorcyclist => "motorcyclist",
            AgentType::Bus => "bus",
            AgentType::Static => "static",
            AgentType::Unknown => "unknown",
        }
    }

    /// The type for an Argoverse 2 `object_type` string; other AV2 types
    /// (`background`, `construction`, `riderless_bicycle`) map to static or unknown.
    pub fn from_av2_name(name: &str) -> AgentType {
        match name {
            "vehicle" => AgentType::Vehicle,
            "pedestrian" => AgentType::Pedestrian,
            "cyclist" => AgentType::Cyclist,
            "motorcyclist" => AgentType::Motorcyclist,
            "bus" => AgentType::Bus,
            "static" | "construction" | "background" => AgentType::Static,
            _ => AgentType::Unknown,
        }
    }
}

/// One observed state of an agent.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AgentState {
    /// Position x, world frame, metres.
    pub x: f32,
    /// Position y, world frame, metres.
    pub y: f32,
    /// Heading, radians, counter-clockwise from the world x axis.
    pub heading: f32,
    /// Velocity x, world frame, metres per second.
    pub vx: f32,
    /// Velocity y, world frame, metres per second.
    pub vy: f32,
    /// Whether this step was observed; the other fields mean nothing when false.
    pub valid: bool,
}

/// One tracked agent with its history, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Agent {
    /// Tracker id, unique within a scene.
    pub track_id: u64,
    /// What kind of road user it is.
    pub agent_type: AgentType,
    /// Whether the daemon should predict this agent (a target agent).
    pub predict: bool,
    /// `HISTORY_STEPS` states, oldest first; the last is the current time.
    /// At least one is valid.
    pub history: Vec<AgentState>,
}

impl Agent {
    /// The most recent valid state and its step index.
    pub fn last_valid(&self) -> Option<(usize, &AgentState)> {
        self.history.iter().enumerate().rev().find(|(_, s)| s.valid)
    }

    /// The speed of the most recent valid state, m/s (0 without one).
    pub fn speed(&self) -> f32 {
        self.last_valid().map_or(0.0, |(_, s)| s.vx.hypot(s.vy))
    }
}

/// A checked scene: every agent of one snapshot.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scene {
    /// The publisher's sequence number of the snapshot.
    pub sequence: u64,
    /// Capture time of the current (last) history step, nanoseconds.
    pub capture_time_ns: u64,
    /// Which map the scene is in (0 when the publisher does not say).
    pub map_id: u32,
    /// The agents, at most `MAX_AGENTS`, with distinct track ids.
    pub agents: Vec<Agent>,
}

/// Per-agent outcome of a prediction.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum AgentStatus {
    /// Predicted by the configured predictor.
    #[default]
    Ok = 0,
    /// The configured predictor could not featurise the agent (off the map, say):
    /// the lane-following prediction was used instead.
    FallbackLane = 1,
    /// The configured predictor could not featurise the agent and no lane was
    /// near: the kinematic prediction was used instead.
    FallbackKinematic = 2,
    /// The agent had no valid history step: no prediction.
    NoValidHistory = 3,
    /// A state of the agent held a non-finite number: no prediction.
    NonFinite = 4,
    /// The agent moved or was said to move faster than physically plausible.
    AbsurdSpeed = 5,
    /// Another agent of the scene had the same track id: neither is predicted.
    DuplicateTrackId = 6,
    /// The agent type code was unknown.
    BadAgentType = 7,
    /// The predictor failed on this agent (an error, a non-finite output, a failed
    /// worker): no prediction; the modes are all zero.
    PredictorError = 8,
    /// The predictor answers with probabilities only and carries no trajectory (the
    /// no-op predictor of `lampd bench ipc`): the modes are all zero and mean nothing.
    NoTrajectory = 9,
}

impl AgentStatus {
    /// Whether the agent's modes hold a usable prediction ([`AgentStatus::NoTrajectory`]
    /// does not).
    pub fn has_prediction(self) -> bool {
        matches!(
            self,
            AgentStatus::Ok | AgentStatus::FallbackLane | AgentStatus::FallbackKinematic
        )
    }
}

/// Six trajectories with probabilities for one target agent, world frame.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentPrediction {
    /// Track id of the agent predicted.
    pub track_id: u64,
    /// How the prediction was made, or why there is none.
    pub status: AgentStatus,
    /// `MODES` trajectories of `FUTURE_STEPS` (x, y) points, world frame.
    pub modes: [[[f32; 2]; FUTURE_STEPS]; MODES],
    /// Probability of each mode; they sum to 1 when `status.has_prediction()`.
    pub probs: [f32; MODES],
}

impl AgentPrediction {
    /// A prediction with no trajectories (all zeros) and the given status.
    pub fn empty(track_id: u64, status: AgentStatus) -> AgentPrediction {
        AgentPrediction {
            track_id,
            status,
            modes: [[[0.0; 2]; FUTURE_STEPS]; MODES],
            probs: [0.0; MODES],
        }
    }
}

// Compile-time check that the history length constant is what the docs say.
const _: () = assert!(HISTORY_STEPS == 50);
