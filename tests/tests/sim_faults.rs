//! End-to-end tests of the fault flags of `lamp-sim publish`: the real `lampd`, the real
//! `lamp-sim publish` and `lamp-sim plan` processes (build them first:
//! `cargo build -p lamp-daemon -p lamp-sim`), each test in its own namespace. Every
//! fault must come back with the status codes it should, the planner must find every
//! answer consistent with its scene, and the daemon must keep serving afterwards.

use std::time::Duration;

use lamp_tests::{Child, Namespace, spawn_lampd, wait_for_daemon};
use serde_json::Value;

const UP: Duration = Duration::from_secs(30);
const LONG: Duration = Duration::from_secs(60);

/// Publishes `count` scenes at `rate` with `faults` while a planner checks them; the
/// planner's JSON summary.
fn run_stream(
    ns: &Namespace,
    faults: &[&str],
    count: u64,
    rate: f64,
    start_seq: u64,
    publisher_extra: &[&str],
) -> Value {
    let mut stream: Vec<String> = vec![
        "--agents".into(),
        "24".into(),
        "--target-every".into(),
        "3".into(),
        "--start-seq".into(),
        start_seq.to_string(),
    ];
    stream.extend(faults.iter().map(|s| s.to_string()));
    let mut plan = vec!["plan".to_string()];
    plan.extend(ns.args());
    plan.extend(stream.iter().cloned());
    // No idle exit (a loaded machine can outrun its clock): the planner is stopped once
    // the publisher has finished.
    plan.extend(["--json", "--ready"].map(String::from));
    let mut planner = Child::spawn("lamp-sim", &plan).unwrap();
    assert_eq!(
        planner.next_line(UP).as_deref(),
        Some("ready"),
        "planner did not start"
    );
    let mut publish = vec!["publish".to_string()];
    publish.extend(ns.args());
    publish.extend(stream);
    publish.extend([
        "--count".to_string(),
        count.to_string(),
        "--rate-hz".to_string(),
        rate.to_string(),
    ]);
    publish.extend(publisher_extra.iter().map(|s| s.to_string()));
    let mut publisher = Child::spawn("lamp-sim", &publish).unwrap();
    assert!(
        publisher.wait_exit(LONG).unwrap().success(),
        "publisher failed"
    );
    stop_planner(&mut planner);
    let summary = planner_summary(&planner);
    assert_eq!(
        summary["errors"], 0,
        "planner found wrong answers: {summary}"
    );
    summary
}

/// Stops the planner once its publishers are done: a second for the daemon's answers to
/// their last scenes (in flight for milliseconds), then SIGTERM, on which it prints its
/// summary and exits.
fn stop_planner(planner: &mut Child) {
    std::thread::sleep(Duration::from_secs(1));
    assert!(planner.terminate(LONG).unwrap().success(), "planner failed");
}

/// The JSON summary `lamp-sim plan` prints last, once it has printed it.
fn planner_summary(planner: &Child) -> Value {
    let lines = planner.lines_until(LONG, |ls| {
        ls.last()
            .is_some_and(|l| serde_json::from_str::<Value>(l).is_ok())
    });
    lines
        .iter()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no summary from the planner: {lines:?}"))
}

fn scene_status(summary: &Value, name: &str) -> u64 {
    summary["scene_status"][name].as_u64().unwrap_or(0)
}

/// Runs a faulty stream, then a clean one on the same daemon.
fn fault_then_clean(tag: &str, faults: &[&str], rate: f64) -> Value {
    let ns = Namespace::new(tag);
    let mut lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let faulty = run_stream(&ns, faults, 40, rate, 1, &[]);
    assert!(faulty["count"].as_u64().unwrap_or(0) > 0, "{faulty}");
    // The daemon keeps serving: a clean stream afterwards is answered, all Ok.
    // A new publisher: time order is kept per publisher, so it needs no clock offset to
    // follow a stream that ran ahead.
    let clean = run_stream(&ns, &[], 10, 20.0, 1000, &[]);
    assert!(clean["count"].as_u64().unwrap_or(0) > 0, "{clean}");
    assert_eq!(scene_status(&clean, "Ok"), clean["count"].as_u64().unwrap());
    assert!(lampd.terminate(Duration::from_secs(10)).unwrap().success());
    faulty
}

