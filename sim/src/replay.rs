//! The scene stream of the synthetic perception process and what the synthetic planner
//! expects of its answers.
//!
//! A [`Replay`] turns scenarios (synthetic, generated from a seed on the daemon's default
//! map, or read from a data set) into frames at 10 Hz: frame `f` is the scene of scenario
//! `f / 61` at step `49 + f % 61`, so every frame has a full 5 s history. Scene `seq` is
//! a pure function of the replay and a [`FaultPlan`]: the publisher (`lamp-sim publish`)
//! and the planner (`lamp-sim plan`) build the same replay and plan from the same flags,
//! so the planner knows the scene each prediction set must answer ([`Replay::expect`]).
//!
//! Faults, each on every `n`-th scene (0 turns it off):
//! - non-finite: one target agent gets a NaN in its history, expected `NonFinite`;
//! - over-capacity: `agent_count` above `MAX_AGENTS`, expected scene `TooManyAgents`;
//! - burst: `burst_size` scenes sent back to back (the daemon may drop all but the
//!   newest; answered ones must still be right);
//! - jitter: capture times moved by up to `jitter_ms` either way; a scene earlier than
//!   the last accepted one is expected to come back `TimeWentBackwards`;
//! - gap: `gap_steps` frames skipped (capture time and histories jump ahead).

use std::path::PathBuf;
use std::sync::Arc;

use lamp_map::LaneGraph;
use lamp_shared::{AgentStatus, MAX_AGENTS, STEP_NANOS, Scene, SceneStatus};

use crate::dataset::{Dataset, DatasetError};
use crate::generate::{LogInfo, ObservationConfig, ScenarioGenerator};
use crate::scenario::{NOW_STEP, SCENARIO_STEPS, Scenario, SceneConversionError};
use crate::traffic::{TrafficConfig, TrafficError, TrafficMap};

/// Frames per scenario: steps 49 to 109.
pub const FRAMES_PER_SCENARIO: usize = SCENARIO_STEPS - NOW_STEP;

/// Where the scenarios come from.
#[derive(Debug, Clone, PartialEq)]
pub enum ReplaySource {
    /// Synthetic traffic on the daemon's default map, every agent tracked.
    Synthetic {
        /// Scenarios to generate.
        scenarios: usize,
    },
    /// A data set in either layout (or one scenario file).
    Dataset(PathBuf),
}

/// What to replay.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayConfig {
    /// The scenarios.
    pub source: ReplaySource,
    /// Agents per scene: fewer are cut (targets kept first), missing ones are copies of
    /// the scene's agents shifted by a few metres with new track ids.
    pub agents: usize,
    /// 0: targets are the scored and focal agents; `k`: every `k`-th agent is a target.
    pub target_every: usize,
    /// Seed of the synthetic scenarios and of the faults.
    pub seed: u64,
}

/// Which faults to inject and how often.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FaultPlan {
    /// Every n-th scene: a non-finite state in one target agent.
    pub non_finite_every: u64,
    /// Every n-th scene: `agent_count` over capacity.
    pub over_capacity_every: u64,
    /// Every n-th scene starts a burst.
    pub burst_every: u64,
    /// Scenes in a burst, sent back to back.
    pub burst_size: u64,
    /// Capture-time jitter, milliseconds either way (0: none).
    pub jitter_ms: f64,
    /// Every n-th scene: a gap of `gap_steps` frames before it.
    pub gap_every: u64,
    /// Frames skipped by a gap.
    pub gap_steps: u64,
}

/// Why a replay could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The data set could not be read.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// Synthetic traffic failed.
    #[error(transparent)]
    Traffic(#[from] TrafficError),
    /// A scenario could not become a scene.
    #[error(transparent)]
    Scene(#[from] SceneConversionError),
    /// No usable scenario.
    #[error("replay: no scenario with agents to replay")]
    Empty,
}

/// What one scene carries and how the daemon should answer it.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenePlan {
    /// Sequence number.
    pub sequence: u64,
    /// Capture time, ns.
    pub capture_time_ns: u64,
    /// The scene (agents, map id); its sequence and capture time are the above.
    pub scene: Scene,
    /// Index (in the scene) of the agent given a non-finite state, if any.
    pub non_finite_agent: Option<usize>,
    /// The `agent_count` to write instead of the real one, if any.
    pub forced_count: Option<u32>,
    /// Whether this scene is sent right after the previous one (inside a burst).
    pub in_burst: bool,
}

/// What the answer to one scene must hold.
#[derive(Debug, Clone, PartialEq)]
pub struct Expected {
    /// Scene status.
    pub scene_status: SceneStatus,
    /// Target agents in scene order: (track id, agent index, required status or `None`
    /// for "any status with a prediction"); the answer holds them only when the scene
    /// status is `Ok`.
    pub targets: Vec<(u64, u16, Option<AgentStatus>)>,
    /// Capture time echoed.
    pub capture_time_ns: u64,
}

