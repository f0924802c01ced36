//! The shared-memory message types: [`SceneSnapshot`], [`PredictionSet`], [`DaemonStatus`].
//!
//! Every type is `#[repr(C)]`, holds only integers, floats and arrays of them (no Rust
//! enum, no `bool`), so every byte pattern is a valid value and reading a sample another
//! process wrote can never be undefined behaviour. Codes (agent type, statuses) are raw
//! integers; convert them with
//! [`AgentType::from_code`](crate::scene::AgentType::from_code), [`AgentStatus::from_code`] and
//! [`SceneStatus::from_code`]. The `type_name` of each type carries a layout version:
//! a daemon and a client built from different layouts refuse each other when they open
//! the service (`IncompatibleTypes`) instead of misreading memory.
//!
//! Sizes: a [`SceneSnapshot`] is about 150 KB, a [`PredictionSet`] about 370 KB. Never
//! build one on the stack: write them in place in a loaned sample (lamp-client does).

use iceoryx2::prelude::*;

use crate::limits::{FUTURE_STEPS, HISTORY_STEPS, MAX_AGENTS, MODES};
use crate::scene::{AgentPrediction, AgentState, AgentStatus};

/// Length of the model id field of a [`PredictionSet`] and a [`DaemonStatus`], in bytes.
pub const MODEL_ID_BYTES: usize = 32;

/// A model id as a fixed, NUL-padded byte array (at most 31 bytes of text).
pub type ModelId = [u8; MODEL_ID_BYTES];

/// Encodes `id` as a [`ModelId`]: cut to 31 bytes (at a character boundary), NUL-padded.
pub fn model_id_bytes(id: &str) -> ModelId {
    let mut out = [0u8; MODEL_ID_BYTES];
    let mut end = id.len().min(MODEL_ID_BYTES - 1);
    while !id.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&id.as_bytes()[..end]);
    out
}

/// Decodes a [`ModelId`] written by another process: the text up to the first NUL, or
/// the longest valid UTF-8 prefix of it.
pub fn model_id_str(id: &ModelId) -> &str {
    let end = id.iter().position(|&b| b == 0).unwrap_or(id.len());
    match core::str::from_utf8(&id[..end]) {
        Ok(s) => s,
        // `valid_up_to` is a char boundary, so this second conversion cannot fail.
        Err(e) => core::str::from_utf8(&id[..e.valid_up_to()]).unwrap_or(""),
    }
}

/// Outcome of a whole scene, carried in [`PredictionHeader::scene_status`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum SceneStatus {
    /// The scene was valid; see each agent's status.
    #[default]
    Ok = 0,
    /// `agent_count` was over [`MAX_AGENTS`]: nothing predicted.
    TooManyAgents = 1,
    /// The capture time was earlier than the last accepted scene's: nothing predicted.
    TimeWentBackwards = 2,
    /// A header field was out of range (a capture time of zero): nothing predicted.
    BadHeader = 3,
    /// The predictor failed on the whole scene: no agent predicted.
    PredictorFailed = 4,
    /// A request found the daemon's workers all busy and their queue full: refused,
    /// nothing predicted (try again).
    Overloaded = 5,
}

impl SceneStatus {
    /// All statuses, in code order.
    pub const ALL: [SceneStatus; 6] = [
        SceneStatus::Ok,
        SceneStatus::TooManyAgents,
        SceneStatus::TimeWentBackwards,
        SceneStatus::BadHeader,
        SceneStatus::PredictorFailed,
        SceneStatus::Overloaded,
    ];

    /// The status for a wire code, or `None` for an unknown code.
    pub fn from_code(code: u32) -> Option<SceneStatus> {
        Self::ALL.get(code as usize).copied()
    }

    /// The wire code of this status.
    pub fn code(self) -> u32 {
        self as u32
    }
}

impl AgentStatus {
    /// All statuses, in wire-code order.
    pub const ALL: [AgentStatus; 10] = [
        AgentStatus::Ok,
        AgentStatus::FallbackLane,
        AgentStatus::FallbackKinematic,
        AgentStatus::NoValidHistory,
        AgentStatus::NonFinite,
        AgentStatus::AbsurdSpeed,
        AgentStatus::DuplicateTrackId,
        AgentStatus::BadAgentType,
        AgentStatus::PredictorError,
        AgentStatus::NoTrajectory,
    ];

    /// The status for a wire code, or `None` for an unknown code.
    pub fn from_code(code: u8) -> Option<AgentStatus> {
        Self::ALL.get(code as usize).copied()
    }

    /// The wire code of this status.
    pub fn code(self) -> u8 {
        self as u8
    }
}

