//! Serving the model: every target agent of a scene in one forward pass, NMS down to
//! `MODES` modes, back to the world frame.

use std::sync::Arc;
use std::time::{Duration, Instant};

use burn::prelude::*;
use rayon::prelude::*;

/// The burn device type, re-exported for crates that do not depend on burn.
pub use burn::tensor::Device;

use lamp_shared::limits::{FUTURE_STEPS, MODES};
use lamp_shared::{AgentPrediction, AgentStatus, AgentType, Scene};

use crate::checkpoint::{self, CheckpointError};
use crate::config::{Backbone, ModelConfig};
use crate::features::{
    FeatureError, MapContext, SharedIntentions, TargetFeatures, TargetIntentions, batch_tensors,
    featurise_target, stack_served_intentions, target_frame,
};
use crate::frame::AgentFrame;
use crate::model::{LampModel, OutputError, SharedQueries, TargetModes};
use crate::nms::nms_endpoints;
use crate::scene::{featurise_scene, scene_tensors};

/// Targets per forward pass by default: every target of a scene in one pass. Measured
/// with `lampd bench infer --max-batch 8|16|32|128` on 2 CPU cores, one pass was the
/// fastest at every target count (the cost per target stays about 0.9 ms up to 128);
/// smaller passes keep the working set smaller for CPUs with small caches.
pub const DEFAULT_MAX_BATCH: usize = lamp_shared::limits::MAX_AGENTS;

/// Targets per thread below which a scene's targets are decoded in one part
/// ([`ScenePredictor::decode_targets`]).
const PARALLEL_DECODE_TARGETS: usize = 16;

/// A loaded model ready to predict scenes on the CPU.
#[derive(Debug)]
pub struct ScenePredictor {
    model: LampModel,
    /// The model's intention queries, the same for every scene (frozen weights).
    queries: SharedQueries,
    /// The model's intentions where its config gives each target its own (aligned to its
    /// lanes, matched to its speed).
    intentions: Option<SharedIntentions>,
    device: Device,
    model_id: String,
    max_batch: usize,
}

/// The model's answer for one target of a scene.
#[derive(Debug)]
pub enum TargetOutcome {
    /// Predicted by the model (status [`AgentStatus::Ok`]).
    Predicted(Box<AgentPrediction>),
    /// The target could not be featurised; the caller decides the fallback.
    NotFeaturised {
        /// Index of the agent in the scene.
        index: usize,
        /// Why.
        reason: FeatureError,
    },
    /// The model's output for this target alone was unusable (a non-finite number);
    /// the other targets of the scene keep theirs.
    Failed {
        /// Index of the agent in the scene.
        index: usize,
        /// Why.
        reason: OutputError,
    },
}

impl ScenePredictor {
    /// Wraps a model (moved to inference mode, decoding its config's serving intentions:
    /// [`ModelConfig::for_serving`]) and its id.
    pub fn new(model: LampModel, model_id: String, device: Device) -> ScenePredictor {
        let mut model = model.valid();
        model.config = model.config.for_serving();
        model.serving = true;
        let intentions = model.config.own_intentions().then(|| {
            SharedIntentions::for_config(
                crate::loss::intention_path_points(&model),
                model.config.match_speed,
            )
        });
        let queries = model.shared_queries();
        ScenePredictor {
            model,
            queries,
            intentions,
            device,
            model_id,
            max_batch: DEFAULT_MAX_BATCH,
        }
    }

    /// Sets the most targets per forward pass (at least 1).
    pub fn with_max_batch(mut self, max_batch: usize) -> ScenePredictor {
        self.max_batch = max_batch.max(1);
        self
    }

    /// The same predictor with lane following's modes mixed in at `weight` instead of
    /// its config's `lane_following_weight` (0: no lane-following mode), or the refusal
    /// of a weight outside [0, 1].
    pub fn with_lane_following_weight(
        mut self,
        weight: f32,
    ) -> Result<ScenePredictor, crate::config::ConfigError> {
        let mut config = self.model.config.clone();
        config.lane_following_weight = weight;
        config.validate()?;
        self.model.config = config;
        Ok(self)
    }

    /// The most targets per forward pass.
    pub fn max_batch(&self) -> usize {
        self.max_batch
    }

    /// The model of `config` from burnpack `bytes`, with its id from the bytes.
    pub fn from_checkpoint_bytes(
        config: &ModelConfig,
        bytes: &[u8],
        device: Device,
    ) -> Result<ScenePredictor, CheckpointError> {
        let model = checkpoint::from_bytes(config, bytes, &device)?;
        Ok(ScenePredictor::new(
            model,
            checkpoint::model_id(config, bytes),
            device,
        ))
    }

    /// A freshly initialised model of `config` on the flex CPU backend (weights drawn with
    /// `seed`), its id from the bytes of its record: for configs with no trained
    /// checkpoint yet (the MTR-style baseline).
    pub fn fresh(config: &ModelConfig, seed: u64) -> Result<ScenePredictor, CheckpointError> {
        let device = Device::flex();
        device.seed(seed);
        let bytes = checkpoint::to_bytes(LampModel::new(config, &device))?;
        ScenePredictor::from_checkpoint_bytes(config, &bytes, device)
    }

    /// The built-in lamp-s checkpoint on the flex CPU backend.
    pub fn default_flex() -> Result<ScenePredictor, CheckpointError> {
        let device = Device::flex();
        let (model, id) = checkpoint::default_model(&device)?;
        Ok(ScenePredictor::new(model, id, device))
    }

    /// Loads a model on the flex CPU backend: `config` (TOML) or lamp-s, and `checkpoint`
    /// (`.bpk`) or, without one, the built-in checkpoint of a built-in config
    /// ([`checkpoint::builtin_checkpoint_bytes`]) and a fresh
    /// initialisation (id `<name>@fresh`) for other configs.
    pub fn load(
        config: Option<&std::path::Path>,
        checkpoint: Option<&std::path::Path>,
    ) -> Result<ScenePredictor, LoadError> {
        ScenePredictor::load_on(config, checkpoint, Device::flex())
    }