/// A deterministic hash of a seed, a sequence and a salt, uniform in u64.
fn mix(seed: u64, seq: u64, salt: u64) -> u64 {
    let mut z =
        seed ^ seq.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ salt.wrapping_mul(0xd1b5_4a32_d192_ed03);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn hits(every: u64, index: u64) -> bool {
    every > 0 && index > 0 && index.is_multiple_of(every)
}

/// The frames of a replay and its fault plan.
#[derive(Debug, Clone)]
pub struct Replay {
    scenarios: Vec<(Scenario, u32)>,
    config: ReplayConfig,
    faults: FaultPlan,
    start_sequence: u64,
}

/// The daemon's time-order check replayed for one stream of scenes: one publisher's
/// (the daemon keeps time order per publisher), whose capture clock started at
/// `time_base_ns`. A planner that reads the answers of several publishers, or of one
/// publisher restarted (a new publisher id, a new time base), keeps one per
/// [`lamp_shared::SceneId::publisher_id`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamOrder {
    time_base_ns: u64,
    /// `accepted_before[i]` is the latest capture time accepted among the scenes before
    /// scene `start + i`.
    accepted_before: Vec<u64>,
}

impl StreamOrder {
    /// The time-order state of a stream whose frame 0 was captured at `time_base_ns`.
    pub fn new(time_base_ns: u64) -> StreamOrder {
        StreamOrder {
            time_base_ns,
            accepted_before: Vec::new(),
        }
    }

    /// The capture time of the stream's frame 0.
    pub fn time_base_ns(&self) -> u64 {
        self.time_base_ns
    }
}

impl Replay {
    /// Builds the replay. `start_sequence` is the sequence of the first scene.
    pub fn new(
        config: ReplayConfig,
        faults: FaultPlan,
        start_sequence: u64,
    ) -> Result<Replay, ReplayError> {
        let scenarios: Vec<(Scenario, u32)> = match &config.source {
            ReplaySource::Synthetic { scenarios } => {
                let graph = Arc::new(LaneGraph::default_map());
                // Dense traffic (the calibrated default keeps 25 lane agents a map): a
                // publisher's scenes should be full of agents to predict.
                let traffic = TrafficConfig {
                    lane_agents: 60,
                    ..TrafficConfig::default()
                };
                let map = Arc::new(TrafficMap::new(graph, &traffic, config.seed));
                let observation = ObservationConfig {
                    range: 1.0e4,
                    pedestrian_range: 1.0e4,
                    dropout_rate: 0.0,
                    ..ObservationConfig::default()
                };
                let mut g = ScenarioGenerator::new(
                    map,
                    traffic,
                    observation,
                    config.seed,
                    LogInfo {
                        log_id: "replay".into(),
                        city: "synthetic".into(),
                        map_id: None,
                        start_timestamp: 0,
                    },
                )?;
                (0..(*scenarios).max(1))
                    .map(|_| (g.next_scenario(), 0))
                    .collect()
            }
            ReplaySource::Dataset(path) => {
                let ds = Dataset::open(path)?;
                let mut out = Vec::new();
                for (i, e) in ds.entries().iter().enumerate() {
                    if let Some(s) = ds.read_scenario(i) {
                        out.push((s?, e.map_id));
                    }
                }
                out
            }
        };
        let scenarios: Vec<(Scenario, u32)> = scenarios
            .into_iter()
            .filter(|(s, _)| s.num_timestamps == SCENARIO_STEPS)
            .collect();
        if scenarios.is_empty() {
            return Err(ReplayError::Empty);
        }
        Ok(Replay {
            scenarios,
            config,
            faults,
            start_sequence,
        })
    }

    /// Sequence of the first scene.
    pub fn start_sequence(&self) -> u64 {
        self.start_sequence
    }

    /// The fault plan.
    pub fn faults(&self) -> &FaultPlan {
        &self.faults
    }

    /// Frame index of scene `seq` (gaps skip frames).
    fn frame_of(&self, seq: u64) -> u64 {
        let i = seq.saturating_sub(self.start_sequence);
        let gaps = i.checked_div(self.faults.gap_every).unwrap_or(0);
        i + gaps * self.faults.gap_steps
    }

    /// Offset of scene `seq`'s capture time from the capture time of frame 0, ns
    /// (frames at 10 Hz plus jitter).
    pub fn capture_offset_ns(&self, seq: u64) -> i64 {
        let base = self.frame_of(seq) as i64 * STEP_NANOS as i64;
        let jitter = if self.faults.jitter_ms > 0.0 {
            let u = (mix(self.config.seed, seq, 1) >> 11) as f64 / (1u64 << 53) as f64;
            ((2.0 * u - 1.0) * self.faults.jitter_ms * 1e6) as i64
        } else {
            0
        };
        base + jitter
    }

