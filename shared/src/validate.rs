//! Validation: a [`SceneSnapshot`] (untrusted shared memory, read once through raw
//! pointers: [`Validator::validate_shared`]) into a checked
//! [`Scene`] plus a status for every target agent, or a precise [`SceneError`].
//!
//! Rules, in the order they are applied:
//! 1. The header is copied out first; `agent_count` over [`MAX_AGENTS`] is
//!    [`SceneError::TooManyAgents`], a capture time of zero is [`SceneError::BadHeader`].
//!    Stream validators then check time: a capture time more than
//!    [`ValidationLimits::max_capture_lead_ns`] ahead of the validator's clock
//!    (`CLOCK_MONOTONIC`, [`crate::monotonic_ns`]) is [`SceneError::CaptureAhead`]
//!    (answered as a bad header), and a capture time earlier than the last accepted
//!    scene *of the same source* (publisher) is [`SceneError::TimeWentBackwards`].
//!    A refused scene never becomes the reference, so no scene, however stamped, can
//!    make the later scenes of another publisher be refused, nor those of its own
//!    publisher for longer than the lead margin.
//! 2. Two filled agents with one track id: both are [`AgentStatus::DuplicateTrackId`].
//! 3. An unknown type code: [`AgentStatus::BadAgentType`].
//! 4. An observed step with a non-finite number, or a position beyond
//!    [`ValidationLimits::max_coordinate_m`]: [`AgentStatus::NonFinite`].
//! 5. A speed (from vx, vy, or from the displacement between two observed steps) over
//!    [`ValidationLimits::max_speed_mps`]: [`AgentStatus::AbsurdSpeed`].
//! 6. No observed step: [`AgentStatus::NoValidHistory`].
//!
//! A rejected agent is left out of the [`Scene`] the predictor sees; a rejected target
//! agent still gets an entry, with its status, in the answer. Unobserved steps are read
//! as [`AgentState::default`] whatever bytes they hold. No byte pattern panics.
//!
//! Speed: the checks of one history run in one branch-free pass over its states read as
//! plain 32-bit words (finiteness and range as integer compares of the float bits), which
//! the compiler vectorises; on x86-64 the same code is also compiled for AVX2 and
//! AVX-512 and picked at run time. A caller whose predictor reads only the targets' ids
//! ([`Histories::Skip`]) gets every check and status without the copy of the histories
//! into the [`Scene`].

use crate::limits::{HISTORY_STEPS, MAX_AGENTS, STEP_SECONDS};
use crate::scene::{Agent, AgentState, AgentStatus, AgentType, Scene};
use crate::wire::{SceneHeader, SceneSnapshot, SceneStatus, WireAgent, WireState};

/// Why a whole scene was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SceneError {
    /// `agent_count` was over capacity.
    #[error("scene {sequence}: agent_count {count} is over the capacity of {max}")]
    TooManyAgents {
        /// The scene's sequence number.
        sequence: u64,
        /// The count written.
        count: u32,
        /// [`MAX_AGENTS`].
        max: usize,
    },
    /// The capture time was earlier than the last accepted scene's.
    #[error(
        "scene {sequence}: capture time {capture_time_ns} ns is before the last accepted {last_ns} ns"
    )]
    TimeWentBackwards {
        /// The scene's sequence number.
        sequence: u64,
        /// Its capture time.
        capture_time_ns: u64,
        /// The last accepted capture time.
        last_ns: u64,
    },
    /// The capture time was further ahead of the validator's clock than the margin
    /// allows: a clock or unit error of the publisher, never taken as the reference.
    #[error(
        "scene {sequence}: capture time {capture_time_ns} ns is {lead_ns} ns ahead of the daemon's CLOCK_MONOTONIC ({now_ns} ns), more than the {max_lead_ns} ns allowed"
    )]
    CaptureAhead {
        /// The scene's sequence number.
        sequence: u64,
        /// Its capture time.
        capture_time_ns: u64,
        /// The validator's clock when it checked.
        now_ns: u64,
        /// How far ahead the capture time was.
        lead_ns: u64,
        /// [`ValidationLimits::max_capture_lead_ns`].
        max_lead_ns: u64,
    },
    /// A header field was out of range.
    #[error("scene {sequence}: header field {field} = {value} is out of range")]
    BadHeader {
        /// The scene's sequence number.
        sequence: u64,
        /// Which field.
        field: &'static str,
        /// Its value.
        value: u64,
    },
}

impl SceneError {
    /// The status code this error is answered with.
    pub fn status(&self) -> SceneStatus {
        match self {
            SceneError::TooManyAgents { .. } => SceneStatus::TooManyAgents,
            SceneError::TimeWentBackwards { .. } => SceneStatus::TimeWentBackwards,
            SceneError::BadHeader { .. } | SceneError::CaptureAhead { .. } => {
                SceneStatus::BadHeader
            }
        }
    }
}

/// Plausibility bounds of validation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidationLimits {
    /// Fastest plausible speed, metres per second (default 100, 360 km/h).
    pub max_speed_mps: f32,
    /// Largest plausible |x| or |y|, metres (default 1e7).
    pub max_coordinate_m: f32,
    /// How far a capture time may be ahead of the validator's `CLOCK_MONOTONIC`, ns
    /// (stream validators; default [`DEFAULT_MAX_CAPTURE_LEAD_NS`]). A scene is captured
    /// before it is published, so on one host its capture time is never ahead of the
    /// daemon's clock; the margin only absorbs rounding of a publisher's own timestamps.
    pub max_capture_lead_ns: u64,
}

/// Default of [`ValidationLimits::max_capture_lead_ns`]: 100 ms.
pub const DEFAULT_MAX_CAPTURE_LEAD_NS: u64 = 100_000_000;

/// Most publishers whose last capture time a stream validator remembers; the one heard
/// from least recently is forgotten first (so a publisher restarted with a new id, or
/// gone, costs nothing).
pub const MAX_TIME_SOURCES: usize = 64;

