//! Which predictor serves: one function from the `[predictor] name` of the config to a
//! boxed [`Predictor`], and a factory that makes one per worker thread.
//!
//! To add a predictor: add one arm to [`build_predictor`] (and its name to [`NAMES`]),
//! loading what it needs from the config (`[map] file`, a checkpoint key you add to
//! `configs/default.toml` and `config.rs`). If it has a costly shared part (weights, a
//! lane graph), load it once in [`predictor_factory`] and move an `Arc` of it into the
//! closure, so each worker's instance shares it.

use std::sync::Arc;

use anyhow::bail;
use lamp_map::LaneGraph;
use lamp_model::LampPredictor;
use lamp_model::config::{IntentionKind, ModelConfig};
use lamp_model::predictor::ScenePredictor;
use lamp_predict::kinematic::KinematicPredictor;
use lamp_predict::lane_following::LaneFollowingPredictor;
use lamp_predict::{PredictError, Predictor};
use lamp_shared::{AgentPrediction, AgentStatus, MODES, Scene};

use crate::config::ServeConfig;

/// The predictor names [`build_predictor`] knows.
pub const NAMES: &[&str] = &[
    "kinematic",
    "noop",
    "lamp",
    "mtr",
    "lamp-scene",
    "mtr-scene",
    "lane",
];

/// Builds the predictor called `name`.
pub fn build_predictor(name: &str, config: &ServeConfig) -> anyhow::Result<Box<dyn Predictor>> {
    match name {
        "kinematic" => Ok(Box::new(KinematicPredictor::new())),
        "noop" => Ok(Box::new(NoopPredictor)),
        // Lane following on the lane graph of `[map] file` (or the built-in map).
        "lane" => Ok(Box::new(LaneFollowingPredictor::new(lane_graph(config)?))),
        // The learned models: lamp-s and the MTR-style baseline at the same size, with
        // the trained checkpoints built into lampd, or `[predictor] model` when set.
        "lamp" => learned_predictor(ModelConfig::lamp_s(), IntentionKind::Lamp, config),
        "mtr" => learned_predictor(ModelConfig::mtr_s(), IntentionKind::Mtr, config),
        // The same two on the scene backbone: the scene encoded once for all targets.
        "lamp-scene" => learned_predictor(ModelConfig::lamp_scene(), IntentionKind::Lamp, config),
        "mtr-scene" => learned_predictor(ModelConfig::mtr_scene(), IntentionKind::Mtr, config),
        other => bail!(
            "unknown predictor {other:?} in [predictor] name; known: {}",
            NAMES.join(", ")
        ),
    }
}

/// A learned model as a predictor on the lane graph of `[map] file`, with lane
/// following's modes mixed in at `[predictor] lane_following_weight` where that is set.
fn learned_predictor(
    default_config: ModelConfig,
    kind: IntentionKind,
    config: &ServeConfig,
) -> anyhow::Result<Box<dyn Predictor>> {
    let mut model = learned(default_config, kind, config)?;
    if let Some(w) = config.predictor.lane_following_weight {
        model = model
            .with_lane_following_weight(w)
            .map_err(|e| anyhow::anyhow!("[predictor] lane_following_weight: {e}"))?;
    }
    Ok(Box::new(LampPredictor::new(model, lane_graph(config)?)))
}

/// A learned model: of `[predictor] model_config` (which must have intentions of
/// `kind`), or of `default_config` when that is ""; with the checkpoint of
/// `[predictor] model`, or the one built into lampd when that is "".
fn learned(
    default_config: ModelConfig,
    kind: IntentionKind,
    config: &ServeConfig,
) -> anyhow::Result<ScenePredictor> {
    let device = lamp_model::predictor::Device::flex();
    let model_config = if config.predictor.model_config.is_empty() {
        default_config
    } else {
        let path = std::path::Path::new(&config.predictor.model_config);
        let c = ModelConfig::from_file(path)?;
        if c.intention != kind {
            bail!(
                "model config {}: its intentions are {:?}, predictor {} needs {kind:?}",
                path.display(),
                c.intention,
                config.predictor.name
            );
        }
        c
    };
    if config.predictor.model.is_empty() {
        if model_config == ModelConfig::lamp_s() {
            return Ok(ScenePredictor::default_flex()?);
        }
        let Some(bytes) = lamp_model::checkpoint::builtin_checkpoint_bytes(&model_config) else {
            bail!(
                "model config {} has no checkpoint built into lampd: set [predictor] model",
                config.predictor.model_config
            );
        };
        return Ok(ScenePredictor::from_checkpoint_bytes(
            &model_config,
            bytes,
            device,
        )?);
    }
    let path = std::path::Path::new(&config.predictor.model);
    let (model, bytes) = lamp_model::checkpoint::load_file(&model_config, path, &device)?;
    let id = lamp_model::checkpoint::model_id(&model_config, &bytes);
    Ok(ScenePredictor::new(model, id, device))
}

