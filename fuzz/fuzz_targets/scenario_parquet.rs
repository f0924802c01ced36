//! Bytes as an AV2 scenario parquet file: the reader must never panic or overflow, and
//! a scenario it accepts must hold its bounds, become scenes and write back identical
//! (`lamp_sim::fuzzing`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    lamp_sim::fuzzing::check_scenario_parquet(data);
});