impl Default for ValidationLimits {
    fn default() -> Self {
        ValidationLimits {
            max_speed_mps: 100.0,
            max_coordinate_m: 1.0e7,
            max_capture_lead_ns: DEFAULT_MAX_CAPTURE_LEAD_NS,
        }
    }
}

/// Where a scene of a stream came from and when it is checked: time order is kept per
/// `source`, and the capture time is held to `now_ns`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamStamp {
    /// The publisher (for the daemon: iceoryx2's unique id of the sending publisher).
    pub source: u128,
    /// The validator's clock, `CLOCK_MONOTONIC` ns ([`crate::monotonic_ns`]).
    pub now_ns: u64,
}

impl StreamStamp {
    /// A scene of `source`, checked now.
    pub fn now(source: u128) -> StreamStamp {
        StreamStamp {
            source,
            now_ns: crate::monotonic_ns(),
        }
    }
}

/// The last accepted capture time of one publisher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct TimeSource {
    source: u128,
    last_capture_time_ns: u64,
    /// The validator's scene counter when this source was last accepted (for eviction).
    last_seen: u64,
}

/// One target agent of the snapshot (its `predict` flag set), in snapshot order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TargetSlot {
    /// Its track id.
    pub track_id: u64,
    /// Its index in the snapshot.
    pub agent_index: u16,
    /// [`AgentStatus::Ok`] when it is in the scene (the predictor answers it), else why not.
    pub status: AgentStatus,
}

/// Whether validation copies the accepted agents' histories into [`Validated::scene`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Histories {
    /// Copy them: the scene holds every accepted agent (what a predictor reads).
    #[default]
    Copy,
    /// Check them only: every agent gets the same checks and status, and the scene's
    /// header is filled, but `scene.agents` stays empty. For a predictor that answers
    /// from the targets' ids alone (the no-op predictor of `lampd bench ipc`).
    Skip,
}

/// What validation produces; reusable, so the serve loop allocates nothing per scene.
#[derive(Debug, Clone, Default)]
pub struct Validated {
    /// The snapshot's header as validation copied it (once) from shared memory: what
    /// an answer echoes, whatever the writer changes afterwards.
    pub header: SceneHeader,
    /// The checked scene: every accepted agent, in snapshot order (no agents when
    /// validated with [`Histories::Skip`]).
    pub scene: Scene,
    /// Every target agent of the snapshot, accepted or not, in snapshot order. The
    /// accepted ones are, in order, the targets of `scene`.
    pub targets: Vec<TargetSlot>,
    /// Agents (targets or not) left out of the scene.
    pub agents_rejected: u32,
}

/// A validator; a stream validator also checks capture times: not ahead of its clock by
/// more than the margin, and never going backwards within one publisher.
#[derive(Debug, Clone)]
pub struct Validator {
    bounds: Bounds,
    check_time_order: bool,
    max_capture_lead_ns: u64,
    sources: Vec<TimeSource>,
    accepted: u64,
    ids: Vec<(u64, u16)>,
    /// Each filled agent's track id as read (once) from the snapshot, and whether
    /// another agent shares it.
    track_ids: Vec<(u64, bool)>,
    /// Each filled agent's type code and predict flag as read (once).
    small: Vec<(u8, u8)>,
}

impl Validator {
    /// A validator for a stream of scenes from one or more publishers (capture times of
    /// each must not decrease, nor lead the clock by more than the margin).
    pub fn stream(limits: ValidationLimits) -> Validator {
        Validator {
            bounds: Bounds::new(&limits),
            check_time_order: true,
            max_capture_lead_ns: limits.max_capture_lead_ns,
            sources: Vec::with_capacity(MAX_TIME_SOURCES),
            accepted: 0,
            ids: Vec::with_capacity(MAX_AGENTS),
            track_ids: Vec::with_capacity(MAX_AGENTS),
            small: Vec::with_capacity(MAX_AGENTS),
        }
    }

    /// A validator for independent scenes (requests): no time-order check.
    pub fn independent(limits: ValidationLimits) -> Validator {
        Validator {
            check_time_order: false,
            ..Validator::stream(limits)
        }
    }

    /// Forgets the last capture time of every publisher.
    pub fn reset_time_order(&mut self) {
        self.sources.clear();
    }

    /// The last accepted capture time of `source`, if the validator remembers one.
    pub fn last_capture_time_ns(&self, source: u128) -> Option<u64> {
        self.sources
            .iter()
            .find(|s| s.source == source)
            .map(|s| s.last_capture_time_ns)
    }

    /// Validates `snapshot` into `out` (overwritten, its buffers reused), copying the
    /// accepted agents' histories into `out.scene`. Stream validators take it as a scene
    /// of source 0, checked now ([`Validator::validate_stamped`] names the source).
    pub fn validate_into(
        &mut self,
        snapshot: &SceneSnapshot,
        out: &mut Validated,
    ) -> Result<(), SceneError> {
        self.validate_with(snapshot, out, Histories::Copy)
    }

    /// Validates `snapshot` into `out` (overwritten, its buffers reused); `histories`
    /// says whether the accepted agents' histories are copied into `out.scene`. The
    /// checks, statuses and targets are the same either way. Stream validators take it
    /// as a scene of source 0, checked now.
    pub fn validate_with(
        &mut self,
        snapshot: &SceneSnapshot,
        out: &mut Validated,
        histories: Histories,
    ) -> Result<(), SceneError> {
        let stamp = if self.check_time_order {
            StreamStamp::now(0)
        } else {
            StreamStamp {
                source: 0,
                now_ns: 0,
            }
        };
        self.validate_stamped(snapshot, out, histories, stamp)
    }