/// The lane graph of `[map] file` (AV2 map JSON), or the built-in synthetic map when "".
fn lane_graph(config: &ServeConfig) -> anyhow::Result<Arc<LaneGraph>> {
    if config.map.file.is_empty() {
        return Ok(Arc::new(LaneGraph::default_map()));
    }
    Ok(Arc::new(LaneGraph::load_av2(&config.map.file)?))
}

/// Makes one predictor per call (one per worker thread), all of the same kind.
pub type PredictorFactory = Arc<dyn Fn() -> anyhow::Result<Box<dyn Predictor>> + Send + Sync>;

/// A factory for the configured predictor; builds one first, so a bad config fails here.
pub fn predictor_factory(config: &ServeConfig) -> anyhow::Result<PredictorFactory> {
    build_predictor(&config.predictor.name, config)?;
    let config = config.clone();
    Ok(Arc::new(move || {
        build_predictor(&config.predictor.name, &config)
    }))
}

/// Uniform mode probabilities.
pub const UNIFORM_PROBS: [f32; MODES] = [1.0 / MODES as f32; MODES];

/// Answers every target agent with status `NoTrajectory` (it carries no trajectory),
/// uniform probabilities and all points at zero: it computes nothing. The serve loop
/// recognises its model id, validates its scenes without copying the histories, and
/// writes each entry whole (points zeroed) straight into shared memory, so
/// `lampd bench ipc` measures the transport, validation and answer alone.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoopPredictor;

impl NoopPredictor {
    /// Its model id.
    pub const MODEL_ID: &'static str = "noop";
}

impl Predictor for NoopPredictor {
    fn model_id(&self) -> &str {
        Self::MODEL_ID
    }

    fn predict(
        &mut self,
        scene: &Scene,
        out: &mut Vec<AgentPrediction>,
    ) -> Result<(), PredictError> {
        for agent in scene.agents.iter().filter(|a| a.predict) {
            let mut p = AgentPrediction::empty(agent.track_id, AgentStatus::NoTrajectory);
            p.probs = UNIFORM_PROBS;
            out.push(p);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_names_build_and_unknown_ones_are_refused() {
        let config = ServeConfig::builtin();
        for name in NAMES {
            assert!(build_predictor(name, &config).is_ok(), "{name}");
        }
        let e = build_predictor("oracle", &config).err().unwrap();
        assert!(e.to_string().contains("oracle"));
        assert_eq!(
            build_predictor("kinematic", &config).unwrap().model_id(),
            KinematicPredictor::MODEL_ID
        );
    }

    #[test]
    fn a_lane_following_weight_outside_0_to_1_is_refused() {
        let mut config = ServeConfig::builtin();
        for name in ["lamp", "mtr", "lamp-scene", "mtr-scene"] {
            config.predictor.lane_following_weight = Some(1.5);
            let e = build_predictor(name, &config).err().unwrap();
            assert!(
                format!("{e:#}").contains("lane_following_weight"),
                "{name}: {e:#}"
            );
            config.predictor.lane_following_weight = Some(0.0);
            assert!(build_predictor(name, &config).is_ok(), "{name}");
        }
    }

    #[test]
    fn the_factory_makes_independent_instances() {
        let mut config = ServeConfig::builtin();
        config.predictor.name = "noop".into();
        let f = predictor_factory(&config).unwrap();
        assert_eq!(f().unwrap().model_id(), "noop");
        config.predictor.name = "nope".into();
        assert!(predictor_factory(&config).is_err());
    }

    #[test]
    fn a_checkpoint_file_replaces_the_built_in_one_and_a_bad_one_is_refused() {
        let mut config = ServeConfig::builtin();
        let built_in = build_predictor("lamp", &config)
            .unwrap()
            .model_id()
            .to_string();
        // The committed file is the built-in checkpoint: same bytes, same id.
        config.predictor.model = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../model/checkpoints/lamp-s.bpk"
        )
        .into();
        assert_eq!(
            build_predictor("lamp", &config).unwrap().model_id(),
            built_in
        );
        // A lamp-s checkpoint does not fit the mtr-s model.
        assert!(build_predictor("mtr", &config).is_err());
        config.predictor.model = "no-such-checkpoint.bpk".into();
        let e = build_predictor("lamp", &config).err().unwrap();
        assert!(format!("{e:#}").contains("no-such-checkpoint.bpk"), "{e:#}");
    }

    #[test]
    fn noop_probabilities_sum_to_one() {
        let s: f32 = UNIFORM_PROBS.iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
    }
}
