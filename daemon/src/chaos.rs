//! `lampd soak --chaos`: the soak's processes (`lampd serve`, one `lamp-sim publish` or
//! `--publishers N` of them, two `lamp-sim plan`) killed with SIGKILL at random moments
//! and restarted, while the publishers inject their fault flags, and every scene
//! published accounted for.
//!
//! # What happens
//!
//! A seeded RNG (`--seed`) draws everything random: the fault flags of the stream (every
//! fault of `lamp-sim publish --help` but the capture-time offset, which would refuse
//! every scene of its publisher: non-finite states, agent counts over capacity, bursts
//! of up to six scenes, capture-time jitter of more than half a frame, gaps; on for the
//! whole run, the same flags for the publisher and the planners, which check every
//! answer against them), and the chaos events. Events come one at a time, a random
//! 0.5 to 1.5 times `--chaos-every-s` after the previous restart, until the last quarter
//! of the run (at most its last 15 s), which runs undisturbed. The kinds take turns in
//! rounds of three in a random order (so each kind is hit once a round): a publisher (one
//! of the `--publishers N`, drawn), one of the two planners, or the daemon is killed with
//! SIGKILL, stays down a random 0 to `--chaos-max-down-s` seconds and is started again
//! with the same flags. A
//! restarted publisher is a new perception process: a new publisher id, sequences from
//! 1 again, its own capture clock. With several publishers they all send the same stream
//! (the same flags and scenarios, numbered alike, told apart by their ids), so the daemon
//! serves several perception processes at once while any of them comes and goes. A
//! process that exits by itself is a failure: it is reported (`unexpected exits`) and
//! started again half a second later.
//!
//! # What is measured
//!
//! - Each publisher runs with `--print-sent`: before each scene is sent it writes
//!   `sent seq=.. t=..` on stdout (line buffered), after a first line with its publisher
//!   id. The soak reads those lines as they come, so a killed publisher's scenes are
//!   known: every scene it sent, and perhaps one more (its last line) it did not send.
//! - The soak's own reader (a thread of this process, never killed) takes every
//!   prediction set on `<ns>/predictions` and keys it by its scene identity
//!   (`SceneId`: publisher id and sequence). The daemon runs with
//!   `[ipc] reader_buffer = --reader-buffer` (16) so a slow wake-up of that reader on a
//!   loaded machine does not lose sets; every other setting is the daemon's default.
//! - The soak polls the heartbeat every 20 ms and keeps, per daemon incarnation (by
//!   pid), its first heartbeat (when it became live: the heartbeat comes after its scene
//!   subscriber exists) and its last one (polled again right before a kill): the
//!   counters `scenes_received`, `sets_published`, `scenes_dropped` as of that moment.
//! - Planners print their figures every second (`--progress-s 1`), so a killed planner's
//!   checks (errors) are known up to its last second.
//!
//! # Accounting: every scene published is in exactly one row
//!
//! 1. **answered Ok** / **refused, per code**: the soak's reader saw a set with its
//!    `SceneId`.
//! 2. **published while no daemon was live**: not answered, its `sent` time in no
//!    daemon's live window (from its first heartbeat to its kill, or to the end of the
//!    run for the last one), and not one of the drops of row 4 (a daemon's scene
//!    subscriber exists a moment before its first heartbeat, so a scene sent while it
//!    was starting may have been received and dropped). Nobody received it; by design
//!    nobody counts it.
//! 3. **published after a killed daemon's last heartbeat**: not answered, sent within a
//!    killed daemon's window but after the last heartbeat the soak saw from it; what
//!    happened to it died with the daemon.
//! 4. For the unanswered scenes sent within a daemon's window up to its last heartbeat
//!    (U, per daemon incarnation), in this order: **dropped and counted**: at most that
//!    heartbeat's `scenes_dropped` of them (drops are counts, not names: what is left of
//!    the count goes to the unanswered scenes sent while that daemon was starting, from
//!    its start to its first heartbeat, which then leave row 2); **in the daemon's pipeline at its last
//!    heartbeat**: at most `scenes_received - sets_published - scenes_dropped` of that
//!    heartbeat (received, neither answered nor dropped yet: the workers' queue and the
//!    scene being predicted) of the rest; **last line of a killed publisher**: at most the
//!    number of such lines among the rest (perhaps never sent); **missed and counted**:
//!    at most that heartbeat's `scenes_missed` of the rest (scenes that never reached the
//!    daemon, its scene queue overflowed while it was busy: `[ipc] scene_queue`, counted
//!    from the gaps in each publisher's sequence numbers).
//! 5. **lost unaccounted**: what is left of U. A scene lost without a count (one the
//!    daemon never saw after the last one it received from that publisher), or an
//!    answer the soak's reader did not get, lands here. It must be 0.
//!
//! Checks beside the rows: answers to scenes no publisher reported, scenes answered
//! twice, counted drops not matched to an unanswered scene, and the sets a daemon counted
//! as published by its last heartbeat that the soak's reader did not see (a lower bound).
//!
//! # Restarts
//!
//! A restart is survived when the restarted process works again: a daemon answers a scene
//! (a set the reader sees, received by the new incarnation), a publisher gets a scene of
//! its new id answered, a planner reads a set. The gap of a restart is from the kill to
//! that moment (for the daemon and the publisher, as the soak's reader saw the answer;
//! for a planner, its own first set).
//!
//! # Memory
//!
//! The daemon's VmRSS every `sample_s` seconds (at most 1 s apart here), per incarnation
//! from its first sample 5 s after it became live (warm) to its last; and the shared
//! memory iceoryx2 holds for the soak's prefix in `/dev/shm` (files and KiB allocated)
//! right before the first kill and at the end, every process up both times, so segments
//! that dead processes leave behind would show.

use std::collections::{BTreeMap, HashMap};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use lamp_client::{Attachment, IpcSettings, WaitError};
use lamp_shared::{DaemonStatus, SceneStatus, monotonic_ns};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::soak::{SoakConfig, await_daemon, vm_rss_kib};

/// The chaos settings of a soak.
#[derive(Debug, Clone, PartialEq)]
pub struct ChaosSettings {
    /// Seed of the fault flags and of every chaos event.
    pub seed: u64,
    /// Mean seconds from a restart to the next kill.
    pub every_s: f64,
    /// A killed process stays down a random 0 to this many seconds.
    pub max_down_s: f64,
    /// Whether the publisher injects its fault flags.
    pub faults: bool,
    /// `[ipc] reader_buffer` of the soak's daemon (1 to 16).
    pub reader_buffer: usize,
}

/// The three kinds of process the chaos kills.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// `lampd serve`.
    Daemon,
    /// `lamp-sim publish`.
    Publisher,
    /// `lamp-sim plan` (two of them).
    Planner,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Daemon => "daemon",
            Kind::Publisher => "publisher",
            Kind::Planner => "planner",
        }
    }
}

/// A scene a publisher reported (`sent seq=.. t=..`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SceneRecord {
    /// The publisher id of its `SceneId`.
    pub publisher_id: u64,
    /// Its sequence.
    pub sequence: u64,
    /// When the publisher was about to send it, `CLOCK_MONOTONIC` ns.
    pub sent_ns: u64,
    /// The last line of a publisher that was then killed (perhaps never sent).
    pub cut: bool,
}

/// A prediction set the soak's reader saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AnswerRecord {
    /// The publisher id of the answered scene.
    pub publisher_id: u64,
    /// Its sequence.
    pub sequence: u64,
    /// Scene status code.
    pub scene_status: u32,
    /// When the daemon received the scene, ns.
    pub received_ns: u64,
    /// When the soak's reader took the set, ns.
    pub seen_ns: u64,
}

