//! `lamp-sim publish`: a synthetic perception process.

use std::time::{Duration, Instant};

use anyhow::Context;
use lamp_shared::{HISTORY_STEPS, monotonic_ns};
use lamp_sim::Replay;

use super::{IpcArgs, StreamArgs, install_stop_handler, open_with_retry, stop_requested};

/// Arguments of `lamp-sim publish`.
#[derive(Debug, clap::Args)]
pub struct PublishArgs {
    #[command(flatten)]
    ipc: IpcArgs,
    #[command(flatten)]
    stream: StreamArgs,
    /// Scenes per second (0: as fast as possible).
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    /// Scenes to publish (0: until SIGINT/SIGTERM or --duration-s).
    #[arg(long, default_value_t = 0)]
    count: u64,
    /// Stop after this many seconds (0: no limit).
    #[arg(long, default_value_t = 0.0)]
    duration_s: f64,
    /// How long to wait for the daemon to come up, seconds.
    #[arg(long, default_value_t = 30.0)]
    wait_s: f64,
    /// Capture times start this many seconds later (a fault of its own: lampd refuses
    /// capture times ahead of its clock by more than `[validation] max_capture_lead_ms`
    /// as bad headers).
    #[arg(long, default_value_t = 0.0)]
    time_offset_s: f64,
    /// Print `published <seq>` after each scene.
    #[arg(long)]
    verbose: bool,
    /// Report what is sent, live, on stdout: `publisher id=<id> pid=<pid>` once attached
    /// (the publisher id of every scene's identity), then `sent seq=<seq> t=<ns>` (t:
    /// CLOCK_MONOTONIC) for each scene, written (stdout is line buffered: one write a
    /// line) just before the scene is sent. So a publisher killed at any moment has
    /// reported every scene it sent, and at most its last line names a scene it did not
    /// get to send.
    #[arg(long)]
    print_sent: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// Scenes over which the capture lead of an unbounded stream is planned (an hour at
/// 10 Hz); a faster or gappy stream that runs longer may get ahead of the clock.
const LEAD_HORIZON_SCENES: u64 = 36_000;

/// How much of the stream a run sends, for planning its capture lead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Planned {
    /// This many scenes (`--count`, or the horizon of an unbounded stream).
    Scenes(u64),
    /// Every scene of this many ticks of the rate (`--duration-s`): a burst's scenes are
    /// sent right after its first one, on no tick of their own, so a run of `n` ticks
    /// sends more than `n` scenes.
    Ticks(u64),
}

/// How far ahead of its earliest send time (from the first scene's) the capture time
/// of the scenes `planned` runs at most, ns: the capture offset of each scene less
/// the tick it waits for (scenes in a burst wait for none).
fn capture_lead_ns(replay: &Replay, planned: Planned, period: Option<Duration>) -> u64 {
    let period_ns = period.map_or(0, |p| p.as_nanos() as i64);
    let (mut next_tick, mut sent_at, mut lead) = (0i64, 0i64, 0i64);
    let (mut scenes, mut ticks) = (0u64, 0u64);
    let mut seq = replay.start_sequence();
    loop {
        let in_burst = replay.in_burst(seq);
        ticks += u64::from(!in_burst);
        let done = match planned {
            Planned::Scenes(n) => scenes >= n,
            Planned::Ticks(n) => ticks > n,
        };
        if done {
            break;
        }
        if !in_burst {
            sent_at = next_tick;
            next_tick = next_tick.saturating_add(period_ns);
        }
        lead = lead.max(replay.capture_offset_ns(seq).saturating_sub(sent_at));
        scenes += 1;
        seq += 1;
    }
    lead.max(0) as u64
}

