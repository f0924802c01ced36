//! `lamp-sim plan`: a synthetic planner that checks every prediction set it reads.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use anyhow::Context;
use hdrhistogram::Histogram;
use lamp_shared::{PredictionSet, SceneId, monotonic_ns};
use lamp_sim::{Replay, StreamOrder};

use super::{IpcArgs, StreamArgs, install_stop_handler, open_with_retry, stop_requested};

/// Arguments of `lamp-sim plan`.
#[derive(Debug, clap::Args)]
pub struct PlanArgs {
    #[command(flatten)]
    ipc: IpcArgs,
    #[command(flatten)]
    stream: StreamArgs,
    /// Stop after this many sets (0: no limit).
    #[arg(long, default_value_t = 0)]
    count: u64,
    /// Stop after this many seconds (0: no limit).
    #[arg(long, default_value_t = 0.0)]
    duration_s: f64,
    /// Stop when no set came for this many seconds after the first (0: never).
    #[arg(long, default_value_t = 0.0)]
    idle_exit_s: f64,
    /// How long to wait for the daemon to come up, seconds.
    #[arg(long, default_value_t = 30.0)]
    wait_s: f64,
    /// A set is stale when publish-to-receive latency exceeds this, milliseconds.
    #[arg(long, default_value_t = 100.0)]
    stale_ms: f64,
    /// Print `ready` once attached (for scripts that start the publisher next).
    #[arg(long)]
    ready: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
    /// Also print the summary so far as one JSON line (`"done": false`) every this many
    /// seconds (0: never), so a planner that is killed leaves its figures behind.
    #[arg(long, default_value_t = 0.0)]
    progress_s: f64,
    /// Exit with an error when any set did not answer its scene correctly.
    #[arg(long)]
    strict: bool,
}

/// The answers of one scene stream: the scenes of one publisher, by
/// [`SceneId::publisher_id`] (a restarted publisher, or a second one numbering its scenes
/// alike, is a stream of its own).
#[derive(Debug)]
struct Stream {
    /// The daemon's time-order check replayed for this stream (its time base from the
    /// first answer read).
    order: StreamOrder,
    /// Sequences answered.
    answered: BTreeSet<u64>,
    /// The highest sequence answered.
    last_seq: u64,
}

impl Stream {
    /// Scenes between the first and the last answered that were not answered.
    fn holes(&self) -> u64 {
        match (self.answered.first(), self.answered.last()) {
            (Some(first), Some(last)) => {
                (last - first + 1).saturating_sub(self.answered.len() as u64)
            }
            _ => 0,
        }
    }
}

/// Checks sets against the replayed scenes and keeps the figures. A set is matched to
/// its scene by the full scene identity ([`SceneId`]: publisher id and sequence), never
/// by the sequence alone.
struct Checker {
    replay: Replay,
    histogram: Histogram<u64>,
    count: u64,
    stale: u64,
    out_of_order: u64,
    errors: u64,
    first_errors: Vec<String>,
    /// One per publisher id.
    streams: BTreeMap<u64, Stream>,
    /// Scenes expected back `TimeWentBackwards` that came back `Ok` (the scene that
    /// set the daemon's latest time was lost before it read it, or the daemon was
    /// restarted since).
    backwards_accepted: u64,
    scene_status: BTreeMap<String, u64>,
    agent_status: BTreeMap<String, u64>,
    stale_ns: u64,
    /// When the first and the last set were read, [`monotonic_ns`].
    first_set_ns: Option<u64>,
    last_set_ns: Option<u64>,
}

impl Checker {
    fn new(replay: Replay, stale_ns: u64) -> anyhow::Result<Checker> {
        Ok(Checker {
            replay,
            histogram: Histogram::new_with_bounds(1, 600_000_000, 3).context("histogram")?,
            count: 0,
            stale: 0,
            out_of_order: 0,
            errors: 0,
            first_errors: Vec::new(),
            streams: BTreeMap::new(),
            backwards_accepted: 0,
            scene_status: BTreeMap::new(),
            agent_status: BTreeMap::new(),
            stale_ns,
            first_set_ns: None,
            last_set_ns: None,
        })
    }

