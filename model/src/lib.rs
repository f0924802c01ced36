//! lamp-model: the LAMP motion-forecasting model in burn (DESIGN.md section 6).
//!
//! - [`config::ModelConfig`]: every size and loss weight, read from `configs/*.toml`
//!   (`lamp-s`, the CPU serving default; `mtr-s`, the MTR-style baseline; `paper`).
//! - [`frame::AgentFrame`]: the one world-to-agent transform.
//! - [`features`]: a target's agents and map polylines as tensors with validity masks,
//!   from a checked [`lamp_shared::Scene`] and any [`features::MapContext`].
//! - [`model::LampModel`]: PointNet polyline encoders, transformer encoder, dense future
//!   head, NSVQ / VQ-VAE / FSQ motion primitives ([`primitives`]), intention queries and
//!   selector, refining decoder with a GMM head.
//! - [`loss`]: the stage-1 and stage-2 losses and the lane prior; [`nms`]: the one NMS.
//! - [`checkpoint`]: burnpack checkpoints, the built-in default, the model id.
//! - [`predictor::ScenePredictor`]: all targets of a scene in one forward pass, NMS, world
//!   frame, and lane following's modes mixed in at the config's `lane_following_weight`
//!   ([`nms::mix_modes`]); [`LampPredictor`]: it as lampd's `Predictor` on a lamp-map lane
//!   graph, with the lane-following or kinematic fallback for agents it cannot featurise.
//!
//! ```
//! use burn::prelude::*;
//! use lamp_model::config::ModelConfig;
//! use lamp_model::features::{batch_tensors, featurise_target, PolylineKind, PolylineMap};
//! use lamp_model::model::LampModel;
//! use lamp_shared::{Agent, AgentState, AgentType, Scene};
//!
//! let config = ModelConfig::lamp_s();
//! let device = Device::flex();
//! let model = LampModel::new(&config, &device);
//! let history = (0..50)
//!     .map(|t| AgentState { x: t as f32, y: 0.0, heading: 0.0, vx: 10.0, vy: 0.0, valid: true })
//!     .collect();
//! let scene = Scene {
//!     agents: vec![Agent { track_id: 7, agent_type: AgentType::Vehicle, predict: true, history }],
//!     ..Scene::default()
//! };
//! let map = PolylineMap {
//!     polylines: vec![(vec![[-50.0, 0.0], [150.0, 0.0]], PolylineKind::LaneCenterline)],
//! };
//! let features = featurise_target(&config, &scene, 0, &map).unwrap();
//! let out = model.forward(&batch_tensors(&config, &[features], &device));
//! let modes = out.final_modes().unwrap();
//! assert_eq!(modes[0].paths.len(), config.l);
//! ```
#![warn(missing_docs)]

pub mod basis;
pub mod checkpoint;
pub mod config;
mod fast_math;
pub mod features;
pub mod frame;
pub mod lane_graph;
pub mod loss;
pub mod model;
pub mod nms;
pub mod nn;
pub mod predictor;
pub mod primitives;
pub mod scene;
pub mod synthetic;
pub mod train;

pub use checkpoint::{CheckpointError, default_model, model_id};
pub use config::{Backbone, IntentionKind, ModelConfig, QuantizerKind};
pub use frame::AgentFrame;
pub use lane_graph::LampPredictor;
pub use model::LampModel;
