//! The checks behind the `cargo fuzz` targets of `fuzz/` (libFuzzer, nightly), kept here
//! so that an ordinary `cargo test` on stable replays the committed corpus and every
//! crash found as a regression input (`shared/tests/fuzz_corpus.rs`).
//!
//! Each check takes arbitrary bytes, validates the snapshot they make with the stream
//! and the request validators, with and without copying the histories, and panics
//! (what the fuzzer reports) when validation panics or breaks one of its rules.

use crate::limits::{HISTORY_STEPS, MAX_AGENTS};
use crate::plain::{bytes_mut, zeroed_box};
use crate::validate::{Histories, StreamStamp, Validated, ValidationLimits, Validator};
use crate::wire::{SceneSnapshot, WireState};

/// Validates `snapshot` every way and holds the result to validation's rules.
fn check(snapshot: &SceneSnapshot) {
    let limits = ValidationLimits::default();
    let mut stream = Validator::stream(limits);
    let mut requests = Validator::independent(limits);
    let mut out = Validated::default();
    // The stream validator's clock is taken from the snapshot's own publish time, so the
    // lead check sees every relation of capture time to clock.
    let stamp = StreamStamp {
        source: u128::from(snapshot.header.map_id),
        now_ns: snapshot.header.publish_time_ns,
    };
    for histories in [Histories::Copy, Histories::Skip] {
        let results = [
            stream.validate_stamped(snapshot, &mut out, histories, stamp),
            requests.validate_with(snapshot, &mut out, histories),
        ];
        for result in results {
            match result {
                Ok(()) => {
                    let n = snapshot.header.agent_count as usize;
                    assert!(n <= MAX_AGENTS, "accepted agent_count {n}");
                    let targets = snapshot.agents[..n]
                        .iter()
                        .filter(|a| a.predict != 0)
                        .count();
                    assert_eq!(out.targets.len(), targets, "one slot per target");
                    assert_eq!(out.header, snapshot.header, "the header echoed");
                    if histories == Histories::Copy {
                        assert_eq!(
                            out.scene.agents.len() + out.agents_rejected as usize,
                            n,
                            "every agent accepted or rejected"
                        );
                        for a in &out.scene.agents {
                            assert_eq!(a.history.len(), HISTORY_STEPS);
                            assert!(a.history.iter().any(|s| s.valid));
                            assert!(a.history.iter().all(|s| {
                                s.x.is_finite()
                                    && s.y.is_finite()
                                    && s.heading.is_finite()
                                    && s.vx.is_finite()
                                    && s.vy.is_finite()
                            }));
                        }
                    } else {
                        assert!(out.scene.agents.is_empty());
                    }
                }
                Err(e) => {
                    let _ = (e.status(), e.to_string());
                }
            }
        }
    }
}

/// Fuzz target `validate_bytes`: `data` as the first bytes of a snapshot (the rest
/// zero).
pub fn check_snapshot_bytes(data: &[u8]) {
    let mut snapshot = zeroed_box::<SceneSnapshot>();
    let bytes = bytes_mut(&mut *snapshot);
    let n = data.len().min(bytes.len());
    bytes[..n].copy_from_slice(&data[..n]);
    check(&snapshot);
}

/// A good snapshot of [`MAX_AGENTS`] straight-driving agents, every third a target.
fn good_snapshot() -> Box<SceneSnapshot> {
    let mut b = zeroed_box::<SceneSnapshot>();
    b.header.sequence = 7;
    b.header.capture_time_ns = 1_000_000_000;
    b.header.publish_time_ns = 1_000_000_000;
    b.header.agent_count = MAX_AGENTS as u32;
    for (i, a) in b.agents.iter_mut().enumerate() {
        a.track_id = 100 + i as u64;
        a.predict = u8::from(i.is_multiple_of(3));
        for (t, st) in a.history.iter_mut().enumerate() {
            *st = WireState {
                x: i as f32 * 4.0 + t as f32,
                y: i as f32,
                heading: 0.0,
                vx: 10.0,
                vy: 0.0,
                valid: 1,
                reserved: [0; 3],
            };
        }
    }
    b
}

/// Fuzz target `validate_mutations`: `data` read as patches of 4 bytes (a 24-bit
/// little-endian offset, taken modulo the snapshot's size, and the byte written there)
/// laid over a good snapshot of 128 agents.
pub fn check_patched_snapshot(data: &[u8]) {
    let mut snapshot = good_snapshot();
    let bytes = bytes_mut(&mut *snapshot);
    let size = bytes.len();
    for patch in data.chunks_exact(4) {
        let offset = u32::from_le_bytes([patch[0], patch[1], patch[2], 0]) as usize % size;
        bytes[offset] = patch[3];
    }
    check(&snapshot);
}

/// Runs `check` on every input of the fuzz target `target` under the fuzz folder `fuzz`
/// (its committed corpus, `corpus/<target>/`, and the crashes kept as regressions,
/// `regressions/<target>/`): how each crate's `cargo test` replays its targets on stable.
/// Returns how many inputs were replayed; a folder that does not exist holds none.
pub fn replay_corpus(
    fuzz: &std::path::Path,
    target: &str,
    check: fn(&[u8]),
) -> std::io::Result<usize> {
    let mut replayed = 0;
    for dir in ["corpus", "regressions"] {
        let Ok(entries) = std::fs::read_dir(fuzz.join(dir).join(target)) else {
            continue;
        };
        for entry in entries {
            let data = std::fs::read(entry?.path())?;
            check(&data);
            replayed += 1;
        }
    }
    Ok(replayed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_checks_take_any_length_of_input() {
        check_snapshot_bytes(&[]);
        check_snapshot_bytes(&[0xff; 64]);
        check_snapshot_bytes(&vec![0x41; core::mem::size_of::<SceneSnapshot>() + 10]);
        check_patched_snapshot(&[]);
        check_patched_snapshot(&[1, 2, 3, 4, 5, 6, 7]);
    }
}
