//! End to end: `lampd eval` on the real Argoverse 2 sample (one scenario with its map),
//! through the binary, checking the JSON of the table and of the dumped predictions; and
//! `lampd plot scene` on the same sample.

use std::ffi::OsStr;
use std::path::PathBuf;
use std::process::Command;

mod common;

use common::{lampd_eval, number, shared_data};

/// The real AV2 forecasting sample, or `None` (with a message) when it is missing.
fn av2_sample() -> Option<PathBuf> {
    shared_data("av2/forecasting")
}

#[test]
fn eval_on_the_real_sample_writes_the_table_and_the_predictions() {
    let Some(data) = av2_sample() else { return };
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("table.json");
    let dump = dir.path().join("predictions.json");
    let predictors = ["kinematic", "lane"];
    let mut args: Vec<&OsStr> = vec![OsStr::new("--data"), data.as_os_str()];
    for p in predictors {
        args.extend([OsStr::new("--predictor"), OsStr::new(p)]);
    }
    args.extend([
        OsStr::new("--json"),
        json.as_os_str(),
        OsStr::new("--dump-predictions"),
        dump.as_os_str(),
    ]);
    let stdout = lampd_eval(args);
    // The markdown table has the paper's columns and a row per predictor and subset.
    assert!(stdout.contains(
        "| predictor | subset | count | b-minADE6 | b-minFDE6 | minADE6 | minFDE6 | DAC | FR | APD6 | FPD6 | DwF | MR |"
    ));
    for p in predictors {
        assert!(stdout.contains(&format!("| {p} | vehicles |")), "{stdout}");
        assert!(stdout.contains(&format!("| {p} | all |")), "{stdout}");
    }

    let table: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(table["dataset"].is_string());
    let all_rows = table["rows"].as_array().unwrap();
    let (rows, bucket_rows): (Vec<&serde_json::Value>, Vec<&serde_json::Value>) =
        all_rows.iter().partition(|r| r.get("bucket").is_none());
    assert_eq!(rows.len(), 2 * predictors.len());
    // The split by future travel: per predictor and subset, the four bands hold every
    // scored agent once (each has a valid future, so a travel); the split by type too.
    for p in predictors {
        for subset in ["vehicles", "all"] {
            let whole = rows
                .iter()
                .find(|r| r["predictor"] == *p && r["subset"] == subset)
                .unwrap()["count"]
                .as_u64()
                .unwrap();
            let of = |prefix: &str| -> u64 {
                bucket_rows
                    .iter()
                    .filter(|r| {
                        r["predictor"] == *p
                            && r["subset"] == subset
                            && r["bucket"].as_str().unwrap().starts_with(prefix)
                    })
                    .map(|r| r["count"].as_u64().unwrap())
                    .sum()
            };
            assert_eq!(of("travel "), whole, "{p} {subset}");
            if subset == "all" {
                assert_eq!(of("type "), whole, "{p} {subset}");
            }
        }
    }
    assert!(
        stdout.contains("| predictor | subset | bucket | count |"),
        "{stdout}"
    );
    let mut all_count = None;
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row["predictor"], predictors[i / 2]);
        assert_eq!(row["subset"], if i % 2 == 0 { "vehicles" } else { "all" });
        let count = row["count"].as_u64().unwrap();
        assert!(count >= 1, "no scored agent in {row}");
        if i % 2 == 1 {
            // Every predictor scores the same agents.
            assert_eq!(*all_count.get_or_insert(count), count);
        }
        for key in [
            "b_minADE6",
            "b_minFDE6",
            "minADE6",
            "minFDE6",
            "APD6",
            "FPD6",
            "DwF",
        ] {
            let v = number(row, key);
            assert!(v.is_finite() && v >= 0.0, "{key} = {v}");
        }
        for key in ["MR", "DAC", "FR"] {
            let v = number(row, key);
            assert!((0.0..=1.0).contains(&v), "{key} = {v}");
        }
        // Definitions: brier adds (1 - p)^2 in [0, 1]; FR implies DAC; ADE <= FDE is not
        // guaranteed, but minADE6 is below the largest FDE seen (100 m on 6 s is plenty).
        let gap = number(row, "b_minFDE6") - number(row, "minFDE6");
        assert!((0.0..=1.0 + 1e-9).contains(&gap), "brier term {gap}");
        assert!(number(row, "FR") <= number(row, "DAC") + 1e-12);
        assert!(number(row, "minADE6") < 100.0);
        // Every mode is feasible or fails one rule first: the shares sum to 1 with FR,
        // and outside-the-area failures are exactly what DAC misses.
        let failures = &row["fr_failures"];
        let shares: f64 = [
            "outside_drivable_area",
            "start_lane_unreachable",
            "off_lane",
            "disconnected",
            "against_direction",
        ]
        .iter()
        .map(|k| number(failures, k))
        .sum();
        assert!(
            (shares + number(row, "FR") - 1.0).abs() < 1e-9,
            "{failures}"
        );
        let outside = number(failures, "outside_drivable_area");
        assert!(
            (outside - (1.0 - number(row, "DAC"))).abs() < 1e-9,
            "{failures}"
        );
    }
    assert!(
        stdout.contains("| predictor | subset | FR | outside drivable area |"),
        "{stdout}"
    );

    // The paired comparison: lane against kinematic (the first named) over the agents
    // both scored, which here are all of them, so its ratio is that of the two rows (of
    // the whole subset, or of the band of travel the pair names).
    let paired = table["paired"].as_array().unwrap();
    assert!(!paired.is_empty(), "{table}");
    assert!(paired.iter().any(|p| p.get("bucket").is_some()), "{table}");
    for pair in paired {
        assert_eq!(pair["predictor"], "lane");
        assert_eq!(pair["baseline"], "kinematic");
        let subset = pair["subset"].as_str().unwrap();
        let bucket = pair.get("bucket");
        if bucket.is_some() {
            assert_eq!(subset, "vehicles", "{pair}");
        }
        let row = |p: &str| {
            all_rows
                .iter()
                .find(|r| r["predictor"] == p && r["subset"] == subset && r.get("bucket") == bucket)
                .unwrap()
        };
        assert_eq!(pair["agents"].as_u64(), row("lane")["count"].as_u64());
        let ratio = &pair["min_fde_ratio"];
        let expected = number(row("lane"), "minFDE6") / number(row("kinematic"), "minFDE6");
        assert!(
            (number(ratio, "estimate") - expected).abs() < 1e-9,
            "{pair}"
        );
        assert!(number(ratio, "low") <= number(ratio, "estimate"), "{pair}");
        assert!(number(ratio, "estimate") <= number(ratio, "high"), "{pair}");
        let fr = &pair["fr_difference"];
        let expected = number(row("lane"), "FR") - number(row("kinematic"), "FR");
        assert!((number(fr, "estimate") - expected).abs() < 1e-9, "{pair}");
    }
    assert!(
        stdout.contains("| predictor | against | subset | bucket | agents | minFDE6 ratio |"),
        "{stdout}"
    );

    // The dump: one entry per predictor and scored agent, world frame.
    let dumped: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&dump).unwrap()).unwrap();
    let entries = dumped["scenarios"].as_array().unwrap();
    assert_eq!(
        entries.len() as u64,
        all_count.unwrap() * predictors.len() as u64
    );
    for e in entries {
        assert_eq!(
            e["scenario_id"].as_str().unwrap(),
            "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
        );
        assert!(e["track_id"].is_string());
        let modes = e["modes"].as_array().unwrap();
        assert_eq!(modes.len(), 6);
        for m in modes {
            let m = m.as_array().unwrap();
            assert_eq!(m.len(), 60);
            assert_eq!(m[0].as_array().unwrap().len(), 2);
        }
        let probs: Vec<f64> = e["probs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p.as_f64().unwrap())
            .collect();
        assert_eq!(probs.len(), 6);
        assert!((probs.iter().sum::<f64>() - 1.0).abs() < 1e-4);
        assert_eq!(e["gt"].as_array().unwrap().len(), 60);
    }
}

