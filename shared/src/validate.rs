//! Validation: a borrowed [`SceneSnapshot`] (untrusted shared memory) into a checked
//! [`Scene`] plus a status for every target agent, or a precise [`SceneError`].
//!
//! Rules, in the order they are applied:
//! 1. The header is copied out first; `agent_count` over [`MAX_AGENTS`] is
//!    [`SceneError::TooManyAgents`], a capture time of zero is [`SceneError::BadHeader`], a
//!    capture time earlier than the last accepted scene's (stream validators only) is
//!    [`SceneError::TimeWentBackwards`].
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

use crate::limits::{HISTORY_STEPS, MAX_AGENTS, STEP_SECONDS};
use crate::scene::{Agent, AgentState, AgentStatus, AgentType, Scene};
use crate::wire::{SceneHeader, SceneSnapshot, SceneStatus, WireAgent};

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
            SceneError::BadHeader { .. } => SceneStatus::BadHeader,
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
}

impl Default for ValidationLimits {
    fn default() -> Self {
        ValidationLimits {
            max_speed_mps: 100.0,
            max_coordinate_m: 1.0e7,
        }
    }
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

/// What validation produces; reusable, so the serve loop allocates nothing per scene.
#[derive(Debug, Clone, Default)]
pub struct Validated {
    /// The checked scene: every accepted agent, in snapshot order.
    pub scene: Scene,
    /// Every target agent of the snapshot, accepted or not, in snapshot order. The
    /// accepted ones are, in order, the targets of `scene`.
    pub targets: Vec<TargetSlot>,
    /// Agents (targets or not) left out of the scene.
    pub agents_rejected: u32,
}

/// A validator; a stream validator also checks that capture times never go backwards.
#[derive(Debug, Clone)]
pub struct Validator {
    limits: ValidationLimits,
    check_time_order: bool,
    last_capture_time_ns: u64,
    ids: Vec<(u64, u16)>,
    duplicate: Vec<bool>,
}

impl Validator {
    /// A validator for one stream of scenes (capture times must not decrease).
    pub fn stream(limits: ValidationLimits) -> Validator {
        Validator {
            limits,
            check_time_order: true,
            last_capture_time_ns: 0,
            ids: Vec::with_capacity(MAX_AGENTS),
            duplicate: vec![false; MAX_AGENTS],
        }
    }

    /// A validator for independent scenes (requests): no time-order check.
    pub fn independent(limits: ValidationLimits) -> Validator {
        Validator {
            check_time_order: false,
            ..Validator::stream(limits)
        }
    }

    /// Forgets the last capture time (a publisher restarted its clock).
    pub fn reset_time_order(&mut self) {
        self.last_capture_time_ns = 0;
    }

