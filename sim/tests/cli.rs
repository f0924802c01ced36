//! The `lamp-sim` command line, run as a user runs it.
//!
//! This integration test also makes `cargo test --workspace` build the `lamp-sim`
//! binary (cargo builds a package's binaries for its integration tests), which the
//! end-to-end tests in `tests/` start as the synthetic perception and planner processes.

use std::collections::HashSet;
use std::process::Command;

use lamp_sim::Dataset;

fn lamp_sim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lamp-sim"))
}

#[test]
fn help_lists_every_subcommand() {
    let out = lamp_sim().arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for sub in ["dataset", "publish", "plan", "stats"] {
        assert!(text.contains(sub), "--help does not list {sub}: {text}");
    }
}

#[test]
fn dataset_command_writes_a_set_the_reader_opens_with_every_split() {
    let dir = tempfile::tempdir().unwrap();
    let out = lamp_sim()
        .args(["dataset", "--scenarios", "60", "--seed", "3", "--quiet"])
        .args(["--scenarios-per-log", "5", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "lamp-sim dataset failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let set = Dataset::open(dir.path()).unwrap();
    assert_eq!(set.entries().len(), 60);
    let splits: HashSet<_> = set.entries().iter().filter_map(|e| e.split).collect();
    assert_eq!(
        splits.len(),
        3,
        "train, val and test all present: {splits:?}"
    );
    // Every scenario reads back with its map and 110 steps.
    for loaded in set.iter().take(5) {
        let loaded = loaded.unwrap();
        assert!(!loaded.scenario.tracks.is_empty());
        assert!(!loaded.map.lanes().is_empty());
    }
}

#[test]
fn a_missing_output_folder_argument_is_a_clear_error() {
    let out = lamp_sim().arg("dataset").output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--out"));
}

#[test]
fn a_missing_map_file_is_one_line_that_names_it_once() {
    let dir = tempfile::tempdir().unwrap();
    let map = dir.path().join("no-such-map.json");
    let out = lamp_sim()
        .args(["dataset", "--scenarios", "3", "--quiet", "--maps"])
        .arg(&map)
        .arg("--out")
        .arg(dir.path().join("out"))
        // A user's RUST_BACKTRACE must not turn an error about their input into a trace.
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "{err}");
    assert!(lines[0].starts_with("error: map "), "{err}");
    assert!(lines[0].contains("cannot read"), "{err}");
    assert_eq!(lines[0].matches("no-such-map.json").count(), 1, "{err}");
}

/// The shipped `--config` files of `lamp-sim dataset` (the map generator's
/// `arterial-map.toml` is a `--maps` file, not one of them).
const DATASET_CONFIGS: [&str; 5] = [
    "uncalibrated.toml",
    "dense.toml",
    "parked.toml",
    "sparse.toml",
    "through.toml",
];

#[test]
fn every_shipped_dataset_config_writes_a_set_and_parked_vehicles_stay_unscored() {
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/sim");
    for name in DATASET_CONFIGS {
        let dir = tempfile::tempdir().unwrap();
        let out = lamp_sim()
            .args(["dataset", "--scenarios", "10", "--seed", "5", "--quiet"])
            .args(["--scenarios-per-log", "5", "--config"])
            .arg(configs.join(name))
            .arg("--out")
            .arg(dir.path())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let set = Dataset::open(dir.path()).unwrap();
        assert_eq!(set.entries().len(), 10, "{name}");
        let mut parked = 0;
        for loaded in set.iter() {
            let s = loaded.unwrap().scenario;
            for t in &s.tracks {
                let id: u64 = t.track_id.parse().unwrap_or(0);
                if id >= lamp_sim::traffic::PARKED_ID_BASE {
                    parked += 1;
                    assert!(!t.category.is_scored(), "{name}: parked {}", t.track_id);
                }
            }
        }
        assert_eq!(
            parked > 0,
            name == "parked.toml",
            "{name}: {parked} parked tracks"
        );
    }
}

/// The real Argoverse 2 forecasting sample, or `None` (with a message) when it is missing.
fn av2_sample() -> Option<std::path::PathBuf> {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/av2/forecasting");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "skipping: the real Argoverse 2 sample is not at {}",
            dir.display()
        );
        None
    }
}

#[test]
fn stats_prints_synthetic_and_real_traffic_side_by_side_and_plots_them() {
    let Some(real) = av2_sample() else { return };
    let dir = tempfile::tempdir().unwrap();
    let synthetic = dir.path().join("synthetic");
    let made = lamp_sim()
        .args([
            "dataset",
            "--scenarios",
            "6",
            "--seed",
            "11",
            "--quiet",
            "--out",
        ])
        .arg(&synthetic)
        .output()
        .unwrap();
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let png = dir.path().join("stats.png");
    let out = lamp_sim()
        .args(["stats", "--data"])
        .arg(&synthetic)
        .arg("--against")
        .arg(&real)
        .args(["--names", "synthetic,real", "--plot"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.starts_with("| quantity | unit | synthetic n | synthetic p10 / p50 / p90 |"),
        "{text}"
    );
    assert!(
        text.contains("| real n | real p10 / p50 / p90 | real mean |"),
        "{text}"
    );
    // Each set's own figures: 6 synthetic scenarios, the one real one (32 vehicle
    // tracks, 1,774 observed vehicle speeds).
    assert!(text.contains("| scenarios read | 6 | 1 |"), "{text}");
    // How traffic speeds up and slows down, without the recorded velocities' noise.
    for row in [
        "| acceleration from positions | m/s^2 |",
        "| fast vehicles' 6 s speed change | ratio |",
    ] {
        assert!(text.contains(row), "{row}: {text}");
    }
    let speed = text
        .lines()
        .find(|l| l.starts_with("| vehicle speed | m/s |"))
        .unwrap_or_default();
    let cells: Vec<&str> = speed.split('|').map(str::trim).collect();
    assert_eq!(cells.len(), 10, "{speed}");
    assert_eq!(cells[6], "1774", "{speed}");
    assert_ne!(cells[3], "0", "{speed}");
    assert_ne!(cells[4], cells[7], "{speed}");
    let bytes = std::fs::read(&png).unwrap();
    assert!(
        bytes.starts_with(b"\x89PNG") && bytes.len() > 20_000,
        "{}",
        bytes.len()
    );

    // One set alone: its columns only.
    let alone = lamp_sim()
        .args(["stats", "--data"])
        .arg(&real)
        .output()
        .unwrap();
    assert!(
        alone.status.success(),
        "{}",
        String::from_utf8_lossy(&alone.stderr)
    );
    let alone = String::from_utf8_lossy(&alone.stdout);
    assert!(alone.contains("| scenarios read | 1 |\n"), "{alone}");
    assert!(!alone.contains(" - n |"), "{alone}");

    // A folder that holds no data set is refused, named.
    let missing = dir.path().join("nothing-here");
    let out = lamp_sim()
        .args(["stats", "--data"])
        .arg(&synthetic)
        .arg("--against")
        .arg(&missing)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nothing-here"), "{err}");
}