#[test]
fn non_finite_states_come_back_non_finite() {
    let s = fault_then_clean("sim_non_finite", &["--fault-non-finite", "2"], 20.0);
    assert!(
        s["agent_status"]["NonFinite"].as_u64().unwrap_or(0) > 0,
        "{s}"
    );
    assert!(s["agent_status"]["Ok"].as_u64().unwrap_or(0) > 0, "{s}");
}

#[test]
fn over_capacity_counts_come_back_too_many_agents() {
    let s = fault_then_clean("sim_over_capacity", &["--fault-over-capacity", "3"], 20.0);
    assert!(scene_status(&s, "TooManyAgents") > 0, "{s}");
    assert!(scene_status(&s, "Ok") > 0, "{s}");
}

#[test]
fn bursts_are_answered_correctly_or_dropped() {
    let s = fault_then_clean(
        "sim_burst",
        &["--fault-burst", "10", "--fault-burst-size", "8"],
        20.0,
    );
    // Dropped scenes (newest wins) are allowed; every answer must be right.
    assert!(scene_status(&s, "Ok") > 0, "{s}");
}

#[test]
fn time_jitter_comes_back_time_went_backwards() {
    let s = fault_then_clean("sim_jitter", &["--fault-jitter-ms", "150"], 20.0);
    assert!(
        scene_status(&s, "TimeWentBackwards") + s["backwards_accepted"].as_u64().unwrap_or(0) > 0,
        "{s}"
    );
    assert!(scene_status(&s, "Ok") > 0, "{s}");
}

#[test]
fn gaps_are_answered_ok() {
    let s = fault_then_clean(
        "sim_gap",
        &["--fault-gap", "5", "--fault-gap-steps", "20"],
        20.0,
    );
    assert_eq!(scene_status(&s, "Ok"), s["count"].as_u64().unwrap(), "{s}");
}

/// Two perception processes numbering their scenes alike (both from 1, on capture clocks
/// of their own) at the same time: the planner tells their answers apart by the full
/// scene identity (publisher id and sequence), so none is taken for the other's.
#[test]
fn two_publishers_numbering_alike_are_told_apart() {
    let ns = Namespace::new("sim_two_publishers");
    let mut lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let stream: Vec<String> = ["--agents", "16", "--target-every", "2"]
        .map(String::from)
        .to_vec();
    let mut plan = vec!["plan".to_string()];
    plan.extend(ns.args());
    plan.extend(stream.iter().cloned());
    // No idle exit: under a loaded machine one publisher may start seconds after the
    // other has finished. The planner is stopped once both have.
    plan.extend(["--json", "--ready"].map(String::from));
    let mut planner = Child::spawn("lamp-sim", &plan).unwrap();
    assert_eq!(planner.next_line(UP).as_deref(), Some("ready"));
    let mut publish = vec!["publish".to_string()];
    publish.extend(ns.args());
    publish.extend(stream);
    publish.extend(["--count", "30", "--rate-hz", "10"].map(String::from));
    let mut first = Child::spawn("lamp-sim", &publish).unwrap();
    let mut second = Child::spawn("lamp-sim", &publish).unwrap();
    assert!(first.wait_exit(LONG).unwrap().success());
    assert!(second.wait_exit(LONG).unwrap().success());
    stop_planner(&mut planner);
    let summary = planner_summary(&planner);
    assert_eq!(summary["errors"], 0, "{summary}");
    assert_eq!(summary["publishers"], 2, "{summary}");
    for s in summary["streams"].as_array().unwrap() {
        assert!(s["count"].as_u64().unwrap_or(0) > 0, "{summary}");
    }
    assert!(lampd.terminate(Duration::from_secs(10)).unwrap().success());
}
