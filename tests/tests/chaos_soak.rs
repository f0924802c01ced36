//! `lampd soak` end to end, with `--chaos` and with several publishers: the real `lampd`,
//! `lamp-sim publish` (one or several) and two `lamp-sim plan` processes (build them
//! first: `cargo build -p lamp-daemon -p lamp-sim`), killed with SIGKILL at seeded random
//! moments and restarted, the publishers' fault flags on, in the test's own namespace. Every scene published must be
//! accounted for, each kind of restart survived at least once, and every answer the
//! planners read right. Nothing here depends on how fast the machine is: only counts are
//! asserted, never a time.

use std::time::Duration;

use lamp_tests::{Finished, Namespace, run_lampd};
use serde_json::Value;

/// `lampd soak` with `args`, 16 agents at 10 Hz on the kinematic predictor, sampled every
/// second, in `ns`: its output, once it has succeeded, and its JSON report.
fn soak(ns: &Namespace, args: &[&str], timeout: Duration) -> (Finished, Value) {
    let json = ns.root().join("soak.json");
    let json_arg = json.display().to_string();
    let mut all = args.to_vec();
    all.extend([
        "--agents",
        "16",
        "--rate",
        "10",
        "--predictor",
        "kinematic",
        "--sample-s",
        "1",
        "--json",
        &json_arg,
    ]);
    let out = run_lampd(ns, "soak", &all, timeout).unwrap();
    assert!(
        out.status.success(),
        "soak failed\n{}\n{}",
        out.stdout,
        out.stderr
    );
    let report = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    (out, report)
}

/// Every scene of a chaos soak's report is in exactly one row, none of them lost
/// unaccounted, no answer to an unknown scene nor two to one, the faults answered with
/// their codes, each kind of restart survived at least once, no planner error, and the
/// last daemon stopped cleanly.
fn assert_every_scene_accounted_for(out: &Finished, report: &Value) {
    let a = &report["accounting"];
    let n = |v: &Value| v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"));
    assert!(n(&a["published"]) > 0, "{}", out.stdout);
    assert_eq!(n(&a["lost_unaccounted"]), 0, "{}", out.stdout);
    assert_eq!(n(&a["answers_to_unknown_scenes"]), 0, "{}", out.stdout);
    assert_eq!(n(&a["duplicate_answers"]), 0, "{}", out.stdout);
    // Every scene is in exactly one row.
    let refused: u64 = a["refused"].as_object().unwrap().values().map(n).sum();
    let rows = n(&a["answered_ok"])
        + refused
        + n(&a["dropped_counted"])
        + n(&a["no_daemon_live"])
        + n(&a["after_last_heartbeat"])
        + n(&a["in_pipeline"])
        + n(&a["cut_by_publisher_kill"])
        + n(&a["missed_counted"])
        + n(&a["lost_unaccounted"]);
    assert_eq!(rows, n(&a["published"]), "{}", out.stdout);
    // The faults came back with their codes.
    assert!(refused > 0, "{}", out.stdout);
    for kind in ["daemon", "publisher", "planner"] {
        assert!(
            n(&report["restarts"][kind]["survived"]) >= 1,
            "no {kind} restart survived\n{}",
            out.stdout
        );
    }
    assert_eq!(n(&report["planner_errors"]), 0, "{}", out.stdout);
    assert!(n(&report["planner_sets"]) > 0, "{}", out.stdout);
    assert_eq!(report["daemon_clean_exit"], true, "{}", out.stdout);
}

#[test]
fn a_chaos_soak_accounts_for_every_scene_and_survives_every_kind_of_restart() {
    let ns = Namespace::new("chaos_soak");
    let (out, report) = soak(
        &ns,
        &[
            "--chaos",
            "--minutes",
            "0.5",
            "--chaos-every-s",
            "2.5",
            "--seed",
            "11",
        ],
        // Start-ups on a loaded machine, the end's settling: far more than it takes.
        Duration::from_secs(600),
    );
    assert_every_scene_accounted_for(&out, &report);
    assert_eq!(report["publishers"], 1, "{}", out.stdout);
}

/// `lampd soak --chaos --publishers 3`: three publishers send the same stream, numbered
/// alike, while the chaos kills one of them at a time (drawn), a planner or the daemon.
/// Every scene of every publisher is still accounted for, and each publisher has scenes
/// answered.
#[test]
fn a_chaos_soak_with_three_publishers_accounts_for_every_scene_of_each() {
    let ns = Namespace::new("chaos_soak_publishers");
    let (out, report) = soak(
        &ns,
        &[
            "--chaos",
            "--publishers",
            "3",
            "--minutes",
            "0.5",
            "--chaos-every-s",
            "2.5",
            "--seed",
            "12",
        ],
        Duration::from_secs(600),
    );
    assert_every_scene_accounted_for(&out, &report);
    assert_eq!(report["publishers"], 3, "{}", out.stdout);
    let counts = |key: &str| -> Vec<u64> {
        report[key]
            .as_array()
            .unwrap_or_else(|| panic!("no {key} in the report"))
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect()
    };
    let published = counts("published_per_publisher");
    let answered = counts("answered_per_publisher");
    assert_eq!(published.len(), 3, "{}", out.stdout);
    assert_eq!(
        report["accounting"]["published"],
        published.iter().sum::<u64>(),
        "{}",
        out.stdout
    );
    for (p, a) in published.iter().zip(&answered) {
        assert!(
            *a > 0 && a <= p,
            "{published:?} {answered:?}\n{}",
            out.stdout
        );
    }
    assert!(
        out.stdout.contains("answered per publisher:"),
        "{}",
        out.stdout
    );
}

/// `lampd soak --publishers 3`: three synthetic publishers numbering their scenes alike
/// send at once; both planners see answers to every one of them, read right, and the
/// report counts each publisher's scenes. Only counts are asserted.
#[test]
fn a_soak_with_three_publishers_answers_every_one_of_them() {
    let ns = Namespace::new("soak_publishers");
    let (out, report) = soak(
        &ns,
        &["--publishers", "3", "--minutes", "0.1"],
        Duration::from_secs(300),
    );
    assert_eq!(report["publishers"], 3, "{}", out.stdout);
    let each: Vec<u64> = report["published_each"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_u64().unwrap())
        .collect();
    assert_eq!(each.len(), 3, "{}", out.stdout);
    assert!(each.iter().all(|&p| p > 0), "{}", out.stdout);
    assert_eq!(
        report["published"],
        each.iter().sum::<u64>(),
        "{}",
        out.stdout
    );
    for planner in report["planners"].as_array().unwrap() {
        assert_eq!(planner["errors"], 0, "{}", out.stdout);
        assert_eq!(planner["publishers"], 3, "{}", out.stdout);
        for stream in planner["streams"].as_array().unwrap() {
            assert!(stream["count"].as_u64().unwrap() > 0, "{}", out.stdout);
        }
    }
    assert!(
        out.stdout.contains("answers per publisher:"),
        "{}",
        out.stdout
    );
    assert!(
        out.stdout.contains("daemon receive to publish p99"),
        "{}",
        out.stdout
    );
}

/// More publishers than a soak runs are refused, by name, before anything starts.
#[test]
fn a_soak_with_too_many_publishers_is_refused() {
    let ns = Namespace::new("soak_too_many_publishers");
    let out = run_lampd(
        &ns,
        "soak",
        &["--chaos", "--publishers", "17", "--minutes", "0.1"],
        Duration::from_secs(60),
    )
    .unwrap();
    assert!(!out.status.success());
    assert!(
        out.stderr.contains("publishers = 17 is not 1 to 16"),
        "{}",
        out.stderr
    );
}
