//! `lampd bench ipc`: what the serving path costs, against serde + bincode over a Unix
//! domain socket, in one run.
//!
//! What is measured, for scenes of `--agents` agents (every one a target), with the
//! daemon's serve loop on a thread of this process and a client (publisher and planner)
//! on the main thread, each with its own iceoryx2 node, over real shared memory:
//! - one way: the scene's publish time to the daemon taking it (`received_time_ns` of
//!   the answer);
//! - round trip: the scene's publish time to the client having read the answering
//!   prediction set in place: wake-up, the daemon's validation of the whole snapshot,
//!   the answer written into a loaned sample, send, the reader's wake-up, and the reader
//!   matching every entry to its agent (track id, status, probabilities);
//! - the round trip's phases: one way, the daemon (validation and answer, from its
//!   `received_time_ns` to its `finished_time_ns`), and back (the set sent to the client
//!   holding it).
//!
//! The predictor is `noop` unless `--predictor` says otherwise: it computes nothing,
//! and its answer (track id, status `NoTrajectory`, uniform probabilities, points
//! zeroed, per target) is written straight into shared memory, so the figures are the
//! transport's. `--workers 0` (the default) predicts on the IPC thread; `--workers 1`
//! adds the hand-over to a worker thread. Both modes are run: event (WaitSet and
//! listener wake-ups) and busy-poll (daemon and client spin).
//!
//! Floors, measured in the same run, that no implementation of the contract gets under
//! on this machine: the wake-up of a thread blocked in the kernel (`park`/`unpark`,
//! one hop; an event-driven round trip has two), and the validation of the same scene
//! repeated on one thread (its data hot in that core's cache; the daemon reads a scene
//! another core has just written).
//!
//! Baseline: the same payloads (a scene of the same agents with full histories, and a
//! prediction set with six modes of sixty points per target) as serde structs, encoded
//! with bincode, sent over a Unix stream socket to a server thread that decodes, answers
//! and encodes, and decoded and read (the same matching) by the client. It does no
//! validation. It is given the same care as ours: each message is one length-prefixed
//! frame written with one call from a reused buffer, socket buffers hold a whole
//! prediction set, and the server reuses its answer's buffers.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use hdrhistogram::Histogram;
use lamp_client::{Attachment, synthetic};
use lamp_shared::{
    FUTURE_STEPS, HISTORY_STEPS, Histories, MAX_AGENTS, MODES, SceneSnapshot, Validated,
    ValidationLimits, Validator, WireAgent, WireState, monotonic_ns, zeroed_box,
};
use serde::{Deserialize, Serialize};

use crate::bench_infer::BuildProfile;
use crate::config::{LoopMode, ServeConfig};
use crate::inproc::InProcessDaemon;
use crate::serve::init_logging;

/// Arguments of `lampd bench ipc`.
#[derive(Debug, clap::Args)]
pub struct BenchIpcArgs {
    /// Print the figures as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Measured round trips per mode.
    #[arg(long, default_value_t = 20_000)]
    pub iterations: usize,
    /// Round trips before measuring.
    #[arg(long, default_value_t = 1_000)]
    pub warmup: usize,
    /// Agents per scene (every one a target).
    #[arg(long, default_value_t = 128)]
    pub agents: usize,
    /// Inference workers of the daemon (0: the IPC thread predicts inline).
    #[arg(long, default_value_t = 0)]
    pub workers: usize,
    /// Predictor.
    #[arg(long, default_value = "noop")]
    pub predictor: String,
    /// Run only this loop mode ("event" or "busy-poll"; both when not given), e.g. to
    /// profile one. The socket baseline always runs.
    #[arg(long)]
    pub mode: Option<LoopMode>,
}

/// Percentiles of one histogram, microseconds.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// 99.9th percentile.
    pub p999_us: f64,
    /// Largest.
    pub max_us: f64,
    /// Samples.
    pub count: u64,
}

impl Percentiles {
    fn of(h: &Histogram<u64>) -> Percentiles {
        let us = |v: u64| v as f64 / 1000.0;
        Percentiles {
            p50_us: us(h.value_at_quantile(0.5)),
            p99_us: us(h.value_at_quantile(0.99)),
            p999_us: us(h.value_at_quantile(0.999)),
            max_us: us(h.max()),
            count: h.len(),
        }
    }
}