/// One daemon incarnation as the accounting sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DaemonWindow {
    /// When it was started, ns.
    pub spawned_ns: u64,
    /// When it became live (its first heartbeat), ns; `None`: it never did.
    pub live_ns: Option<u64>,
    /// Its last heartbeat the soak saw (time and counters).
    pub last: Option<DaemonStatus>,
    /// When it was killed (or, for the last one, the end of the run), ns.
    pub end_ns: u64,
    /// Whether it was killed (or died) rather than stopped at the end.
    pub killed: bool,
}

/// Where every scene published went (see the module documentation for the rows).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Accounting {
    /// Scenes the publishers reported.
    pub published: u64,
    /// Answered with scene status Ok.
    pub answered_ok: u64,
    /// Answered with another scene status, by status name.
    pub refused: BTreeMap<String, u64>,
    /// Not answered, and counted in a daemon's `scenes_dropped`.
    pub dropped_counted: u64,
    /// Not answered, sent while no daemon was live.
    pub no_daemon_live: u64,
    /// Not answered, sent after the last heartbeat of a daemon that was then killed.
    pub after_last_heartbeat: u64,
    /// Not answered, in a daemon's pipeline at its last heartbeat.
    pub in_pipeline: u64,
    /// Not answered, the last line of a killed publisher (perhaps never sent).
    pub cut_by_publisher_kill: u64,
    /// Not answered, and counted in a daemon's `scenes_missed` (it never reached it).
    pub missed_counted: u64,
    /// Not answered and not accounted for by anything above. Must be 0.
    pub lost_unaccounted: u64,
    /// Answers whose scene no publisher reported.
    pub answers_to_unknown_scenes: u64,
    /// Scenes answered more than once (extra answers).
    pub duplicate_answers: u64,
    /// Drops a daemon counted beyond the unanswered scenes of its window.
    pub drops_not_matched: u64,
    /// Sets daemons counted as published by their last heartbeat that the soak's reader
    /// did not see (at least).
    pub reader_missed_at_least: u64,
}

/// How a process of `kind` in `slot` is named after its kind in the output: " 2" for the
/// second planner, and for the second publisher when there are several; "" otherwise.
fn slot_label(kind: Kind, slot: usize, publishers: usize) -> String {
    match kind {
        Kind::Planner => format!(" {}", slot + 1),
        Kind::Publisher if publishers > 1 => format!(" {}", slot + 1),
        _ => String::new(),
    }
}

fn status_name(code: u32) -> String {
    match SceneStatus::from_code(code) {
        Some(s) => format!("{s:?}"),
        None => format!("code {code}"),
    }
}

/// Puts every scene in its row (the module documentation defines them).
pub fn account(
    scenes: &[SceneRecord],
    answers: &[AnswerRecord],
    daemons: &[DaemonWindow],
) -> Accounting {
    let mut a = Accounting {
        published: scenes.len() as u64,
        ..Accounting::default()
    };
    let mut by_id: HashMap<(u64, u64), &AnswerRecord> = HashMap::with_capacity(answers.len());
    for r in answers {
        if by_id.insert((r.publisher_id, r.sequence), r).is_some() {
            a.duplicate_answers += 1;
        }
    }
    let known: std::collections::HashSet<(u64, u64)> = scenes
        .iter()
        .map(|s| (s.publisher_id, s.sequence))
        .collect();
    a.answers_to_unknown_scenes = by_id.keys().filter(|k| !known.contains(k)).count() as u64;
    // Per daemon: unanswered scenes up to its last heartbeat, and those of them cut.
    let mut unanswered = vec![0u64; daemons.len()];
    let mut cut = vec![0u64; daemons.len()];
    let mut starting = vec![0u64; daemons.len()];
    for s in scenes {
        if let Some(r) = by_id.get(&(s.publisher_id, s.sequence)) {
            if r.scene_status == SceneStatus::Ok.code() {
                a.answered_ok += 1;
            } else {
                *a.refused.entry(status_name(r.scene_status)).or_default() += 1;
            }
            continue;
        }
        let window = daemons.iter().position(|d| {
            d.live_ns
                .is_some_and(|live| s.sent_ns >= live && s.sent_ns <= d.end_ns)
        });
        let Some(k) = window else {
            a.no_daemon_live += 1;
            // Sent while a daemon was starting: it may have received it (its scene
            // subscriber comes before its first heartbeat) and dropped it.
            if let Some(k) = daemons.iter().position(|d| {
                d.live_ns
                    .is_some_and(|live| s.sent_ns >= d.spawned_ns && s.sent_ns < live)
            }) {
                starting[k] += 1;
            }
            continue;
        };
        let d = &daemons[k];
        let last_beat = d.last.map_or(0, |h| h.time_ns);
        if d.killed && s.sent_ns > last_beat {
            a.after_last_heartbeat += 1;
            continue;
        }
        unanswered[k] += 1;
        cut[k] += u64::from(s.cut);
    }
    for (k, d) in daemons.iter().enumerate() {
        let (dropped, pending, missed) = d.last.map_or((0, 0, 0), |h| {
            (
                h.scenes_dropped,
                h.scenes_received
                    .saturating_sub(h.sets_published)
                    .saturating_sub(h.scenes_dropped),
                h.scenes_missed,
            )
        });
        let mut rest = unanswered[k];
        let counted = rest.min(dropped);
        // Drops left over belong to scenes sent while it was starting.
        let early = starting[k].min(dropped - counted);
        a.dropped_counted += counted + early;
        a.no_daemon_live -= early;
        a.drops_not_matched += dropped - counted - early;
        rest -= counted;
        let in_pipeline = rest.min(pending);
        a.in_pipeline += in_pipeline;
        rest -= in_pipeline;
        let cut_here = rest.min(cut[k]);
        a.cut_by_publisher_kill += cut_here;
        rest -= cut_here;
        let missed_here = rest.min(missed);
        a.missed_counted += missed_here;
        rest -= missed_here;
        a.lost_unaccounted += rest;
        if let Some(h) = d.last {
            let seen = by_id
                .values()
                .filter(|r| r.received_ns >= d.spawned_ns && r.received_ns <= h.time_ns)
                .count() as u64;
            a.reader_missed_at_least += h.sets_published.saturating_sub(seen);
        }
    }
    a
}

/// One restart.
#[derive(Debug, Clone, Serialize)]
pub struct RestartRecord {
    /// What was killed.
    pub kind: Kind,
    /// Which planner (0 or 1) or publisher (0 to N - 1); 0 for the daemon.
    pub slot: usize,
    /// Seconds into the run of the kill.
    pub killed_at_s: f64,
    /// Seconds it stayed down.
    pub down_s: f64,
    /// Whether it was killed by the chaos (false: it exited by itself).
    pub by_chaos: bool,
    /// Seconds from the kill to the restarted process working again; `None`: it did not
    /// (not survived).
    pub gap_s: Option<f64>,
}

/// Restarts of one kind of process.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct RestartCount {
    /// Restarts done (after a kill, or an exit of its own).
    pub done: u64,
    /// Of which the restarted process worked again.
    pub survived: u64,
}