    /// Validates `snapshot` like [`Validator::validate_with`], as a scene of
    /// `stamp.source` checked at `stamp.now_ns` (stream validators; independent ones
    /// ignore the stamp).
    pub fn validate_stamped(
        &mut self,
        snapshot: &SceneSnapshot,
        out: &mut Validated,
        histories: Histories,
        stamp: StreamStamp,
    ) -> Result<(), SceneError> {
        // SAFETY: a pointer from a reference to a whole, live snapshot.
        unsafe { self.validate_shared(snapshot, out, histories, stamp) }
    }

    /// Validates the snapshot at `snapshot`, which may lie in shared memory another
    /// process still writes, like [`Validator::validate_stamped`]: every field is read
    /// exactly once, through raw pointers only (no reference to the snapshot is made),
    /// into `out` and the validator's own buffers, and everything (the duplicate check,
    /// the echoes, the checks and the histories of the scene) comes from those copies.
    /// The header is one volatile read; each counted agent's track id, type code and
    /// predict flag one volatile read each; its history one `copy_nonoverlapping` into
    /// a local buffer, checked there (and not read at all for a duplicate or an unknown
    /// type). Entries past the count and padding are never read.
    ///
    /// # Safety
    /// `snapshot` must be aligned and point to the memory of a whole `SceneSnapshot`
    /// that stays mapped and readable for the call (a received sample not yet
    /// released). Another process may write it meanwhile: every byte pattern is a
    /// valid `SceneSnapshot` (`crate::Plain`).
    pub unsafe fn validate_shared(
        &mut self,
        snapshot: *const SceneSnapshot,
        out: &mut Validated,
        histories: Histories,
        stamp: StreamStamp,
    ) -> Result<(), SceneError> {
        // Copy the header out (once) before trusting anything in it.
        // SAFETY: the caller guarantees the snapshot is aligned, mapped and readable.
        let header: SceneHeader =
            unsafe { core::ptr::read_volatile(core::ptr::addr_of!((*snapshot).header)) };
        out.header = header;
        out.targets.clear();
        out.agents_rejected = 0;
        out.scene.sequence = header.sequence;
        out.scene.capture_time_ns = header.capture_time_ns;
        out.scene.map_id = header.map_id;
        let count = header.agent_count as usize;
        if count > MAX_AGENTS {
            out.scene.agents.clear();
            return Err(SceneError::TooManyAgents {
                sequence: header.sequence,
                count: header.agent_count,
                max: MAX_AGENTS,
            });
        }
        if header.capture_time_ns == 0 {
            out.scene.agents.clear();
            return Err(SceneError::BadHeader {
                sequence: header.sequence,
                field: "capture_time_ns",
                value: 0,
            });
        }
        if self.check_time_order {
            let lead_ns = header.capture_time_ns.saturating_sub(stamp.now_ns);
            if lead_ns > self.max_capture_lead_ns {
                out.scene.agents.clear();
                return Err(SceneError::CaptureAhead {
                    sequence: header.sequence,
                    capture_time_ns: header.capture_time_ns,
                    now_ns: stamp.now_ns,
                    lead_ns,
                    max_lead_ns: self.max_capture_lead_ns,
                });
            }
            if let Some(last_ns) = self.last_capture_time_ns(stamp.source)
                && header.capture_time_ns < last_ns
            {
                out.scene.agents.clear();
                return Err(SceneError::TimeWentBackwards {
                    sequence: header.sequence,
                    capture_time_ns: header.capture_time_ns,
                    last_ns,
                });
            }
        }
        // SAFETY: within the snapshot the caller guarantees; `count <= MAX_AGENTS`.
        let agents = unsafe { core::ptr::addr_of!((*snapshot).agents).cast::<WireAgent>() };
        // SAFETY: as above, for the first `count` agents.
        unsafe { self.read_small_fields(agents, count) };
        self.mark_duplicates();
        // SAFETY: as above.
        unsafe {
            check_agents(
                agents,
                &self.track_ids,
                &self.small,
                &self.bounds,
                histories,
                out,
            )
        };
        if self.check_time_order {
            self.accept_time(stamp.source, header.capture_time_ns);
        }
        Ok(())
    }

    /// Makes `capture_time_ns` the reference of `source`; a new source beyond
    /// [`MAX_TIME_SOURCES`] takes the place of the one accepted least recently.
    fn accept_time(&mut self, source: u128, capture_time_ns: u64) {
        self.accepted += 1;
        let seen = self.accepted;
        if let Some(s) = self.sources.iter_mut().find(|s| s.source == source) {
            s.last_capture_time_ns = capture_time_ns;
            s.last_seen = seen;
            return;
        }
        let entry = TimeSource {
            source,
            last_capture_time_ns: capture_time_ns,
            last_seen: seen,
        };
        if self.sources.len() < MAX_TIME_SOURCES {
            self.sources.push(entry);
        } else if let Some(oldest) = self.sources.iter_mut().min_by_key(|s| s.last_seen) {
            *oldest = entry;
        }
    }

    /// Reads every filled agent's track id, type code and predict flag once (volatile
    /// reads) into `self.track_ids` and `self.small`; validation uses these copies from
    /// then on.
    ///
    /// # Safety
    /// `agents` points to at least `count` aligned, readable `WireAgent`s.
    unsafe fn read_small_fields(&mut self, agents: *const WireAgent, count: usize) {
        self.track_ids.clear();
        self.small.clear();
        for i in 0..count {
            // SAFETY: i < count, within what the caller guarantees.
            unsafe {
                let a = agents.add(i);
                let id = core::ptr::read_volatile(core::ptr::addr_of!((*a).track_id));
                let code = core::ptr::read_volatile(core::ptr::addr_of!((*a).agent_type));
                let predict = core::ptr::read_volatile(core::ptr::addr_of!((*a).predict));
                self.track_ids.push((id, false));
                self.small.push((code, predict));
            }
        }
    }

