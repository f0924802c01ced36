//! Random bytes as a `SceneSnapshot`: the stream and the request validator must never
//! panic, and what they accept must hold the rules of `lamp_shared::validate`.
#![no_main]

use lamp_shared::fuzzing::check_snapshot_bytes;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    check_snapshot_bytes(data);
});
