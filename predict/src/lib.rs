//! lamp-predict: the [`Predictor`] trait that `lampd` serves, and the predictors that
//! need no learned weights.
//!
//! - [`kinematic::KinematicPredictor`]: six physically plausible modes per agent
//!   (constant turn rate, constant velocity, acceleration, braking, left and right turn).
//! - [`lane_following::LaneFollowingPredictor`]: the lane graph alone, one mode per
//!   reachable route, with speed variants.
//!
//! Both also offer a per-agent `predict_agent` that the learned model uses as its
//! fallback for agents it cannot featurise.
//!
//! ```
//! use lamp_predict::{Predictor, kinematic::KinematicPredictor};
//! use lamp_shared::{Agent, AgentState, AgentType, HISTORY_STEPS, Scene};
//!
//! let history = (0..HISTORY_STEPS)
//!     .map(|i| AgentState { x: i as f32, vx: 10.0, valid: true, ..Default::default() })
//!     .collect();
//! let agent = Agent { track_id: 7, agent_type: AgentType::Vehicle, predict: true, history };
//! let scene = Scene { agents: vec![agent], ..Default::default() };
//! let mut out = Vec::new();
//! KinematicPredictor::new().predict(&scene, &mut out).unwrap();
//! assert_eq!(out.len(), 1);
//! assert!((out[0].probs.iter().sum::<f32>() - 1.0).abs() < 1e-4);
//! ```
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