    /// Whether scene `seq` is sent right after the one before (inside a burst).
    pub fn in_burst(&self, seq: u64) -> bool {
        let size = self.faults.burst_size.max(1);
        if self.faults.burst_every == 0 || size < 2 {
            return false;
        }
        let i = seq.saturating_sub(self.start_sequence);
        // A burst starts at each multiple of burst_every and covers `size` scenes.
        let into = i % self.faults.burst_every.max(size + 1);
        i >= self.faults.burst_every && into > 0 && into < size
    }

    /// The scene `seq` with its faults; `time_base_ns` is the capture time of frame 0.
    pub fn scene(&self, seq: u64, time_base_ns: u64) -> Result<ScenePlan, ReplayError> {
        let frame = self.frame_of(seq) as usize;
        let (scenario, map_id) =
            &self.scenarios[(frame / FRAMES_PER_SCENARIO) % self.scenarios.len()];
        let now = NOW_STEP + frame % FRAMES_PER_SCENARIO;
        let mut scene = scenario.to_scene(now, *map_id)?;
        let n = self.config.agents.clamp(1, MAX_AGENTS);
        if self.config.target_every > 0 {
            for (i, a) in scene.agents.iter_mut().enumerate() {
                a.predict =
                    i % self.config.target_every == 0 && a.history.last().is_some_and(|s| s.valid);
            }
        }
        // Targets first, then the rest, stable.
        scene.agents.sort_by_key(|a| !a.predict);
        scene.agents.truncate(n);
        let originals = scene.agents.len();
        if originals == 0 {
            return Err(ReplayError::Empty);
        }
        let mut k = 0;
        while scene.agents.len() < n {
            let mut copy = scene.agents[k % originals].clone();
            let round = (k / originals + 1) as f32;
            copy.track_id = copy.track_id.wrapping_add((1u64 << 40) * round as u64);
            copy.predict = false;
            for s in copy.history.iter_mut().filter(|s| s.valid) {
                s.x += 3.0 * round;
                s.y += 3.0 * round;
            }
            scene.agents.push(copy);
            k += 1;
        }
        let index = seq.saturating_sub(self.start_sequence);
        let capture = (time_base_ns as i64 + self.capture_offset_ns(seq)).max(1) as u64;
        scene.sequence = seq;
        scene.capture_time_ns = capture;
        let mut non_finite_agent = None;
        if hits(self.faults.non_finite_every, index) {
            let targets: Vec<usize> = (0..scene.agents.len())
                .filter(|&i| scene.agents[i].predict)
                .collect();
            let pool = if targets.is_empty() {
                (0..scene.agents.len()).collect()
            } else {
                targets
            };
            let pick = pool[(mix(self.config.seed, seq, 2) % pool.len() as u64) as usize];
            non_finite_agent = Some(pick);
        }
        let forced_count = hits(self.faults.over_capacity_every, index).then(|| {
            let over = (mix(self.config.seed, seq, 3) % 4) as u32;
            match over {
                0 => u32::MAX,
                _ => MAX_AGENTS as u32 + over * 100,
            }
        });
        Ok(ScenePlan {
            sequence: seq,
            capture_time_ns: capture,
            scene,
            non_finite_agent,
            forced_count,
            in_burst: self.in_burst(seq),
        })
    }

    /// The time base of the stream scene `seq` with capture time `capture_time_ns`
    /// belongs to (what a planner that joins a stream late derives from the first answer
    /// it reads).
    pub fn time_base_of(&self, seq: u64, capture_time_ns: u64) -> u64 {
        (capture_time_ns as i64)
            .saturating_sub(self.capture_offset_ns(seq))
            .max(0) as u64
    }

