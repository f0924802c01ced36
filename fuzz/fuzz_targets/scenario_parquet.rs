//! Bytes as an AV2 scenario parquet file: the reader must never panic or overflow, and
//! a scenario it accepts must hold its bounds, become scenes and write back identical
//! (`lamp_sim::fuzzing`).
//!
//! The parquet crate asserts (panics) on some malformed files where it should return an
//! error; lamp-sim's reader catches those panics and reports
//! `ReadScenarioError::Decoder`. libFuzzer's panic hook aborts on every panic, caught or
//! not, so the hook is wrapped: a panic raised inside the parquet crate unwinds to the
//! reader's catch (and becomes its error), every other panic aborts as a crash.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(
    init: {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let in_parquet = info
                .location()
                .is_some_and(|l| l.file().contains("/parquet-"));
            if !in_parquet {
                previous(info);
            }
        }));
    },
    |data: &[u8]| {
        lamp_sim::fuzzing::check_scenario_parquet(data);
    }
);
