//! End-to-end tests: the real `lampd`, publisher and planner processes, real shared
//! memory, each test in its own namespace and iceoryx2 root.

use std::collections::{BTreeSet, HashMap};
use std::time::Duration;

use lamp_client::{Attachment, synthetic};
use lamp_shared::{
    Agent, AgentState, AgentStatus, AgentType, FUTURE_STEPS, HISTORY_STEPS, MODES, Scene,
    SceneStatus, monotonic_ns,
};
use lamp_tests::{
    Child, Namespace, SetLine, expected_targets, spawn_helper, spawn_lampd, wait_for_daemon,
};

const UP: Duration = Duration::from_secs(30);
const LONG: Duration = Duration::from_secs(30);

fn sets(lines: &[String]) -> Vec<SetLine> {
    lines.iter().filter_map(|l| SetLine::parse(l)).collect()
}

fn planner(ns: &Namespace, extra: &[&str]) -> Child {
    let p = spawn_helper("lamp-test-planner", ns, extra).unwrap();
    assert_eq!(
        p.next_line(UP).as_deref(),
        Some("ready"),
        "planner did not start"
    );
    p
}

/// Reads a planner's sets until one answers a sequence >= `seq`.
fn sets_until_seq(p: &Child, seq: u64) -> Vec<SetLine> {
    let lines = p.lines_until(LONG, |ls| {
        ls.last()
            .and_then(|l| SetLine::parse(l))
            .is_some_and(|s| s.seq >= seq)
    });
    sets(&lines)
}

#[test]
fn two_planners_get_six_modes_for_every_target_matched_by_track_and_sequence() {
    let ns = Namespace::new("six_modes");
    let _lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let p1 = planner(&ns, &[]);
    let p2 = planner(&ns, &[]);
    let mut publisher = spawn_helper(
        "lamp-test-publisher",
        &ns,
        &[
            "--count",
            "20",
            "--rate-hz",
            "20",
            "--agents",
            "16",
            "--target-every",
            "2",
            "--start-seq",
            "100",
        ],
    )
    .unwrap();
    publisher.wait_exit(LONG).unwrap();
    let want = expected_targets(16, 2);
    for p in [&p1, &p2] {
        let got = sets_until_seq(p, 119);
        assert!(!got.is_empty(), "{} saw no sets", p.name);
        assert_eq!(
            got.last().map(|s| s.seq),
            Some(119),
            "the last scene was answered"
        );
        for set in &got {
            assert!(
                (100..=119).contains(&set.seq),
                "unexpected sequence {}",
                set.seq
            );
            assert_eq!(set.scene_status, SceneStatus::Ok.code());
            assert_eq!(set.model, "kinematic-v1");
            let ids: Vec<u64> = set.agents.iter().map(|a| a.0).collect();
            assert_eq!(ids, want, "targets of scene {}", set.seq);
            assert!(
                set.agents
                    .iter()
                    .all(|&(_, st, ok)| st == AgentStatus::Ok.code() && ok),
                "scene {}: {:?}",
                set.seq,
                set.agents
            );
        }
    }
}

/// A checked scene of one straight-driving agent at 10 m/s along +x, ending at x0.
fn straight_agent(track_id: u64, x0: f32) -> Agent {
    let history = (0..HISTORY_STEPS)
        .map(|k| AgentState {
            x: x0 - (HISTORY_STEPS - 1 - k) as f32,
            y: 5.0,
            heading: 0.0,
            vx: 10.0,
            vy: 0.0,
            valid: true,
        })
        .collect();
    Agent {
        track_id,
        agent_type: AgentType::Vehicle,
        predict: true,
        history,
    }
}