/// `--predictor ground-truth`: the real future scored as all six modes. Its errors are
/// zero where the future is whole, it scores the same agents as a predictor, and its DAC
/// and FR are the recorded traffic's own on the map.
#[test]
fn the_ground_truth_row_scores_the_real_future_itself() {
    let Some(data) = av2_sample() else { return };
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("table.json");
    let stdout = lampd_eval([
        OsStr::new("--predictor"),
        OsStr::new("ground-truth"),
        OsStr::new("--predictor"),
        OsStr::new("lane"),
        OsStr::new("--data"),
        data.as_os_str(),
        OsStr::new("--json"),
        json.as_os_str(),
    ]);
    assert!(stdout.contains("| ground-truth | vehicles |"), "{stdout}");
    let table: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let row = |predictor: &str, subset: &str| {
        table["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| {
                r["predictor"] == predictor && r["subset"] == subset && r.get("bucket").is_none()
            })
            .unwrap_or_else(|| panic!("no {predictor} {subset} row"))
            .clone()
    };
    let truth = row("ground-truth", "all");
    assert_eq!(truth["count"], row("lane", "all")["count"]);
    // Scored agents of AV2 are observed over the whole future: no error at all.
    assert!(number(&truth, "minFDE6") < 1e-6, "{truth}");
    assert!(number(&truth, "minADE6") < 1e-6, "{truth}");
    assert_eq!(number(&truth, "MR"), 0.0);
    // Six copies of one path: no spread.
    assert!(number(&truth, "FPD6") < 1e-6, "{truth}");
    for key in ["DAC", "FR"] {
        let v = number(&truth, key);
        assert!((0.0..=1.0).contains(&v), "{key} = {v}");
    }
    // Real vehicles on a real AV2 map drive in its drivable area.
    assert!(number(&row("ground-truth", "vehicles"), "DAC") > 0.5);
}