    fn error(&mut self, message: String) {
        self.errors += 1;
        if self.first_errors.len() < 10 {
            eprintln!("plan: {message}");
            self.first_errors.push(message);
        }
    }

    fn check(&mut self, set: &PredictionSet, received_ns: u64) {
        let h = set.header;
        let id: SceneId = h.scene_id();
        if h.sequence < self.replay.start_sequence() {
            // A set of an earlier stream (the newest one is kept for late subscribers).
            return;
        }
        self.count += 1;
        self.first_set_ns.get_or_insert(received_ns);
        self.last_set_ns = Some(received_ns);
        let latency_ns = received_ns.saturating_sub(h.scene_publish_time_ns);
        let _ = self.histogram.record((latency_ns / 1000).max(1));
        if latency_ns > self.stale_ns {
            self.stale += 1;
        }
        let status_name = match set.scene_status() {
            Some(s) => format!("{s:?}"),
            None => format!("code {}", h.scene_status),
        };
        *self.scene_status.entry(status_name).or_default() += 1;
        // The stream's time base, from the first set of that publisher read.
        let replay = &self.replay;
        let stream = self
            .streams
            .entry(id.publisher_id)
            .or_insert_with(|| Stream {
                order: StreamOrder::new(replay.time_base_of(h.sequence, h.capture_time_ns)),
                answered: BTreeSet::new(),
                last_seq: h.sequence,
            });
        // Sets may come out of order (the daemon answers refused scenes at once and
        // predicts the others on workers); each scene is answered at most once.
        if h.sequence < stream.last_seq {
            self.out_of_order += 1;
        }
        stream.last_seq = stream.last_seq.max(h.sequence);
        if !stream.answered.insert(h.sequence) {
            self.error(format!("scene {id} answered twice"));
            return;
        }
        let expected = match self.replay.expect(h.sequence, &mut stream.order) {
            Ok(e) => e,
            Err(e) => {
                self.error(format!("set for scene {id}: cannot rebuild its scene: {e}"));
                return;
            }
        };
        if h.capture_time_ns != expected.capture_time_ns {
            self.error(format!(
                "set for scene {id}: capture time {} is not the scene's {}",
                h.capture_time_ns, expected.capture_time_ns
            ));
        }
        let lost_latest = expected.scene_status == lamp_shared::SceneStatus::TimeWentBackwards
            && set.scene_status() == Some(lamp_shared::SceneStatus::Ok);
        if lost_latest {
            self.backwards_accepted += 1;
        } else if set.scene_status() != Some(expected.scene_status) {
            self.error(format!(
                "set for scene {id}: scene status {} expected {:?}",
                h.scene_status, expected.scene_status
            ));
            return;
        }
        let predictions = set.predictions();
        if set.scene_status() != Some(lamp_shared::SceneStatus::Ok) {
            if !predictions.is_empty() {
                self.error(format!(
                    "set for scene {id}: refused scene carries {} predictions",
                    predictions.len()
                ));
            }
            return;
        }
        if predictions.len() != expected.targets.len() {
            self.error(format!(
                "set for scene {id}: {} predictions for {} target agents",
                predictions.len(),
                expected.targets.len()
            ));
            return;
        }
        for (p, &(track_id, index, required)) in predictions.iter().zip(&expected.targets) {
            let status = p.agent_status();
            let name = match status {
                Some(s) => format!("{s:?}"),
                None => format!("code {}", p.status),
            };
            *self.agent_status.entry(name).or_default() += 1;
            if p.track_id != track_id || p.agent_index != index {
                self.error(format!(
                    "set for scene {id}: prediction for track {} (index {}) where track {track_id} (index {index}) was expected",
                    p.track_id, p.agent_index
                ));
                continue;
            }
            let Some(status) = status else {
                self.error(format!(
                    "set for scene {id}: track {track_id} has unknown status {}",
                    p.status
                ));
                continue;
            };
            match required {
                Some(want) if status != want => self.error(format!(
                    "set for scene {id}: track {track_id} status {status:?}, expected {want:?}"
                )),
                None if !status.has_prediction() => self.error(format!(
                    "set for scene {id}: track {track_id} status {status:?}, expected a prediction"
                )),
                _ => {}
            }
            if status.has_prediction() {
                let sum: f32 = p.probs.iter().sum();
                let finite = p.probs.iter().all(|v| v.is_finite() && *v >= 0.0)
                    && p.modes.iter().flatten().flatten().all(|v| v.is_finite());
                if !finite || (sum - 1.0).abs() > 1e-3 {
                    self.error(format!(
                        "set for scene {id}: track {track_id}: probabilities sum to {sum} or points are not finite"
                    ));
                }
            }
        }
    }