/// One observed state on the wire (24 bytes). See [`AgentState`] for the meaning.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("lamp.state.v1")]
pub struct WireState {
    /// Position x, world frame, metres.
    pub x: f32,
    /// Position y, world frame, metres.
    pub y: f32,
    /// Heading, radians.
    pub heading: f32,
    /// Velocity x, metres per second.
    pub vx: f32,
    /// Velocity y, metres per second.
    pub vy: f32,
    /// 1 when this step was observed, 0 when not; any other value is read as observed.
    pub valid: u8,
    /// Padding, written as zero.
    pub reserved: [u8; 3],
}

impl WireState {
    /// The wire form of a checked state.
    pub fn from_state(s: &AgentState) -> WireState {
        WireState {
            x: s.x,
            y: s.y,
            heading: s.heading,
            vx: s.vx,
            vy: s.vy,
            valid: u8::from(s.valid),
            reserved: [0; 3],
        }
    }
}

/// One agent of a [`SceneSnapshot`] on the wire.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("lamp.agent.v1")]
pub struct WireAgent {
    /// Tracker id, unique within a scene.
    pub track_id: u64,
    /// [`AgentType`](crate::scene::AgentType) code.
    pub agent_type: u8,
    /// 1 when the daemon should predict this agent; any non-zero value means yes.
    pub predict: u8,
    /// Padding, written as zero.
    pub reserved: [u8; 6],
    /// [`HISTORY_STEPS`] states, oldest first; the last is the capture time.
    pub history: [WireState; HISTORY_STEPS],
}

/// The identity of a scene: the id of the publisher that sent it and that publisher's
/// sequence number. Unique across publishers and restarts (a publisher draws its id
/// when it is created), where the sequence alone is not (every publisher counts from
/// 1). A prediction set echoes both ([`PredictionHeader::scene_id`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, PartialOrd, Ord)]
pub struct SceneId {
    /// [`SceneHeader::publisher_id`]: 0 when the writer set none (a request, say).
    pub publisher_id: u64,
    /// [`SceneHeader::sequence`].
    pub sequence: u64,
}

impl core::fmt::Display for SceneId {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "{} of publisher {:016x}",
            self.sequence, self.publisher_id
        )
    }
}

/// Header of a [`SceneSnapshot`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("lamp.scene_header.v2")]
pub struct SceneHeader {
    /// The publisher's sequence number, echoed in the predictions.
    pub sequence: u64,
    /// The publisher's id, drawn when it was created (lamp-client's `ScenePublisher`),
    /// echoed in the predictions: with `sequence`, the scene's identity ([`SceneId`]).
    /// Untrusted like every field; 0 means none.
    pub publisher_id: u64,
    /// Capture time of the last history step, nanoseconds (the publisher's clock).
    pub capture_time_ns: u64,
    /// When the publisher sent the sample, `CLOCK_MONOTONIC` nanoseconds
    /// ([`crate::monotonic_ns`]); used for latency figures only.
    pub publish_time_ns: u64,
    /// Which map the scene is in (0 when unknown).
    pub map_id: u32,
    /// How many entries of `agents` are filled; untrusted, checked against [`MAX_AGENTS`].
    pub agent_count: u32,
}

/// A perception snapshot: up to [`MAX_AGENTS`] agents with history, world frame.
#[repr(C)]
#[derive(Debug, ZeroCopySend)]
#[type_name("lamp.scene.v2")]
pub struct SceneSnapshot {
    /// Sequence, times and counts.
    pub header: SceneHeader,
    /// The agents; only the first `header.agent_count` mean anything.
    pub agents: [WireAgent; MAX_AGENTS],
}

/// Header of a [`PredictionSet`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("lamp.predictions_header.v2")]
pub struct PredictionHeader {
    /// The answered scene's sequence number.
    pub sequence: u64,
    /// The answered scene's publisher id ([`SceneHeader::publisher_id`]).
    pub publisher_id: u64,
    /// The answered scene's capture time, nanoseconds.
    pub capture_time_ns: u64,
    /// The answered scene's `publish_time_ns`, echoed for latency figures.
    pub scene_publish_time_ns: u64,
    /// When the daemon received the scene, `CLOCK_MONOTONIC` nanoseconds.
    pub received_time_ns: u64,
    /// When the daemon finished the set, `CLOCK_MONOTONIC` nanoseconds.
    pub finished_time_ns: u64,
    /// What predicted ([`model_id_str`] decodes it).
    pub model_id: ModelId,
    /// [`SceneStatus`] code.
    pub scene_status: u32,
    /// How many entries of `agents` are filled (the scene's target agents).
    pub agent_count: u32,
    /// Which map the scene was in.
    pub map_id: u32,
    /// Padding, written as zero.
    pub reserved: u32,
}

