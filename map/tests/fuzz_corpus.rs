//! Replays the committed fuzz corpus and the crashes found (`fuzz/corpus/<target>/`,
//! `fuzz/regressions/<target>/`) through the check of the fuzz target, on stable.

use std::path::Path;

fn replay(target: &str, check: fn(&[u8])) -> usize {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let mut replayed = 0;
    for dir in ["corpus", "regressions"] {
        let Ok(entries) = std::fs::read_dir(root.join(dir).join(target)) else {
            continue;
        };
        for entry in entries.flatten() {
            let data = std::fs::read(entry.path())
                .unwrap_or_else(|e| panic!("reading {}: {e}", entry.path().display()));
            check(&data);
            replayed += 1;
        }
    }
    replayed
}

#[test]
fn the_map_json_corpus_and_regressions_pass() {
    let n = replay("map_json", lamp_map::fuzzing::check_map_json);
    assert!(n > 0, "no corpus found");
}