    /// [`ScenePredictor::load`] on the burn device `device` (a backend of its own, such
    /// as [`cpu_backend_device`]'s).
    pub fn load_on(
        config: Option<&std::path::Path>,
        checkpoint: Option<&std::path::Path>,
        device: Device,
    ) -> Result<ScenePredictor, LoadError> {
        let config = match config {
            Some(path) => ModelConfig::from_file(path)?,
            None => ModelConfig::lamp_s(),
        };
        match checkpoint {
            Some(path) => {
                let (model, bytes) = checkpoint::load_file(&config, path, &device)?;
                Ok(ScenePredictor::new(
                    model,
                    checkpoint::model_id(&config, &bytes),
                    device,
                ))
            }
            None if let Some(bytes) = checkpoint::builtin_checkpoint_bytes(&config) => Ok(
                ScenePredictor::from_checkpoint_bytes(&config, bytes, device)?,
            ),
            None => {
                let id = format!("{}@fresh", config.name);
                Ok(ScenePredictor::new(
                    LampModel::new(&config, &device),
                    id,
                    device,
                ))
            }
        }
    }

    /// The model id (`<name>@<hash>`).
    pub fn model_id(&self) -> &str {
        &self.model_id
    }

    /// The model's configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.model.config
    }

    /// The model.
    pub fn model(&self) -> &LampModel {
        &self.model
    }

    /// Predicts every agent of `scene` with its `predict` flag set, in scene order, with
    /// map polylines from `map`: the targets that featurise go through the model in
    /// passes of at most [`ScenePredictor::max_batch`] (a target's prediction does not
    /// depend on the others in its pass).
    pub fn predict_targets(
        &self,
        scene: &Scene,
        map: &(dyn MapContext + Sync),
    ) -> Result<Vec<TargetOutcome>, OutputError> {
        Ok(self.predict_targets_timed(scene, map)?.0)
    }

    /// [`ScenePredictor::predict_targets`], with the wall time of each of its stages.
    pub fn predict_targets_timed(
        &self,
        scene: &Scene,
        map: &(dyn MapContext + Sync),
    ) -> Result<(Vec<TargetOutcome>, StageTimes), OutputError> {
        // On a thread of rayon's pool (the calling thread, when it is one), so that the
        // many small parallel ops of a scene start as work stolen within the pool, not
        // each as a job handed in from outside and waited for.
        rayon::scope(|_| match self.model.config.backbone {
            Backbone::Target => self.predict_per_target(scene, map),
            Backbone::Scene => self.predict_scene(scene, map),
        })
    }

    /// The per-target backbone: each target's own features, encoded target by target.
    fn predict_per_target(
        &self,
        scene: &Scene,
        map: &(dyn MapContext + Sync),
    ) -> Result<(Vec<TargetOutcome>, StageTimes), OutputError> {
        let config = &self.model.config;
        let mut clock = StageClock::default();
        // Each target's features, built in parallel on the rayon pool (the one the
        // model's forward pass runs on), in scene order.
        let prepared: Vec<(usize, Result<TargetFeatures, FeatureError>)> = scene
            .agents
            .par_iter()
            .enumerate()
            .filter(|(_, agent)| agent.predict)
            .map(|(index, _)| (index, featurise_target(config, scene, index, map)))
            .collect();
        let mut outcomes: Vec<Option<TargetOutcome>> = Vec::with_capacity(prepared.len());
        let mut features: Vec<TargetFeatures> = Vec::with_capacity(prepared.len());
        let mut decoded: Vec<DecodedTarget> = Vec::with_capacity(prepared.len());
        for (index, prepared) in prepared {
            match prepared {
                Ok(f) => {
                    decoded.push(DecodedTarget {
                        slot: outcomes.len(),
                        index,
                        frame: f.frame,
                        track_id: f.track_id,
                        agent_type: scene.agents[index].agent_type,
                        speed: scene.agents[index].speed(),
                    });
                    outcomes.push(None);
                    features.push(f);
                }
                Err(reason) => outcomes.push(Some(TargetOutcome::NotFeaturised { index, reason })),
            }
        }
        clock.lap(|t| &mut t.features);
        let mut modes = Vec::with_capacity(features.len());
        for (chunk, targets) in features
            .chunks(self.max_batch)
            .zip(decoded.chunks(self.max_batch))
        {
            let batch = batch_tensors(config, chunk, &self.device);
            clock.lap(|t| &mut t.tensors);
            let (memory, invalid) = self.model.encode(&batch);
            clock.lap(|t| &mut t.encode);
            clock.times.tokens[0] += chunk.len() * config.n_agents_ctx;
            clock.times.tokens[1] += chunk.len() * config.n_polylines;
            modes.extend(self.decode_targets(memory, invalid, targets, map, &mut clock)?);
        }
        Ok(self.finish(scene, map, outcomes, &decoded, modes, clock))
    }

    /// The scene backbone: the scene's tokens encoded once, each target decoding its
    /// context of them ([`crate::scene`]).
    fn predict_scene(
        &self,
        scene: &Scene,
        map: &(dyn MapContext + Sync),
    ) -> Result<(Vec<TargetOutcome>, StageTimes), OutputError> {
        let config = &self.model.config;
        let mut clock = StageClock::default();
        let mut outcomes: Vec<Option<TargetOutcome>> = Vec::new();
        let mut candidates: Vec<(usize, usize)> = Vec::new();
        for (index, _) in scene.agents.iter().enumerate().filter(|(_, a)| a.predict) {
            match target_frame(scene, index) {
                Err(reason) => outcomes.push(Some(TargetOutcome::NotFeaturised { index, reason })),
                Ok(_) => {
                    candidates.push((outcomes.len(), index));
                    outcomes.push(None);
                }
            }
        }
        let indices: Vec<usize> = candidates.iter().map(|&(_, index)| index).collect();
        let features = match featurise_scene(config, scene, &indices, map) {
            Ok(f) => f,
            // Every candidate was checked above; should the scene still be refused, each
            // of them says why.
            Err(reason) => {
                for &(slot, index) in &candidates {
                    outcomes[slot] = Some(TargetOutcome::NotFeaturised {
                        index,
                        reason: reason.clone(),
                    });
                }
                return Ok(self.finish(scene, map, outcomes, &[], Vec::new(), clock));
            }
        };
        let mut decoded: Vec<DecodedTarget> = Vec::with_capacity(candidates.len());
        for (t, &(slot, index)) in candidates.iter().enumerate() {
            decoded.push(DecodedTarget {
                slot,
                index,
                frame: features.frames[t],
                track_id: features.track_ids[t],
                agent_type: scene.agents[index].agent_type,
                speed: scene.agents[index].speed(),
            });
        }
        clock.lap(|t| &mut t.features);
        let mut modes = Vec::with_capacity(decoded.len());
        if !decoded.is_empty() {
            let rows: Vec<(usize, usize)> = (0..decoded.len()).map(|t| (0, t)).collect();
            let tensors = scene_tensors(config, &[&features], &rows, &self.device);
            clock.times.tokens = [tensors.agent_tokens, tensors.map_tokens];
            clock.lap(|t| &mut t.tensors);
            let (memory, invalid) = self.model.encode_scene(&tensors);
            clock.lap(|t| &mut t.encode);
            modes = self.decode_targets(memory, invalid, &decoded, map, &mut clock)?;
        }
        // A target with no map piece near is off the map, as the per-target backbone
        // says (its modes, decoded with the others, are not used).
        for (t, target) in decoded.iter().enumerate() {
            if features.map_context[t] == 0 {
                outcomes[target.slot] = Some(TargetOutcome::NotFeaturised {
                    index: target.index,
                    reason: FeatureError::OffMap {
                        track_id: target.track_id,
                        radius: config.map_radius,
                    },
                });
            }
        }
        Ok(self.finish(scene, map, outcomes, &decoded, modes, clock))
    }

    /// The selector, each target's lane-aligned intentions (only those the selector
    /// kept: the decoder reads no other) and the decoder, for the encoded `memory` of
    /// `targets`; the modes of each target. Many targets are split into one part per
    /// thread of rayon's pool, decoded side by side: most of the decoder's tensor ops are
    /// too small for burn to spread over the threads itself.
    fn decode_targets(
        &self,
        memory: Tensor<3>,
        invalid: Tensor<2, Bool>,
        targets: &[DecodedTarget],
        map: &(dyn MapContext + Sync),
        clock: &mut StageClock,
    ) -> Result<Vec<Result<TargetModes, OutputError>>, OutputError> {
        let b = targets.len();
        let parts = rayon::current_num_threads()
            .min(b / PARALLEL_DECODE_TARGETS)
            .max(1);
        if parts == 1 {
            return self.decode_part(memory, invalid, targets, map, clock);
        }
        let per = b.div_ceil(parts);
        let start = Instant::now();
        let decoded: Vec<Result<(Vec<EachModes>, StageTimes), OutputError>> = (0..parts)
            .into_par_iter()
            .map(|part| {
                let first = part * per;
                let len = per.min(b - first);
                let mut own = StageClock::default();
                let modes = self.decode_part(
                    memory.clone().narrow(0, first, len),
                    invalid.clone().narrow(0, first, len),
                    &targets[first..first + len],
                    map,
                    &mut own,
                )?;
                Ok((modes, own.times))
            })
            .collect();
        let mut modes = Vec::with_capacity(b);
        let mut busy = StageTimes::default();
        for part in decoded {
            let (part_modes, times) = part?;
            modes.extend(part_modes);
            busy = busy.plus(&times);
        }
        // The parts ran side by side: their wall time goes to the stages in the shares
        // of the time the parts spent in each.
        clock.times = clock.times.plus(&busy.share_of(start.elapsed()));
        clock.last = Instant::now();
        Ok(modes)
    }

    /// [`ScenePredictor::decode_targets`] of one part of the targets, on this thread.
    fn decode_part(
        &self,
        memory: Tensor<3>,
        invalid: Tensor<2, Bool>,
        targets: &[DecodedTarget],
        map: &(dyn MapContext + Sync),
        clock: &mut StageClock,
    ) -> Result<Vec<Result<TargetModes, OutputError>>, OutputError> {
        let selection = self.model.select(&memory, &self.queries);
        clock.lap(|t| &mut t.decode);
        let align = self.model.config.align_intentions;
        let mut on_route: Vec<Vec<bool>> = Vec::new();
        let own = match self.intentions.as_ref() {
            Some(shared) => {
                let kept = selection
                    .selected
                    .clone()
                    .into_data()
                    .iter::<i64>()
                    .map(|i| i as usize)
                    .collect::<Vec<usize>>();
                let per_target = kept.len() / targets.len().max(1);
                let aligned: Vec<TargetIntentions> = targets
                    .par_iter()
                    .zip(kept.par_chunks(per_target.max(1)))
                    .map(|(target, which)| {
                        let own = shared.for_speed(target.speed);
                        align
                            .then(|| {
                                map.lane_aligned_selection(
                                    &target.frame,
                                    target.agent_type,
                                    &own,
                                    which,
                                )
                            })
                            .flatten()
                            .unwrap_or_else(|| own.unaligned_subset(which))
                    })
                    .collect();
                clock.lap(|t| &mut t.intentions);
                let refs: Vec<&TargetIntentions> = aligned.iter().collect();
                let stacked = stack_served_intentions(&refs, &self.device);
                // The flags go on with the modes; the rest is in the tensors now.
                on_route = aligned.into_iter().map(|a| a.on_route).collect();
                clock.lap(|t| &mut t.tensors);
                stacked
            }
            None => None,
        };
        let out = self
            .model
            .decode_selected(memory, invalid, &self.queries, selection, own);
        clock.lap(|t| &mut t.decode);
        let mut modes = out.final_modes_each()?;
        for (m, flags) in modes.iter_mut().zip(on_route) {
            if let Ok(m) = m
                && flags.len() == m.paths.len()
            {
                m.on_route = flags;
            }
        }
        clock.lap(|t| &mut t.output);
        Ok(modes)
    }

    /// NMS down to the served modes and the world frame, for the decoded `targets` and
    /// their `modes`, into `outcomes` (the targets' slots), the off-route modes'
    /// probabilities first times the config's `off_route_weight`; then, for road vehicles with
    /// a lane at their pose, lane following's modes mixed in at the config's
    /// `lane_following_weight` ([`crate::nms::mix_modes`]) and, with `cover_routes`, its
    /// uncovered routes given slots ([`crate::nms::cover_routes`]); last, for targets
    /// slower than `hold_speed`, the standing hold ([`crate::nms::hold_standing`]: within
    /// `hold_radius`, or wherever the nearest mode ends for a target that has stayed
    /// within `hold_radius` of its position since it was first seen,
    /// [`crate::nms::stood_still`]).
    /// Targets side by side on the rayon pool.
    fn finish(
        &self,
        scene: &Scene,
        map: &(dyn MapContext + Sync),
        mut outcomes: Vec<Option<TargetOutcome>>,
        targets: &[DecodedTarget],
        modes: Vec<Result<TargetModes, OutputError>>,
        mut clock: StageClock,
    ) -> (Vec<TargetOutcome>, StageTimes) {
        let config = &self.model.config;
        let finished: Vec<(usize, TargetOutcome)> = targets
            .par_iter()
            .zip(modes.into_par_iter())
            .with_min_len(8)
            .filter(|(target, _)| outcomes[target.slot].is_none())
            .map(|(target, m)| {
                let m = match m {
                    Ok(m) => m,
                    Err(reason) => {
                        let index = target.index;
                        return (target.slot, TargetOutcome::Failed { index, reason });
                    }
                };
                let endpoints: Vec<[f32; 2]> =
                    m.paths.iter().map(|p| p[FUTURE_STEPS - 1]).collect();
                let weighted = off_route_weighted(&m, config.off_route_weight);
                let (chosen, probs) = nms_endpoints(
                    &endpoints,
                    weighted.as_deref().unwrap_or(&m.probs),
                    config.nms_threshold,
                    MODES,
                );
                let mut prediction = AgentPrediction::empty(target.track_id, AgentStatus::Ok);
                for (mode, (&i, &p)) in chosen.iter().zip(&probs).enumerate() {
                    prediction.modes[mode] = to_world_path(&target.frame, &m.paths[i]);
                    prediction.probs[mode] = p;
                }
                let agent = &scene.agents[target.index];
                let mixes =
                    config.lane_following_weight > 0.0 && agent.agent_type.is_vehicle_like();
                if let Some(lane) = mixes.then(|| map.lane_following(agent)).flatten() {
                    prediction = crate::nms::mix_modes(
                        &prediction,
                        &lane,
                        config.lane_following_weight,
                        config.nms_threshold,
                    );
                    if config.cover_routes > 0 {
                        prediction = crate::nms::cover_routes(
                            &prediction,
                            &lane,
                            config.lane_following_weight,
                            config.cover_routes,
                        );
                    }
                }
                if target.speed < config.hold_speed
                    && let Some((_, now)) = agent.last_valid()
                {
                    let at = [now.x, now.y];
                    // One that has not left its spot since it was first seen keeps a mode
                    // that stays, wherever the model's nearest one ends.
                    let radius = if crate::nms::stood_still(&agent.history, at, config.hold_radius)
                    {
                        f32::INFINITY
                    } else {
                        config.hold_radius
                    };
                    crate::nms::hold_standing(&mut prediction, at, radius);
                }
                (target.slot, TargetOutcome::Predicted(Box::new(prediction)))
            })
            .collect();
        for (slot, outcome) in finished {
            outcomes[slot] = Some(outcome);
        }
        let outcomes = outcomes.into_iter().flatten().collect();
        clock.lap(|t| &mut t.output);
        (outcomes, clock.times)
    }
}

