//! The check behind the `cargo fuzz` target `scenario_parquet` of `fuzz/` (libFuzzer,
//! nightly), kept here so that an ordinary `cargo test` on stable replays the committed
//! corpus and every crash found (`sim/tests/fuzz_corpus.rs`).

use crate::av2_parquet::{MAX_SCENARIO_TIME_NS, ReadScenarioError, ScenarioBounds, ScenarioWriter};
use crate::scenario::{NOW_STEP, Targets};
use std::path::Path;

/// Reads `data` as a scenario parquet file: it must give a scenario or an error, never
/// a panic; a scenario must hold the reader's bounds, turn into a scene (or a typed
/// error) at a few steps, give its ground truth, and write back so that it reads back
/// identical.
pub fn check_scenario_parquet(data: &[u8]) {
    let bounds = ScenarioBounds::default();
    let name = Path::new("<fuzz>");
    let scenario = match bounds.read_bytes(name, bytes::Bytes::copy_from_slice(data)) {
        Ok(s) => s,
        Err(e) => {
            // Every error names the file.
            assert!(e.to_string().contains("<fuzz>"), "{e}");
            return;
        }
    };
    assert!(scenario.tracks.len() <= bounds.max_tracks);
    assert!(scenario.num_timestamps <= bounds.max_steps);
    assert!((0..=MAX_SCENARIO_TIME_NS).contains(&scenario.start_timestamp));
    assert!(scenario.end_timestamp >= scenario.start_timestamp);
    assert!(scenario.end_timestamp - scenario.start_timestamp <= bounds.max_span_ns);
    let rows: usize = scenario.tracks.iter().map(|t| t.object_states.len()).sum();
    assert!(rows <= bounds.max_rows);
    for track in &scenario.tracks {
        assert!(
            track
                .object_states
                .windows(2)
                .all(|w| w[0].timestep < w[1].timestep),
            "track {} steps not strictly increasing",
            track.track_id
        );
        assert!(
            track
                .object_states
                .iter()
                .all(|s| s.timestep < scenario.num_timestamps)
        );
    }
    let last = scenario.num_timestamps.saturating_sub(1);
    for now in [0, NOW_STEP.min(last), last] {
        let _ = scenario.timestamp_ns(now);
        for targets in [Targets::Scored, Targets::FullTracks] {
            if let Ok(scene) = scenario.to_scene_for(now, 1, targets) {
                assert!(scene.agents.len() <= lamp_shared::MAX_AGENTS);
            }
            // At most one future per track.
            let futures = scenario.ground_truth_for(now, targets);
            assert!(futures.len() <= scenario.tracks.len());
        }
    }
    // What was read writes back and reads back the same (NaN compared by bits).
    let mut writer = ScenarioWriter::new();
    let Ok(written) = writer.encode(&scenario, name) else {
        return;
    };
    let again = match bounds.read_bytes(name, bytes::Bytes::copy_from_slice(written)) {
        Ok(s) => s,
        Err(ReadScenarioError::TooLarge { .. }) => return,
        Err(e) => panic!("a scenario written back does not read back: {e}"),
    };
    assert_eq!(format!("{again:?}"), format!("{scenario:?}"));
}