    fn quantile_us(&self, q: f64) -> u64 {
        if self.histogram.is_empty() {
            0
        } else {
            self.histogram.value_at_quantile(q)
        }
    }

    /// The figures so far as one JSON object; `done` is false for a progress line.
    fn summary(&self, done: bool) -> serde_json::Value {
        let streams: Vec<serde_json::Value> = self
            .streams
            .iter()
            .map(|(id, s)| {
                serde_json::json!({
                    "publisher_id": id,
                    "count": s.answered.len(),
                    "first_seq": s.answered.first(),
                    "last_seq": s.answered.last(),
                    "dropped": s.holes(),
                })
            })
            .collect();
        serde_json::json!({
            "done": done,
            "backwards_accepted": self.backwards_accepted,
            "count": self.count,
            "dropped": self.streams.values().map(Stream::holes).sum::<u64>(),
            "stale": self.stale,
            "out_of_order": self.out_of_order,
            "errors": self.errors,
            "first_errors": self.first_errors,
            "publishers": self.streams.len(),
            "streams": streams,
            "first_set_ns": self.first_set_ns,
            "last_set_ns": self.last_set_ns,
            "p50_us": self.quantile_us(0.5),
            "p99_us": self.quantile_us(0.99),
            "p999_us": self.quantile_us(0.999),
            "max_us": self.histogram.max(),
            "scene_status": self.scene_status,
            "agent_status": self.agent_status,
        })
    }
}

