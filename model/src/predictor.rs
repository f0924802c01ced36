//! Serving the model: every target agent of a scene in one forward pass, NMS down to
//! `MODES` modes, back to the world frame.

use std::sync::Arc;

use burn::prelude::*;
use rayon::prelude::*;

/// The burn device type, re-exported for crates that do not depend on burn.
pub use burn::tensor::Device;

use lamp_shared::limits::{FUTURE_STEPS, MODES};
use lamp_shared::{AgentPrediction, AgentStatus, Scene};

use crate::checkpoint::{self, CheckpointError};
use crate::config::ModelConfig;
use crate::features::{
    FeatureError, MapContext, SharedIntentions, TargetFeatures, batch_tensors, featurise_target,
};
use crate::frame::AgentFrame;
use crate::model::{LampModel, OutputError};
use crate::nms::nms_endpoints;

/// Targets per forward pass by default: every target of a scene in one pass. Measured
/// with `lampd bench infer --max-batch 8|16|32|128` on 2 CPU cores, one pass was the
/// fastest at every target count (the cost per target stays about 0.9 ms up to 128);
/// smaller passes keep the working set smaller for CPUs with small caches.
pub const DEFAULT_MAX_BATCH: usize = lamp_shared::limits::MAX_AGENTS;

/// A loaded model ready to predict scenes on the CPU.
#[derive(Debug)]
pub struct ScenePredictor {
    model: LampModel,
    /// The model's intentions where its config aligns them to lanes.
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
        let intentions = model
            .config
            .align_intentions
            .then(|| SharedIntentions::new(crate::loss::intention_path_points(&model)));
        ScenePredictor {
            model,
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
    /// (`.bpk`) or, without one, the built-in checkpoint for lamp-s and mtr-s and a fresh
    /// initialisation (id `<name>@fresh`) for other configs.
    pub fn load(
        config: Option<&std::path::Path>,
        checkpoint: Option<&std::path::Path>,
    ) -> Result<ScenePredictor, LoadError> {
        let device = Device::flex();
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
            None if config == ModelConfig::lamp_s() => Ok(ScenePredictor::default_flex()?),
            None if config == ModelConfig::mtr_s() => Ok(ScenePredictor::from_checkpoint_bytes(
                &config,
                checkpoint::mtr_checkpoint_bytes(),
                device,
            )?),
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
        let config = &self.model.config;
        // Each target's features and lane-aligned intentions, built in parallel on the
        // rayon pool (the one the model's forward pass runs on), in scene order.
        let intentions = self.intentions.as_ref();
        let prepared: Vec<(usize, Result<TargetFeatures, FeatureError>)> = scene
            .agents
            .par_iter()
            .enumerate()
            .filter(|(_, agent)| agent.predict)
            .map(|(index, agent)| {
                let features = featurise_target(config, scene, index, map).map(|mut f| {
                    if let Some(shared) = intentions {
                        f.intentions = Some(
                            map.lane_aligned_intentions(&f.frame, agent.agent_type, shared)
                                .unwrap_or_else(|| shared.unaligned.clone()),
                        );
                    }
                    f
                });
                (index, features)
            })
            .collect();
        let mut outcomes: Vec<Option<TargetOutcome>> = Vec::with_capacity(prepared.len());
        let mut features: Vec<TargetFeatures> = Vec::with_capacity(prepared.len());
        // (slot in `outcomes`, index in the scene) of each featurised target.
        let mut slots: Vec<(usize, usize)> = Vec::with_capacity(prepared.len());
        for (index, prepared) in prepared {
            match prepared {
                Ok(f) => {
                    slots.push((outcomes.len(), index));
                    outcomes.push(None);
                    features.push(f);
                }
                Err(reason) => outcomes.push(Some(TargetOutcome::NotFeaturised { index, reason })),
            }
        }
        let mut modes = Vec::with_capacity(features.len());
        for chunk in features.chunks(self.max_batch) {
            let batch = batch_tensors(config, chunk, &self.device);
            modes.extend(self.model.forward(&batch).final_modes_each()?);
        }
        for ((&(slot, index), f), m) in slots.iter().zip(&features).zip(modes) {
            let m = match m {
                Ok(m) => m,
                Err(reason) => {
                    outcomes[slot] = Some(TargetOutcome::Failed { index, reason });
                    continue;
                }
            };
            let endpoints: Vec<[f32; 2]> = m.paths.iter().map(|p| p[FUTURE_STEPS - 1]).collect();
            let (chosen, probs) = nms_endpoints(&endpoints, &m.probs, config.nms_threshold, MODES);
            let mut prediction = AgentPrediction::empty(f.track_id, AgentStatus::Ok);
            for (mode, (&i, &p)) in chosen.iter().zip(&probs).enumerate() {
                prediction.modes[mode] = to_world_path(&f.frame, &m.paths[i]);
                prediction.probs[mode] = p;
            }
            outcomes[slot] = Some(TargetOutcome::Predicted(Box::new(prediction)));
        }
        Ok(outcomes.into_iter().flatten().collect())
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

/// A map shared between predictors on several worker threads.
pub type SharedMap = Arc<dyn MapContext + Send + Sync>;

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
    fn the_default_serves_the_selectors_serving_l_intentions() {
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
        assert_eq!(out.selected.dims(), [3, trained.serving_l]);
        assert!(trained.serving_l < trained.l);
    }
}