    /// Validates `snapshot` into `out` (overwritten, its buffers reused).
    pub fn validate_into(
        &mut self,
        snapshot: &SceneSnapshot,
        out: &mut Validated,
    ) -> Result<(), SceneError> {
        // Copy the header out before trusting anything in it.
        let header: SceneHeader = snapshot.header;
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
        if self.check_time_order && header.capture_time_ns < self.last_capture_time_ns {
            out.scene.agents.clear();
            return Err(SceneError::TimeWentBackwards {
                sequence: header.sequence,
                capture_time_ns: header.capture_time_ns,
                last_ns: self.last_capture_time_ns,
            });
        }
        let wire_agents = &snapshot.agents[..count];
        self.mark_duplicates(wire_agents);

        let mut accepted = 0usize;
        for (index, wire) in wire_agents.iter().enumerate() {
            // Copy the small per-agent fields out once: another process may change them.
            let track_id = wire.track_id;
            let type_code = wire.agent_type;
            let predict = wire.predict != 0;
            let status = if self.duplicate[index] {
                AgentStatus::DuplicateTrackId
            } else if let Some(agent_type) = AgentType::from_code(type_code) {
                if accepted == out.scene.agents.len() {
                    out.scene.agents.push(Agent {
                        track_id: 0,
                        agent_type: AgentType::Unknown,
                        predict: false,
                        history: Vec::with_capacity(HISTORY_STEPS),
                    });
                }
                let agent = &mut out.scene.agents[accepted];
                let status = check_history(wire, &mut agent.history, &self.limits);
                if status == AgentStatus::Ok {
                    agent.track_id = track_id;
                    agent.agent_type = agent_type;
                    agent.predict = predict;
                    accepted += 1;
                }
                status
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
        out.scene.agents.truncate(accepted);
        if self.check_time_order {
            self.last_capture_time_ns = header.capture_time_ns;
        }
        Ok(())
    }

    /// Sets `self.duplicate[i]` for every agent whose track id another agent shares.
    fn mark_duplicates(&mut self, agents: &[WireAgent]) {
        self.ids.clear();
        self.ids.extend(
            agents
                .iter()
                .enumerate()
                .map(|(i, a)| (a.track_id, i as u16)),
        );
        self.ids.sort_unstable();
        self.duplicate.clear();
        self.duplicate.resize(agents.len(), false);
        for pair in self.ids.windows(2) {
            if pair[0].0 == pair[1].0 {
                self.duplicate[pair[0].1 as usize] = true;
                self.duplicate[pair[1].1 as usize] = true;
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

/// Checks one agent's history and copies it into `history` (made [`HISTORY_STEPS`]
/// long). Written branch-light: this loop runs for every step of every agent of every
/// scene, so it is most of the daemon's cost per scene.
fn check_history(
    wire: &WireAgent,
    history: &mut Vec<AgentState>,
    limits: &ValidationLimits,
) -> AgentStatus {
    if history.len() != HISTORY_STEPS {
        history.clear();
        history.resize(HISTORY_STEPS, AgentState::default());
    }
    let max_c = limits.max_coordinate_m;
    let max_v2 = limits.max_speed_mps * limits.max_speed_mps;
    let step_d2 = max_v2 * STEP_SECONDS * STEP_SECONDS;
    // Pass 1: every step on its own (finiteness, range, reported speed) and the copy.
    let mut any_bad = false;
    let mut any_fast = false;
    let mut observed = 0u32;
    for (dst, src) in history.iter_mut().zip(wire.history.iter()) {
        // One copy of the step: it lives in memory another process writes.
        let w = *src;
        let valid = w.valid != 0;
        // A comparison with NaN is false and infinities are out of range, so these
        // five comparisons check finiteness and range at once.
        let sound = (w.x.abs() <= max_c)
            & (w.y.abs() <= max_c)
            & (w.heading.abs() < f32::INFINITY)
            & (w.vx.abs() < f32::INFINITY)
            & (w.vy.abs() < f32::INFINITY);
        let ok = valid & sound;
        any_bad |= valid & !sound;
        any_fast |= ok & (w.vx * w.vx + w.vy * w.vy > max_v2);
        observed += u32::from(ok);
        *dst = if ok {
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
    if any_bad {
        return AgentStatus::NonFinite;
    }
    if observed == 0 {
        return AgentStatus::NoValidHistory;
    }
    // Pass 2: the displacement between observed steps, over the checked copy.
    let too_fast = if observed as usize == HISTORY_STEPS {
        history.windows(2).fold(false, |fast, p| {
            let (dx, dy) = (p[1].x - p[0].x, p[1].y - p[0].y);
            fast | (dx * dx + dy * dy > step_d2)
        })
    } else {
        let mut fast = false;
        let mut last: Option<(usize, f32, f32)> = None;
        for (step, s) in history.iter().enumerate().filter(|(_, s)| s.valid) {
            if let Some((prev, px, py)) = last {
                let gap = (step - prev) as f32;
                let (dx, dy) = (s.x - px, s.y - py);
                fast |= dx * dx + dy * dy > step_d2 * gap * gap;
            }
            last = Some((step, s.x, s.y));
        }
        fast
    };
    if any_fast | too_fast {
        AgentStatus::AbsurdSpeed
    } else {
        AgentStatus::Ok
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
        val.validate_into(&b, &mut out).unwrap();
        b.header.capture_time_ns = 500;
        let e = val.validate_into(&b, &mut out).unwrap_err();
        assert_eq!(e.status(), SceneStatus::TimeWentBackwards);
        b.header.capture_time_ns = 2_000_000_000;
        val.validate_into(&b, &mut out).unwrap();
        b.header.capture_time_ns = 0;
        let e = val.validate_into(&b, &mut out).unwrap_err();
        assert_eq!(e.status(), SceneStatus::BadHeader);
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

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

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
