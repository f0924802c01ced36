//! End to end: `lampd plot scene` on the real Argoverse 2 sample, through the binary.

use std::path::PathBuf;
use std::process::Command;

/// The real AV2 forecasting sample, or `None` (with a message) when it is missing.
fn av2_sample() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/av2/forecasting");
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

/// Width and height from a PNG file's header, or `None` when it is not a PNG.
fn png_size(bytes: &[u8]) -> Option<(u32, u32)> {
    const SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
    if bytes.len() < 24 || bytes[..8] != SIGNATURE || &bytes[12..16] != b"IHDR" {
        return None;
    }
    let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    Some((be(&bytes[16..20]), be(&bytes[20..24])))
}

/// Both target rules draw a panel per predictor; the full tracks draw more (the parked
/// and unscored cars' futures and modes), so the pictures differ.
#[test]
fn plot_scene_draws_the_benchmarks_agents_or_every_full_track() {
    let Some(data) = av2_sample() else { return };
    let dir = tempfile::tempdir().unwrap();
    let draw = |targets: &str| -> Vec<u8> {
        let out = dir.path().join(format!("{targets}.png"));
        let run = Command::new(env!("CARGO_BIN_EXE_lampd"))
            .args([
                "plot",
                "scene",
                "--predictor",
                "kinematic",
                "--predictor",
                "lane",
            ])
            .args(["--size", "300", "--targets", targets, "--data"])
            .arg(&data)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "lampd plot scene failed: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        std::fs::read(&out).unwrap()
    };
    let scored = draw("scored");
    let full = draw("full-tracks");
    // One row of two 300-pixel panels.
    assert_eq!(png_size(&scored), Some((600, 300)));
    assert_eq!(png_size(&full), Some((600, 300)));
    assert_ne!(scored, full);
    // A rule it does not know is refused.
    let refused = Command::new(env!("CARGO_BIN_EXE_lampd"))
        .args([
            "plot",
            "scene",
            "--predictor",
            "lane",
            "--targets",
            "everyone",
            "--data",
        ])
        .arg(&data)
        .arg("--out")
        .arg(dir.path().join("no.png"))
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(!dir.path().join("no.png").exists());
}
