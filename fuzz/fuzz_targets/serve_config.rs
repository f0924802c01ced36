//! Bytes as a `lampd serve` config file: parsing, laying it over the built-in defaults
//! and checking must never panic, and a config accepted holds every bound
//! (`lamp_daemon::config::fuzz_check_config`). The config module is compiled in from
//! the daemon's source, so the target builds without the model and burn.
#![no_main]

use libfuzzer_sys::fuzz_target;

#[allow(dead_code, missing_docs)]
#[path = "../../daemon/src/config.rs"]
mod config;

fuzz_target!(|data: &[u8]| {
    config::fuzz_check_config(data);
});