/// A daemon incarnation's life and memory.
#[derive(Debug, Clone, Serialize)]
pub struct DaemonLifeReport {
    /// Its pid.
    pub pid: u32,
    /// Seconds into the run it was started.
    pub started_at_s: f64,
    /// Seconds from its start to its first heartbeat.
    pub startup_s: Option<f64>,
    /// Seconds it was live.
    pub live_s: f64,
    /// How it ended: "killed", "exited" (by itself), "stopped" (SIGTERM at the end).
    pub end: String,
    /// Its last heartbeat's counters: received, published, dropped, rejected.
    pub scenes_received: u64,
    /// Sets published by its last heartbeat.
    pub sets_published: u64,
    /// Scenes dropped by its last heartbeat.
    pub scenes_dropped: u64,
    /// Scenes refused by its last heartbeat.
    pub scenes_rejected: u64,
    /// VmRSS KiB at its first sample 5 s after it became live.
    pub rss_warm_kib: Option<u64>,
    /// VmRSS KiB at its last sample.
    pub rss_end_kib: Option<u64>,
    /// Seconds between those two samples.
    pub rss_span_s: f64,
}

/// What the chaos soak reports.
#[derive(Debug, Clone, Serialize)]
pub struct ChaosReport {
    /// The seed.
    pub seed: u64,
    /// Minutes run.
    pub minutes: f64,
    /// Agents per scene.
    pub agents: usize,
    /// Scenes per second.
    pub rate_hz: f64,
    /// The daemon's predictor ("default": its own).
    pub predictor: String,
    /// The fault flags of the stream.
    pub fault_flags: Vec<String>,
    /// Publishers sending at once (`--publishers`).
    pub publishers: usize,
    /// Scenes each publisher reported, over all its lives (by slot).
    pub published_per_publisher: Vec<u64>,
    /// Of those, the ones the soak's reader saw answered (any status), by slot.
    pub answered_per_publisher: Vec<u64>,
    /// Where every scene went.
    pub accounting: Accounting,
    /// Restarts by kind.
    pub restarts: BTreeMap<Kind, RestartCount>,
    /// The longest gap of a survived restart, seconds, by kind.
    pub longest_gap_s: BTreeMap<Kind, f64>,
    /// Every restart.
    pub restart_log: Vec<RestartRecord>,
    /// Processes that exited by themselves, by kind.
    pub unexpected_exits: BTreeMap<Kind, u64>,
    /// The longest time between two answers the soak's reader saw, seconds.
    pub longest_answer_gap_s: f64,
    /// Planner incarnations.
    pub planner_runs: u64,
    /// Sets the planners checked (their last reports).
    pub planner_sets: u64,
    /// Answers the planners found wrong. Must be 0.
    pub planner_errors: u64,
    /// The first errors they printed.
    pub planner_first_errors: Vec<String>,
    /// Expected `TimeWentBackwards`, answered Ok (the daemon had lost the reference).
    pub planner_backwards_accepted: u64,
    /// Every daemon incarnation.
    pub daemons: Vec<DaemonLifeReport>,
    /// VmRSS growth of the longest-lived daemon incarnation, KiB (warm to end).
    pub rss_growth_longest_kib: Option<i64>,
    /// Seconds over which that growth was measured.
    pub rss_growth_span_s: f64,
    /// Files and KiB in /dev/shm under the soak's prefix right before the first kill
    /// (every process up).
    pub shm_start: (u64, u64),
    /// The same at the end, all processes still up.
    pub shm_end: (u64, u64),
    /// Whether the last daemon exited cleanly on SIGTERM.
    pub daemon_clean_exit: bool,
}

/// The fault flags drawn from the seed.
fn fault_flags(rng: &mut ChaCha8Rng) -> Vec<String> {
    let mut flags = Vec::new();
    let mut put = |name: &str, value: String| {
        flags.push(format!("--{name}"));
        flags.push(value);
    };
    put("fault-non-finite", rng.random_range(10..=20u64).to_string());
    put(
        "fault-over-capacity",
        rng.random_range(12..=25u64).to_string(),
    );
    put("fault-burst", rng.random_range(40..=80u64).to_string());
    // At most 6: with the scene before it, a burst fits the daemon's queue of 8 even
    // when the daemon does not run before it ends.
    put("fault-burst-size", rng.random_range(3..=6u64).to_string());
    // Frames are 100 ms apart: jitter beyond 50 ms makes some scenes go back in time.
    put(
        "fault-jitter-ms",
        format!("{:.0}", rng.random_range(55.0..80.0f64)),
    );
    put("fault-gap", rng.random_range(30..=60u64).to_string());
    put("fault-gap-steps", rng.random_range(3..=12u64).to_string());
    flags
}

/// Files and KiB allocated in /dev/shm whose names start with `prefix`.
fn shm_usage(prefix: &str) -> (u64, u64) {
    use std::os::unix::fs::MetadataExt;
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return (0, 0);
    };
    let mut files = 0;
    let mut kib = 0;
    for e in entries.flatten() {
        if e.file_name().to_string_lossy().starts_with(prefix) {
            files += 1;
            kib += e.metadata().map_or(0, |m| m.blocks() / 2);
        }
    }
    (files, kib)
}

/// A running process of the soak.
struct Proc {
    child: Child,
    lines: Receiver<String>,
    /// Index into its kind's life table.
    life: usize,
}

impl Proc {
    fn spawn(path: &Path, args: &[String], life: usize) -> anyhow::Result<Proc> {
        let mut child = Command::new(path)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting {}", path.display()))?;
        let stdout = child.stdout.take().context("child stdout")?;
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok(Proc { child, lines, life })
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn kill9(&mut self) {
        // SAFETY: plain syscall on our own child's pid (not reaped yet, so not reused).
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGKILL);
        }
        let _ = self.child.wait();
    }

    /// SIGTERM, then up to `timeout` for it to exit (then SIGKILL); whether it exited
    /// successfully.
    fn terminate(&mut self, timeout: Duration) -> bool {
        if let Ok(Some(status)) = self.child.try_wait() {
            return status.success();
        }
        // SAFETY: as in `kill9`.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Ok(Some(status)) = self.child.try_wait() {
                return status.success();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.kill9();
        false
    }

    fn exited(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(Some(_)))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.kill9();
        }
    }
}

#[derive(Debug)]
struct DaemonLife {
    pid: u32,
    spawned_ns: u64,
    /// The first heartbeat seen: (counter, time).
    first_beat: Option<(u64, u64)>,
    last: Option<DaemonStatus>,
    end_ns: Option<u64>,
    end: &'static str,
    rss: Vec<(u64, u64)>,
}

#[derive(Debug, Default)]
struct PublisherLife {
    /// Which publisher of the soak's N (its slot) this life is.
    slot: usize,
    id: Option<u64>,
    scenes: Vec<(u64, u64)>,
    killed: bool,
}

#[derive(Debug, Default)]
struct PlannerLife {
    report: Option<serde_json::Value>,
}

/// The processes, their lives, and how to start each.
struct Cast<'a> {
    lampd: &'a Path,
    sim: &'a Path,
    serve_args: Vec<String>,
    publish_args: Vec<String>,
    plan_args: Vec<String>,
    run_end: Instant,
    daemon: Option<Proc>,
    /// The publishers' processes, one slot each (`--publishers N`).
    publisher_slots: Vec<Option<Proc>>,
    planners: [Option<Proc>; 2],
    daemons: Vec<DaemonLife>,
    publishers: Vec<PublisherLife>,
    plans: Vec<PlannerLife>,
}

