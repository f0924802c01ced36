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
use lamp_model::config::ModelConfig;
use lamp_model::predictor::ScenePredictor;
use lamp_predict::kinematic::KinematicPredictor;
use lamp_predict::lane_following::LaneFollowingPredictor;
use lamp_predict::{PredictError, Predictor};
use lamp_shared::{AgentPrediction, AgentStatus, MODES, Scene};

use crate::config::ServeConfig;

/// The predictor names [`build_predictor`] knows.
pub const NAMES: &[&str] = &["kinematic", "noop", "lamp", "mtr", "lane"];

/// Builds the predictor called `name`.
pub fn build_predictor(name: &str, config: &ServeConfig) -> anyhow::Result<Box<dyn Predictor>> {
    let _ = config;
    match name {
        "kinematic" => Ok(Box::new(KinematicPredictor::new())),
        "noop" => Ok(Box::new(NoopPredictor)),
        // Lane following on the lane graph of `[map] file` (or the built-in map).
        "lane" => Ok(Box::new(LaneFollowingPredictor::new(lane_graph(config)?))),
        // The learned models: lamp-s and the MTR-style baseline at the same size, both
        // with the trained checkpoints built into lampd.
        "lamp" => Ok(Box::new(LampPredictor::new(
            ScenePredictor::default_flex()?,
            lane_graph(config)?,
        ))),
        "mtr" => Ok(Box::new(LampPredictor::new(
            ScenePredictor::from_checkpoint_bytes(
                &ModelConfig::mtr_s(),
                lamp_model::checkpoint::mtr_checkpoint_bytes(),
                lamp_model::predictor::Device::flex(),
            )?,
            lane_graph(config)?,
        ))),
        other => bail!(
            "unknown predictor {other:?} in [predictor] name; known: {}",
            NAMES.join(", ")
        ),
    }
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

/// Answers every target agent with status `Ok`, uniform probabilities and all points at
/// zero: it computes nothing. The serve loop recognises its model id and writes only
/// the per-agent headers and probabilities straight into shared memory (no points), so
/// `lampd bench ipc` measures the transport, validation and answer headers alone.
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
            let mut p = AgentPrediction::empty(agent.track_id, AgentStatus::Ok);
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
    fn the_factory_makes_independent_instances() {
        let mut config = ServeConfig::builtin();
        config.predictor.name = "noop".into();
        let f = predictor_factory(&config).unwrap();
        assert_eq!(f().unwrap().model_id(), "noop");
        config.predictor.name = "nope".into();
        assert!(predictor_factory(&config).is_err());
    }

    #[test]
    fn noop_probabilities_sum_to_one() {
        let s: f32 = UNIFORM_PROBS.iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
    }
}
