//! Replays the committed fuzz corpus and the crashes found (`fuzz/corpus/<target>/`,
//! `fuzz/regressions/<target>/`) through the check of the fuzz target, on stable.

use std::path::Path;

fn replay(target: &str, check: fn(&[u8])) -> usize {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    lamp_shared::fuzzing::replay_corpus(&fuzz, target, check)
        .unwrap_or_else(|e| panic!("replaying {target}: {e}"))
}

#[test]
fn the_map_json_corpus_and_regressions_pass() {
    let n = replay("map_json", lamp_map::fuzzing::check_map_json);
    assert!(n > 0, "no corpus found");
}