impl Cast<'_> {
    fn start(&mut self, kind: Kind, slot: usize) -> anyhow::Result<()> {
        match kind {
            Kind::Daemon => {
                let life = self.daemons.len();
                let p = Proc::spawn(self.lampd, &self.serve_args, life)?;
                self.daemons.push(DaemonLife {
                    pid: p.pid(),
                    spawned_ns: monotonic_ns(),
                    first_beat: None,
                    last: None,
                    end_ns: None,
                    end: "stopped",
                    rss: Vec::new(),
                });
                self.daemon = Some(p);
            }
            Kind::Publisher => {
                let left = self
                    .run_end
                    .saturating_duration_since(Instant::now())
                    .as_secs_f64()
                    .max(1.0);
                let mut args = self.publish_args.clone();
                args.extend(["--duration-s".to_string(), format!("{left:.3}")]);
                let life = self.publishers.len();
                self.publishers.push(PublisherLife {
                    slot,
                    ..PublisherLife::default()
                });
                self.publisher_slots[slot] = Some(Proc::spawn(self.sim, &args, life)?);
            }
            Kind::Planner => {
                let life = self.plans.len();
                self.plans.push(PlannerLife::default());
                self.planners[slot] = Some(Proc::spawn(self.sim, &self.plan_args, life)?);
            }
        }
        Ok(())
    }

    fn proc_mut(&mut self, kind: Kind, slot: usize) -> &mut Option<Proc> {
        match kind {
            Kind::Daemon => &mut self.daemon,
            Kind::Publisher => &mut self.publisher_slots[slot],
            Kind::Planner => &mut self.planners[slot],
        }
    }

    /// Reads what the publishers and the planners printed.
    fn drain_lines(&mut self) {
        for p in self.publisher_slots.iter().flatten() {
            let life = &mut self.publishers[p.life];
            while let Ok(line) = p.lines.try_recv() {
                parse_publisher_line(&line, life);
            }
        }
        for p in self.planners.iter().flatten() {
            let life = &mut self.plans[p.life];
            while let Ok(line) = p.lines.try_recv() {
                if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line)
                    && v.is_object()
                {
                    life.report = Some(v);
                }
            }
        }
        if let Some(p) = &self.daemon {
            while p.lines.try_recv().is_ok() {}
        }
    }

    /// Kills a process (SIGKILL) and marks its life ended; its last lines are read.
    fn kill(&mut self, kind: Kind, slot: usize, status: &mut lamp_client::StatusReader) {
        if kind == Kind::Daemon {
            // The freshest heartbeat before the kill.
            self.poll_status(status);
        }
        let now = monotonic_ns();
        let Some(mut p) = self.proc_mut(kind, slot).take() else {
            return;
        };
        p.kill9();
        self.ended(kind, &p, now, "killed");
    }

    /// Reads what a process that ended printed to its last line, and marks its life
    /// ended at `now` (`how`: "killed" or "exited"; a publisher's last line may name a
    /// scene it did not send).
    fn ended(&mut self, kind: Kind, p: &Proc, now: u64, how: &'static str) {
        // The line reader ends at EOF once the process is gone.
        let deadline = Instant::now() + Duration::from_secs(2);
        let mut lines = Vec::new();
        loop {
            match p.lines.recv_timeout(Duration::from_millis(50)) {
                Ok(l) => lines.push(l),
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
                Err(mpsc::RecvTimeoutError::Timeout) if Instant::now() >= deadline => break,
                Err(mpsc::RecvTimeoutError::Timeout) => {}
            }
        }
        match kind {
            Kind::Publisher => {
                let life = &mut self.publishers[p.life];
                for l in &lines {
                    parse_publisher_line(l, life);
                }
                life.killed |= how != "stopped";
            }
            Kind::Planner => {
                for l in &lines {
                    if let Ok(v) = serde_json::from_str::<serde_json::Value>(l)
                        && v.is_object()
                    {
                        self.plans[p.life].report = Some(v);
                    }
                }
            }
            Kind::Daemon => {
                let d = &mut self.daemons[p.life];
                d.end_ns = Some(now);
                d.end = how;
            }
        }
    }

    fn poll_status(&mut self, status: &mut lamp_client::StatusReader) {
        let Ok(Some(s)) = status.latest() else {
            return;
        };
        if let Some(d) = self
            .daemons
            .iter_mut()
            .rev()
            .find(|d| d.pid == s.pid && d.end_ns.is_none())
        {
            d.first_beat.get_or_insert((s.heartbeat, s.time_ns));
            if d.last.is_none_or(|l| l.heartbeat < s.heartbeat) {
                d.last = Some(s);
            }
        }
    }
}

fn parse_publisher_line(line: &str, life: &mut PublisherLife) {
    let field = |key: &str| {
        line.split_whitespace()
            .find_map(|f| f.strip_prefix(key))
            .and_then(|v| v.parse::<u64>().ok())
    };
    if line.starts_with("publisher ") {
        life.id = field("id=");
    } else if line.starts_with("sent ")
        && let (Some(seq), Some(t)) = (field("seq="), field("t="))
    {
        life.scenes.push((seq, t));
    }
}