/// The modes of one target, or why its output was unusable.
type EachModes = Result<TargetModes, OutputError>;

/// A target that goes through the model: its slot among a scene's outcomes, its index
/// in the scene, its frame, track id and type.
#[derive(Debug, Clone, Copy)]
struct DecodedTarget {
    slot: usize,
    index: usize,
    frame: AgentFrame,
    track_id: u64,
    agent_type: AgentType,
    /// Its current speed, m/s (what speed-matched intentions are scaled to).
    speed: f32,
}

/// The stages' wall times of one scene, lapped as they end.
#[derive(Debug)]
struct StageClock {
    times: StageTimes,
    last: Instant,
}

impl Default for StageClock {
    fn default() -> Self {
        StageClock {
            times: StageTimes::default(),
            last: Instant::now(),
        }
    }
}

impl StageClock {
    /// Adds the time since the last lap to the stage `stage` picks.
    fn lap(&mut self, stage: impl FnOnce(&mut StageTimes) -> &mut Duration) {
        let now = Instant::now();
        *stage(&mut self.times) += now - self.last;
        self.last = now;
    }
}

/// Wall time of the stages of one scene's prediction
/// ([`ScenePredictor::predict_targets_timed`]), summed over its forward passes. The
/// model encodes each target's own agent-centric copy of the scene, so every stage grows
/// with the number of targets; what all targets share (the intention queries) is
/// computed once when the model is loaded.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Each target's features (in parallel on rayon's pool).
    pub features: Duration,
    /// The lane-aligned intentions of each target, of those the selector kept (in
    /// parallel on rayon's pool).
    pub intentions: Duration,
    /// Stacking features and intentions into the batch's tensors.
    pub tensors: Duration,
    /// The encoder: polyline encoders and the transformer over each target's tokens.
    pub encode: Duration,
    /// The selector (with the read-back of its logits), the dense future, the decoder
    /// and its heads.
    pub decode: Duration,
    /// Reading the modes back, NMS, and the world frame.
    pub output: Duration,
    /// Agent and map tokens encoded: the scene's (scene backbone), or every target's
    /// own context slots summed (per-target backbone).
    pub tokens: [usize; 2],
}