    /// Marks the track ids (as read) that another agent shares.
    fn mark_duplicates(&mut self) {
        self.ids.clear();
        self.ids.extend(
            self.track_ids
                .iter()
                .enumerate()
                .map(|(i, &(id, _))| (id, i as u16)),
        );
        self.ids.sort_unstable();
        for pair in self.ids.windows(2) {
            if pair[0].0 == pair[1].0 {
                self.track_ids[pair[0].1 as usize].1 = true;
                self.track_ids[pair[1].1 as usize].1 = true;
            }
        }
    }
}

/// Validates one snapshot on its own (no time-order check), allocating the result.
pub fn validate(snapshot: &SceneSnapshot) -> Result<Validated, SceneError> {
    let mut out = Validated::default();
    Validator::independent(ValidationLimits::default()).validate_into(snapshot, &mut out)?;
    Ok(out)
}

/// The limits of [`ValidationLimits`] in the form the per-step checks use.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Bounds {
    /// Bits of the largest |coordinate| (compared with the bits of |x| and |y|); -1 when
    /// no coordinate can pass (a NaN or negative limit).
    max_coordinate_bits: i32,
    /// Largest squared speed, (m/s)^2.
    max_speed2: f32,
    /// Largest squared displacement over one step, m^2.
    max_step2: f32,
}

impl Bounds {
    fn new(limits: &ValidationLimits) -> Bounds {
        let max_c = limits.max_coordinate_m;
        let max_v2 = limits.max_speed_mps * limits.max_speed_mps;
        Bounds {
            max_coordinate_bits: if max_c >= 0.0 {
                max_c.to_bits() as i32
            } else {
                -1
            },
            max_speed2: max_v2,
            max_step2: max_v2 * STEP_SECONDS * STEP_SECONDS,
        }
    }
}

/// Words (4 bytes) per [`WireState`]: x, y, heading, vx, vy, then valid and padding.
const STATE_WORDS: usize = 6;
/// Bits of a float without its sign.
const ABS: u32 = 0x7fff_ffff;
/// Bits of the largest finite float: |v| is finite when its bits are at most this.
const MAX_FINITE: i32 = 0x7f7f_ffff;
/// The `valid` byte within the last word of a state (first in memory, any byte order).
const VALID_BYTE: u32 = u32::from_ne_bytes([0xff, 0, 0, 0]);

/// What the per-step checks of one history found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct StepChecks {
    /// An observed step held a non-finite number or an out-of-range position.
    unsound: bool,
    /// An observed step reported a speed over the limit.
    fast: bool,
    /// Observed steps.
    observed: u32,
}

/// The per-step checks of one history, branch-free over its states read as words: for
/// every observed step, finiteness and range (integer compares of the float bits: a NaN
/// or an infinity has the largest bits), and the reported speed. One pass, no early exit,
/// so the compiler vectorises it.
#[inline(always)]
fn check_steps(history: &[WireState; HISTORY_STEPS], b: &Bounds) -> StepChecks {
    let w = crate::plain::state_words(history);
    let mut unsound = 0u32;
    let mut fast = 0u32;
    let mut observed = 0u32;
    for t in 0..HISTORY_STEPS {
        let step = &w[t * STATE_WORDS..][..STATE_WORDS];
        let valid = u32::from(step[5] & VALID_BYTE != 0);
        let bad = u32::from(((step[0] & ABS) as i32) > b.max_coordinate_bits)
            | u32::from(((step[1] & ABS) as i32) > b.max_coordinate_bits)
            | u32::from(((step[2] & ABS) as i32) > MAX_FINITE)
            | u32::from(((step[3] & ABS) as i32) > MAX_FINITE)
            | u32::from(((step[4] & ABS) as i32) > MAX_FINITE);
        let (vx, vy) = (f32::from_bits(step[3]), f32::from_bits(step[4]));
        unsound |= valid & bad;
        fast |= valid & u32::from(vx * vx + vy * vy > b.max_speed2);
        observed = observed.wrapping_add(valid);
    }
    StepChecks {
        unsound: unsound != 0,
        fast: fast != 0,
        observed,
    }
}

/// Whether the displacement between two observed steps of a sound history is over the
/// limit. Every step observed: one branch-free pass over neighbours; else from each
/// observed step to the next, the limit scaled by the gap.
#[inline(always)]
fn too_far(history: &[WireState; HISTORY_STEPS], b: &Bounds, observed: u32) -> bool {
    let w = crate::plain::state_words(history);
    if observed as usize == HISTORY_STEPS {
        let mut far = 0u32;
        for t in 0..HISTORY_STEPS - 1 {
            let pair = &w[t * STATE_WORDS..][..STATE_WORDS + 2];
            let dx = f32::from_bits(pair[STATE_WORDS]) - f32::from_bits(pair[0]);
            let dy = f32::from_bits(pair[STATE_WORDS + 1]) - f32::from_bits(pair[1]);
            far |= u32::from(dx * dx + dy * dy > b.max_step2);
        }
        return far != 0;
    }
    let mut far = false;
    let mut last: Option<(usize, f32, f32)> = None;
    for (index, s) in history.iter().enumerate().filter(|(_, s)| s.valid != 0) {
        if let Some((prev, px, py)) = last {
            let gap = (index - prev) as f32;
            let (dx, dy) = (s.x - px, s.y - py);
            far |= dx * dx + dy * dy > b.max_step2 * gap * gap;
        }
        last = Some((index, s.x, s.y));
    }
    far
}

/// The status of one history (on a copy the caller owns, or read in place when nothing
/// is copied out of it).
#[inline(always)]
fn history_status(history: &[WireState; HISTORY_STEPS], b: &Bounds) -> AgentStatus {
    let checks = check_steps(history, b);
    if checks.unsound {
        return AgentStatus::NonFinite;
    }
    if checks.observed == 0 {
        return AgentStatus::NoValidHistory;
    }
    if checks.fast || too_far(history, b, checks.observed) {
        return AgentStatus::AbsurdSpeed;
    }
    AgentStatus::Ok
}

