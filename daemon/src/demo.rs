//! `lampd demo`: the whole path for a few seconds in one process: the daemon's serve
//! loop, a synthetic perception publisher and a planner on three threads, each with its
//! own iceoryx2 node, talking through real shared memory (an isolated namespace and
//! iceoryx2 root, removed afterwards). Prints latency percentiles and a sample of
//! predictions. Needs no files.

use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use hdrhistogram::Histogram;
use lamp_client::{Attachment, WaitError, synthetic};
use lamp_shared::{AgentStatus, FUTURE_STEPS, MODES, WireAgentPrediction, monotonic_ns};

use crate::config::ServeConfig;
use crate::inproc::InProcessDaemon;
use crate::serve::init_logging;

/// Arguments of `lampd demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// How long to run, seconds.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Scenes per second from the synthetic publisher.
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// Agents per scene (at most 128).
    #[arg(long, default_value_t = 32)]
    pub agents: usize,
    /// Every n-th agent is a target.
    #[arg(long, default_value_t = 1)]
    pub target_every: usize,
    /// Predictor name.
    #[arg(long, default_value = "lamp")]
    pub predictor: String,
    /// Inference workers (0: inline).
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// How many agents' predictions to print at the end.
    #[arg(long, default_value_t = 3)]
    pub show: usize,
}

/// What the planner thread saw.
struct PlannerReport {
    sets: u64,
    latency_ns: Histogram<u64>,
    sample: Vec<WireAgentPrediction>,
    sample_seq: u64,
    model: String,
}

fn planner(settings: lamp_client::IpcSettings, until: Instant) -> anyhow::Result<PlannerReport> {
    let lamp = Attachment::attach_named(&settings, "lampd-demo-planner")?;
    let reader = lamp.prediction_reader()?;
    let mut report = PlannerReport {
        sets: 0,
        latency_ns: Histogram::new_with_bounds(1, 60_000_000_000, 3)?,
        sample: Vec::new(),
        sample_seq: 0,
        model: String::new(),
    };
    let mut last = None;
    while Instant::now() < until + Duration::from_millis(300) {
        let set = match reader.wait_until(Duration::from_millis(100), "next", |s| {
            Some(s.header.sequence) != last
        }) {
            Ok(set) => set,
            Err(WaitError::Timeout { .. }) => continue,
            Err(e) => return Err(e.into()),
        };
        last = Some(set.header.sequence);
        report.sets += 1;
        report
            .latency_ns
            .saturating_record(set.publish_to_receive().as_nanos().max(1) as u64);
        // Keep a copy of a few predictions of the latest set (the set stays in place).
        report.sample.clear();
        report
            .sample
            .extend(set.predictions().iter().take(8).copied());
        report.sample_seq = set.header.sequence;
        report.model = set.model_id().to_string();
    }
    Ok(report)
}

fn publisher(
    settings: lamp_client::IpcSettings,
    until: Instant,
    rate_hz: f64,
    agents: usize,
    target_every: usize,
) -> anyhow::Result<u64> {
    let lamp = Attachment::attach_named(&settings, "lampd-demo-publisher")?;
    let publisher = lamp.scene_publisher()?;
    let period = Duration::from_secs_f64(1.0 / rate_hz.max(0.1));
    let start = Instant::now();
    let mut sent = 0u64;
    while Instant::now() < until {
        let mut w = publisher.loan()?;
        w.set_header(sent + 1, monotonic_ns(), 0);
        synthetic::push_agents(
            &mut w,
            agents,
            target_every,
            5.0 + start.elapsed().as_secs_f64(),
        )?;
        w.publish()?;
        sent += 1;
        if let Some(wait) = (period * sent as u32).checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
    }
    Ok(sent)
}

fn us(h: &Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1000.0
}

/// Runs the demo.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    init_logging();
    if args.agents == 0 || args.agents > lamp_shared::MAX_AGENTS {
        return Err(anyhow!("--agents must be 1 to {}", lamp_shared::MAX_AGENTS));
    }
    let mut config = ServeConfig::builtin();
    config.predictor.name = args.predictor.clone();
    config.serve.workers = args.workers;
    config.check()?;
    println!(
        "lampd demo: daemon ({} predictor, {} worker(s), event mode), synthetic publisher \
         ({} agents at {} Hz) and a planner, for {} s, over iceoryx2 shared memory",
        args.predictor, args.workers, args.agents, args.rate_hz, args.seconds
    );
    let mut daemon = InProcessDaemon::start(config, "demo").context("starting the daemon")?;
    let until = Instant::now() + Duration::from_secs_f64(args.seconds.max(0.1));
    let s1 = daemon.settings().clone();
    let s2 = daemon.settings().clone();
    let planner_thread = std::thread::spawn(move || planner(s1, until));
    // Let the planner subscribe before the first scene.
    std::thread::sleep(Duration::from_millis(100));
    let (rate, agents, every) = (args.rate_hz, args.agents, args.target_every);
    let publisher_thread = std::thread::spawn(move || publisher(s2, until, rate, agents, every));
    let sent = publisher_thread
        .join()
        .map_err(|_| anyhow!("the publisher thread panicked"))??;
    let report = planner_thread
        .join()
        .map_err(|_| anyhow!("the planner thread panicked"))??;
    let summary = daemon.stop()?;

    println!();
    println!("scenes published      {sent}");
    println!(
        "daemon                received {}, published {}, dropped {}, rejected {}",
        summary.scenes_received,
        summary.sets_published,
        summary.scenes_dropped,
        summary.scenes_rejected
    );
    println!("planner sets received {}", report.sets);
    if !report.latency_ns.is_empty() {
        let h = &report.latency_ns;
        println!(
            "scene publish -> predictions received (us): p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}",
            us(h, 0.5),
            us(h, 0.99),
            us(h, 0.999),
            h.max() as f64 / 1000.0
        );
    }
    let l = summary.latency;
    println!(
        "daemon receive -> publish (us):             p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}",
        l.p50_us, l.p99_us, l.p999_us, l.max_us
    );
    println!();
    println!(
        "sample of scene {} (model {}), world frame, mode endpoints after {:.1} s:",
        report.sample_seq,
        report.model,
        FUTURE_STEPS as f32 * lamp_shared::STEP_SECONDS
    );
    for p in report.sample.iter().take(args.show) {
        let status = AgentStatus::from_code(p.status)
            .map(|s| format!("{s:?}"))
            .unwrap_or_else(|| format!("code {}", p.status));
        println!("  track {} ({status}):", p.track_id);
        for m in 0..MODES {
            let first = p.modes[m][0];
            let end = p.modes[m][FUTURE_STEPS - 1];
            println!(
                "    mode {m}: p = {:.2}  first ({:8.2}, {:8.2})  end ({:8.2}, {:8.2})",
                p.probs[m], first[0], first[1], end[0], end[1]
            );
        }
    }
    if report.sets == 0 {
        return Err(anyhow!("the planner received no predictions"));
    }
    Ok(())
}