/// Runs the planner.
pub fn run(args: PlanArgs) -> anyhow::Result<()> {
    install_stop_handler();
    let replay = Replay::new(
        args.stream.replay(),
        args.stream.faults(),
        args.stream.start_seq,
    )
    .context("building the scene stream")?;
    let settings = args.ipc.settings();
    let (_lamp, reader) = open_with_retry(Duration::from_secs_f64(args.wait_s), || {
        let lamp = lamp_client::Attachment::attach_named(&settings, "lamp-sim-plan")?;
        let reader = lamp.prediction_reader()?;
        Ok((lamp, reader))
    })?;
    if args.ready {
        println!("ready");
    }
    let mut checker = Checker::new(replay, (args.stale_ms * 1e6) as u64)?;
    let start = Instant::now();
    let mut last_set = Instant::now();
    let progress = (args.progress_s > 0.0).then(|| Duration::from_secs_f64(args.progress_s));
    let mut next_progress = progress.unwrap_or_default();
    loop {
        if let Some(every) = progress
            && start.elapsed() >= next_progress
        {
            println!("{}", checker.summary(false));
            next_progress += every;
        }
        if stop_requested()
            || (args.count > 0 && checker.count >= args.count)
            || (args.duration_s > 0.0 && start.elapsed().as_secs_f64() >= args.duration_s)
            || (args.idle_exit_s > 0.0
                && checker.count > 0
                && last_set.elapsed().as_secs_f64() >= args.idle_exit_s)
            || (checker.count == 0
                && start.elapsed().as_secs_f64() > args.wait_s.max(args.idle_exit_s))
        {
            break;
        }
        // Every delivered set is checked inside the closure, newest kept.
        let before = checker.count;
        let got = reader.wait_until(Duration::from_millis(100), "at all", |set| {
            checker.check(set, monotonic_ns());
            true
        });
        match got {
            Ok(_) | Err(lamp_client::WaitError::Timeout { .. }) => {}
            // A signal interrupts the wait: the loop sees the stop flag.
            Err(_) if stop_requested() => {}
            Err(e) => return Err(e.into()),
        }
        if checker.count > before {
            last_set = Instant::now();
        }
    }
    let summary = checker.summary(true);
    if args.json {
        println!("{summary}");
    } else {
        println!(
            "plan: count {} dropped {} stale {} errors {} publishers {} latency p50 {} us p99 {} us p99.9 {} us max {} us",
            checker.count,
            summary["dropped"],
            checker.stale,
            checker.errors,
            checker.streams.len(),
            checker.quantile_us(0.5),
            checker.quantile_us(0.99),
            checker.quantile_us(0.999),
            checker.histogram.max()
        );
    }
    if args.strict && checker.errors > 0 {
        anyhow::bail!(
            "{} sets did not answer their scenes correctly",
            checker.errors
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamp_shared::{AgentStatus, MODES, SceneStatus, zeroed_box};
    use lamp_sim::{FaultPlan, ReplayConfig, ReplaySource};

    fn replay() -> Replay {
        Replay::new(
            ReplayConfig {
                source: ReplaySource::Synthetic { scenarios: 1 },
                agents: 8,
                target_every: 2,
                seed: 1,
            },
            FaultPlan::default(),
            1,
        )
        .unwrap()
    }

    /// The right answer to scene `seq` of publisher `publisher_id`, whose capture clock
    /// started at `time_base`.
    fn answer(r: &Replay, publisher_id: u64, seq: u64, time_base: u64) -> Box<PredictionSet> {
        let e = r.expect(seq, &mut StreamOrder::new(time_base)).unwrap();
        let mut set = zeroed_box::<PredictionSet>();
        set.header.sequence = seq;
        set.header.publisher_id = publisher_id;
        set.header.capture_time_ns = e.capture_time_ns;
        set.header.scene_publish_time_ns = 1;
        set.header.scene_status = e.scene_status.code();
        set.header.agent_count = e.targets.len() as u32;
        for (slot, &(track_id, index, _)) in set.agents.iter_mut().zip(&e.targets) {
            slot.write_without_trajectory(
                track_id,
                index,
                AgentStatus::Ok,
                &[1.0 / MODES as f32; MODES],
            );
        }
        set
    }

    #[test]
    fn sets_are_matched_by_publisher_id_and_sequence() {
        let r = replay();
        let mut c = Checker::new(r.clone(), u64::MAX).unwrap();
        // Two publishers numbering their scenes alike, on clocks 7 s apart.
        for seq in 1..=5 {
            c.check(&answer(&r, 0xaaaa, seq, 10_000_000_000), 2);
            c.check(&answer(&r, 0xbbbb, seq, 17_000_000_000), 2);
        }
        assert_eq!(c.errors, 0, "{:?}", c.first_errors);
        assert_eq!((c.count, c.streams.len()), (10, 2));
        assert_eq!(c.summary(true)["dropped"], 0);
        assert_eq!(c.scene_status.get("Ok"), Some(&10));
        // The same scene identity again is an error; a hole is a dropped scene.
        c.check(&answer(&r, 0xaaaa, 3, 10_000_000_000), 2);
        assert_eq!(c.errors, 1);
        assert!(
            c.first_errors[0].contains("answered twice"),
            "{:?}",
            c.first_errors
        );
        c.check(&answer(&r, 0xbbbb, 8, 17_000_000_000), 2);
        assert_eq!(c.summary(true)["dropped"], 2);
        // A set carrying one publisher's id with the other's scene is caught.
        c.check(&answer(&r, 0xaaaa, 6, 17_000_000_000), 2);
        assert_eq!(c.errors, 2);
        assert!(
            c.first_errors[1].contains("capture time"),
            "{:?}",
            c.first_errors
        );
        // A refused scene's answer carries no predictions.
        let mut refused = answer(&r, 0xcccc, 1, 1_000_000_000);
        refused.header.scene_status = SceneStatus::TooManyAgents.code();
        c.check(&refused, 2);
        assert_eq!(c.errors, 3);
        assert_eq!(c.summary(false)["publishers"], 3);
    }
}