/// Checks every agent (the per-step checks compiled for the best instruction set this
/// CPU has) and fills `out`'s agents, targets and rejection count.
///
/// # Safety
/// `agents` points to at least `track_ids.len()` aligned, readable `WireAgent`s.
unsafe fn check_agents(
    agents: *const WireAgent,
    track_ids: &[(u64, bool)],
    small: &[(u8, u8)],
    b: &Bounds,
    histories: Histories,
    out: &mut Validated,
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx2")
        {
            // SAFETY: the CPU has every feature the function is compiled for (checked
            // just above); the code is `check_agents_body`, whose contract the caller
            // keeps.
            unsafe { check_agents_avx512(agents, track_ids, small, b, histories, out) };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above, for AVX2.
            unsafe { check_agents_avx2(agents, track_ids, small, b, histories, out) };
            return;
        }
    }
    // SAFETY: the caller keeps the contract of `check_agents_body`.
    unsafe { check_agents_body(agents, track_ids, small, b, histories, out) };
}

/// # Safety
/// As [`check_agents_body`], on a CPU with these features.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2")]
unsafe fn check_agents_avx512(
    agents: *const WireAgent,
    track_ids: &[(u64, bool)],
    small: &[(u8, u8)],
    b: &Bounds,
    histories: Histories,
    out: &mut Validated,
) {
    // SAFETY: the caller keeps the contract.
    unsafe { check_agents_body(agents, track_ids, small, b, histories, out) };
}

/// # Safety
/// As [`check_agents_body`], on a CPU with AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn check_agents_avx2(
    agents: *const WireAgent,
    track_ids: &[(u64, bool)],
    small: &[(u8, u8)],
    b: &Bounds,
    histories: Histories,
    out: &mut Validated,
) {
    // SAFETY: the caller keeps the contract.
    unsafe { check_agents_body(agents, track_ids, small, b, histories, out) };
}

/// The loop of [`check_agents`], inlined into each instruction-set variant. Each
/// history checked is copied once into a local buffer and checked (and converted)
/// there; duplicates and unknown types are not read further.
///
/// # Safety
/// `agents` points to at least `track_ids.len()` aligned, readable `WireAgent`s.
#[inline(always)]
unsafe fn check_agents_body(
    agents: *const WireAgent,
    track_ids: &[(u64, bool)],
    small: &[(u8, u8)],
    b: &Bounds,
    histories: Histories,
    out: &mut Validated,
) {
    if histories == Histories::Skip {
        out.scene.agents.clear();
    }
    let mut accepted = 0usize;
    let mut local = core::mem::MaybeUninit::<[WireState; HISTORY_STEPS]>::uninit();
    for (index, (&(track_id, duplicate), &(type_code, predict))) in
        track_ids.iter().zip(small).enumerate()
    {
        // The small fields were read once, before the duplicate check.
        let predict = predict != 0;
        let status = if duplicate {
            AgentStatus::DuplicateTrackId
        } else if let Some(agent_type) = AgentType::from_code(type_code) {
            // One copy of the history, checked (and converted) there: the values the
            // scene gets are the values checked, whatever another process writes
            // meanwhile.
            // SAFETY: `index` is below the count the caller guarantees; every byte
            // pattern is a valid `WireState` array, so the copy is initialised.
            let local: &[WireState; HISTORY_STEPS] = unsafe {
                core::ptr::copy_nonoverlapping(
                    core::ptr::addr_of!((*agents.add(index)).history),
                    local.as_mut_ptr(),
                    1,
                );
                local.assume_init_ref()
            };
            match histories {
                Histories::Skip => history_status(local, b),
                Histories::Copy => {
                    let status = history_status(local, b);
                    if status == AgentStatus::Ok {
                        if accepted == out.scene.agents.len() {
                            out.scene.agents.push(Agent {
                                track_id: 0,
                                agent_type: AgentType::Unknown,
                                predict: false,
                                history: Vec::with_capacity(HISTORY_STEPS),
                            });
                        }
                        let agent = &mut out.scene.agents[accepted];
                        agent.track_id = track_id;
                        agent.agent_type = agent_type;
                        agent.predict = predict;
                        copy_history(local, &mut agent.history);
                        accepted += 1;
                    }
                    status
                }
            }
        } else {
            AgentStatus::BadAgentType
        };
        if status != AgentStatus::Ok {
            out.agents_rejected += 1;
        }
        if predict {
            out.targets.push(TargetSlot {
                track_id,
                agent_index: index as u16,
                status,
            });
        }
    }
    if histories == Histories::Copy {
        out.scene.agents.truncate(accepted);
    }
}