impl StageTimes {
    /// Each stage's time added to `other`'s (tokens added too).
    fn plus(&self, other: &StageTimes) -> StageTimes {
        StageTimes {
            features: self.features + other.features,
            intentions: self.intentions + other.intentions,
            tensors: self.tensors + other.tensors,
            encode: self.encode + other.encode,
            decode: self.decode + other.decode,
            output: self.output + other.output,
            tokens: [
                self.tokens[0] + other.tokens[0],
                self.tokens[1] + other.tokens[1],
            ],
        }
    }

    /// `wall` split over the stages in the shares of these times (no tokens).
    fn share_of(&self, wall: Duration) -> StageTimes {
        let total = self.total().as_secs_f64();
        let part = |d: Duration| {
            if total > 0.0 {
                wall.mul_f64(d.as_secs_f64() / total)
            } else {
                Duration::ZERO
            }
        };
        StageTimes {
            features: part(self.features),
            intentions: part(self.intentions),
            tensors: part(self.tensors),
            encode: part(self.encode),
            decode: part(self.decode) + if total > 0.0 { Duration::ZERO } else { wall },
            output: part(self.output),
            tokens: [0, 0],
        }
    }

    /// The forward pass: encoder and decoder.
    pub fn forward(&self) -> Duration {
        self.encode + self.decode
    }

