//! Helpers shared by the integration tests that run `lampd eval` through the binary.

use std::ffi::OsStr;
use std::path::PathBuf;
use std::process::Command;

/// `<shared>/data/<relative>` beside the checkout, or `None` (with a message) when it is
/// missing: the real data sets are not part of the repository.
pub fn shared_data(relative: &str) -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data")
        .join(relative);
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: the real data set is not at {}", dir.display());
        None
    }
}

/// Runs `lampd eval` with `args`, checks that it succeeded, and returns what it printed.
pub fn lampd_eval<I, S>(args: I) -> String
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let out = Command::new(env!("CARGO_BIN_EXE_lampd"))
        .arg("eval")
        .arg("--no-progress")
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "lampd eval failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// The number `key` of a JSON row; panics, naming the row, when it is not one.
pub fn number(row: &serde_json::Value, key: &str) -> f64 {
    row[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} is not a number in {row}"))
}
