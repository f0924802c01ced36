//! Replays the committed fuzz corpus and the crashes found (`fuzz/corpus/<target>/`,
//! `fuzz/regressions/<target>/`) through the checks of the fuzz targets, on stable.

use std::path::Path;

fn replay(target: &str, check: fn(&[u8])) -> usize {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    lamp_shared::fuzzing::replay_corpus(&fuzz, target, check)
        .unwrap_or_else(|e| panic!("replaying {target}: {e}"))
}

#[test]
fn the_validator_corpus_and_regressions_pass() {
    let bytes = replay("validate_bytes", lamp_shared::fuzzing::check_snapshot_bytes);
    let patches = replay(
        "validate_mutations",
        lamp_shared::fuzzing::check_patched_snapshot,
    );
    assert!(
        bytes > 0 && patches > 0,
        "no corpus found ({bytes}, {patches})"
    );
}
