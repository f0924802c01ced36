//! lamp-sim: Argoverse 2 scenarios, synthetic traffic, data sets, and the synthetic
//! perception and planner processes of soak and latency runs.
//!
//! - [`scenario`]: the [`Scenario`] type (AV2 semantics: tracks of object states over 110
//!   steps at 10 Hz, with focal, scored, unscored and fragment categories), its
//!   conversion to a checked [`lamp_shared::Scene`] at a "now" step, and the ground-truth
//!   future of its scored agents.
//! - [`av2_parquet`]: reader and writer of AV2 scenario parquet with exactly the real schema.
//! - [`dataset`]: data sets in the AV2 layout or LAMP's shared-map layout ([`Dataset`]).
//! - [`traffic`]: traffic on a lane graph (IDM car following, curve speeds, stops and
//!   yields, random routes at forks, lane changes, buses, cyclists, pedestrians).
//! - [`generate`]: scenarios cut from simulated logs, observed through a tracker model.
//! - [`stats`]: motion statistics of a data set (`lamp-sim stats`), to compare synthetic
//!   traffic with real recordings.
//! - [`replay`]: the scene stream of `lamp-sim publish` with its faults, and what
//!   `lamp-sim plan` expects of each answer.
//!
//! ```no_run
//! use std::path::Path;
//! use lamp_sim::{read_scenario, NOW_STEP};
//!
//! let scenario = read_scenario(Path::new("scenario_0a1e6f0a.parquet"))?;
//! let scene = scenario.to_scene(NOW_STEP, 0)?;
//! let futures = scenario.ground_truth(NOW_STEP);
//! println!("{} agents, {} scored", scene.agents.len(), futures.len());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![warn(missing_docs)]

pub mod av2_parquet;
pub mod dataset;
pub mod fuzzing;
pub mod generate;
mod ipc_args;
pub mod replay;
pub mod scenario;
pub mod stats;
pub mod synth_dataset;
pub mod traffic;

pub use av2_parquet::{
    ReadScenarioError, ScenarioBounds, ScenarioWriter, WriteScenarioError, read_scenario,
    scenario_schema, write_scenario,
};
pub use dataset::{
    Dataset, DatasetEntry, DatasetError, LoadedScenario, MANIFEST_FILE, Manifest, Split,
};
pub use generate::{LogInfo, ObservationConfig, ScenarioGenerator};
pub use ipc_args::IpcArgs;
pub use replay::{
    Expected, FaultPlan, Replay, ReplayConfig, ReplayError, ReplaySource, ScenePlan, StreamOrder,
};
pub use scenario::{
    GroundTruth, NOW_STEP, OBSERVED_STEPS, ObjectState, ObjectType, SCENARIO_STEPS, Scenario,
    SceneConversionError, Targets, Track, TrackCategory, track_id_to_u64,
};
pub use synth_dataset::{DatasetSpec, MapSource, WriteDatasetError, split_leaks, write_dataset};
pub use traffic::{Traffic, TrafficConfig, TrafficError, TrafficMap, TrueState};

#[cfg(test)]
pub(crate) mod test_data {
    use std::path::PathBuf;

    /// The real AV2 sample folder, or `None` (with a message) when it is missing.
    pub fn av2_dir() -> Option<PathBuf> {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/av2");
        if dir.is_dir() {
            Some(dir)
        } else {
            eprintln!(
                "skipping: the real Argoverse 2 sample is not at {}",
                dir.display()
            );
            None
        }
    }

    /// The real sample scenario parquet file.
    pub fn real_scenario_file() -> Option<PathBuf> {
        let dir = av2_dir()?.join("forecasting");
        let entry = std::fs::read_dir(&dir).ok()?.flatten().find(|e| {
            let name = e.file_name();
            let name = name.to_string_lossy();
            name.starts_with("scenario_") && name.ends_with(".parquet")
        });
        if entry.is_none() {
            eprintln!("skipping: no scenario parquet in {}", dir.display());
        }
        entry.map(|e| e.path())
    }
}
