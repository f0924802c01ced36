//! End-to-end tests of the daemon's robustness (issue 16): the real `lampd` and client
//! processes, each test in its own namespace and iceoryx2 root.

use std::time::Duration;

use lamp_client::{Attachment, synthetic};
use lamp_shared::{AgentStatus, MAX_AGENTS, SceneHeader, SceneId, SceneStatus, monotonic_ns};
use lamp_tests::{Namespace, run_lampd, spawn_lampd, wait_for_daemon};

const UP: Duration = Duration::from_secs(30);
const LONG: Duration = Duration::from_secs(30);
const SECOND: u64 = 1_000_000_000;

/// Publishes three synthetic agents (all targets) stamped `capture_ns`; its identity.
fn publish(p: &lamp_client::ScenePublisher, seq: u64, capture_ns: u64) -> SceneId {
    publish_agents(p, seq, capture_ns, 3)
}

/// Publishes `agents` synthetic agents (all targets) stamped `capture_ns`; its identity.
fn publish_agents(
    p: &lamp_client::ScenePublisher,
    seq: u64,
    capture_ns: u64,
    agents: usize,
) -> SceneId {
    let mut w = p.loan().unwrap();
    w.set_header(seq, capture_ns, 0);
    synthetic::push_agents(&mut w, agents, 1, 5.0 + seq as f64 * 0.1).unwrap();
    w.publish().unwrap()
}

#[test]
fn a_scene_stamped_in_the_future_is_refused_and_poisons_nothing() {
    let ns = Namespace::new("future");
    let _lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let first = lamp.scene_publisher().unwrap();
    let reader = lamp.prediction_reader().unwrap();
    let status_of = |scene: SceneId| reader.wait_for(scene, LONG).unwrap().scene_status();

    assert_eq!(
        status_of(publish(&first, 1, monotonic_ns())),
        Some(SceneStatus::Ok)
    );
    // An hour ahead (a clock step), and nanoseconds read from a millisecond clock times a
    // million (a unit slip): bad headers.
    let now = monotonic_ns();
    for (seq, capture) in [(2, now + 3600 * SECOND), (3, now.saturating_mul(1000))] {
        assert_eq!(
            status_of(publish(&first, seq, capture)),
            Some(SceneStatus::BadHeader),
            "capture {capture} at {now}"
        );
    }
    // The real scenes that follow are served, not refused as going backwards.
    for seq in 4..8 {
        assert_eq!(
            status_of(publish(&first, seq, monotonic_ns())),
            Some(SceneStatus::Ok),
            "scene {seq}"
        );
    }

    // A second perception process whose clock reads earlier (stamped 10 s back): its
    // own stream is in order, so it is served, and the first one's is too.
    let other = Attachment::attach(&ns.settings).unwrap();
    let second = other.scene_publisher().unwrap();
    let base = monotonic_ns() - 10 * SECOND;
    assert_eq!(
        status_of(publish(&second, 100, base)),
        Some(SceneStatus::Ok)
    );
    assert_eq!(
        status_of(publish(&first, 8, monotonic_ns())),
        Some(SceneStatus::Ok)
    );
    assert_eq!(
        status_of(publish(&second, 101, base + SECOND / 10)),
        Some(SceneStatus::Ok)
    );
    // Its own order is still kept.
    assert_eq!(
        status_of(publish(&second, 102, base)),
        Some(SceneStatus::TimeWentBackwards)
    );
    let set = reader
        .wait_for(publish(&second, 103, base + SECOND / 5), LONG)
        .unwrap();
    assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
    assert!(
        set.predictions()
            .iter()
            .all(|p| p.agent_status() == Some(AgentStatus::Ok))
    );
}

