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

#[test]
fn bench_ipc_json_has_the_round_trip_the_baseline_and_the_floors() {
    let out = lampd()
        .args([
            "bench",
            "ipc",
            "--json",
            "--iterations",
            "200",
            "--warmup",
            "20",
        ])
        .env_remove("LAMP_CONFIG")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in ["p50_us", "p99_us", "baseline_p50_us", "ratio_p50"] {
        let v = report[key].as_f64();
        assert!(v.is_some_and(|v| v > 0.0), "{key}: {report}");
    }
    for floor in ["wake_floor", "validate_hot"] {
        assert!(
            report[floor]["p50_us"].as_f64().is_some_and(|v| v > 0.0),
            "{floor}: {report}"
        );
        assert!(
            report[floor]["count"].as_u64().is_some_and(|n| n >= 200),
            "{floor}: {report}"
        );
    }
    // Every measured round trip of both modes and the baseline.
    for mode in ["event", "busy_poll", "baseline"] {
        let rt = if mode == "baseline" {
            &report[mode]
        } else {
            &report[mode]["round_trip"]
        };
        assert_eq!(rt["count"].as_u64(), Some(200), "{mode}: {report}");
    }
    check_build(&report, &out.stderr);
}

/// The report says which profile the binary was built with (the test build: the dev
/// profile), and stderr warns exactly when it is not optimised.
fn check_build(report: &serde_json::Value, stderr: &[u8]) {
    let build = &report["build"];
    assert_eq!(
        build["debug_assertions"].as_bool(),
        Some(cfg!(debug_assertions)),
        "{report}"
    );
    let level = build["opt_level"].as_str().unwrap_or_default().to_string();
    assert!(
        ["0", "1", "2", "3", "s", "z"].contains(&level.as_str()),
        "{report}"
    );
    let optimised = build["optimised"].as_bool().unwrap();
    assert_eq!(optimised, level == "2" || level == "3");
    let warned = String::from_utf8_lossy(stderr).contains("built without optimisation");
    assert_eq!(warned, !optimised, "{}", String::from_utf8_lossy(stderr));
}

#[test]
fn bench_infer_json_splits_the_scene_into_shared_and_per_target_parts() {
    let out = lampd()
        .args([
            "bench",
            "infer",
            "--json",
            "--targets",
            "1,4",
            "--iterations",
            "3",
            "--warmup",
            "1",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    check_build(&report, &out.stderr);
    assert!(report["matmul_gflops"].as_f64().is_some_and(|v| v > 0.0));
    // The matmul the forward pass is compared with: the mean of before and after.
    let before = report["matmul_before_gflops"].as_f64().unwrap_or(f64::NAN);
    let after = report["matmul_after_gflops"].as_f64().unwrap_or(f64::NAN);
    assert!(before > 0.0 && after > 0.0, "{report}");
    assert!(
        (report["matmul_gflops"].as_f64().unwrap() - (before + after) / 2.0).abs() < 1e-9,
        "{report}"
    );
    let rows = report["targets"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{report}");
    for row in rows {
        let get = |key: &str| row[key].as_f64().unwrap_or(f64::NAN);
        let n = get("n");
        // Shared and per-target parts add up to the p50 scene.
        let whole = get("shared_ms") + n * get("per_target_ms");
        assert!(
            (whole - get("p50_ms")).abs() < 1e-6 * get("p50_ms"),
            "{row}"
        );
        assert!(
            (get("marginal_share") * get("p50_ms") - get("marginal_ms")).abs() < 1e-9,
            "{row}"
        );
        let forward = row["stages"]["forward_ms"].as_f64().unwrap();
        assert!(forward > 0.0 && forward <= get("p50_ms"), "{row}");
        let share = get("forward_gflops") / report["matmul_gflops"].as_f64().unwrap();
        assert!((get("forward_matmul_share") - share).abs() < 1e-9, "{row}");
    }
}

#[test]
fn a_checkpoint_with_nan_weights_is_refused_at_start_naming_the_parameter() {
    let dir = tempfile::tempdir().unwrap();
    // The shipped lamp-s with its last 64 KiB of weights overwritten by NaN (0xff bytes).
    let mut bytes = lamp_model::checkpoint::default_checkpoint_bytes().to_vec();
    let end = bytes.len() - 16;
    bytes[end - 65_536..end].fill(0xff);
    let checkpoint = dir.path().join("nan.bpk");
    std::fs::write(&checkpoint, &bytes).unwrap();
    let config = dir.path().join("lampd.toml");
    std::fs::write(
        &config,
        format!(
            "[ipc]\nnamespace = \"nan-checkpoint-{}\"\n[predictor]\nname = \"lamp\"\nmodel = {:?}\n",
            std::process::id(),
            checkpoint.display().to_string()
        ),
    )
    .unwrap();
    let mut child = lampd()
        .arg("serve")
        .arg("--config")
        .arg(&config)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Were the checkpoint taken, lampd would serve until stopped: give it a minute.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while child.try_wait().unwrap().is_none() {
        if std::time::Instant::now() > deadline {
            child.kill().unwrap();
            panic!("lampd still serving a NaN checkpoint after 60 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    assert!(!out.status.success(), "lampd exited 0 on a NaN checkpoint");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("nan.bpk") && err.contains("NaN or infinite") && err.contains("weight"),
        "{err}"
    );
}
