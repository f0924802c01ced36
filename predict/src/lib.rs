//! lamp-predict: the [`Predictor`] trait that `lampd` serves, and the predictors that
//! need no learned weights.
//!
//! (Doc comment to be completed: kinematic multimodal baseline, lane following.)
#![warn(missing_docs)]

pub mod kinematic;
pub mod lane_following;

use lamp_shared::{AgentPrediction, Scene};

/// Why a predictor could not answer a scene at all.
///
/// Per-agent trouble is not an error: it is an [`lamp_shared::AgentStatus`] in the output.
#[derive(Debug, thiserror::Error)]
pub enum PredictError {
    /// The predictor's model failed (a tensor op, a shape), with what it said.
    #[error("predictor {predictor} failed: {reason}")]
    Model {
        /// Which predictor.
        predictor: String,
        /// What went wrong.
        reason: String,
    },
}

/// Something that predicts every target agent of a checked scene.
///
/// One instance runs on one worker thread; the daemon builds one per worker.
pub trait Predictor: Send {
    /// What is served, e.g. `kinematic-v1` or `lamp-s@1a2b3c4d`: shown in
    /// `lamp/status` and copied into every prediction set. At most 31 bytes of ASCII.
    fn model_id(&self) -> &str;

    /// Predicts every agent of `scene` whose `predict` flag is set, in scene order,
    /// appending one [`AgentPrediction`] per target to `out` (which the caller clears).
    /// Modes are in the world frame; the probabilities of a prediction sum to 1.
    fn predict(
        &mut self,
        scene: &Scene,
        out: &mut Vec<AgentPrediction>,
    ) -> Result<(), PredictError>;
}
