//! Bytes as an Argoverse 2 map JSON file: the loader must never panic, hang or
//! allocate without bound, and a graph it accepts must hold its bounds and answer the
//! queries the model and the metrics run (`lamp_map::fuzzing`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    lamp_map::fuzzing::check_map_json(data);
});
