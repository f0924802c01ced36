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

/// How far ahead of its earliest send time (from the first scene's) the capture time
/// of the first `scenes` scenes runs at most, ns: the capture offset of each scene less
/// the tick it waits for (scenes in a burst wait for none).
fn capture_lead_ns(replay: &Replay, scenes: u64, period: Option<Duration>) -> u64 {
    let period_ns = period.map_or(0, |p| p.as_nanos() as i64);
    let start = replay.start_sequence();
    let (mut next_tick, mut sent_at, mut lead) = (0i64, 0i64, 0i64);
    for seq in start..start.saturating_add(scenes) {
        if !replay.in_burst(seq) {
            sent_at = next_tick;
            next_tick = next_tick.saturating_add(period_ns);
        }
        lead = lead.max(replay.capture_offset_ns(seq).saturating_sub(sent_at));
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
        args.count
    } else if args.duration_s > 0.0 && args.rate_hz > 0.0 {
        (args.duration_s * args.rate_hz).ceil() as u64 + 1
    } else {
        LEAD_HORIZON_SCENES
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