/// `--targets full-tracks`: the benchmark's agents keep their figures, and every other
/// road user tracked through the whole future (parked and far-off cars) is scored too.
#[test]
fn full_tracks_score_every_fully_observed_road_user_besides_the_scored_ones() {
    let Some(data) = av2_sample() else { return };
    let dir = tempfile::tempdir().unwrap();
    let run = |targets: &str| -> (serde_json::Value, Vec<serde_json::Value>) {
        let json = dir.path().join(format!("{targets}.json"));
        let dump = dir.path().join(format!("{targets}-predictions.json"));
        let stdout = lampd_eval([
            OsStr::new("--predictor"),
            OsStr::new("kinematic"),
            OsStr::new("--predictor"),
            OsStr::new("lane"),
            OsStr::new("--targets"),
            OsStr::new(targets),
            OsStr::new("--data"),
            data.as_os_str(),
            OsStr::new("--json"),
            json.as_os_str(),
            OsStr::new("--dump-predictions"),
            dump.as_os_str(),
        ]);
        assert!(
            stdout.contains(&format!("agents scored: {targets}")),
            "{stdout}"
        );
        let table: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(table["targets"], targets);
        let dumped: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&dump).unwrap()).unwrap();
        (table, dumped["scenarios"].as_array().unwrap().clone())
    };
    let (scored_table, scored) = run("scored");
    let (full_table, full) = run("full-tracks");
    let count = |table: &serde_json::Value| {
        table["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["predictor"] == "lane" && r["subset"] == "all" && r.get("bucket").is_none())
            .unwrap()["count"]
            .as_u64()
            .unwrap()
    };
    assert!(count(&full_table) > count(&scored_table));
    assert!(scored.iter().all(|e| e["scored"] == true));
    let added: Vec<&serde_json::Value> = full.iter().filter(|e| e["scored"] == false).collect();
    assert!(!added.is_empty());
    // Every added agent has its whole future.
    for e in &added {
        assert!(
            e["gt"].as_array().unwrap().iter().all(|p| !p.is_null()),
            "{e}"
        );
    }
    // The benchmark's agents are predicted and scored as before.
    let benchmark: Vec<&serde_json::Value> = full.iter().filter(|e| e["scored"] == true).collect();
    assert_eq!(benchmark.len(), scored.len());
    for e in &scored {
        assert!(benchmark.contains(&e), "{e} changed with more targets");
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

/// `--predictor lamp@CHECKPOINT@MODEL_CONFIG` is that checkpoint served with that config,
/// beside the other predictors of the run: the embedded lamp-scene, named so, gives the
/// rows of `--predictor lamp-scene` exactly, and the paired table compares the two (a
/// ratio of 1). A predictor given twice is refused.
#[test]
fn a_predictor_with_its_own_checkpoint_and_config_compares_in_the_same_run() {
    let Some(data) = av2_sample() else { return };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let own = format!(
        "lamp@{}@{}",
        root.join("model/checkpoints/lamp-scene.bpk").display(),
        root.join("configs/lamp-scene.toml").display()
    );
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("table.json");
    let args: Vec<&OsStr> = vec![
        OsStr::new("--data"),
        data.as_os_str(),
        OsStr::new("--targets"),
        OsStr::new("full-tracks"),
        OsStr::new("--predictor"),
        OsStr::new("lamp-scene"),
        OsStr::new("--predictor"),
        OsStr::new(&own),
        OsStr::new("--predictor"),
        OsStr::new("lamp"),
        OsStr::new("--json"),
        json.as_os_str(),
    ];
    lampd_eval(args);
    let table: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let row = |predictor: &str| {
        table["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| {
                r["predictor"] == predictor && r["subset"] == "all" && r.get("bucket").is_none()
            })
            .unwrap_or_else(|| panic!("no row of {predictor}: {table}"))
            .clone()
    };
    let (scene, named, lamp_s) = (row("lamp-scene"), row(&own), row("lamp"));
    for key in ["count", "minADE6", "minFDE6", "DAC", "FR", "DwF"] {
        assert_eq!(number(&scene, key), number(&named, key), "{key}");
    }
    assert_ne!(number(&scene, "minADE6"), number(&lamp_s, "minADE6"));
    let paired = table["paired"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["predictor"] == own.as_str() && r["subset"] == "all")
        .unwrap_or_else(|| panic!("no paired row of {own}: {table}"))
        .clone();
    assert_eq!(paired["baseline"], "lamp-scene");
    assert_eq!(
        number(&paired["min_fde_ratio"], "estimate"),
        1.0,
        "{paired}"
    );

    let out = Command::new(env!("CARGO_BIN_EXE_lampd"))
        .args(["eval", "--no-progress", "--data"])
        .arg(&data)
        .args(["--predictor", "lane", "--predictor", "lane"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("given twice"));
}