fn histogram() -> anyhow::Result<Histogram<u64>> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).context("histogram")
}

/// One mode's figures.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ModeFigures {
    /// Publish to the daemon taking the scene (wake-up and receive).
    pub one_way: Percentiles,
    /// The daemon taking the scene to finishing its set (validation and the answer
    /// written in place).
    pub daemon: Percentiles,
    /// The daemon finishing the set to the client holding it (send, notify, wake-up,
    /// receive).
    pub back: Percentiles,
    /// Publish to the client holding the answer.
    pub round_trip: Percentiles,
}

/// A scene of `agents` synthetic agents, every one a target, on the heap.
fn template(agents: usize) -> Box<SceneSnapshot> {
    let mut snap = zeroed_box::<SceneSnapshot>();
    for (i, a) in snap.agents[..agents].iter_mut().enumerate() {
        a.track_id = synthetic::track_id(i);
        a.agent_type = synthetic::agent_type(i).code();
        a.predict = 1;
        synthetic::fill_history(i, 10.0, &mut a.history);
    }
    snap.header.agent_count = agents as u32;
    snap
}

fn run_mode(
    args: &BenchIpcArgs,
    mode: LoopMode,
    scene: &SceneSnapshot,
) -> anyhow::Result<ModeFigures> {
    let mut config = ServeConfig::builtin();
    config.predictor.name = args.predictor.clone();
    config.serve.workers = args.workers;
    config.serve.mode = mode;
    config.serve.heartbeat_ms = 1000;
    let tag = match mode {
        LoopMode::Event => "benchev",
        LoopMode::BusyPoll => "benchbp",
    };
    let mut daemon = InProcessDaemon::start(config, tag)?;
    let lamp = Attachment::attach_named(daemon.settings(), "lampd-bench-client")?;
    let publisher = lamp.scene_publisher()?;
    let reader = lamp.prediction_reader()?;
    let mut one_way = histogram()?;
    let mut daemon_time = histogram()?;
    let mut back = histogram()?;
    let mut round_trip = histogram()?;
    let agents = &scene.agents[..args.agents];
    for i in 0..(args.warmup + args.iterations) {
        let mut w = publisher.loan()?;
        w.set_header(i as u64 + 1, monotonic_ns(), 0);
        for a in agents {
            *w.push_raw()? = *a;
        }
        let seq = w.publish()?;
        let set = match mode {
            LoopMode::Event => reader.wait_for(seq, Duration::from_secs(5))?,
            LoopMode::BusyPoll => {
                let start = Instant::now();
                loop {
                    if let Some(set) = reader.try_newest()?
                        && set.header.scene_id() == seq
                    {
                        break set;
                    }
                    if start.elapsed() > Duration::from_secs(5) {
                        return Err(anyhow!("no answer to scene {seq} in busy-poll mode"));
                    }
                    std::hint::spin_loop();
                }
            }
        };
        // The planner reads the answer in place: every entry matched to its agent.
        read_answer(set.predictions(), agents)
            .with_context(|| format!("the answer to scene {seq}"))?;
        let read = monotonic_ns();
        if i >= args.warmup {
            let h = &set.header;
            let published = h.scene_publish_time_ns;
            let received = set.received_ns();
            one_way.saturating_record(h.received_time_ns.saturating_sub(published).max(1));
            daemon_time
                .saturating_record(h.finished_time_ns.saturating_sub(h.received_time_ns).max(1));
            back.saturating_record(received.saturating_sub(h.finished_time_ns).max(1));
            round_trip.saturating_record(read.saturating_sub(published).max(1));
        }
    }
    drop((publisher, reader, lamp));
    daemon.stop()?;
    Ok(ModeFigures {
        one_way: Percentiles::of(&one_way),
        daemon: Percentiles::of(&daemon_time),
        back: Percentiles::of(&back),
        round_trip: Percentiles::of(&round_trip),
    })
}

