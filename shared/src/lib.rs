//! lamp-shared: the wire contract between perception, `lampd` and planning.
//!
//! (Doc comment to be completed with the wire types: `SceneSnapshot`, `PredictionSet`,
//! `DaemonStatus`, validation and service names.)
//!
//! The plain, checked types in [`scene`] are what every crate past validation works
//! with: the model, the baselines, the metrics and the simulator.
#![warn(missing_docs)]

pub mod limits;
pub mod scene;

pub use limits::*;
pub use scene::*;
