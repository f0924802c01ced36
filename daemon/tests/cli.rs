//! The `lampd` command line. (This integration test also makes `cargo test --workspace`
//! build the `lampd` binary, which the end-to-end tests in `tests/` start.)

use std::process::Command;

fn lampd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lampd"))
}

#[test]
fn help_lists_the_subcommands() {
    let out = lampd().arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for sub in ["serve", "demo", "bench"] {
        assert!(text.contains(sub), "--help lacks {sub}: {text}");
    }
}

#[test]
fn a_missing_config_file_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.toml");
    let out = lampd()
        .arg("serve")
        .arg("--config")
        .arg(&missing)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nope.toml"), "{err}");
}

#[test]
fn a_bad_config_key_and_an_unknown_predictor_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, "[serve]\nthreads = 3\n").unwrap();
    let out = lampd()
        .arg("serve")
        .arg("--config")
        .arg(&path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("threads"));

    let out = lampd()
        .args(["serve", "--predictor", "oracle"])
        .env_remove("LAMP_CONFIG")
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("oracle"));
}