#[test]
fn a_second_daemon_on_the_same_namespace_refuses_to_start_and_the_first_keeps_serving() {
    let ns = Namespace::new("second");
    let first = spawn_lampd(&ns, &["--predictor", "kinematic"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let second = run_lampd(&ns, "serve", &["--predictor", "kinematic"], LONG).unwrap();
    assert!(!second.status.success(), "{second:?}");
    assert!(
        second
            .stderr
            .contains(&format!("already served by lampd pid {}", first.pid())),
        "{}",
        second.stderr
    );
    assert!(
        second.stderr.contains(&ns.settings.namespace),
        "{}",
        second.stderr
    );
    // The first still answers.
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let publisher = lamp.scene_publisher().unwrap();
    let reader = lamp.prediction_reader().unwrap();
    let seq = publish(&publisher, 1, monotonic_ns());
    let set = reader.wait_for(seq, LONG).unwrap();
    assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
    assert_eq!(set.predictions().len(), 3);
}

#[test]
fn lampd_status_prints_the_live_heartbeat_and_fails_without_a_daemon() {
    let ns = Namespace::new("status");
    let lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let out = run_lampd(&ns, "status", &[], LONG).unwrap();
    assert!(out.status.success(), "{out:?}");
    assert!(out.stdout.contains("alive"), "{}", out.stdout);
    assert!(
        out.stdout.contains(&format!("pid {}", lampd.pid())),
        "{}",
        out.stdout
    );
    assert!(out.stdout.contains("kinematic-v1"), "{}", out.stdout);
    assert!(out.stdout.contains("workers restarted 0"), "{}", out.stdout);
    let json = run_lampd(&ns, "status", &["--json"], LONG).unwrap();
    assert!(json.status.success(), "{json:?}");
    let v: serde_json::Value = serde_json::from_str(json.stdout.trim()).unwrap();
    assert_eq!(v["pid"].as_u64(), Some(u64::from(lampd.pid())));
    assert_eq!(v["last_error"].as_str(), Some("None"));

    // No daemon in another namespace: a non-zero exit that says so.
    let empty = Namespace::new("status_none");
    let out = run_lampd(&empty, "status", &["--timeout-ms", "300"], LONG).unwrap();
    assert!(!out.status.success(), "{out:?}");
    assert!(out.stderr.contains("no lampd answers"), "{}", out.stderr);
}

#[test]
fn lampd_status_fails_once_the_daemon_died_while_clients_hold_its_services() {
    let ns = Namespace::new("status_dead");
    let mut lampd = spawn_lampd(&ns, &["--predictor", "kinematic"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    // A client holds the services (and the last heartbeat stays in the history).
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let _reader = lamp.prediction_reader().unwrap();
    let _status = lamp.status_reader().unwrap();
    lampd.kill9();
    let out = run_lampd(&ns, "status", &["--timeout-ms", "500"], LONG).unwrap();
    assert!(!out.status.success(), "{out:?}");
    assert!(out.stderr.contains("no lampd answers"), "{}", out.stderr);
}

#[test]
fn a_planner_holding_a_view_still_gets_the_newest_set() {
    let ns = Namespace::new("hold_view");
    let _lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let publisher = lamp.scene_publisher().unwrap();
    let reader = lamp.prediction_reader().unwrap();
    let mut status = lamp.status_reader().unwrap();
    let base = status.wait_newer(0, LONG).unwrap().sets_published;
    let held = reader
        .wait_for(publish(&publisher, 1, monotonic_ns()), LONG)
        .unwrap();
    // Two more sets queue up while the planner holds the first.
    let published = |status: &mut lamp_client::StatusReader, n: u64| {
        let deadline = std::time::Instant::now() + LONG;
        while status.wait_newer(0, LONG).unwrap().sets_published < base + n {
            assert!(
                std::time::Instant::now() < deadline,
                "the daemon did not answer"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    publish(&publisher, 2, monotonic_ns());
    published(&mut status, 2);
    publish(&publisher, 3, monotonic_ns());
    published(&mut status, 3);
    let newest = reader.wait_newest(LONG).unwrap();
    assert_eq!(newest.header.sequence, 3);
    // The held view is still good.
    assert_eq!(held.header.sequence, 1);
    assert_eq!(held.predictions().len(), 3);
}

#[test]
fn a_daemon_restarted_with_other_service_settings_says_so() {
    let ns = Namespace::new("other_settings");
    let mut lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    // A planner holds the services past the daemon's death.
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let _reader = lamp.prediction_reader().unwrap();
    lampd.kill9();
    // More workers need more publishers on <ns>/predictions than the service has.
    let out = run_lampd(
        &ns,
        "serve",
        &["--predictor", "kinematic", "--workers", "4"],
        LONG,
    )
    .unwrap();
    assert!(!out.status.success(), "{out:?}");
    assert!(
        out.stderr.contains("already exists with other settings"),
        "{}",
        out.stderr
    );
    assert!(out.stderr.contains("/predictions"), "{}", out.stderr);
}

#[test]
fn two_publishers_numbering_alike_each_get_their_own_answer() {
    let ns = Namespace::new("scene_identity");
    let _lampd = spawn_lampd(&ns, &["--predictor", "kinematic", "--workers", "1"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    // Two perception processes, each with its own node, and two planners.
    let perception_a = Attachment::attach(&ns.settings).unwrap();
    let perception_b = Attachment::attach(&ns.settings).unwrap();
    let a = perception_a.scene_publisher().unwrap();
    let b = perception_b.scene_publisher().unwrap();
    assert_ne!(a.id(), b.id());
    let planner_a = perception_a.prediction_reader().unwrap();
    let planner_b = perception_b.prediction_reader().unwrap();
    let mut status = perception_a.status_reader().unwrap();
    let base = status.wait_newer(0, LONG).unwrap().sets_published;
    let answered = |status: &mut lamp_client::StatusReader, n: u64| {
        let deadline = std::time::Instant::now() + LONG;
        while status.wait_newer(0, LONG).unwrap().sets_published < base + n {
            assert!(std::time::Instant::now() < deadline, "no answer");
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    // Both number their first scene 1: B's (five agents) is answered first, then A's
    // (three agents), so both sets wait in each planner's queue.
    let send = |p: &lamp_client::ScenePublisher, agents: usize| {
        publish_agents(p, 1, monotonic_ns(), agents)
    };
    let scene_b = send(&b, 5);
    answered(&mut status, 1);
    let scene_a = send(&a, 3);
    answered(&mut status, 2);
    assert_eq!(scene_a.sequence, scene_b.sequence);
    let set_b = planner_b.wait_for(scene_b, LONG).unwrap();
    assert_eq!(set_b.header.scene_id(), scene_b);
    assert_eq!(set_b.header.publisher_id, b.id());
    assert_eq!(set_b.predictions().len(), 5);
    let set_a = planner_a.wait_for(scene_a, LONG).unwrap();
    assert_eq!(set_a.header.scene_id(), scene_a);
    assert_eq!(set_a.predictions().len(), 3);
    // A restarted publisher (a new one on the same node) is a new identity too.
    drop(b);
    let b_again = perception_b.scene_publisher().unwrap();
    assert_ne!(b_again.id(), scene_b.publisher_id);
    let scene = send(&b_again, 2);
    let set = planner_b.wait_for(scene, LONG).unwrap();
    assert_eq!(set.predictions().len(), 2);
}

#[test]
fn a_128_agent_request_goes_through_a_worker_while_scenes_are_taken_in() {
    let ns = Namespace::new("request_worker");
    // Heartbeats every 2 ms: the IPC thread's own record of the scenes it took in.
    let _lampd = spawn_lampd(
        &ns,
        &[
            "--predictor",
            "lamp",
            "--workers",
            "2",
            "--heartbeat-ms",
            "2",
        ],
    )
    .unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    // This thread streams scenes; its ports come first, so the stream starts as soon
    // as the request is sent (on a loaded machine, setting them up once took longer
    // than the whole request, and no scene was sent during it).
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let publisher = lamp.scene_publisher().unwrap();
    let reader = lamp.prediction_reader().unwrap();
    let mut status = lamp.status_reader().unwrap();
    // A request of 128 targets for the learned model, from its own thread (ports are
    // not Send), while this thread streams scenes.
    let settings = ns.settings.clone();
    let requester = std::thread::spawn(move || {
        let lamp = Attachment::attach(&settings).unwrap();
        let client = lamp.predict_client().unwrap();
        let answer = client
            .request_with(LONG, |header, agents| {
                *header = SceneHeader {
                    sequence: 1,
                    capture_time_ns: monotonic_ns(),
                    agent_count: MAX_AGENTS as u32,
                    ..SceneHeader::default()
                };
                for (i, a) in agents.iter_mut().enumerate() {
                    a.track_id = synthetic::track_id(i);
                    a.agent_type = synthetic::agent_type(i).code();
                    a.predict = 1;
                    a.reserved = [0; 6];
                    synthetic::fill_history(i, 5.0, &mut a.history);
                }
            })
            .unwrap();
        (answer.header, answer.predictions().len())
    });
    // A scene every millisecond, without waiting for its answer: how soon a scene is
    // answered while a 128-agent request fills both cores is the CPU's to say, but the
    // IPC thread must keep taking scenes in.
    let (mut seq, mut beats) = (1, Vec::new());
    while !requester.is_finished() {
        publish(&publisher, seq, monotonic_ns());
        seq += 1;
        if let Ok(Some(beat)) = status.latest()
            && beats.last().is_none_or(|&(t, _)| t != beat.time_ns)
        {
            beats.push((beat.time_ns, beat.scenes_received));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let (request, answered) = requester.join().unwrap();
    assert_eq!(request.scene_status, SceneStatus::Ok.code());
    assert_eq!(answered, MAX_AGENTS);
    // Two heartbeats sent while the request was predicted, the later one counting more
    // scenes received: the IPC thread was not predicting the request (inline, it would
    // send no heartbeat then).
    let inside: Vec<_> = beats
        .iter()
        .filter(|(t, _)| *t > request.received_time_ns && *t < request.finished_time_ns)
        .collect();
    assert!(
        inside.windows(2).any(|w| w[1].1 > w[0].1),
        "no scene was taken in while the request was predicted: {} heartbeats in its {:.1} ms, {} in all, {} scenes sent",
        inside.len(),
        (request.finished_time_ns - request.received_time_ns) as f64 / 1e6,
        beats.len(),
        seq - 1
    );
    // And the stream is answered once the request is.
    let last = reader
        .wait_for(publish(&publisher, seq, monotonic_ns()), LONG)
        .unwrap();
    assert_eq!(last.scene_status(), Some(SceneStatus::Ok));
}

#[test]
fn scenes_lost_to_a_full_scene_queue_are_counted_missed() {
    let ns = Namespace::new("missed");
    // The learned model predicting inline (no workers) on 128-agent scenes: the IPC
    // thread is busy for tens of milliseconds a scene, while the publisher sends a
    // burst far larger than the scene queue (`[ipc] scene_queue`, 8 by default).
    let _lampd = spawn_lampd(&ns, &["--predictor", "lamp", "--workers", "0"]).unwrap();
    wait_for_daemon(&ns, UP).unwrap();
    let lamp = Attachment::attach(&ns.settings).unwrap();
    let publisher = lamp.scene_publisher().unwrap();
    let reader = lamp.prediction_reader().unwrap();
    let mut status = lamp.status_reader().unwrap();
    let send = |seq: u64| publish_agents(&publisher, seq, monotonic_ns(), MAX_AGENTS);
    // The first scene is answered before the burst, so the daemon knows where the
    // publisher's numbers start.
    let first = reader.wait_for(send(1), LONG).unwrap();
    assert_eq!(first.scene_status(), Some(SceneStatus::Ok));
    let last = 300;
    let mut newest = None;
    for seq in 2..=last {
        newest = Some(send(seq));
    }
    // The last scene always arrives (nothing overwrites it) and is answered.
    let set = reader.wait_for(newest.unwrap(), LONG).unwrap();
    assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
    // A heartbeat sent after that answer.
    let mut s = status.wait_newer(0, LONG).unwrap();
    while s.sets_published < 2 || s.time_ns <= set.header.finished_time_ns {
        s = status.wait_newer(s.heartbeat, LONG).unwrap();
    }
    // Every scene published is received or counted missed, and every one received is
    // answered or counted dropped.
    assert!(s.scenes_missed > 0, "{s:?}");
    assert_eq!(s.scenes_received + s.scenes_missed, last, "{s:?}");
    assert_eq!(
        s.sets_published + s.scenes_dropped,
        s.scenes_received,
        "{s:?}"
    );
}