/// What a planner does with an answer, ours or the baseline's: every entry matched to
/// its agent (same track, in scene order), with a usable status and probabilities that
/// sum to 1.
fn read_entries<'a>(
    entries: impl ExactSizeIterator<Item = (u64, u8, &'a [f32; MODES])>,
    agents: &[WireAgent],
) -> anyhow::Result<()> {
    if entries.len() != agents.len() {
        return Err(anyhow!(
            "{} predictions for {} targets",
            entries.len(),
            agents.len()
        ));
    }
    for ((track_id, status, probs), agent) in entries.zip(agents) {
        let sum: f32 = probs.iter().sum();
        if track_id != agent.track_id
            || !(status == lamp_shared::AgentStatus::Ok.code()
                || status == lamp_shared::AgentStatus::NoTrajectory.code())
            || (sum - 1.0).abs() > 1e-3
        {
            return Err(anyhow!(
                "track {track_id} (status {status}, probabilities summing to {sum}) answers agent {}",
                agent.track_id
            ));
        }
    }
    Ok(())
}

fn read_answer(
    predictions: &[lamp_shared::WireAgentPrediction],
    agents: &[WireAgent],
) -> anyhow::Result<()> {
    read_entries(
        predictions.iter().map(|p| (p.track_id, p.status, &p.probs)),
        agents,
    )
}

/// The baseline's scene: the same content as a snapshot, as serde values.
#[derive(Debug, Serialize, Deserialize)]
struct SerdeScene {
    sequence: u64,
    capture_time_ns: u64,
    map_id: u32,
    agents: Vec<SerdeAgent>,
}

#[derive(Debug, Serialize, Deserialize)]
struct SerdeAgent {
    track_id: u64,
    agent_type: u8,
    predict: bool,
    history: Vec<SerdeState>,
}

#[derive(Debug, Serialize, Deserialize)]
struct SerdeState {
    x: f32,
    y: f32,
    heading: f32,
    vx: f32,
    vy: f32,
    valid: bool,
}

/// The baseline's answer: the same content as a prediction set.
#[derive(Debug, Serialize, Deserialize)]
struct SerdeSet {
    sequence: u64,
    capture_time_ns: u64,
    received_time_ns: u64,
    finished_time_ns: u64,
    model_id: String,
    scene_status: u32,
    agents: Vec<SerdePrediction>,
}

#[derive(Debug, Serialize, Deserialize)]
struct SerdePrediction {
    track_id: u64,
    status: u8,
    probs: [f32; MODES],
    modes: Vec<Vec<[f32; 2]>>,
}

fn serde_scene(agents: &[WireAgent]) -> SerdeScene {
    let state = |s: &WireState| SerdeState {
        x: s.x,
        y: s.y,
        heading: s.heading,
        vx: s.vx,
        vy: s.vy,
        valid: s.valid != 0,
    };
    SerdeScene {
        sequence: 0,
        capture_time_ns: 0,
        map_id: 0,
        agents: agents
            .iter()
            .map(|a| SerdeAgent {
                track_id: a.track_id,
                agent_type: a.agent_type,
                predict: a.predict != 0,
                history: a.history.iter().map(state).collect(),
            })
            .collect(),
    }
}

/// Bytes of the length prefix of a baseline frame.
const FRAME_PREFIX: usize = 4;

/// Encodes `value` into `frame` after a length prefix and returns the frame's length;
/// `frame` is reused from call to call (grown when a value does not fit).
fn encode_frame<T: Serialize>(value: &T, frame: &mut Vec<u8>) -> anyhow::Result<usize> {
    if frame.len() < 1 << 16 {
        frame.resize(1 << 16, 0);
    }
    loop {
        match bincode::serde::encode_into_slice(
            value,
            &mut frame[FRAME_PREFIX..],
            bincode::config::standard(),
        ) {
            Ok(len) => {
                let prefix = u32::try_from(len).context("frame too long")?;
                frame[..FRAME_PREFIX].copy_from_slice(&prefix.to_le_bytes());
                return Ok(FRAME_PREFIX + len);
            }
            Err(bincode::error::EncodeError::UnexpectedEnd) => {
                let grown = frame.len() * 2;
                frame.resize(grown, 0);
            }
            Err(e) => return Err(e.into()),
        }
    }
}

/// Reads one frame's payload into `buf` (reused).
fn read_frame(stream: &mut UnixStream, buf: &mut Vec<u8>) -> std::io::Result<()> {
    let mut len = [0u8; FRAME_PREFIX];
    stream.read_exact(&mut len)?;
    buf.resize(u32::from_le_bytes(len) as usize, 0);
    stream.read_exact(buf)
}