/// The prediction of one target agent on the wire.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("lamp.agent_prediction.v1")]
pub struct WireAgentPrediction {
    /// Track id of the agent.
    pub track_id: u64,
    /// Index of the agent in the scene snapshot.
    pub agent_index: u16,
    /// [`AgentStatus`] code.
    pub status: u8,
    /// Padding, written as zero.
    pub reserved: [u8; 5],
    /// Probability of each mode; they sum to 1 when the status has a prediction.
    pub probs: [f32; MODES],
    /// [`MODES`] trajectories of [`FUTURE_STEPS`] (x, y) points, world frame; meaningful
    /// only when the status has a prediction.
    pub modes: [[[f32; 2]; FUTURE_STEPS]; MODES],
}

impl WireAgentPrediction {
    /// Writes a checked prediction into this entry (every byte of it).
    pub fn write(&mut self, agent_index: u16, p: &AgentPrediction) {
        self.write_ids(p.track_id, agent_index, p.status, &p.probs);
        self.modes = p.modes;
    }

    /// Writes an entry without a trajectory (every byte of it: the points are zeroed, so
    /// nothing of an earlier set stays in the slot): a rejected agent, a failed
    /// prediction, or the no-op predictor's [`AgentStatus::NoTrajectory`].
    pub fn write_without_trajectory(
        &mut self,
        track_id: u64,
        agent_index: u16,
        status: AgentStatus,
        probs: &[f32; MODES],
    ) {
        self.write_ids(track_id, agent_index, status, probs);
        self.modes = [[[0.0; 2]; FUTURE_STEPS]; MODES];
    }

    fn write_ids(
        &mut self,
        track_id: u64,
        agent_index: u16,
        status: AgentStatus,
        probs: &[f32; MODES],
    ) {
        self.track_id = track_id;
        self.agent_index = agent_index;
        self.status = status.code();
        self.reserved = [0; 5];
        self.probs = *probs;
    }

    /// The status, or `None` for a code this build does not know.
    pub fn agent_status(&self) -> Option<AgentStatus> {
        AgentStatus::from_code(self.status)
    }

    /// Copies this entry out as a checked [`AgentPrediction`] (unknown status codes read
    /// as [`AgentStatus::PredictorError`]).
    pub fn to_prediction(&self) -> AgentPrediction {
        AgentPrediction {
            track_id: self.track_id,
            status: self.agent_status().unwrap_or(AgentStatus::PredictorError),
            modes: self.modes,
            probs: self.probs,
        }
    }
}

/// The daemon's answer to one scene: per target agent, six modes with probabilities.
#[repr(C)]
#[derive(Debug, ZeroCopySend)]
#[type_name("lamp.predictions.v2")]
pub struct PredictionSet {
    /// Sequence echo, times, model id, scene status, count.
    pub header: PredictionHeader,
    /// The target agents, in scene order; only the first `header.agent_count` are filled.
    pub agents: [WireAgentPrediction; MAX_AGENTS],
}

impl PredictionSet {
    /// The filled entries (the count clamped to [`MAX_AGENTS`], so a bad writer cannot
    /// make a reader index out of bounds).
    pub fn predictions(&self) -> &[WireAgentPrediction] {
        let n = (self.header.agent_count as usize).min(MAX_AGENTS);
        &self.agents[..n]
    }

    /// The scene status, or `None` for a code this build does not know.
    pub fn scene_status(&self) -> Option<SceneStatus> {
        SceneStatus::from_code(self.header.scene_status)
    }

    /// The entry of `track_id`, if the set has one.
    pub fn find(&self, track_id: u64) -> Option<&WireAgentPrediction> {
        self.predictions().iter().find(|p| p.track_id == track_id)
    }

    /// The model id as text.
    pub fn model_id(&self) -> &str {
        model_id_str(&self.header.model_id)
    }
}

impl SceneHeader {
    /// The scene's identity: publisher id and sequence.
    pub fn id(&self) -> SceneId {
        SceneId {
            publisher_id: self.publisher_id,
            sequence: self.sequence,
        }
    }
}

impl PredictionHeader {
    /// The identity of the scene this set answers.
    pub fn scene_id(&self) -> SceneId {
        SceneId {
            publisher_id: self.publisher_id,
            sequence: self.sequence,
        }
    }
}

impl SceneSnapshot {
    /// The filled agents (the count clamped to [`MAX_AGENTS`]).
    pub fn filled_agents(&self) -> &[WireAgent] {
        let n = (self.header.agent_count as usize).min(MAX_AGENTS);
        &self.agents[..n]
    }
}