    /// Every stage.
    pub fn total(&self) -> Duration {
        self.features + self.intentions + self.tensors + self.encode + self.decode + self.output
    }
}

/// A path of the agent frame in the world frame.
pub fn to_world_path(
    frame: &AgentFrame,
    path: &[[f32; 2]; FUTURE_STEPS],
) -> [[f32; 2]; FUTURE_STEPS] {
    let mut out = [[0.0; 2]; FUTURE_STEPS];
    for (o, p) in out.iter_mut().zip(path) {
        *o = frame.to_world(*p);
    }
    out
}

/// Why a model could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The config was refused.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The checkpoint was refused.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
}

/// GFLOP/s of a plain `n x n` by `n x n` f32 matmul on `device`: the median of `repeats`
/// timed runs after two untimed ones.
pub fn matmul_gflops(device: &Device, n: usize, repeats: usize) -> f64 {
    let a = Tensor::<2>::random([n, n], burn::tensor::Distribution::Normal(0.0, 1.0), device);
    let b = Tensor::<2>::random([n, n], burn::tensor::Distribution::Normal(0.0, 1.0), device);
    let mut times = Vec::with_capacity(repeats);
    for i in 0..repeats + 2 {
        let start = std::time::Instant::now();
        let c = a.clone().matmul(b.clone());
        let _ = c.into_data();
        if i >= 2 {
            times.push(start.elapsed().as_secs_f64());
        }
    }
    times.sort_by(f64::total_cmp);
    let median = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
    2.0 * (n as f64).powi(3) / median / 1e9
}

/// The burn backend the predictors run on, in words.
pub const BACKEND: &str = "flex (burn 0.22.1: std, simd, rayon)";

/// The CPU backends this build of lamp-model can run on: `flex` always, `ndarray` with the
/// crate's `ndarray` feature.
pub fn cpu_backends() -> &'static [&'static str] {
    if cfg!(feature = "ndarray") {
        &["flex", "ndarray"]
    } else {
        &["flex"]
    }
}

/// The burn device of the CPU backend `name` (one of [`cpu_backends`]), with its
/// description; `None` for a backend this build lacks.
pub fn cpu_backend_device(name: &str) -> Option<(Device, &'static str)> {
    match name {
        "flex" => Some((Device::flex(), BACKEND)),
        #[cfg(feature = "ndarray")]
        #[allow(deprecated)]
        "ndarray" => Some((
            Device::ndarray(),
            "ndarray (burn 0.22.1: matrixmultiply, no BLAS)",
        )),
        _ => None,
    }
}

/// A map shared between predictors on several worker threads.
pub type SharedMap = Arc<dyn MapContext + Send + Sync>;