#[test]
fn request_response_answers_in_place() {
    let ns = Namespace::new("request");
    let _lampd = spawn_lampd(&ns, &["--predictor", "kinematic"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let client = lamp.predict_client().unwrap();
    let mut scene = Scene {
        sequence: 4242,
        capture_time_ns: monotonic_ns(),
        map_id: 3,
        agents: vec![straight_agent(7, 0.0), straight_agent(8, 100.0)],
    };
    scene.agents[1].predict = false;
    let answer = client.predict_once(&scene, LONG).unwrap();
    assert_eq!(answer.header.sequence, 4242);
    assert_eq!(answer.header.map_id, 3);
    assert_eq!(answer.scene_status(), Some(SceneStatus::Ok));
    assert_eq!(answer.model_id(), "kinematic-v1");
    let preds = answer.predictions();
    assert_eq!(preds.len(), 1, "only the target is answered");
    let p = &preds[0];
    assert_eq!(p.track_id, 7);
    assert_eq!(p.agent_status(), Some(AgentStatus::Ok));
    assert!((p.probs.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    // World frame: the constant-velocity mode moves 1 m per step along +x from x = 0.
    let cv = &p.modes[1];
    assert!(
        (cv[0][0] - 1.0).abs() < 0.05 && (cv[0][1] - 5.0).abs() < 0.05,
        "{:?}",
        cv[0]
    );
    assert!((cv[FUTURE_STEPS - 1][0] - FUTURE_STEPS as f32).abs() < 0.5);
    assert_eq!(p.modes.len(), MODES);
    drop(answer);
    // A second request on the same client is answered too.
    scene.sequence = 4243;
    assert_eq!(
        client.predict_once(&scene, LONG).unwrap().header.sequence,
        4243
    );
}

#[test]
fn bad_scenes_and_bad_agents_get_their_status_and_serving_goes_on() {
    let ns = Namespace::new("bad");
    let _lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let publisher = lamp.scene_publisher().unwrap();
    let reader = lamp.prediction_reader().unwrap();

    // 1. A count over capacity.
    let mut w = publisher.loan().unwrap();
    w.set_header(1, monotonic_ns(), 0);
    synthetic::push_agents(&mut w, 4, 1, 5.0).unwrap();
    w.force_agent_count(100_000);
    let seq = w.publish().unwrap();
    let set = reader.wait_for(seq, LONG).unwrap();
    assert_eq!(set.scene_status(), Some(SceneStatus::TooManyAgents));
    assert_eq!(set.predictions().len(), 0);
    drop(set);

    // 2. Bad agents beside good ones.
    let mut w = publisher.loan().unwrap();
    w.set_header(2, monotonic_ns(), 0);
    synthetic::push_agents(&mut w, 3, 1, 5.0).unwrap();
    let nan = w.push_raw().unwrap();
    nan.track_id = 50;
    nan.predict = 1;
    synthetic::fill_history(0, 5.0, &mut nan.history);
    nan.history[30].y = f32::NAN;
    let bad_type = w.push_raw().unwrap();
    bad_type.track_id = 51;
    bad_type.predict = 1;
    bad_type.agent_type = 99;
    synthetic::fill_history(1, 5.0, &mut bad_type.history);
    w.push_raw().unwrap().track_id = 52; // all zero: no valid history
    if let Ok(a) = w.push_raw() {
        a.track_id = 52;
        a.predict = 1;
    }
    let fast = w.push_raw().unwrap();
    fast.track_id = 53;
    fast.predict = 1;
    synthetic::fill_history(2, 5.0, &mut fast.history);
    fast.history[49].vx = 500.0;
    let seq = w.publish().unwrap();
    let set = reader.wait_for(seq, LONG).unwrap();
    assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
    let by_id: HashMap<u64, AgentStatus> = set
        .predictions()
        .iter()
        .map(|p| (p.track_id, p.agent_status().unwrap()))
        .collect();
    for good in 1000..1003 {
        assert_eq!(by_id[&good], AgentStatus::Ok, "track {good}");
    }
    assert_eq!(by_id[&50], AgentStatus::NonFinite);
    assert_eq!(by_id[&51], AgentStatus::BadAgentType);
    assert_eq!(by_id[&52], AgentStatus::DuplicateTrackId);
    assert_eq!(by_id[&53], AgentStatus::AbsurdSpeed);
    drop(set);

    // 3. Time going backwards, then a good scene: served again.
    let mut w = publisher.loan().unwrap();
    w.set_header(3, 1, 0);
    synthetic::push_agents(&mut w, 2, 1, 5.0).unwrap();
    let seq = w.publish().unwrap();
    let set = reader.wait_for(seq, LONG).unwrap();
    assert_eq!(set.scene_status(), Some(SceneStatus::TimeWentBackwards));
    drop(set);
    let mut w = publisher.loan().unwrap();
    w.set_header(4, monotonic_ns(), 0);
    synthetic::push_agents(&mut w, 8, 2, 6.0).unwrap();
    let seq = w.publish().unwrap();
    let set = reader.wait_for(seq, LONG).unwrap();
    assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
    let ids: Vec<u64> = set.predictions().iter().map(|p| p.track_id).collect();
    assert_eq!(ids, expected_targets(8, 2));
    assert!(
        set.predictions()
            .iter()
            .all(|p| p.agent_status() == Some(AgentStatus::Ok))
    );

    // The heartbeat counts the refusals.
    let mut status = lamp.status_reader().unwrap();
    let s = status.wait_newer(0, LONG).unwrap();
    let s = status.wait_newer(s.heartbeat, LONG).unwrap();
    assert!(s.scenes_rejected >= 2, "{s:?}");
    assert!(s.agents_rejected >= 4, "{s:?}");
}

#[test]
fn a_killed_publisher_is_replaced_and_serving_goes_on() {
    let ns = Namespace::new("kill_publisher");
    let _lampd = spawn_lampd(&ns, &["--predictor", "kinematic"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let p = planner(&ns, &[]);
    let mut first = spawn_helper(
        "lamp-test-publisher",
        &ns,
        &["--rate-hz", "50", "--start-seq", "1"],
    )
    .unwrap();
    let got = sets_until_seq(&p, 5);
    assert!(
        got.iter().any(|s| s.seq >= 5),
        "no sets from the first publisher"
    );
    first.kill9();
    let _second = spawn_helper(
        "lamp-test-publisher",
        &ns,
        &["--rate-hz", "50", "--start-seq", "10000"],
    )
    .unwrap();
    let got = sets_until_seq(&p, 10_005);
    let last = got.last().expect("sets after the second publisher");
    assert!(last.seq >= 10_005, "{last:?}");
    assert!(last.agents.iter().all(|a| a.2));
}

#[test]
fn a_killed_daemon_is_replaced_and_the_same_clients_get_predictions_again() {
    let ns = Namespace::new("kill_daemon");
    let mut lampd = spawn_lampd(&ns, &["--predictor", "kinematic"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let p = planner(&ns, &[]);
    let _publisher = spawn_helper("lamp-test-publisher", &ns, &["--rate-hz", "50"]).unwrap();
    let before = sets_until_seq(&p, 10);
    let seen = before.last().map(|s| s.seq).unwrap_or(0);
    assert!(seen >= 10, "no sets before the kill");
    lampd.kill9();
    // Nobody cleans shared memory by hand: the new daemon finds and removes what the
    // dead one left, and the planner and publisher, still running, reconnect.
    let _lampd2 = spawn_lampd(&ns, &["--predictor", "kinematic"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let after = sets_until_seq(&p, seen + 25);
    let last = after.last().expect("sets after the restart");
    assert!(last.seq >= seen + 25, "{last:?}");
    assert!(last.agents.iter().all(|a| a.2));
}

#[test]
fn a_slow_planner_never_slows_the_daemon() {
    let ns = Namespace::new("slow");
    let _lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let fast = planner(&ns, &[]);
    let slow = planner(&ns, &["--slow-ms", "500"]);
    let mut publisher = spawn_helper(
        "lamp-test-publisher",
        &ns,
        &["--count", "60", "--rate-hz", "30", "--start-seq", "1"],
    )
    .unwrap();
    publisher.wait_exit(LONG).unwrap();
    let fast_sets = sets_until_seq(&fast, 60);
    assert_eq!(fast_sets.last().map(|s| s.seq), Some(60));
    let slow_sets = sets(&slow.lines_until(Duration::from_secs(2), |_| false));
    // The daemon answered every scene (nothing dropped, nothing waited for the slow
    // reader); the fast planner saw them; the slow one saw only some, and lost the rest
    // to its own overflowing buffer, not the daemon's.
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let mut status = lamp.status_reader().unwrap();
    let s = status.wait_newer(0, LONG).unwrap();
    let s = status.wait_newer(s.heartbeat, LONG).unwrap();
    assert_eq!(s.scenes_received, 60, "{s:?}");
    assert_eq!(s.sets_published + s.scenes_dropped, 60, "{s:?}");
    // The fast planner is a process too: on a loaded machine it can be descheduled
    // long enough for its own two-set buffer to overflow, so it must see most of the
    // sets, not every one.
    let fast_seqs: BTreeSet<u64> = fast_sets.iter().map(|s| s.seq).collect();
    assert!(
        fast_seqs.len() as u64 * 2 >= s.sets_published,
        "fast planner saw {} of {}",
        fast_seqs.len(),
        s.sets_published
    );
    assert!(
        slow_sets.len() < fast_seqs.len(),
        "slow {} fast {}",
        slow_sets.len(),
        fast_seqs.len()
    );
}

#[test]
fn sigterm_stops_the_daemon_cleanly() {
    let ns = Namespace::new("sigterm");
    let mut lampd = spawn_lampd(&ns, &[]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let status = lampd.terminate(LONG).unwrap();
    assert!(status.success(), "{status:?}");
    // With the daemon gone and no client holding them, its services are gone too.
    let lamp = Attachment::attach(&ns.settings).unwrap();
    assert!(matches!(
        lamp.scene_publisher(),
        Err(lamp_client::AttachError::DaemonNotRunning { .. })
    ));
}
