//! `lamp-sim plan`: a synthetic planner that checks every prediction set it reads.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::Context;
use hdrhistogram::Histogram;
use lamp_shared::{PredictionSet, monotonic_ns};
use lamp_sim::Replay;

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
    /// Exit with an error when any set did not answer its scene correctly.
    #[arg(long)]
    strict: bool,
}

/// Checks sets against the replayed scenes and keeps the figures.
struct Checker {
    replay: Replay,
    time_base: Option<u64>,
    histogram: Histogram<u64>,
    count: u64,
    stale: u64,
    dropped: u64,
    out_of_order: u64,
    errors: u64,
    first_errors: Vec<String>,
    last_seq: Option<u64>,
    first_seq: Option<u64>,
    /// Sequences answered, from `first_seq`.
    answered: Vec<bool>,
    /// Scenes expected back `TimeWentBackwards` that came back `Ok` (the scene that
    /// set the daemon's latest time was lost before it read it).
    backwards_accepted: u64,
    scene_status: BTreeMap<String, u64>,
    agent_status: BTreeMap<String, u64>,
    stale_ns: u64,
}

impl Checker {
    fn error(&mut self, message: String) {
        self.errors += 1;
        if self.first_errors.len() < 10 {
            eprintln!("plan: {message}");
            self.first_errors.push(message);
        }
    }

    fn check(&mut self, set: &PredictionSet, received_ns: u64) {
        let h = set.header;
        self.count += 1;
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
        // Sets may come out of order (the daemon answers refused scenes at once and
        // predicts the others on workers); each scene is answered at most once.
        let first = *self.first_seq.get_or_insert(h.sequence);
        if h.sequence < first {
            self.error(format!(
                "set {} answers a scene before the first set's {first}",
                h.sequence
            ));
            return;
        }
        if self.last_seq.is_some_and(|last| h.sequence < last) {
            self.out_of_order += 1;
        }
        self.last_seq = Some(self.last_seq.map_or(h.sequence, |l| l.max(h.sequence)));
        let slot = (h.sequence - first) as usize;
        if slot >= self.answered.len() {
            self.answered.resize(slot + 1, false);
        }
        if std::mem::replace(&mut self.answered[slot], true) {
            self.error(format!("scene {} answered twice", h.sequence));
            return;
        }
        if h.sequence < self.replay.start_sequence() {
            self.error(format!(
                "set {} answers a scene before the stream's first",
                h.sequence
            ));
            return;
        }
        // The stream's time base, from the first set's capture time.
        let base = *self.time_base.get_or_insert_with(|| {
            (h.capture_time_ns as i64 - self.replay.capture_offset_ns(h.sequence)).max(0) as u64
        });
        let expected = match self.replay.expect(h.sequence, base) {
            Ok(e) => e,
            Err(e) => {
                self.error(format!("set {}: cannot rebuild its scene: {e}", h.sequence));
                return;
            }
        };
        if h.capture_time_ns != expected.capture_time_ns {
            self.error(format!(
                "set {}: capture time {} is not the scene's {}",
                h.sequence, h.capture_time_ns, expected.capture_time_ns
            ));
        }
        let lost_latest = expected.scene_status == lamp_shared::SceneStatus::TimeWentBackwards
            && set.scene_status() == Some(lamp_shared::SceneStatus::Ok);
        if lost_latest {
            self.backwards_accepted += 1;
        } else if set.scene_status() != Some(expected.scene_status) {
            self.error(format!(
                "set {}: scene status {} expected {:?}",
                h.sequence, h.scene_status, expected.scene_status
            ));
            return;
        }
        let predictions = set.predictions();
        if set.scene_status() != Some(lamp_shared::SceneStatus::Ok) {
            if !predictions.is_empty() {
                self.error(format!(
                    "set {}: refused scene carries {} predictions",
                    h.sequence,
                    predictions.len()
                ));
            }
            return;
        }
        if predictions.len() != expected.targets.len() {
            self.error(format!(
                "set {}: {} predictions for {} target agents",
                h.sequence,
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
                    "set {}: prediction for track {} (index {}) where track {track_id} (index {index}) was expected",
                    h.sequence, p.track_id, p.agent_index
                ));
                continue;
            }
            let Some(status) = status else {
                self.error(format!(
                    "set {}: track {track_id} has unknown status {}",
                    h.sequence, p.status
                ));
                continue;
            };
            match required {
                Some(want) if status != want => self.error(format!(
                    "set {}: track {track_id} status {status:?}, expected {want:?}",
                    h.sequence
                )),
                None if !status.has_prediction() => self.error(format!(
                    "set {}: track {track_id} status {status:?}, expected a prediction",
                    h.sequence
                )),
                _ => {}
            }
            if status.has_prediction() {
                let sum: f32 = p.probs.iter().sum();
                let finite = p.probs.iter().all(|v| v.is_finite() && *v >= 0.0)
                    && p.modes.iter().flatten().flatten().all(|v| v.is_finite());
                if !finite || (sum - 1.0).abs() > 1e-3 {
                    self.error(format!(
                        "set {}: track {track_id}: probabilities sum to {sum} or points are not finite",
                        h.sequence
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
    let mut checker = Checker {
        replay,
        time_base: None,
        histogram: Histogram::new_with_bounds(1, 600_000_000, 3).context("histogram")?,
        count: 0,
        stale: 0,
        dropped: 0,
        out_of_order: 0,
        errors: 0,
        first_errors: Vec::new(),
        last_seq: None,
        first_seq: None,
        answered: Vec::new(),
        backwards_accepted: 0,
        scene_status: BTreeMap::new(),
        agent_status: BTreeMap::new(),
        stale_ns: (args.stale_ms * 1e6) as u64,
    };
    let start = Instant::now();
    let mut last_set = Instant::now();
    loop {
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
    checker.dropped = checker.answered.iter().filter(|a| !**a).count() as u64;
    let summary = serde_json::json!({
        "backwards_accepted": checker.backwards_accepted,
        "count": checker.count,
        "dropped": checker.dropped,
        "stale": checker.stale,
        "out_of_order": checker.out_of_order,
        "errors": checker.errors,
        "first_errors": checker.first_errors,
        "first_seq": checker.first_seq,
        "last_seq": checker.last_seq,
        "p50_us": checker.quantile_us(0.5),
        "p99_us": checker.quantile_us(0.99),
        "p999_us": checker.quantile_us(0.999),
        "max_us": checker.histogram.max(),
        "scene_status": checker.scene_status,
        "agent_status": checker.agent_status,
    });
    if args.json {
        println!("{summary}");
    } else {
        println!(
            "plan: count {} dropped {} stale {} errors {} latency p50 {} us p99 {} us p99.9 {} us max {} us",
            checker.count,
            checker.dropped,
            checker.stale,
            checker.errors,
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