/// The probabilities of `m` with those of its off-route modes (whose intention fits no
/// reachable route) times `weight`, where at least one of its modes is on a route and
/// the weight changes anything; `None`: the decoded probabilities stand.
fn off_route_weighted(m: &TargetModes, weight: f32) -> Option<Vec<f32>> {
    let applies = weight < 1.0
        && m.on_route.len() == m.probs.len()
        && m.on_route.iter().any(|&on| on)
        && m.on_route.iter().any(|&on| !on);
    applies.then(|| {
        m.probs
            .iter()
            .zip(&m.on_route)
            .map(|(&p, &on)| if on { p } else { p * weight })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::tests::straight_road_scene;

    #[test]
    fn same_checkpoint_gives_the_same_predictions_twice_and_after_a_fresh_load() {
        let config = ModelConfig::lamp_s();
        let device = Device::flex();
        let bytes = checkpoint::to_bytes(LampModel::new(&config, &device)).unwrap();
        let (scene, map) = straight_road_scene(9);
        let first = ScenePredictor::from_checkpoint_bytes(&config, &bytes, device.clone()).unwrap();
        let a = first.predict_targets(&scene, &map).unwrap();
        let b = first.predict_targets(&scene, &map).unwrap();
        let again = ScenePredictor::from_checkpoint_bytes(&config, &bytes, device).unwrap();
        let c = again.predict_targets(&scene, &map).unwrap();
        assert_eq!(first.model_id(), again.model_id());
        assert_eq!(a.len(), 9);
        let preds = |v: &[TargetOutcome]| -> Vec<AgentPrediction> {
            v.iter()
                .map(|o| match o {
                    TargetOutcome::Predicted(p) => (**p).clone(),
                    TargetOutcome::NotFeaturised { reason, .. } => panic!("{reason}"),
                    TargetOutcome::Failed { reason, .. } => panic!("{reason}"),
                })
                .collect()
        };
        let (pa, pb, pc) = (preds(&a), preds(&b), preds(&c));
        assert_eq!(pa, pb);
        assert_eq!(pa, pc);
        for p in &pa {
            assert!((p.probs.iter().sum::<f32>() - 1.0).abs() < 1e-4);
            assert!(
                p.modes
                    .iter()
                    .flatten()
                    .all(|q| q[0].is_finite() && q[1].is_finite())
            );
        }
        // Scene order and track ids are kept.
        let ids: Vec<u64> = pa.iter().map(|p| p.track_id).collect();
        let expected: Vec<u64> = scene.agents.iter().map(|a| a.track_id).collect();
        assert_eq!(ids, expected);
    }

    #[test]
    fn targets_built_in_parallel_come_back_in_scene_order_with_their_failures() {
        // The default model on a lane graph, so each target's intentions are aligned.
        let graph = lamp_map::LaneGraph::default_map();
        let mut scene = crate::synthetic::lane_graph_scene(&graph, 24);
        scene.agents[3].predict = false;
        scene.agents[7].history.truncate(10);
        let predictor = ScenePredictor::default_flex().unwrap();
        let outcomes = predictor.predict_targets(&scene, &graph).unwrap();
        assert_eq!(outcomes.len(), scene.agents.len() - 1);
        let mut expected = scene.agents.iter().enumerate().filter(|(_, a)| a.predict);
        for outcome in &outcomes {
            let (index, agent) = expected.next().unwrap();
            match outcome {
                TargetOutcome::Predicted(p) => {
                    assert_ne!(index, 7);
                    assert_eq!(p.track_id, agent.track_id);
                }
                TargetOutcome::NotFeaturised { index: at, reason } => {
                    assert_eq!((*at, index), (7, 7), "{reason}");
                    assert!(matches!(reason, FeatureError::HistoryLength { .. }));
                }
                TargetOutcome::Failed { reason, .. } => panic!("{reason}"),
            }
        }
        // The same answers one target at a time.
        for (index, agent) in scene
            .agents
            .iter()
            .enumerate()
            .filter(|(i, _)| *i == 0 || *i == 12)
        {
            let mut alone = scene.clone();
            for (j, other) in alone.agents.iter_mut().enumerate() {
                other.predict = j == index;
            }
            let single = predictor.predict_targets(&alone, &graph).unwrap();
            let pick = |o: &TargetOutcome| match o {
                TargetOutcome::Predicted(p) => (**p).clone(),
                TargetOutcome::NotFeaturised { reason, .. } => panic!("{reason}"),
                TargetOutcome::Failed { reason, .. } => panic!("{reason}"),
            };
            let in_scene = outcomes
                .iter()
                .find_map(|o| match o {
                    TargetOutcome::Predicted(p) if p.track_id == agent.track_id => {
                        Some((**p).clone())
                    }
                    _ => None,
                })
                .unwrap();
            assert_eq!(pick(&single[0]), in_scene);
        }
    }

    #[test]
    fn targets_decoded_in_parts_side_by_side_match_one_part() {
        let graph = lamp_map::LaneGraph::default_map();
        let scene = crate::synthetic::lane_graph_scene(&graph, 48);
        for predictor in [
            ScenePredictor::default_flex().unwrap(),
            ScenePredictor::load(
                Some(std::path::Path::new(concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/../configs/lamp-scene.toml"
                ))),
                None,
            )
            .unwrap(),
        ] {
            let in_pool = |threads: usize| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap()
                    .install(|| predictor.predict_targets(&scene, &graph).unwrap())
            };
            // One thread: one part; three: three parts of 16 targets.
            let (one, three) = (in_pool(1), in_pool(3));
            assert_eq!(one.len(), 48);
            for (a, b) in one.iter().zip(&three) {
                let (TargetOutcome::Predicted(a), TargetOutcome::Predicted(b)) = (a, b) else {
                    panic!("{}: {a:?} {b:?}", predictor.model_id());
                };
                assert_eq!(a.track_id, b.track_id);
                for (p, q) in a.probs.iter().zip(&b.probs) {
                    assert!((p - q).abs() < 1e-4, "{p} vs {q}");
                }
                for (p, q) in a.modes.iter().flatten().zip(b.modes.iter().flatten()) {
                    assert!((p[0] - q[0]).abs() < 1e-3 && (p[1] - q[1]).abs() < 1e-3);
                }
            }
        }
    }

    #[test]
    fn the_default_serves_all_the_selectors_intentions() {
        let trained = ModelConfig::lamp_s();
        let predictor = ScenePredictor::default_flex().unwrap();
        assert_eq!(predictor.config(), &trained.for_serving());
        let (scene, map) = straight_road_scene(3);
        let feats: Vec<_> = (0..3)
            .map(|i| crate::features::featurise_target(predictor.config(), &scene, i, &map))
            .collect::<Result<_, _>>()
            .unwrap();
        let batch = crate::features::batch_tensors(predictor.config(), &feats, &predictor.device);
        let out = predictor.model().forward(&batch);
        // lamp-s's `serving_l` is 0: serving decodes all L, as training does.
        assert_eq!(trained.serving_l, 0);
        assert_eq!(out.selected.dims(), [3, trained.l]);
    }

    /// The two built-in checkpoints on the fixed scene of the golden files: the 12
    /// targets of `lane_graph_scene` on the default lane graph (lane-aligned intentions
    /// for lamp-s).
    fn golden_cases() -> Vec<(&'static str, ScenePredictor)> {
        let mtr = ScenePredictor::from_checkpoint_bytes(
            &ModelConfig::mtr_s(),
            checkpoint::mtr_checkpoint_bytes(),
            Device::flex(),
        )
        .unwrap();
        let builtin = |config: ModelConfig| {
            let bytes = checkpoint::builtin_checkpoint_bytes(&config).unwrap();
            ScenePredictor::from_checkpoint_bytes(&config, bytes, Device::flex()).unwrap()
        };
        // The models' own modes: lane following's are mixed in after them (tested below).
        let alone = |p: ScenePredictor| p.with_lane_following_weight(0.0).unwrap();
        vec![
            ("lamp-s", alone(ScenePredictor::default_flex().unwrap())),
            ("mtr-s", alone(mtr)),
            ("lamp-scene", alone(builtin(ModelConfig::lamp_scene()))),
            ("mtr-scene", alone(builtin(ModelConfig::mtr_scene()))),
        ]
    }

    /// Served at the config's weight, the modes are the model's own and lane
    /// following's; lane following's likeliest one is kept (or a mode ending near it)
    /// wherever its weighted probability beats the model's least likely mode's.
    #[test]
    fn served_modes_take_in_lane_followings_likeliest_mode() {
        let graph = lamp_map::LaneGraph::default_map();
        let scene = crate::synthetic::lane_graph_scene(&graph, GOLDEN_TARGETS);
        let served = ScenePredictor::default_flex().unwrap();
        let w = served.config().lane_following_weight;
        assert!(w > 0.0 && w < 1.0, "{w}");
        let threshold = served.config().nms_threshold;
        let alone = golden_predictions(
            &ScenePredictor::default_flex()
                .unwrap()
                .with_lane_following_weight(0.0)
                .unwrap(),
        );
        let mixed = golden_predictions(&served);
        let end = |m: &[[f32; 2]; FUTURE_STEPS]| m[FUTURE_STEPS - 1];
        let dist = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
        let (mut taken, mut checked) = (0, 0);
        for ((agent, own), mixed) in scene.agents.iter().zip(&alone).zip(&mixed) {
            assert_eq!(own.track_id, mixed.track_id);
            if !agent.agent_type.is_vehicle_like() {
                // Cyclists and pedestrians keep the model's modes.
                assert_eq!(own, mixed, "track {}", agent.track_id);
                continue;
            }
            let lane = lamp_predict::lane_following::predict_agent(&graph, agent).unwrap();
            for m in &mixed.modes {
                let from_lane = lane.modes.contains(m);
                assert!(
                    from_lane || own.modes.contains(m),
                    "track {}: a mode of neither",
                    agent.track_id
                );
                taken += usize::from(from_lane && !own.modes.contains(m));
            }
            assert!((mixed.probs.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            let (best, p_best) = lane
                .probs
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .unwrap();
            let least_own = own.probs.iter().copied().fold(f32::INFINITY, f32::min);
            if w * p_best > (1.0 - w) * least_own {
                checked += 1;
                assert!(
                    mixed
                        .modes
                        .iter()
                        .any(|m| dist(end(m), end(&lane.modes[best])) < threshold),
                    "track {}: lane following's likeliest mode is lost",
                    agent.track_id
                );
            }
        }
        assert!(taken > 0 && checked > 0, "taken {taken}, checked {checked}");
    }

    /// The standing hold. A target standing since it was first seen (a parked car) has
    /// the mode that ends nearest where it stands hold that position, wherever it ended;
    /// one that arrived moving and stopped, only where that mode ends within
    /// `hold_radius`. Every other mode, every probability and every moving target's
    /// prediction are the same as without the hold.
    #[test]
    fn a_standing_targets_nearest_mode_holds_its_position() {
        let graph = lamp_map::LaneGraph::default_map();
        let mut scene = crate::synthetic::lane_graph_scene(&graph, 12);
        for (i, agent) in scene.agents.iter_mut().take(8).enumerate() {
            let now = *agent.last_valid().unwrap().1;
            // The first four stand through their whole history; the next four drove
            // in and have stood for the last second.
            let from = if i < 4 {
                0
            } else {
                lamp_shared::HISTORY_STEPS - 10
            };
            for state in agent.history[from..].iter_mut() {
                *state = lamp_shared::AgentState {
                    vx: 0.0,
                    vy: 0.0,
                    valid: true,
                    ..now
                };
            }
        }
        let held = ScenePredictor::default_flex().unwrap();
        let config = held.config().clone();
        assert!(config.hold_speed > 0.0 && config.hold_radius > 0.0);
        let mut off = ScenePredictor::default_flex().unwrap();
        off.model.config.hold_speed = 0.0;
        let predict = |p: &ScenePredictor| -> Vec<AgentPrediction> {
            p.predict_targets(&scene, &graph)
                .unwrap()
                .into_iter()
                .map(|o| match o {
                    TargetOutcome::Predicted(p) => *p,
                    _ => panic!("not predicted"),
                })
                .collect()
        };
        let (with, without) = (predict(&held), predict(&off));
        let (mut parked, mut stopped, mut left, mut replaced) = (0, 0, 0, 0);
        for (i, ((agent, w), o)) in scene.agents.iter().zip(&with).zip(&without).enumerate() {
            assert_eq!(w.probs, o.probs, "track {}", agent.track_id);
            if agent.speed() >= config.hold_speed {
                assert!(i >= 8);
                assert_eq!(w, o, "moving track {}", agent.track_id);
                continue;
            }
            let (_, now) = agent.last_valid().unwrap();
            let at = [now.x, now.y];
            let changed: Vec<usize> = (0..MODES).filter(|&k| w.modes[k] != o.modes[k]).collect();
            let distance = |m: &[[f32; 2]; FUTURE_STEPS]| {
                let e = m[FUTURE_STEPS - 1];
                (e[0] - at[0]).hypot(e[1] - at[1])
            };
            let nearest = (0..MODES)
                .min_by(|&a, &b| distance(&o.modes[a]).total_cmp(&distance(&o.modes[b])))
                .unwrap();
            if i < 4 || distance(&o.modes[nearest]) < config.hold_radius {
                // Lane following's mode for a standing car may stand already.
                assert!(
                    changed.is_empty() || changed == [nearest],
                    "track {}",
                    agent.track_id
                );
                assert!(w.modes[nearest].iter().all(|p| *p == at));
                replaced += changed.len();
                if i < 4 {
                    parked += 1;
                } else {
                    stopped += 1;
                }
            } else {
                assert!(changed.is_empty(), "track {}", agent.track_id);
                left += 1;
            }
        }
        assert_eq!(parked, 4);
        assert_eq!(stopped + left, 4, "{stopped} held, {left} left");
        assert!(replaced > 0, "the hold changed no mode");
    }

    #[test]
    fn off_route_modes_are_weighted_only_beside_a_mode_on_a_route() {
        let modes = |on_route: Vec<bool>| TargetModes {
            paths: vec![[[0.0; 2]; FUTURE_STEPS]; 3],
            probs: vec![0.5, 0.3, 0.2],
            on_route,
        };
        assert_eq!(
            off_route_weighted(&modes(vec![true, false, true]), 0.1),
            Some(vec![0.5, 0.3 * 0.1, 0.2])
        );
        // At 1, with every mode on a route or none, or without flags: as decoded.
        assert_eq!(
            off_route_weighted(&modes(vec![true, false, true]), 1.0),
            None
        );
        assert_eq!(off_route_weighted(&modes(vec![true; 3]), 0.1), None);
        assert_eq!(off_route_weighted(&modes(vec![false; 3]), 0.1), None);
        assert_eq!(off_route_weighted(&modes(Vec::new()), 0.1), None);
    }

    /// With the shipped lamp-s, a lower off-route weight serves fewer modes that leave
    /// the drivable area.
    #[test]
    fn the_shipped_lamp_s_serves_fewer_modes_off_the_road_at_a_lower_off_route_weight() {
        let graph = lamp_map::LaneGraph::default_map();
        let scene = crate::synthetic::lane_graph_scene(&graph, 48);
        let off_road = |weight: f32| {
            let mut config = ModelConfig::lamp_s();
            config.off_route_weight = weight;
            let bytes = checkpoint::default_checkpoint_bytes();
            let predictor =
                ScenePredictor::from_checkpoint_bytes(&config, bytes, Device::flex()).unwrap();
            let mut count = 0;
            for outcome in predictor.predict_targets(&scene, &graph).unwrap() {
                if let TargetOutcome::Predicted(p) = outcome {
                    count += p
                        .modes
                        .iter()
                        .filter(|m| {
                            m.iter().any(|q| {
                                !graph.in_drivable_area(&lamp_map::Point2::new(
                                    f64::from(q[0]),
                                    f64::from(q[1]),
                                ))
                            })
                        })
                        .count();
                }
            }
            count
        };
        let (kept, demoted) = (off_road(1.0), off_road(0.0));
        assert!(
            demoted < kept,
            "{demoted} modes off the road, {kept} at weight 1"
        );
    }

    const GOLDEN_TARGETS: usize = 12;

    fn golden_path(name: &str) -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("testdata")
            .join(format!("{name}-predictions.bin"))
    }

    /// Predictions as little-endian bytes: per target its track id (u64), then its six
    /// probabilities and its six modes of 60 points (f32).
    fn prediction_bytes(predictions: &[AgentPrediction]) -> Vec<u8> {
        let mut out = Vec::new();
        for p in predictions {
            out.extend_from_slice(&p.track_id.to_le_bytes());
            for v in p.probs.iter().chain(p.modes.iter().flatten().flatten()) {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }

    fn golden_predictions(predictor: &ScenePredictor) -> Vec<AgentPrediction> {
        let graph = lamp_map::LaneGraph::default_map();
        let scene = crate::synthetic::lane_graph_scene(&graph, GOLDEN_TARGETS);
        predictor
            .predict_targets(&scene, &graph)
            .unwrap()
            .into_iter()
            .map(|o| match o {
                TargetOutcome::Predicted(p) => *p,
                TargetOutcome::NotFeaturised { reason, .. } => panic!("{reason}"),
                TargetOutcome::Failed { reason, .. } => panic!("{reason}"),
            })
            .collect()
    }

    /// Writes the golden files from the code as it is (run once, with `--ignored`, by
    /// the change that sets what the model predicts).
    #[test]
    #[ignore = "writes the golden files"]
    fn write_golden_predictions() {
        for (name, predictor) in golden_cases() {
            let path = golden_path(name);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(&path, prediction_bytes(&golden_predictions(&predictor))).unwrap();
        }
    }

    /// The embedded checkpoints predict what they predicted when the golden files were
    /// written (before the serving path was made faster), to float rounding.
    #[test]
    fn embedded_checkpoints_predict_the_golden_scene_as_before() {
        for (name, predictor) in golden_cases() {
            let golden = std::fs::read(golden_path(name)).unwrap();
            let now = prediction_bytes(&golden_predictions(&predictor));
            let per_target = 8 + 4 * MODES * (1 + FUTURE_STEPS * 2);
            assert_eq!(golden.len(), GOLDEN_TARGETS * per_target, "{name}");
            assert_eq!(now.len(), golden.len(), "{name}");
            let mut worst_point = 0.0f32;
            let mut worst_prob = 0.0f32;
            for (t, (g, n)) in golden
                .chunks(per_target)
                .zip(now.chunks(per_target))
                .enumerate()
            {
                assert_eq!(g[..8], n[..8], "{name} target {t}: track id");
                let floats = |b: &[u8]| -> Vec<f32> {
                    b[8..]
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect()
                };
                let (g, n) = (floats(g), floats(n));
                for (i, (a, b)) in g.iter().zip(&n).enumerate() {
                    let d = (a - b).abs();
                    if i < MODES {
                        worst_prob = worst_prob.max(d);
                    } else {
                        worst_point = worst_point.max(d);
                    }
                }
            }
            // Points are in the world frame (metres, up to a few hundred): rounding of
            // f32 arithmetic done in another order stays far below a millimetre.
            assert!(
                worst_point < 1e-3 && worst_prob < 1e-4,
                "{name}: points differ by up to {worst_point} m, probabilities by {worst_prob}"
            );
        }
    }
}
