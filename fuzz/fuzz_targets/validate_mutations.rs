//! Patches of a good snapshot: the input is a list of (offset, byte) patches laid over
//! a snapshot of 128 plausible agents, so the fuzzer reaches the per-agent checks.
#![no_main]

use lamp_shared::fuzzing::check_patched_snapshot;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    check_patched_snapshot(data);
});