/// The soak's own reader: every set on `<ns>/predictions`, until `stop`.
fn read_answers(
    settings: IpcSettings,
    stop: Arc<AtomicBool>,
    out: Arc<Mutex<Vec<AnswerRecord>>>,
    ready: mpsc::Sender<anyhow::Result<()>>,
) {
    let attached = Attachment::attach_named(&settings, "lampd-soak-reader")
        .and_then(|a| a.prediction_reader().map(|r| (a, r)));
    let (_lamp, reader) = match attached {
        Ok(pair) => {
            let _ = ready.send(Ok(()));
            pair
        }
        Err(e) => {
            let _ = ready.send(Err(e.into()));
            return;
        }
    };
    let mut batch = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        let got = reader.wait_until(Duration::from_millis(100), "at all", |set| {
            let h = set.header;
            batch.push(AnswerRecord {
                publisher_id: h.publisher_id,
                sequence: h.sequence,
                scene_status: h.scene_status,
                received_ns: h.received_time_ns,
                seen_ns: monotonic_ns(),
            });
            false
        });
        match got {
            Ok(_) | Err(WaitError::Timeout { .. }) => {}
            Err(e) => {
                tracing::warn!(error = %e, "the soak's reader: waiting for sets failed");
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        if !batch.is_empty()
            && let Ok(mut v) = out.lock()
        {
            v.append(&mut batch);
        }
    }
}

/// Runs the chaos soak in the namespace of `settings` (already private to it); `work`
/// is a folder for its daemon config.
pub fn run(
    config: &SoakConfig,
    chaos: &ChaosSettings,
    lampd: &Path,
    sim: &Path,
    settings: &IpcSettings,
    ns_args: &[String],
    work: &Path,
) -> anyhow::Result<ChaosReport> {
    if !(chaos.every_s > 0.0 && chaos.max_down_s >= 0.0) {
        bail!("soak --chaos: --chaos-every-s must be positive and --chaos-max-down-s not negative");
    }
    if !(1..=16).contains(&chaos.reader_buffer) {
        bail!("soak --chaos: --reader-buffer must be 1 to 16");
    }
    let mut rng = ChaCha8Rng::seed_from_u64(chaos.seed);
    let faults = if chaos.faults {
        fault_flags(&mut rng)
    } else {
        Vec::new()
    };
    let daemon_config: PathBuf = work.join("lampd-chaos.toml");
    std::fs::write(
        &daemon_config,
        format!("[ipc]\nreader_buffer = {}\n", chaos.reader_buffer),
    )
    .with_context(|| format!("writing {}", daemon_config.display()))?;
    let mut serve_args = vec!["serve".to_string(), "--config".to_string()];
    serve_args.push(daemon_config.display().to_string());
    serve_args.extend(ns_args.iter().cloned());
    if !config.predictor.is_empty() {
        serve_args.extend(["--predictor".to_string(), config.predictor.clone()]);
    }
    let mut stream = vec![
        "--agents".to_string(),
        config.agents.to_string(),
        "--target-every".to_string(),
        config.target_every.to_string(),
        "--seed".to_string(),
        chaos.seed.to_string(),
    ];
    stream.extend(faults.iter().cloned());
    let mut publish_args = vec!["publish".to_string()];
    publish_args.extend(ns_args.iter().cloned());
    publish_args.extend(stream.iter().cloned());
    publish_args.extend(
        [
            "--rate-hz",
            &config.rate_hz.to_string(),
            "--wait-s",
            "600",
            "--print-sent",
        ]
        .map(String::from),
    );
    let mut plan_args = vec!["plan".to_string()];
    plan_args.extend(ns_args.iter().cloned());
    plan_args.extend(stream.iter().cloned());
    plan_args.extend(["--json", "--progress-s", "1", "--wait-s", "100000"].map(String::from));

    let seconds = config.minutes * 60.0;
    let t0 = Instant::now();
    let t0_ns = monotonic_ns();
    let mut cast = Cast {
        lampd,
        sim,
        serve_args,
        publish_args,
        plan_args,
        run_end: t0 + Duration::from_secs_f64(seconds),
        daemon: None,
        publisher_slots: (0..config.publishers).map(|_| None).collect(),
        planners: [None, None],
        daemons: Vec::new(),
        publishers: Vec::new(),
        plans: Vec::new(),
    };
    cast.start(Kind::Daemon, 0)?;
    let (_lamp, mut status) = await_daemon(
        settings,
        Duration::from_secs(120),
        Duration::from_millis(50),
        Duration::from_secs(60),
    )?;
    cast.poll_status(&mut status);
    let prefix = settings.iceoryx_prefix.clone().unwrap_or_default();
    // Taken when every process is up, right before the first kill.
    let mut shm_start = None;
    let stop_reader = Arc::new(AtomicBool::new(false));
    let answers = Arc::new(Mutex::new(Vec::<AnswerRecord>::new()));
    let (ready_tx, ready_rx) = mpsc::channel();
    let reader = {
        let (settings, stop, out) = (settings.clone(), stop_reader.clone(), answers.clone());
        std::thread::spawn(move || read_answers(settings, stop, out, ready_tx))
    };
    ready_rx
        .recv()
        .context("the soak's reader thread ended")?
        .context("the soak's reader could not attach")?;
    cast.start(Kind::Planner, 0)?;
    cast.start(Kind::Planner, 1)?;
    std::thread::sleep(Duration::from_millis(500));
    for slot in 0..config.publishers {
        cast.start(Kind::Publisher, slot)?;
    }
    let at = |ns: u64| ns.saturating_sub(t0_ns) as f64 / 1e9;
    println!(
        "chaos soak: {:.1} min, {} agents at {} Hz from {} publisher(s), seed {}, a kill every {:.1} s on average; faults {}",
        config.minutes,
        config.agents,
        config.rate_hz,
        config.publishers,
        chaos.seed,
        chaos.every_s,
        if faults.is_empty() {
            "off".to_string()
        } else {
            faults.join(" ")
        }
    );

    let chaos_end = t0 + Duration::from_secs_f64(seconds - (seconds * 0.25).min(15.0));
    let draw_wait = |rng: &mut ChaCha8Rng| {
        Duration::from_secs_f64(chaos.every_s * rng.random_range(0.5..1.5f64))
    };
    let mut next_event = Instant::now() + draw_wait(&mut rng);
    let mut round: Vec<Kind> = Vec::new();
    // Restarts due: (kind, slot, restart at, killed ns, by chaos).
    let mut pending: Vec<(Kind, usize, Instant, u64, bool)> = Vec::new();
    let mut restarts: Vec<Restart> = Vec::new();
    let mut unexpected: BTreeMap<Kind, u64> = BTreeMap::new();
    let sample_every = Duration::from_secs_f64(config.sample_s.clamp(0.05, 1.0));
    let mut next_sample = Instant::now();
    let mut publisher_done = vec![false; config.publishers];
    loop {
        let now = Instant::now();
        cast.drain_lines();
        cast.poll_status(&mut status);
        if now >= next_sample {
            next_sample += sample_every;
            if let Some(p) = &cast.daemon {
                let kib = vm_rss_kib(p.pid());
                if kib > 0 {
                    cast.daemons[p.life].rss.push((monotonic_ns(), kib));
                }
            }
        }
        // Processes that exited by themselves.
        let every_process = std::iter::once((Kind::Daemon, 0))
            .chain((0..config.publishers).map(|slot| (Kind::Publisher, slot)))
            .chain([(Kind::Planner, 0), (Kind::Planner, 1)]);
        for (kind, slot) in every_process {
            let exited = cast.proc_mut(kind, slot).as_mut().is_some_and(Proc::exited);
            if !exited {
                continue;
            }
            let ended_ns = monotonic_ns();
            let Some(p) = cast.proc_mut(kind, slot).take() else {
                continue;
            };
            if kind == Kind::Publisher && now >= cast.run_end - Duration::from_secs(1) {
                // Its --duration-s is over: the normal end.
                cast.ended(kind, &p, ended_ns, "stopped");
                publisher_done[slot] = true;
                continue;
            }
            cast.ended(kind, &p, ended_ns, "exited");
            *unexpected.entry(kind).or_default() += 1;
            tracing::warn!(
                kind = kind.name(),
                "a process exited by itself; starting it again"
            );
            // Half a second later, so a process that cannot start does not spin.
            pending.push((
                kind,
                slot,
                now + Duration::from_millis(500),
                ended_ns,
                false,
            ));
        }
        let due: Vec<_> = pending.iter().copied().filter(|p| now >= p.2).collect();
        pending.retain(|p| now < p.2);
        for (kind, slot, _, killed_ns, by_chaos) in due {
            cast.start(kind, slot)?;
            let life = match kind {
                Kind::Daemon => cast.daemons.len() - 1,
                Kind::Publisher => cast.publishers.len() - 1,
                Kind::Planner => cast.plans.len() - 1,
            };
            restarts.push((kind, slot, killed_ns, monotonic_ns(), by_chaos, life));
            next_event = Instant::now() + draw_wait(&mut rng);
        }
        if pending.is_empty() && now >= next_event && now < chaos_end {
            if round.is_empty() {
                round = vec![Kind::Daemon, Kind::Publisher, Kind::Planner];
                round.shuffle(&mut rng);
            }
            let kind = round.pop().unwrap_or(Kind::Daemon);
            // (One publisher draws nothing, so a seed's chaos is what it was before
            // there could be several.)
            let slot = match kind {
                Kind::Planner => rng.random_range(0..2usize),
                Kind::Publisher if config.publishers > 1 => rng.random_range(0..config.publishers),
                Kind::Publisher | Kind::Daemon => 0,
            };
            let down = Duration::from_secs_f64(rng.random_range(0.0..=chaos.max_down_s));
            if cast.proc_mut(kind, slot).is_some() {
                shm_start.get_or_insert_with(|| shm_usage(&prefix));
                let killed_ns = monotonic_ns();
                cast.kill(kind, slot, &mut status);
                println!(
                    "  t {:7.1} s  kill -9 {}{}, down {:.1} s",
                    at(killed_ns),
                    kind.name(),
                    slot_label(kind, slot, config.publishers),
                    down.as_secs_f64()
                );
                pending.push((kind, slot, Instant::now() + down, killed_ns, true));
            }
        }
        if now >= cast.run_end && pending.is_empty() {
            break;
        }
        if now >= cast.run_end + Duration::from_secs(120) {
            bail!("soak --chaos: a restart did not happen in time");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // The end: the publishers finish their --duration-s, the daemon answers what it has.
    let wait_publishers = Instant::now();
    for (slot, done) in publisher_done.iter().enumerate() {
        while !done && cast.publisher_slots[slot].is_some() {
            cast.drain_lines();
            cast.poll_status(&mut status);
            if cast.publisher_slots[slot]
                .as_mut()
                .is_some_and(Proc::exited)
            {
                break;
            }
            if wait_publishers.elapsed() > Duration::from_secs(60) {
                if let Some(p) = cast.publisher_slots[slot].as_mut() {
                    p.terminate(Duration::from_secs(5));
                }
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if let Some(p) = cast.publisher_slots[slot].take() {
            cast.ended(Kind::Publisher, &p, monotonic_ns(), "stopped");
        }
    }
    let end_of_scenes = monotonic_ns();
    // Settled: a heartbeat after the last scene with nothing left in the pipeline.
    let settle = Instant::now();
    while settle.elapsed() < Duration::from_secs(30) {
        cast.drain_lines();
        cast.poll_status(&mut status);
        let settled = cast.daemons.last().and_then(|d| d.last).is_some_and(|h| {
            h.time_ns > end_of_scenes + 200_000_000
                && h.scenes_received == h.sets_published + h.scenes_dropped
        });
        if settled {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let shm_end = shm_usage(&prefix);
    let shm_start = shm_start.unwrap_or(shm_end);
    for slot in 0..2 {
        if let Some(mut p) = cast.planners[slot].take() {
            p.terminate(Duration::from_secs(15));
            cast.ended(Kind::Planner, &p, monotonic_ns(), "stopped");
        }
    }
    // Sets still on their way to the reader.
    std::thread::sleep(Duration::from_millis(300));
    stop_reader.store(true, Ordering::Relaxed);
    let _ = reader.join();
    let end_ns = monotonic_ns();
    let mut daemon_clean_exit = false;
    if let Some(mut p) = cast.daemon.take() {
        daemon_clean_exit = p.terminate(Duration::from_secs(15));
        cast.ended(Kind::Daemon, &p, end_ns, "stopped");
    }
    let answers = answers.lock().map(|v| v.clone()).unwrap_or_default();

    let report = build_report(Finished {
        config,
        seed: chaos.seed,
        faults,
        cast: &cast,
        answers: &answers,
        restarts: &restarts,
        unexpected,
        t0_ns,
        end_ns,
        shm_start,
        shm_end,
        daemon_clean_exit,
    });
    print_report(&report);
    Ok(report)
}

/// A restart as the run loop records it: kind, slot, killed (or exited) ns, started
/// again ns, whether the chaos killed it, and the index of the new life.
type Restart = (Kind, usize, u64, u64, bool, usize);

/// What a finished run leaves for its report.
struct Finished<'a, 'c> {
    config: &'a SoakConfig,
    seed: u64,
    faults: Vec<String>,
    cast: &'a Cast<'c>,
    answers: &'a [AnswerRecord],
    restarts: &'a [Restart],
    unexpected: BTreeMap<Kind, u64>,
    t0_ns: u64,
    end_ns: u64,
    shm_start: (u64, u64),
    shm_end: (u64, u64),
    daemon_clean_exit: bool,
}

/// The accounting, the restarts and their gaps, the planners' checks and the memory.
fn build_report(f: Finished<'_, '_>) -> ChaosReport {
    let Finished {
        config,
        seed,
        faults,
        cast,
        answers,
        restarts,
        unexpected,
        t0_ns,
        end_ns,
        shm_start,
        shm_end,
        daemon_clean_exit,
    } = f;
    let at = |ns: u64| ns.saturating_sub(t0_ns) as f64 / 1e9;
    let period_ns = crate::config::ServeConfig::builtin().serve.heartbeat_ms * 1_000_000;
    let windows: Vec<DaemonWindow> = cast
        .daemons
        .iter()
        .map(|d| DaemonWindow {
            spawned_ns: d.spawned_ns,
            // A missed first heartbeat: the latest it can have been (heartbeats are at
            // least a period apart), so the live window never starts before it.
            live_ns: d
                .first_beat
                .map(|(n, t)| t.saturating_sub(n.saturating_sub(1) * period_ns)),
            last: d.last,
            end_ns: d.end_ns.unwrap_or(end_ns),
            killed: d.end != "stopped",
        })
        .collect();
    let mut scenes = Vec::new();
    for p in &cast.publishers {
        let Some(id) = p.id else { continue };
        let n = p.scenes.len();
        for (i, &(seq, t)) in p.scenes.iter().enumerate() {
            scenes.push(SceneRecord {
                publisher_id: id,
                sequence: seq,
                sent_ns: t,
                cut: p.killed && i + 1 == n,
            });
        }
    }
    let accounting = account(&scenes, answers, &windows);
    let answered: std::collections::HashSet<(u64, u64)> = answers
        .iter()
        .map(|a| (a.publisher_id, a.sequence))
        .collect();
    let mut published_per_publisher = vec![0u64; cast.publisher_slots.len()];
    let mut answered_per_publisher = vec![0u64; cast.publisher_slots.len()];
    for p in &cast.publishers {
        let (Some(id), Some(published), Some(got)) = (
            p.id,
            published_per_publisher.get_mut(p.slot),
            answered_per_publisher.get_mut(p.slot),
        ) else {
            continue;
        };
        *published += p.scenes.len() as u64;
        *got += p
            .scenes
            .iter()
            .filter(|(seq, _)| answered.contains(&(id, *seq)))
            .count() as u64;
    }

    // Restarts and their gaps.
    let mut seen_sorted: Vec<u64> = answers.iter().map(|a| a.seen_ns).collect();
    seen_sorted.sort_unstable();
    let longest_answer_gap_s = seen_sorted
        .windows(2)
        .map(|w| (w[1] - w[0]) as f64 / 1e9)
        .fold(0.0, f64::max);
    let mut restart_log = Vec::new();
    for &(kind, slot, killed_ns, respawned_ns, by_chaos, life) in restarts {
        let back_ns = match kind {
            Kind::Daemon => {
                let end = windows.get(life).map_or(u64::MAX, |w| w.end_ns);
                answers
                    .iter()
                    .filter(|a| a.received_ns >= respawned_ns && a.received_ns <= end)
                    .map(|a| a.seen_ns)
                    .min()
            }
            Kind::Publisher => cast.publishers.get(life).and_then(|p| p.id).and_then(|id| {
                answers
                    .iter()
                    .filter(|a| a.publisher_id == id)
                    .map(|a| a.seen_ns)
                    .min()
            }),
            Kind::Planner => cast
                .plans
                .get(life)
                .and_then(|p| p.report.as_ref())
                .and_then(|r| r["first_set_ns"].as_u64()),
        };
        restart_log.push(RestartRecord {
            kind,
            slot,
            killed_at_s: at(killed_ns),
            down_s: respawned_ns.saturating_sub(killed_ns) as f64 / 1e9,
            by_chaos,
            gap_s: back_ns.map(|b| b.saturating_sub(killed_ns) as f64 / 1e9),
        });
    }
    let mut restarts_by_kind: BTreeMap<Kind, RestartCount> = BTreeMap::new();
    let mut longest_gap_s: BTreeMap<Kind, f64> = BTreeMap::new();
    for r in &restart_log {
        let e = restarts_by_kind.entry(r.kind).or_default();
        e.done += 1;
        if let Some(g) = r.gap_s {
            e.survived += 1;
            let m = longest_gap_s.entry(r.kind).or_insert(0.0);
            *m = m.max(g);
        }
    }
    // Planners: the last report of each incarnation.
    let (mut planner_sets, mut planner_errors, mut backwards) = (0, 0, 0);
    let mut first_errors = Vec::new();
    for p in &cast.plans {
        let Some(r) = &p.report else { continue };
        planner_sets += r["count"].as_u64().unwrap_or(0);
        planner_errors += r["errors"].as_u64().unwrap_or(0);
        backwards += r["backwards_accepted"].as_u64().unwrap_or(0);
        for e in r["first_errors"].as_array().into_iter().flatten() {
            if first_errors.len() < 10
                && let Some(s) = e.as_str()
            {
                first_errors.push(s.to_string());
            }
        }
    }
    // Daemon lives and memory.
    let warm_ns = 5_000_000_000u64;
    let daemons: Vec<DaemonLifeReport> = cast
        .daemons
        .iter()
        .zip(&windows)
        .map(|(d, w)| {
            let warm = w
                .live_ns
                .and_then(|live| d.rss.iter().find(|(t, _)| *t >= live + warm_ns));
            let last = d.rss.last();
            let span = match (warm, last) {
                (Some(a), Some(b)) if b.0 > a.0 => (b.0 - a.0) as f64 / 1e9,
                _ => 0.0,
            };
            DaemonLifeReport {
                pid: d.pid,
                started_at_s: at(d.spawned_ns),
                startup_s: w
                    .live_ns
                    .map(|l| l.saturating_sub(d.spawned_ns) as f64 / 1e9),
                live_s: w
                    .live_ns
                    .map_or(0.0, |l| w.end_ns.saturating_sub(l) as f64 / 1e9),
                end: d.end.to_string(),
                scenes_received: d.last.map_or(0, |h| h.scenes_received),
                sets_published: d.last.map_or(0, |h| h.sets_published),
                scenes_dropped: d.last.map_or(0, |h| h.scenes_dropped),
                scenes_rejected: d.last.map_or(0, |h| h.scenes_rejected),
                rss_warm_kib: warm.map(|w| w.1),
                rss_end_kib: if warm.is_some() {
                    last.map(|l| l.1)
                } else {
                    None
                },
                rss_span_s: span,
            }
        })
        .collect();
    let longest = daemons
        .iter()
        .filter(|d| d.rss_warm_kib.is_some())
        .max_by(|a, b| a.rss_span_s.total_cmp(&b.rss_span_s));
    ChaosReport {
        seed,
        minutes: config.minutes,
        agents: config.agents,
        rate_hz: config.rate_hz,
        predictor: if config.predictor.is_empty() {
            "default".to_string()
        } else {
            config.predictor.clone()
        },
        fault_flags: faults,
        publishers: cast.publisher_slots.len(),
        published_per_publisher,
        answered_per_publisher,
        accounting,
        restarts: restarts_by_kind,
        longest_gap_s,
        restart_log,
        unexpected_exits: unexpected,
        longest_answer_gap_s,
        planner_runs: cast.plans.len() as u64,
        planner_sets,
        planner_errors,
        planner_first_errors: first_errors,
        planner_backwards_accepted: backwards,
        rss_growth_longest_kib: longest
            .and_then(|d| Some(d.rss_end_kib? as i64 - d.rss_warm_kib? as i64)),
        rss_growth_span_s: longest.map_or(0.0, |d| d.rss_span_s),
        daemons,
        shm_start,
        shm_end,
        daemon_clean_exit,
    }
}

/// Prints the report as text.
pub fn print_report(r: &ChaosReport) {
    let a = &r.accounting;
    println!("chaos soak report (seed {}):", r.seed);
    println!(
        "  scenes published                                   {:>7}",
        a.published
    );
    println!(
        "    answered Ok                                      {:>7}",
        a.answered_ok
    );
    for (code, n) in &a.refused {
        println!("    refused {code:<40} {n:>7}");
    }
    let rows = [
        ("dropped and counted by the daemon", a.dropped_counted),
        ("published while no daemon was live", a.no_daemon_live),
        (
            "published after a killed daemon's last heartbeat",
            a.after_last_heartbeat,
        ),
        (
            "in a daemon's pipeline at its last heartbeat",
            a.in_pipeline,
        ),
        (
            "last line of a killed publisher, unanswered",
            a.cut_by_publisher_kill,
        ),
        (
            "missed (never reached the daemon) and counted",
            a.missed_counted,
        ),
        ("lost unaccounted", a.lost_unaccounted),
    ];
    for (name, n) in rows {
        println!("    {name:<48} {n:>7}");
    }
    if r.publishers > 1 {
        let each: Vec<String> = r
            .published_per_publisher
            .iter()
            .zip(&r.answered_per_publisher)
            .map(|(published, answered)| format!("{answered} of {published}"))
            .collect();
        println!("  answered per publisher: {}", each.join(", "));
    }
    println!(
        "  checks: answers to unknown scenes {}, duplicate answers {}, counted drops not matched {}, sets the soak's reader missed >= {}",
        a.answers_to_unknown_scenes,
        a.duplicate_answers,
        a.drops_not_matched,
        a.reader_missed_at_least
    );
    let kinds = [Kind::Daemon, Kind::Publisher, Kind::Planner];
    let restarts: Vec<String> = kinds
        .iter()
        .map(|k| {
            let RestartCount { done, survived } = r.restarts.get(k).copied().unwrap_or_default();
            let gap = r
                .longest_gap_s
                .get(k)
                .map_or("-".to_string(), |g| format!("{g:.2} s"));
            format!("{} {survived}/{done} (longest gap {gap})", k.name())
        })
        .collect();
    println!("  restarts survived: {}", restarts.join(", "));
    if !r.unexpected_exits.is_empty() {
        println!("  unexpected exits: {:?}", r.unexpected_exits);
    }
    for x in &r.restart_log {
        println!(
            "    t {:7.1} s  {}{}  down {:.2} s  back after {}",
            x.killed_at_s,
            x.kind.name(),
            slot_label(x.kind, x.slot, r.publishers),
            x.down_s,
            x.gap_s.map_or("never".to_string(), |g| format!("{g:.2} s"))
        );
    }
    println!(
        "  longest time between two answers: {:.2} s",
        r.longest_answer_gap_s
    );
    println!(
        "  planners: {} runs, {} sets checked, {} wrong (expected TimeWentBackwards answered Ok after a loss or a restart: {})",
        r.planner_runs, r.planner_sets, r.planner_errors, r.planner_backwards_accepted
    );
    for e in &r.planner_first_errors {
        println!("    {e}");
    }
    for d in &r.daemons {
        println!(
            "  lampd pid {} from t {:.1} s: up in {}, live {:.1} s, {}; received {} published {} dropped {} refused {}; rss {} -> {} KiB over {:.0} s",
            d.pid,
            d.started_at_s,
            d.startup_s.map_or("-".to_string(), |s| format!("{s:.2} s")),
            d.live_s,
            d.end,
            d.scenes_received,
            d.sets_published,
            d.scenes_dropped,
            d.scenes_rejected,
            d.rss_warm_kib.map_or("-".to_string(), |v| v.to_string()),
            d.rss_end_kib.map_or("-".to_string(), |v| v.to_string()),
            d.rss_span_s
        );
    }
    match r.rss_growth_longest_kib {
        Some(g) => println!(
            "  lampd resident memory growth (longest-lived incarnation, warm to end): {g:+} KiB over {:.0} s",
            r.rss_growth_span_s
        ),
        None => println!("  lampd resident memory growth: no incarnation lived past its warm-up"),
    }
    println!(
        "  /dev/shm under the soak's prefix: {} files {} KiB at the start, {} files {} KiB at the end; last lampd exited cleanly on SIGTERM: {}",
        r.shm_start.0, r.shm_start.1, r.shm_end.0, r.shm_end.1, r.daemon_clean_exit
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(publisher_id: u64, sequence: u64, sent_ns: u64) -> SceneRecord {
        SceneRecord {
            publisher_id,
            sequence,
            sent_ns,
            cut: false,
        }
    }

    fn answer(publisher_id: u64, sequence: u64, status: SceneStatus, at: u64) -> AnswerRecord {
        AnswerRecord {
            publisher_id,
            sequence,
            scene_status: status.code(),
            received_ns: at,
            seen_ns: at + 1,
        }
    }

    fn beat(time_ns: u64, received: u64, published: u64, dropped: u64) -> DaemonStatus {
        let mut s = *lamp_shared::zeroed_box::<DaemonStatus>();
        s.time_ns = time_ns;
        s.heartbeat = 1;
        s.scenes_received = received;
        s.sets_published = published;
        s.scenes_dropped = dropped;
        s
    }

    #[test]
    fn every_scene_lands_in_one_row() {
        // Daemon 1 live 100..=300 (last heartbeat at 250), killed at 300; daemon 2 live
        // 400..=1000, stopped.
        let daemons = [
            DaemonWindow {
                spawned_ns: 90,
                live_ns: Some(100),
                // 6 received: 2 answered, 2 dropped, 2 in the pipeline.
                last: Some(beat(250, 6, 2, 2)),
                end_ns: 300,
                killed: true,
            },
            DaemonWindow {
                spawned_ns: 350,
                live_ns: Some(400),
                last: Some(beat(990, 3, 2, 1)),
                end_ns: 1000,
                killed: false,
            },
        ];
        let mut scenes = vec![
            scene(7, 1, 50),  // before any daemon: no daemon live
            scene(7, 2, 110), // answered Ok
            scene(7, 3, 120), // refused
            scene(7, 4, 130), // dropped
            scene(7, 5, 140), // dropped
            scene(7, 6, 150), // in the pipeline
            scene(7, 7, 160), // in the pipeline
            scene(7, 8, 260), // after the last heartbeat of a killed daemon
            scene(7, 9, 320), // between the daemons: no daemon live
            scene(9, 1, 500), // a new publisher numbering from 1: answered
            scene(9, 2, 510), // dropped by daemon 2
            scene(9, 3, 520), // lost
        ];
        let answers = [
            answer(7, 2, SceneStatus::Ok, 111),
            answer(7, 3, SceneStatus::TooManyAgents, 121),
            answer(9, 1, SceneStatus::Ok, 501),
            answer(9, 9, SceneStatus::Ok, 600),
        ];
        let a = account(&scenes, &answers, &daemons);
        assert_eq!(a.published, 12);
        assert_eq!(a.answered_ok, 2);
        assert_eq!(a.refused.get("TooManyAgents"), Some(&1));
        assert_eq!(a.no_daemon_live, 2);
        assert_eq!(a.after_last_heartbeat, 1);
        assert_eq!(a.dropped_counted, 3);
        assert_eq!(a.in_pipeline, 2);
        assert_eq!(a.lost_unaccounted, 1);
        assert_eq!(a.answers_to_unknown_scenes, 1);
        // Daemon 2 published 2 by its heartbeat; the reader saw 2 of its window.
        assert_eq!(a.reader_missed_at_least, 0);
        let rows = a.answered_ok
            + a.refused.values().sum::<u64>()
            + a.dropped_counted
            + a.no_daemon_live
            + a.after_last_heartbeat
            + a.in_pipeline
            + a.cut_by_publisher_kill
            + a.missed_counted
            + a.lost_unaccounted;
        assert_eq!(rows, a.published);
        // A scene sent while daemon 2 was starting (360 < 400) is no daemon's, unless
        // daemon 2 counted a drop it cannot match in its window.
        let mut early = scenes.clone();
        early.push(scene(9, 0, 360));
        let b = account(&early, &answers, &daemons);
        assert_eq!((b.no_daemon_live, b.dropped_counted), (3, 3));
        let mut more_drops = daemons;
        more_drops[1].last = Some(beat(990, 4, 1, 3));
        let b = account(&early, &answers, &more_drops);
        assert_eq!((b.no_daemon_live, b.dropped_counted), (2, 5));
        assert_eq!((b.lost_unaccounted, b.drops_not_matched), (0, 0));
        // The lost scene was the last line of a killed publisher: accounted.
        scenes[11].cut = true;
        let a = account(&scenes, &answers, &daemons);
        assert_eq!((a.cut_by_publisher_kill, a.lost_unaccounted), (1, 0));
        scenes[11].cut = false;
        // Or daemon 2 counted it missed (its scene queue overflowed): accounted.
        let mut missed = daemons;
        let mut beat_missed = beat(990, 3, 2, 1);
        beat_missed.scenes_missed = 1;
        missed[1].last = Some(beat_missed);
        let a = account(&scenes, &answers, &missed);
        assert_eq!((a.missed_counted, a.lost_unaccounted), (1, 0));
        // The same sequence of another publisher is another scene; a second answer to
        // one scene is a duplicate.
        let mut twice = answers.to_vec();
        twice.push(answer(7, 2, SceneStatus::Ok, 112));
        assert_eq!(account(&scenes, &twice, &daemons).duplicate_answers, 1);
    }

    #[test]
    fn a_daemon_that_never_came_up_has_no_window() {
        let daemons = [DaemonWindow {
            spawned_ns: 0,
            live_ns: None,
            last: None,
            end_ns: 1000,
            killed: true,
        }];
        let a = account(&[scene(1, 1, 10)], &[], &daemons);
        assert_eq!((a.no_daemon_live, a.lost_unaccounted), (1, 0));
    }

    #[test]
    fn fault_flags_come_from_the_seed() {
        let a = fault_flags(&mut ChaCha8Rng::seed_from_u64(3));
        let b = fault_flags(&mut ChaCha8Rng::seed_from_u64(3));
        assert_eq!(a, b);
        assert_eq!(a.len(), 14);
        let size: u64 = a[7].parse().unwrap();
        assert!((3..=6).contains(&size));
    }

    #[test]
    fn publisher_lines_parse() {
        let mut life = PublisherLife::default();
        parse_publisher_line("publisher id=42 pid=7", &mut life);
        parse_publisher_line("sent seq=1 t=100", &mut life);
        parse_publisher_line("sent seq=2", &mut life);
        parse_publisher_line("{\"published\": 2}", &mut life);
        assert_eq!(life.id, Some(42));
        assert_eq!(life.scenes, vec![(1, 100)]);
    }
}