/// Runs the publisher.
pub fn run(args: PublishArgs) -> anyhow::Result<()> {
    install_stop_handler();
    let replay = Replay::new(
        args.stream.replay(),
        args.stream.faults(),
        args.stream.start_seq,
    )
    .context("building the scene stream")?;
    let settings = args.ipc.settings();
    let (_lamp, publisher) = open_with_retry(Duration::from_secs_f64(args.wait_s), || {
        let lamp = lamp_client::Attachment::attach_named(&settings, "lamp-sim-publish")?;
        let publisher = lamp.scene_publisher()?;
        Ok((lamp, publisher))
    })?;
    if args.print_sent {
        println!("publisher id={} pid={}", publisher.id(), std::process::id());
    }
    let period = (args.rate_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / args.rate_hz));
    // Frames are 100 ms apart in capture time whatever the publishing rate, and gaps
    // skip frames: start the capture clock far enough back that no planned scene is
    // stamped ahead of the moment it is sent (lampd refuses scenes from the future).
    let planned = if args.count > 0 {
        Planned::Scenes(args.count)
    } else if args.duration_s > 0.0 && args.rate_hz > 0.0 {
        Planned::Ticks((args.duration_s * args.rate_hz).ceil() as u64 + 1)
    } else {
        Planned::Scenes(LEAD_HORIZON_SCENES)
    };
    let lead = capture_lead_ns(&replay, planned, period);
    let time_base =
        monotonic_ns().saturating_sub(lead).max(1) + (args.time_offset_s.max(0.0) * 1e9) as u64;
    let start = Instant::now();
    let mut next_tick = Duration::ZERO;
    let (mut published, mut non_finite, mut over_capacity, mut burst, mut first, mut last) =
        (0u64, 0u64, 0u64, 0u64, None, 0u64);
    let mut seq = replay.start_sequence();
    loop {
        if stop_requested()
            || (args.count > 0 && published >= args.count)
            || (args.duration_s > 0.0 && start.elapsed().as_secs_f64() >= args.duration_s)
        {
            break;
        }
        let plan = replay.scene(seq, time_base)?;
        if let Some(period) = period
            && !plan.in_burst
        {
            if let Some(wait) = next_tick.checked_sub(start.elapsed()) {
                std::thread::sleep(wait);
            }
            next_tick += period;
        }
        let mut w = publisher.loan()?;
        w.set_header(seq, plan.capture_time_ns, plan.scene.map_id);
        for (i, agent) in plan.scene.agents.iter().enumerate() {
            let wire = w.push_raw()?;
            wire.write(agent);
            if plan.non_finite_agent == Some(i) {
                // Corrupt the newest observed step.
                if let Some(step) = (0..HISTORY_STEPS)
                    .rev()
                    .find(|&k| wire.history[k].valid != 0)
                {
                    wire.history[step].vx = f32::NAN;
                    wire.history[step].x = f32::INFINITY;
                }
                non_finite += 1;
            }
        }
        if let Some(count) = plan.forced_count {
            w.force_agent_count(count);
            over_capacity += 1;
        }
        burst += u64::from(plan.in_burst);
        if args.print_sent {
            println!("sent seq={seq} t={}", monotonic_ns());
        }
        w.publish()?;
        published += 1;
        first.get_or_insert(seq);
        last = seq;
        if args.verbose {
            println!("published {seq}");
        }
        seq += 1;
    }
    let summary = serde_json::json!({
        "published": published,
        "first_seq": first,
        "last_seq": last,
        "non_finite_scenes": non_finite,
        "over_capacity_scenes": over_capacity,
        "burst_scenes": burst,
        "seconds": start.elapsed().as_secs_f64(),
    });
    if args.json {
        println!("{summary}");
    } else {
        println!(
            "publish: {published} scenes (seq {first:?}..={last}) in {:.1} s; non-finite {non_finite}, over-capacity {over_capacity}, in bursts {burst}",
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamp_sim::{FaultPlan, ReplayConfig, ReplaySource};

    /// A small synthetic stream with `faults`, from sequence 1.
    fn replay(faults: FaultPlan) -> Replay {
        Replay::new(
            ReplayConfig {
                source: ReplaySource::Synthetic { scenarios: 1 },
                agents: 4,
                target_every: 0,
                seed: 11,
            },
            faults,
            1,
        )
        .unwrap()
    }

    /// A `--duration-s` run with bursts and gaps (the chaos soak's stream): every scene
    /// it sends on its schedule is stamped no later than the moment it is sent. Planning
    /// the lead over `duration x rate + 1` scenes, as before, left out the scenes the
    /// bursts add, and a gap after them put their capture times ahead of the clock, which
    /// lampd refuses (seen as BadHeader answers in a chaos soak).
    #[test]
    fn no_scene_of_a_timed_run_is_stamped_ahead_of_when_it_is_sent() {
        let faults = FaultPlan {
            burst_every: 56,
            burst_size: 5,
            jitter_ms: 60.0,
            gap_every: 56,
            gap_steps: 8,
            ..FaultPlan::default()
        };
        let replay = replay(faults);
        let rate_hz = 10.0;
        let period = Duration::from_secs_f64(1.0 / rate_hz);
        for duration_s in [16.2, 30.0] {
            let ticks = (duration_s * rate_hz).ceil() as u64 + 1;
            let lead = capture_lead_ns(&replay, Planned::Ticks(ticks), Some(period)) as i64;
            // The publisher's schedule: each scene out of a burst waits for the next
            // tick; the run stops at the first tick at or past its duration.
            let (mut tick, mut seq, mut sent) = (0i64, replay.start_sequence(), 0u64);
            let period_ns = period.as_nanos() as i64;
            loop {
                let in_burst = replay.in_burst(seq);
                let sent_at = if in_burst { tick - period_ns } else { tick };
                if sent_at as f64 >= duration_s * 1e9 {
                    break;
                }
                if !in_burst {
                    tick += period_ns;
                }
                let stamped = replay.capture_offset_ns(seq) - lead;
                assert!(
                    stamped <= sent_at,
                    "{duration_s} s: scene {seq} stamped {} ms ahead",
                    (stamped - sent_at) as f64 / 1e6
                );
                sent += 1;
                seq += 1;
            }
            // More scenes than ticks: what the old planning missed.
            assert!(sent > ticks, "{duration_s} s: {sent} scenes, {ticks} ticks");
        }
    }

    /// `--count` plans exactly its scenes, the bursts among them included.
    #[test]
    fn a_counted_run_plans_its_scenes() {
        let replay = replay(FaultPlan {
            gap_every: 3,
            gap_steps: 10,
            ..FaultPlan::default()
        });
        let period = Some(Duration::from_millis(100));
        let two = capture_lead_ns(&replay, Planned::Scenes(2), period);
        let ten = capture_lead_ns(&replay, Planned::Scenes(10), period);
        // The gaps among the ten put the stream further ahead of its ticks.
        assert!(ten > two, "{two} {ten}");
    }
}