impl WireAgent {
    /// Writes a checked agent into this entry (every byte of it).
    pub fn write(&mut self, agent: &Agent) {
        self.track_id = agent.track_id;
        self.agent_type = agent.agent_type.code();
        self.predict = u8::from(agent.predict);
        self.reserved = [0; 6];
        for (i, slot) in self.history.iter_mut().enumerate() {
            *slot = agent
                .history
                .get(i)
                .map(WireState::from_state)
                .unwrap_or_default();
        }
    }
}

use crate::scene::Agent;

/// Latency percentiles in microseconds, as carried by [`DaemonStatus`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("lamp.latency.v1")]
pub struct LatencySummary {
    /// Median.
    pub p50_us: f32,
    /// 99th percentile.
    pub p99_us: f32,
    /// 99.9th percentile.
    pub p999_us: f32,
    /// Largest.
    pub max_us: f32,
    /// Samples in the window.
    pub count: u64,
}

/// The last failure of the daemon itself, carried in [`DaemonStatus::last_error`].
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum DaemonErrorCode {
    /// Nothing failed since start.
    #[default]
    None = 0,
    /// An inference worker panicked or ended; it was replaced.
    WorkerFailed = 1,
    /// The predictor failed on a whole scene.
    PredictorFailed = 2,
    /// A prediction set or a heartbeat could not be loaned, sent or notified.
    PublishFailed = 3,
    /// Receiving scenes or requests failed.
    ReceiveFailed = 4,
    /// A response to a request could not be loaned or sent.
    ResponseFailed = 5,
    /// A replacement worker could not be started (node, publisher or predictor).
    WorkerStartFailed = 6,
}

impl DaemonErrorCode {
    /// All codes, in wire-code order.
    pub const ALL: [DaemonErrorCode; 7] = [
        DaemonErrorCode::None,
        DaemonErrorCode::WorkerFailed,
        DaemonErrorCode::PredictorFailed,
        DaemonErrorCode::PublishFailed,
        DaemonErrorCode::ReceiveFailed,
        DaemonErrorCode::ResponseFailed,
        DaemonErrorCode::WorkerStartFailed,
    ];

    /// The code for a wire value, or `None` for an unknown one.
    pub fn from_code(code: u32) -> Option<DaemonErrorCode> {
        Self::ALL.get(code as usize).copied()
    }

    /// The wire value of this code.
    pub fn code(self) -> u32 {
        self as u32
    }
}

/// The daemon's heartbeat on `<namespace>/status`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("lamp.status.v3")]
pub struct DaemonStatus {
    /// Heartbeat counter, from 1.
    pub heartbeat: u64,
    /// When it was sent, `CLOCK_MONOTONIC` nanoseconds.
    pub time_ns: u64,
    /// Daemon process id.
    pub pid: u32,
    /// 0 for event mode, 1 for busy-poll mode.
    pub mode: u32,
    /// Inference workers (0: the IPC thread predicts inline).
    pub workers: u32,
    /// [`DaemonErrorCode`] of the daemon's last failure (0: none since start).
    pub last_error: u32,
    /// What is served.
    pub model_id: ModelId,
    /// Scenes taken from `<namespace>/scene`.
    pub scenes_received: u64,
    /// Prediction sets published on `<namespace>/predictions`.
    pub sets_published: u64,
    /// Scenes not predicted because a newer one came first.
    pub scenes_dropped: u64,
    /// Scenes answered with a scene status other than Ok.
    pub scenes_rejected: u64,
    /// Agents left out of a scene by validation.
    pub agents_rejected: u64,
    /// Requests answered on `<namespace>/predict`.
    pub requests_answered: u64,
    /// Sequence number of the last scene predicted.
    pub last_sequence: u64,
    /// Time from receiving a scene to publishing its set, since start.
    pub serve_latency: LatencySummary,
    /// Workers that panicked or ended and were replaced, since start.
    pub worker_restarts: u64,
    /// Requests answered with a scene status other than Ok (refused).
    pub requests_refused: u64,
    /// When the last failure happened, `CLOCK_MONOTONIC` ns (0: none since start).
    pub last_error_time_ns: u64,
    /// Scenes that never reached the daemon: gaps in a publisher's sequence numbers
    /// between two scenes the daemon received (a scene queue that overflowed while the
    /// daemon was busy, `[ipc] scene_queue`). Counted from the sequence numbers the
    /// publishers stamp (one more per scene, as `lamp-client` numbers them).
    pub scenes_missed: u64,
}

impl DaemonStatus {
    /// The last failure, or `None` for a code this build does not know.
    pub fn last_error(&self) -> Option<DaemonErrorCode> {
        DaemonErrorCode::from_code(self.last_error)
    }
}