/// Socket buffers big enough for a whole prediction set, so each frame goes in one
/// write and, once there, comes out in one read.
fn widen_buffers(stream: &UnixStream) -> anyhow::Result<()> {
    use std::os::fd::AsRawFd;
    let bytes: libc::c_int = 4 << 20;
    for option in [libc::SO_SNDBUF, libc::SO_RCVBUF] {
        // SAFETY: a valid socket descriptor and a pointer to a c_int of the given size.
        let rc = unsafe {
            libc::setsockopt(
                stream.as_raw_fd(),
                libc::SOL_SOCKET,
                option,
                (&bytes as *const libc::c_int).cast(),
                size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
        if rc != 0 {
            return Err(anyhow!(
                "setting the socket buffer size: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    Ok(())
}

fn baseline_server(mut stream: UnixStream) -> anyhow::Result<()> {
    widen_buffers(&stream)?;
    let config = bincode::config::standard();
    let mut buf = Vec::new();
    let mut frame = Vec::new();
    // The answer's buffers are reused from scene to scene, as the daemon's are.
    let mut answer = SerdeSet {
        sequence: 0,
        capture_time_ns: 0,
        received_time_ns: 0,
        finished_time_ns: 0,
        model_id: "noop".into(),
        scene_status: 0,
        agents: Vec::new(),
    };
    loop {
        if read_frame(&mut stream, &mut buf).is_err() {
            return Ok(()); // the client hung up
        }
        let received = monotonic_ns();
        let (scene, _): (SerdeScene, usize) = bincode::serde::decode_from_slice(&buf, config)?;
        answer.sequence = scene.sequence;
        answer.capture_time_ns = scene.capture_time_ns;
        answer.received_time_ns = received;
        let targets = scene.agents.iter().filter(|a| a.predict);
        answer
            .agents
            .resize_with(targets.clone().count(), || SerdePrediction {
                track_id: 0,
                status: 0,
                probs: [0.0; MODES],
                modes: vec![vec![[0.0; 2]; FUTURE_STEPS]; MODES],
            });
        for (slot, agent) in answer.agents.iter_mut().zip(targets) {
            slot.track_id = agent.track_id;
            slot.status = lamp_shared::AgentStatus::Ok.code();
            slot.probs = [1.0 / MODES as f32; MODES];
        }
        answer.finished_time_ns = monotonic_ns();
        let len = encode_frame(&answer, &mut frame)?;
        stream.write_all(&frame[..len])?;
    }
}

fn run_baseline(
    args: &BenchIpcArgs,
    scene: &SceneSnapshot,
) -> anyhow::Result<(Percentiles, usize, usize)> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("bench.sock");
    let listener = UnixListener::bind(&path).context("binding the baseline socket")?;
    let server = std::thread::spawn(move || -> anyhow::Result<()> {
        let (stream, _) = listener.accept()?;
        baseline_server(stream)
    });
    let mut stream = UnixStream::connect(&path)?;
    widen_buffers(&stream)?;
    let config = bincode::config::standard();
    let agents = &scene.agents[..args.agents];
    let mut scene_value = serde_scene(agents);
    let mut h = histogram()?;
    let mut buf = Vec::new();
    let mut frame = Vec::new();
    let (mut scene_bytes, mut set_bytes) = (0, 0);
    for i in 0..(args.warmup + args.iterations) {
        scene_value.sequence = i as u64 + 1;
        let start = monotonic_ns();
        scene_value.capture_time_ns = start;
        let len = encode_frame(&scene_value, &mut frame)?;
        stream.write_all(&frame[..len])?;
        read_frame(&mut stream, &mut buf)?;
        let (set, _): (SerdeSet, usize) = bincode::serde::decode_from_slice(&buf, config)?;
        if set.sequence != scene_value.sequence {
            return Err(anyhow!("baseline answer mismatch"));
        }
        read_entries(
            set.agents.iter().map(|p| (p.track_id, p.status, &p.probs)),
            agents,
        )
        .context("the baseline's answer")?;
        let end = monotonic_ns();
        scene_bytes = len - FRAME_PREFIX;
        set_bytes = buf.len();
        if i >= args.warmup {
            h.saturating_record(end.saturating_sub(start).max(1));
        }
    }
    drop(stream);
    server
        .join()
        .map_err(|_| anyhow!("the baseline server panicked"))??;
    Ok((Percentiles::of(&h), scene_bytes, set_bytes))
}

/// Everything `--json` prints.
#[derive(Debug, Serialize)]
struct Report {
    /// The Cargo profile this binary was built with.
    build: BuildProfile,
    /// Wake-up of a thread blocked in the kernel, one hop (`park`/`unpark`).
    wake_floor: Percentiles,
    /// Validation of the scene on one thread, its data hot in the cache.
    validate_hot: Percentiles,
    /// Round trip of the headline mode (event mode unless `--mode busy-poll`).
    p50_us: f64,
    p99_us: f64,
    p999_us: f64,
    max_us: f64,
    /// "event" or "busy-poll": the mode of the headline figures.
    headline_mode: &'static str,
    /// Baseline round trip.
    baseline_p50_us: f64,
    baseline_p99_us: f64,
    /// Baseline p50 over ours (headline mode).
    ratio_p50: f64,
    event: Option<ModeFigures>,
    busy_poll: Option<ModeFigures>,
    baseline: Percentiles,
    agents: usize,
    iterations: usize,
    predictor: String,
    workers: usize,
    scene_bytes: usize,
    prediction_set_bytes: usize,
    baseline_scene_bytes: usize,
    baseline_set_bytes: usize,
}

/// Wake-up of a sleeping thread, one hop: a partner thread parks (blocks in the kernel)
/// and this one, after giving it time to fall asleep, unparks it; the partner takes the
/// time it woke. An event-driven round trip has two such hops (the daemon woken by the
/// scene, the planner by the answer), whatever carries the data.
fn wake_floor(iterations: usize, warmup: usize) -> anyhow::Result<Percentiles> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    /// Time the partner gets to block before each unpark.
    const ASLEEP: Duration = Duration::from_micros(200);
    let total = (iterations.min(5_000) + warmup.min(500)) as u64;
    let skip = warmup.min(500) as u64;
    // Odd: the partner's turn; even: ours. `sent` holds the unpark time.
    let token = Arc::new(AtomicU64::new(0));
    let sent = Arc::new(AtomicU64::new(0));
    let partner = {
        let (token, sent) = (Arc::clone(&token), Arc::clone(&sent));
        let mut h = histogram()?;
        std::thread::Builder::new()
            .name("wake-floor".into())
            .spawn(move || -> anyhow::Result<Percentiles> {
                for i in 0..total {
                    while token.load(Ordering::Acquire) != 2 * i + 1 {
                        std::thread::park();
                    }
                    let woke = monotonic_ns();
                    if i >= skip {
                        h.record(woke.saturating_sub(sent.load(Ordering::Acquire)).max(1))
                            .context("recording")?;
                    }
                    token.store(2 * i + 2, Ordering::Release);
                }
                Ok(Percentiles::of(&h))
            })
            .context("spawning the wake-up partner")?
    };
    for i in 0..total {
        let until = Instant::now() + ASLEEP;
        while Instant::now() < until {
            std::hint::spin_loop();
        }
        sent.store(monotonic_ns(), Ordering::Release);
        token.store(2 * i + 1, Ordering::Release);
        partner.thread().unpark();
        while token.load(Ordering::Acquire) != 2 * i + 2 {
            std::hint::spin_loop();
        }
    }
    partner
        .join()
        .map_err(|_| anyhow!("the wake-up partner panicked"))?
}

/// The daemon's validation of the bench scene of `agents` agents (histories checked in
/// place, as for the no-op predictor), repeated on this thread: the compute part of
/// "validate + answer".
fn validate_hot(agents: usize, iterations: usize, warmup: usize) -> anyhow::Result<Percentiles> {
    let mut scene = template(agents);
    scene.header.capture_time_ns = 10_000_000_000;
    let mut validator = Validator::independent(ValidationLimits::default());
    let mut out = Validated::default();
    let mut h = histogram()?;
    for i in 0..iterations + warmup {
        let start = Instant::now();
        validator
            .validate_with(&scene, &mut out, Histories::Skip)
            .context("validating the bench scene")?;
        std::hint::black_box(&out);
        if i >= warmup {
            h.record(start.elapsed().as_nanos() as u64)
                .context("recording")?;
        }
    }
    Ok(Percentiles::of(&h))
}

/// Runs the benchmark.
pub fn run(args: BenchIpcArgs) -> anyhow::Result<()> {
    init_logging();
    let build = BuildProfile::current();
    build.warn_if_unoptimised("ipc");
    if args.agents == 0 || args.agents > MAX_AGENTS {
        return Err(anyhow!("--agents must be 1 to {MAX_AGENTS}"));
    }
    if args.iterations == 0 {
        return Err(anyhow!("--iterations must be at least 1"));
    }
    let scene = template(args.agents);
    let wanted = |m: LoopMode| args.mode.is_none_or(|only| only == m);
    let event = if wanted(LoopMode::Event) {
        Some(run_mode(&args, LoopMode::Event, &scene).context("event mode")?)
    } else {
        None
    };
    let busy_poll = if wanted(LoopMode::BusyPoll) {
        Some(run_mode(&args, LoopMode::BusyPoll, &scene).context("busy-poll mode")?)
    } else {
        None
    };
    let (baseline, baseline_scene_bytes, baseline_set_bytes) =
        run_baseline(&args, &scene).context("socket baseline")?;
    let wake_floor = wake_floor(args.iterations, args.warmup).context("wake-up floor")?;
    let validate_hot = validate_hot(args.agents, args.iterations, args.warmup)?;
    let (headline_mode, headline) = match (&event, &busy_poll) {
        (Some(e), _) => ("event", e.round_trip),
        (None, Some(b)) => ("busy-poll", b.round_trip),
        (None, None) => return Err(anyhow!("no mode was run")),
    };
    let report = Report {
        build,
        wake_floor,
        validate_hot,
        p50_us: headline.p50_us,
        p99_us: headline.p99_us,
        p999_us: headline.p999_us,
        max_us: headline.max_us,
        headline_mode,
        baseline_p50_us: baseline.p50_us,
        baseline_p99_us: baseline.p99_us,
        ratio_p50: baseline.p50_us / headline.p50_us.max(1e-9),
        event,
        busy_poll,
        baseline,
        agents: args.agents,
        iterations: args.iterations,
        predictor: args.predictor.clone(),
        workers: args.workers,
        scene_bytes: size_of::<SceneSnapshot>(),
        prediction_set_bytes: size_of::<lamp_shared::PredictionSet>(),
        baseline_scene_bytes,
        baseline_set_bytes,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    let row = |name: &str, p: &Percentiles| {
        println!(
            "{name:<38} {:>9.2} {:>9.2} {:>9.2} {:>10.2}",
            p.p50_us, p.p99_us, p.p999_us, p.max_us
        )
    };
    println!(
        "lampd bench ipc: {} agents x {} history steps, predictor {}, {} worker(s), {} round trips per mode",
        args.agents, HISTORY_STEPS, args.predictor, args.workers, args.iterations
    );
    println!("build: {}", report.build.describe());
    println!(
        "{:<38} {:>9} {:>9} {:>9} {:>10}",
        "microseconds", "p50", "p99", "p99.9", "max"
    );
    for (name, figures) in [("event", &report.event), ("busy-poll", &report.busy_poll)] {
        let Some(f) = figures else { continue };
        row(&format!("iceoryx2 {name}: one way"), &f.one_way);
        row("  daemon: validate + answer", &f.daemon);
        row("  back: set sent to client holds it", &f.back);
        row(&format!("iceoryx2 {name}: round trip"), &f.round_trip);
    }
    row("serde+bincode over UDS: round trip", &report.baseline);
    row("floor: wake a sleeping thread, one hop", &report.wake_floor);
    row(
        "floor: validate, hot cache, one thread",
        &report.validate_hot,
    );
    println!(
        "baseline / iceoryx2 {headline_mode} at p50: {:.1}x  (payloads: shm {} + {} bytes in place; bincode {} + {} bytes)",
        report.ratio_p50,
        report.scene_bytes,
        report.prediction_set_bytes,
        baseline_scene_bytes,
        baseline_set_bytes
    );
    Ok(())
}