    /// What the answer to scene `seq` of the stream `order` must hold, in any order of
    /// `seq`.
    ///
    /// The daemon's time-order check is replayed over every scene from the first: a
    /// scene is accepted when its capture time is not before the latest accepted one, so
    /// that latest is the running maximum over the scenes not refused for their count.
    /// (A scene the daemon never received, lost in a burst or sent while no daemon ran,
    /// does not move its maximum, nor does a daemon restarted meanwhile remember it: an
    /// expected `TimeWentBackwards` may then come back `Ok`.)
    pub fn expect(&self, seq: u64, order: &mut StreamOrder) -> Result<Expected, ReplayError> {
        let idx = seq.saturating_sub(self.start_sequence) as usize;
        let time_base_ns = order.time_base_ns;
        while order.accepted_before.len() <= idx {
            let i = order.accepted_before.len();
            let before = if i == 0 {
                0
            } else {
                let prev_seq = self.start_sequence + i as u64 - 1;
                let prev = order.accepted_before[i - 1];
                if hits(self.faults.over_capacity_every, i as u64 - 1) {
                    prev
                } else {
                    let capture =
                        (time_base_ns as i64 + self.capture_offset_ns(prev_seq)).max(1) as u64;
                    prev.max(capture)
                }
            };
            order.accepted_before.push(before);
        }
        let last_accepted = order.accepted_before[idx];
        let plan = self.scene(seq, time_base_ns)?;
        let mut expected = Expected {
            scene_status: SceneStatus::Ok,
            targets: Vec::new(),
            capture_time_ns: plan.capture_time_ns,
        };
        if plan.forced_count.is_some() {
            expected.scene_status = SceneStatus::TooManyAgents;
        } else if plan.capture_time_ns < last_accepted {
            expected.scene_status = SceneStatus::TimeWentBackwards;
        }
        for (i, a) in plan.scene.agents.iter().enumerate() {
            if a.predict {
                let status = (plan.non_finite_agent == Some(i)).then_some(AgentStatus::NonFinite);
                expected.targets.push((a.track_id, i as u16, status));
            }
        }
        Ok(expected)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn replay(faults: FaultPlan) -> Replay {
        Replay::new(
            ReplayConfig {
                source: ReplaySource::Synthetic { scenarios: 2 },
                agents: 64,
                target_every: 0,
                seed: 1,
            },
            faults,
            1,
        )
        .unwrap()
    }

    #[test]
    fn scenes_are_full_and_deterministic() {
        let r = replay(FaultPlan::default());
        let a = r.scene(5, 1_000).unwrap();
        let b = r.scene(5, 1_000).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.scene.agents.len(), 64);
        assert!(a.scene.agents.iter().any(|x| x.predict));
        let ids: std::collections::BTreeSet<u64> =
            a.scene.agents.iter().map(|x| x.track_id).collect();
        assert_eq!(ids.len(), 64, "distinct track ids");
        let next = r.scene(6, 1_000).unwrap();
        assert_eq!(next.capture_time_ns - a.capture_time_ns, STEP_NANOS);
        assert!(!a.in_burst && a.non_finite_agent.is_none() && a.forced_count.is_none());
    }

    #[test]
    fn fault_plan_marks_the_expected_answers() {
        let faults = FaultPlan {
            non_finite_every: 3,
            over_capacity_every: 5,
            burst_every: 7,
            burst_size: 3,
            jitter_ms: 120.0,
            gap_every: 4,
            gap_steps: 10,
        };
        let r = replay(faults);
        let mut order = StreamOrder::new(5_000_000_000);
        let mut statuses = std::collections::BTreeMap::new();
        let mut non_finite = 0;
        let mut bursts = 0;
        for seq in 1..=60 {
            let plan = r.scene(seq, 5_000_000_000).unwrap();
            bursts += usize::from(plan.in_burst);
            let e = r.expect(seq, &mut order).unwrap();
            assert_eq!(
                r.time_base_of(seq, plan.capture_time_ns),
                5_000_000_000,
                "the time base follows from any scene"
            );
            *statuses.entry(e.scene_status.code()).or_insert(0) += 1;
            if e.scene_status == SceneStatus::Ok {
                assert!(
                    r.expect(seq, &mut StreamOrder::new(5_000_000_000)).unwrap() == e,
                    "order independent"
                );
                non_finite += e
                    .targets
                    .iter()
                    .filter(|t| t.2 == Some(AgentStatus::NonFinite))
                    .count();
                assert_eq!(
                    e.targets.len(),
                    plan.scene.agents.iter().filter(|a| a.predict).count()
                );
            }
            if plan.forced_count.is_some() {
                assert_eq!(e.scene_status, SceneStatus::TooManyAgents);
            }
        }
        assert!(
            statuses
                .get(&SceneStatus::TooManyAgents.code())
                .is_some_and(|n| *n >= 10)
        );
        assert!(
            statuses
                .get(&SceneStatus::TimeWentBackwards.code())
                .is_some_and(|n| *n > 0)
        );
        assert!(
            statuses
                .get(&SceneStatus::Ok.code())
                .is_some_and(|n| *n > 20)
        );
        assert!(non_finite > 0);
        assert!(bursts > 0);
        // A gap: scene 5 follows 4 gap frames after... its capture jumps by 11 frames.
        let r2 = replay(FaultPlan {
            gap_every: 4,
            gap_steps: 10,
            ..FaultPlan::default()
        });
        let d = r2.capture_offset_ns(5) - r2.capture_offset_ns(4);
        assert_eq!(d, 11 * STEP_NANOS as i64);
    }
}
