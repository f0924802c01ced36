//! lamp-shared: the wire contract between perception, `lampd` and planning.
//!
//! - [`wire`]: the shared-memory message types [`SceneSnapshot`] (about 150 KB),
//!   [`PredictionSet`] (about 370 KB) and [`DaemonStatus`], `#[repr(C)]` and
//!   `ZeroCopySend` with versioned type names (`lamp.scene.v2`, ...), and the wire codes
//!   [`SceneStatus`], [`AgentStatus`], [`AgentType`].
//! - [`service`]: the service names under a configurable namespace ([`ServiceNames`]) and
//!   the cross-process clock [`monotonic_ns`].
//! - [`validate`](mod@validate): a snapshot (in shared memory: each field read once through raw
//!   pointers, [`Validator::validate_shared`]) into a checked [`Scene`] plus per-target statuses,
//!   or a precise [`SceneError`]; no byte pattern panics it.
//! - [`scene`]: the checked plain types every crate past validation works with: the
//!   model, the baselines, the metrics and the simulator. [`limits`]: the capacities.
//! - [`plain`]: zeroed heap values and byte views of the wire types.
//! - [`fuzzing`]: the checks of the `cargo fuzz` targets in `fuzz/`, replayed on stable
//!   over the committed corpus by `cargo test`.
//!
//! ```
//! use lamp_shared::{SceneSnapshot, ServiceNames, validate, zeroed_box};
//!
//! let names = ServiceNames::new("lamp").unwrap();
//! assert_eq!(names.scene, "lamp/scene");
//!
//! // A snapshot on the heap (never on the stack: it is about 150 KB).
//! let mut snap = zeroed_box::<SceneSnapshot>();
//! snap.header.sequence = 1;
//! snap.header.capture_time_ns = 1_000;
//! snap.header.agent_count = 1;
//! snap.agents[0].track_id = 42;
//! snap.agents[0].predict = 1;
//! snap.agents[0].history[49].valid = 1;
//! let checked = validate(&snap).unwrap();
//! assert_eq!(checked.scene.agents[0].track_id, 42);
//! assert_eq!(checked.targets.len(), 1);
//! ```
#![warn(missing_docs)]

pub mod fuzzing;
pub mod limits;
pub mod plain;
pub mod report;
pub mod scene;
pub mod service;
pub mod validate;
pub mod wire;

pub use limits::*;
pub use plain::{Plain, bytes, bytes_mut, zeroed_box};
pub use report::{error_report, exit_code};
pub use scene::*;
pub use service::{DEFAULT_NAMESPACE, NamespaceError, ServiceNames, monotonic_ns};
pub use validate::{
    DEFAULT_MAX_CAPTURE_LEAD_NS, Histories, MAX_TIME_SOURCES, SceneError, StreamStamp, TargetSlot,
    Validated, ValidationLimits, Validator, validate,
};
pub use wire::*;