/// Copies a checked history into `history` (made [`HISTORY_STEPS`] long); unobserved
/// steps become [`AgentState::default`].
#[inline(always)]
fn copy_history(local: &[WireState; HISTORY_STEPS], history: &mut Vec<AgentState>) {
    if history.len() != HISTORY_STEPS {
        history.clear();
        history.resize(HISTORY_STEPS, AgentState::default());
    }
    for (dst, w) in history.iter_mut().zip(local.iter()) {
        *dst = if w.valid != 0 {
            AgentState {
                x: w.x,
                y: w.y,
                heading: w.heading,
                vx: w.vx,
                vy: w.vy,
                valid: true,
            }
        } else {
            AgentState::default()
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plain::{bytes_mut, zeroed_box};
    use crate::wire::WireState;
    use proptest::prelude::*;

    /// A good snapshot of `n` straight-driving agents, every third one a target.
    fn good(n: usize) -> Box<SceneSnapshot> {
        let mut b = zeroed_box::<SceneSnapshot>();
        let s = &mut *b;
        s.header.sequence = 7;
        s.header.capture_time_ns = 1_000_000_000;
        s.header.agent_count = n as u32;
        for (i, a) in s.agents[..n].iter_mut().enumerate() {
            a.track_id = 100 + i as u64;
            a.agent_type = 0;
            a.predict = u8::from(i.is_multiple_of(3));
            for (t, st) in a.history.iter_mut().enumerate() {
                *st = WireState {
                    x: i as f32 * 4.0 + t as f32 * 1.0,
                    y: i as f32,
                    heading: 0.0,
                    vx: 10.0,
                    vy: 0.0,
                    valid: 1,
                    reserved: [0; 3],
                };
            }
        }
        b
    }

    fn status_of(v: &Validated, index: u16) -> AgentStatus {
        v.targets
            .iter()
            .find(|t| t.agent_index == index)
            .map(|t| t.status)
            .unwrap()
    }

    #[test]
    fn a_good_scene_is_accepted_whole() {
        let b = good(10);
        let v = validate(&b).unwrap();
        assert_eq!(v.scene.agents.len(), 10);
        assert_eq!(v.scene.sequence, 7);
        assert_eq!(v.targets.len(), 4);
        assert!(v.targets.iter().all(|t| t.status == AgentStatus::Ok));
        assert_eq!(v.agents_rejected, 0);
        assert_eq!(v.scene.agents[3].history[49].x, 12.0 + 49.0);
        assert!(v.scene.agents[3].predict);
    }

    #[test]
    fn counts_over_capacity_are_refused() {
        let mut b = good(3);
        b.header.agent_count = 129;
        let e = validate(&b).unwrap_err();
        assert_eq!(e.status(), SceneStatus::TooManyAgents);
        b.header.agent_count = u32::MAX;
        assert!(matches!(
            validate(&b),
            Err(SceneError::TooManyAgents {
                count: u32::MAX,
                ..
            })
        ));
    }

    #[test]
    fn bad_agents_get_their_status() {
        let mut b = good(12);
        let s = &mut *b;
        s.agents[0].history[10].vx = f32::NAN;
        s.agents[3].history[20].x = f32::INFINITY;
        s.agents[6].agent_type = 200;
        s.agents[9].history[30].x += 50.0; // a 50 m jump in 0.1 s
        s.agents[1].track_id = 103; // agent 3 already has it
        for st in s.agents[2].history.iter_mut() {
            st.valid = 0;
        }
        s.agents[2].predict = 1;
        let v = validate(&b).unwrap();
        assert_eq!(status_of(&v, 0), AgentStatus::NonFinite);
        assert_eq!(status_of(&v, 3), AgentStatus::DuplicateTrackId);
        assert_eq!(status_of(&v, 6), AgentStatus::BadAgentType);
        assert_eq!(status_of(&v, 9), AgentStatus::AbsurdSpeed);
        assert_eq!(status_of(&v, 2), AgentStatus::NoValidHistory);
        // Agents 0, 1, 2, 3, 6, 9 are out; 6 agents left.
        assert_eq!(v.agents_rejected, 6);
        assert_eq!(v.scene.agents.len(), 6);
        assert!(v.scene.agents.iter().all(|a| a.track_id != 103));
    }

    #[test]
    fn unobserved_steps_are_ignored_whatever_they_hold() {
        let mut b = good(1);
        let st = &mut b.agents[0].history[5];
        st.valid = 0;
        st.x = f32::NAN;
        st.vx = 1e30;
        let v = validate(&b).unwrap();
        assert_eq!(v.targets[0].status, AgentStatus::Ok);
        assert!(!v.scene.agents[0].history[5].valid);
    }

    #[test]
    fn absurd_reported_speed_is_refused() {
        let mut b = good(1);
        b.agents[0].history[49].vx = 150.0;
        let v = validate(&b).unwrap();
        assert_eq!(v.targets[0].status, AgentStatus::AbsurdSpeed);
    }

    #[test]
    fn stream_time_must_not_go_backwards() {
        let mut val = Validator::stream(ValidationLimits::default());
        let mut out = Validated::default();
        let mut b = good(2);
        let at = |now_ns| StreamStamp { source: 1, now_ns };
        val.validate_stamped(&b, &mut out, Histories::Copy, at(5_000_000_000))
            .unwrap();
        b.header.capture_time_ns = 500;
        let e = val
            .validate_stamped(&b, &mut out, Histories::Copy, at(5_000_000_000))
            .unwrap_err();
        assert_eq!(e.status(), SceneStatus::TimeWentBackwards);
        b.header.capture_time_ns = 2_000_000_000;
        val.validate_stamped(&b, &mut out, Histories::Copy, at(5_000_000_000))
            .unwrap();
        b.header.capture_time_ns = 0;
        let e = val
            .validate_stamped(&b, &mut out, Histories::Copy, at(5_000_000_000))
            .unwrap_err();
        assert_eq!(e.status(), SceneStatus::BadHeader);
    }

    const SECOND: u64 = 1_000_000_000;

    /// Validates `b` stamped with capture time `capture`, from `source`, at `now`.
    fn stamped(
        val: &mut Validator,
        b: &mut SceneSnapshot,
        capture: u64,
        source: u128,
        now: u64,
    ) -> Result<(), SceneError> {
        b.header.capture_time_ns = capture;
        let mut out = Validated::default();
        val.validate_stamped(
            b,
            &mut out,
            Histories::Copy,
            StreamStamp {
                source,
                now_ns: now,
            },
        )
    }

    #[test]
    fn a_capture_time_far_ahead_is_a_bad_header_and_never_the_reference() {
        let mut val = Validator::stream(ValidationLimits::default());
        let mut b = good(2);
        let now = 100 * SECOND;
        stamped(&mut val, &mut b, now - SECOND / 10, 7, now).unwrap();
        // One scene an hour in the future (a clock step), then one with milliseconds
        // read as nanoseconds times a million (a unit slip): both refused as bad headers.
        for ahead in [now + 3600 * SECOND, now * 1_000_000] {
            let e = stamped(&mut val, &mut b, ahead, 7, now).unwrap_err();
            assert!(matches!(e, SceneError::CaptureAhead { .. }), "{e}");
            assert_eq!(e.status(), SceneStatus::BadHeader);
        }
        assert_eq!(val.last_capture_time_ns(7), Some(now - SECOND / 10));
        // The real scenes that follow are served, not refused as going backwards.
        for k in 1..=5 {
            stamped(
                &mut val,
                &mut b,
                now + k * SECOND / 10,
                7,
                now + k * SECOND / 10,
            )
            .unwrap();
        }
        // Within the margin is accepted; just past it is not.
        let later = now + SECOND;
        stamped(
            &mut val,
            &mut b,
            later + DEFAULT_MAX_CAPTURE_LEAD_NS,
            7,
            later,
        )
        .unwrap();
        let e = stamped(
            &mut val,
            &mut b,
            later + DEFAULT_MAX_CAPTURE_LEAD_NS + 1,
            7,
            later,
        )
        .unwrap_err();
        assert!(
            matches!(e, SceneError::CaptureAhead { lead_ns, .. } if lead_ns == DEFAULT_MAX_CAPTURE_LEAD_NS + 1),
            "{e}"
        );
        // Independent validators (requests) keep no reference and check no lead.
        let mut requests = Validator::independent(ValidationLimits::default());
        stamped(&mut requests, &mut b, u64::MAX, 7, now).unwrap();
        stamped(&mut requests, &mut b, 1, 7, now).unwrap();
    }

    #[test]
    fn time_order_is_kept_per_publisher() {
        let mut val = Validator::stream(ValidationLimits::default());
        let mut b = good(2);
        let now = 1000 * SECOND;
        // Publisher 1 runs ahead of publisher 2 (another clock base, a restart): both
        // are served.
        stamped(&mut val, &mut b, 900 * SECOND, 1, now).unwrap();
        stamped(&mut val, &mut b, 10 * SECOND, 2, now).unwrap();
        stamped(&mut val, &mut b, 11 * SECOND, 2, now).unwrap();
        stamped(&mut val, &mut b, 901 * SECOND, 1, now).unwrap();
        // Each one's own order is still kept.
        let e = stamped(&mut val, &mut b, 900 * SECOND, 1, now).unwrap_err();
        assert_eq!(
            e,
            SceneError::TimeWentBackwards {
                sequence: 7,
                capture_time_ns: 900 * SECOND,
                last_ns: 901 * SECOND
            }
        );
        // A unit slip (microseconds for nanoseconds) refuses that scene alone.
        let e = stamped(&mut val, &mut b, 12 * SECOND / 1000, 2, now).unwrap_err();
        assert_eq!(e.status(), SceneStatus::TimeWentBackwards);
        stamped(&mut val, &mut b, 12 * SECOND, 2, now).unwrap();
        stamped(&mut val, &mut b, 902 * SECOND, 1, now).unwrap();
    }

    #[test]
    fn the_least_recent_publisher_is_forgotten_first() {
        let mut val = Validator::stream(ValidationLimits::default());
        let mut b = good(1);
        let now = 1000 * SECOND;
        for source in 0..MAX_TIME_SOURCES as u128 {
            stamped(&mut val, &mut b, 500 * SECOND, source, now).unwrap();
        }
        // Source 0 is heard from again, so source 1 is now the least recent.
        stamped(&mut val, &mut b, 501 * SECOND, 0, now).unwrap();
        stamped(&mut val, &mut b, 1, 9999, now).unwrap();
        assert_eq!(val.last_capture_time_ns(1), None);
        assert_eq!(val.last_capture_time_ns(0), Some(501 * SECOND));
        assert_eq!(val.last_capture_time_ns(9999), Some(1));
        assert_eq!(val.last_capture_time_ns(2), Some(500 * SECOND));
        // A forgotten publisher starts afresh.
        stamped(&mut val, &mut b, 2, 1, now).unwrap();
    }

    #[test]
    fn buffers_are_reused_across_scenes_of_different_sizes() {
        let mut val = Validator::independent(ValidationLimits::default());
        let mut out = Validated::default();
        val.validate_into(&good(50), &mut out).unwrap();
        assert_eq!(out.scene.agents.len(), 50);
        val.validate_into(&good(5), &mut out).unwrap();
        assert_eq!(out.scene.agents.len(), 5);
        assert_eq!(out.targets.len(), 2);
        val.validate_into(&good(128), &mut out).unwrap();
        assert_eq!(out.scene.agents.len(), 128);
    }

    /// Fills `b` with bytes from a SplitMix64 stream seeded by `seed`.
    fn fill_random(b: &mut SceneSnapshot, seed: u64) {
        let mut state = seed;
        for chunk in bytes_mut(b).chunks_mut(8) {
            state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            let bytes = z.to_le_bytes();
            chunk.copy_from_slice(&bytes[..chunk.len()]);
        }
    }

    /// The rules of the module doc for one history, written the plain way (step by
    /// step, with floats), to hold the branch-free checks to.
    fn reference_status(history: &[WireState; HISTORY_STEPS], l: &ValidationLimits) -> AgentStatus {
        let max_v2 = l.max_speed_mps * l.max_speed_mps;
        let step_d2 = max_v2 * STEP_SECONDS * STEP_SECONDS;
        let observed: Vec<(usize, WireState)> = history
            .iter()
            .copied()
            .enumerate()
            .filter(|(_, s)| s.valid != 0)
            .collect();
        let sound = |s: &WireState| {
            s.x.abs() <= l.max_coordinate_m
                && s.y.abs() <= l.max_coordinate_m
                && s.heading.is_finite()
                && s.vx.is_finite()
                && s.vy.is_finite()
        };
        if observed.iter().any(|(_, s)| !sound(s)) {
            return AgentStatus::NonFinite;
        }
        if observed.is_empty() {
            return AgentStatus::NoValidHistory;
        }
        let fast = observed
            .iter()
            .any(|(_, s)| s.vx * s.vx + s.vy * s.vy > max_v2);
        let far = observed.windows(2).any(|p| {
            let gap = (p[1].0 - p[0].0) as f32;
            let (dx, dy) = (p[1].1.x - p[0].1.x, p[1].1.y - p[0].1.y);
            dx * dx + dy * dy > step_d2 * gap * gap
        });
        if fast || far {
            AgentStatus::AbsurdSpeed
        } else {
            AgentStatus::Ok
        }
    }

    /// A value that tests the edges of the checks.
    fn edge_value(code: u8, base: f32) -> f32 {
        match code % 12 {
            0 => f32::NAN,
            1 => f32::INFINITY,
            2 => f32::NEG_INFINITY,
            3 => 1.0e7,
            4 => -1.0e7 - 1.0,
            5 => f32::MAX,
            6 => f32::from_bits(0x7f80_0001), // a signalling NaN
            7 => -0.0,
            8 => base + 10.0,  // exactly the largest step at 100 m/s
            9 => base + 10.01, // just over it
            10 => 100.0,
            _ => f32::MIN_POSITIVE / 2.0, // subnormal
        }
    }

    #[test]
    fn skipping_histories_keeps_every_check() {
        let mut b = good(12);
        b.agents[4].history[7].heading = f32::NAN;
        b.agents[5].history[30].x += 80.0;
        let mut val = Validator::independent(ValidationLimits::default());
        let (mut copied, mut skipped) = (Validated::default(), Validated::default());
        val.validate_with(&b, &mut copied, Histories::Copy).unwrap();
        val.validate_with(&b, &mut skipped, Histories::Skip)
            .unwrap();
        assert_eq!(copied.targets, skipped.targets);
        assert_eq!(copied.agents_rejected, 2);
        assert_eq!(copied.agents_rejected, skipped.agents_rejected);
        assert_eq!(copied.scene.agents.len(), 10);
        assert!(skipped.scene.agents.is_empty());
        assert_eq!(skipped.scene.sequence, 7);
        // The buffers are reused: copying again after skipping fills the scene.
        val.validate_with(&b, &mut skipped, Histories::Copy)
            .unwrap();
        assert_eq!(skipped.scene, copied.scene);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// The branch-free checks give every agent the status the plain rules give it,
        /// with histories copied or not, for edge values (NaN, infinities, limits,
        /// subnormals, just-too-far steps) patched into good and gappy histories.
        #[test]
        fn checks_agree_with_the_plain_rules(
            patches in prop::collection::vec(
                (0usize..16, 0usize..HISTORY_STEPS, 0usize..6, any::<u8>()), 0..24),
            gaps in prop::collection::vec((0usize..16, 0usize..HISTORY_STEPS), 0..40),
        ) {
            let mut b = good(16);
            for (agent, step) in gaps {
                b.agents[agent].history[step].valid = 0;
            }
            for (agent, step, field, code) in patches {
                let st = &mut b.agents[agent].history[step];
                match field {
                    0 => st.x = edge_value(code, st.x),
                    1 => st.y = edge_value(code, st.y),
                    2 => st.heading = edge_value(code, st.heading),
                    3 => st.vx = edge_value(code, st.vx),
                    4 => st.vy = edge_value(code, st.vy),
                    _ => st.valid = code,
                }
            }
            for a in b.agents[..16].iter_mut() {
                a.predict = 1;
            }
            let limits = ValidationLimits::default();
            let mut val = Validator::independent(limits);
            for histories in [Histories::Copy, Histories::Skip] {
                let mut out = Validated::default();
                val.validate_with(&b, &mut out, histories).unwrap();
                for t in &out.targets {
                    let expected = reference_status(&b.agents[t.agent_index as usize].history, &limits);
                    prop_assert_eq!(t.status, expected, "agent {} ({:?})", t.agent_index, histories);
                }
            }
        }

        /// Any byte pattern, viewed as a snapshot, validates without panicking; counts in
        /// range reach the per-agent checks, and every target gets one slot.
        #[test]
        fn random_bytes_never_panic(seed in any::<u64>(), count in prop::option::of(0u32..=130),
                                    flags in any::<bool>()) {
            let mut b = zeroed_box::<SceneSnapshot>();
            fill_random(&mut b, seed);
            if let Some(c) = count {
                b.header.agent_count = c;
            }
            if flags {
                // Make the valid flags and type codes plausible so the number checks run.
                for a in b.agents.iter_mut() {
                    a.agent_type %= 8;
                    for st in a.history.iter_mut() {
                        st.valid &= 1;
                    }
                }
            }
            let mut val = Validator::stream(ValidationLimits::default());
            let mut out = Validated::default();
            match val.validate_into(&b, &mut out) {
                Ok(()) => {
                    let n = b.header.agent_count as usize;
                    prop_assert!(n <= MAX_AGENTS);
                    let targets = b.agents[..n].iter().filter(|a| a.predict != 0).count();
                    prop_assert_eq!(out.targets.len(), targets);
                    prop_assert!(out.scene.agents.len() + out.agents_rejected as usize == n);
                    for a in &out.scene.agents {
                        prop_assert_eq!(a.history.len(), HISTORY_STEPS);
                        prop_assert!(a.history.iter().all(|s| s.x.is_finite() && s.vx.is_finite()));
                    }
                }
                Err(e) => { let _ = e.status(); }
            }
        }

        /// A good snapshot with a few random bytes patched in anywhere never panics.
        #[test]
        fn patched_bytes_never_panic(patches in prop::collection::vec((0usize..core::mem::size_of::<SceneSnapshot>(), any::<u8>()), 1..64)) {
            let mut b = good(128);
            for (offset, byte) in patches {
                bytes_mut(&mut *b)[offset] = byte;
            }
            let _ = validate(&b);
        }
    }
}
