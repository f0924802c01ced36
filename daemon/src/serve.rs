//! `lampd serve`: the serve loop.
//!
//! The IPC thread cleans up what dead nodes of an earlier run left, refuses to start
//! when a live daemon already serves the namespace, creates and holds every service of
//! the namespace, and then loops (on a WaitSet in event mode, spinning in busy-poll
//! mode):
//! 1. takes every scene delivered on `<ns>/scene`, keeps the newest of each publisher
//!    (the older ones of the same publisher are counted as dropped; one publisher never
//!    loses a scene to another's), and validates it while it still holds the sample, reading
//!    each field once through raw pointers (time
//!    order per publisher, capture times ahead of its clock refused);
//! 2. answers a bad scene itself (a set with the scene status and no agents), and hands a
//!    good one to the inference workers over a crossbeam queue holding one waiting scene
//!    per publisher: a scene still waiting there when a newer one of its publisher comes
//!    is dropped and counted (newest wins, for each publisher), and the publisher
//!    answered longest ago goes first ([`PublisherTurns`]). With `workers = 0` it
//!    predicts inline, in the same order;
//! 3. validates requests on `<ns>/predict` and hands them to the workers over a bounded
//!    queue ([`REQUEST_QUEUE`]); a request that finds the queue full is answered at once
//!    with `Overloaded` (counted in `requests_refused`), so a large request never holds
//!    up scene intake. A worker predicts it (scenes come first, but right after a scene
//!    a waiting request does: `next_work`) and gives the answer back; the IPC thread,
//!    woken by the worker's notification on the request event, writes it into the
//!    response sample in place (iceoryx2's active requests stay on the thread that
//!    received them). With `workers = 0` it predicts requests inline;
//! 4. publishes the heartbeat on `<ns>/status`;
//! 5. supervises the workers: one that ended (a panic) is logged and counted, the scene
//!    it held is answered with `PredictorFailed`, and a fresh one takes its place.
//!
//! A predictor's output is checked before it is written: a target with a non-finite
//! number gets `PredictorError` alone. Every entry a set counts is written whole.
//!
//! Each worker thread owns its own iceoryx2 node and its own publisher on
//! `<ns>/predictions` (ports are not `Send`): it loans a sample, writes the set straight
//! into shared memory, sends it and notifies the readers.
//!
//! SIGINT and SIGTERM set a flag; the loop ends, the workers are joined and every port
//! and node is dropped cleanly.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError};
use hdrhistogram::Histogram;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use lamp_predict::Predictor;
use lamp_shared::{
    AgentPrediction, AgentStatus, DaemonErrorCode, DaemonStatus, Histories, LatencySummary,
    MAX_TIME_SOURCES, MODES, ModelId, PredictionHeader, PredictionSet, SceneHeader, SceneSnapshot,
    SceneStatus, ServiceNames, StreamStamp, TargetSlot, Validated, Validator, model_id_bytes,
    monotonic_ns,
};

use crate::config::{LoopMode, ServeConfig};
use crate::predictors::{NoopPredictor, PredictorFactory, UNIFORM_PROBS, predictor_factory};

/// Arguments of `lampd serve`; flags override the config file.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
    /// The config file and the namespace flags.
    #[command(flatten)]
    pub ipc: IpcFlags,
    /// "event" or "busy-poll" ([serve] mode).
    #[arg(long)]
    pub mode: Option<LoopMode>,
    /// Inference worker threads, 0 for inline ([serve] workers).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Predictor name (the config's `[predictor] name`).
    #[arg(long)]
    pub predictor: Option<String>,
    /// Heartbeat period in ms ([serve] heartbeat_ms).
    #[arg(long)]
    pub heartbeat_ms: Option<u64>,
}

/// The config file and namespace flags of every subcommand that talks to a daemon
/// (`lampd serve`, `lampd status`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct IpcFlags {
    /// Config file (else $LAMP_CONFIG, else ./lampd.toml, else built-in defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Service namespace ([ipc] namespace).
    #[arg(long)]
    pub namespace: Option<String>,
    /// iceoryx2 file prefix ([ipc] iceoryx_prefix).
    #[arg(long)]
    pub iceoryx_prefix: Option<String>,
    /// iceoryx2 root folder ([ipc] iceoryx_root).
    #[arg(long)]
    pub iceoryx_root: Option<String>,
}

impl IpcFlags {
    /// The config by the lookup order with these flags laid over its `[ipc]`, and where
    /// it came from.
    pub fn load(&self) -> anyhow::Result<(ServeConfig, String)> {
        let (mut config, origin) = ServeConfig::load(self.config.as_deref())?;
        if let Some(v) = &self.namespace {
            config.ipc.namespace = v.clone();
        }
        if let Some(v) = &self.iceoryx_prefix {
            config.ipc.iceoryx_prefix = v.clone();
        }
        if let Some(v) = &self.iceoryx_root {
            config.ipc.iceoryx_root = v.clone();
        }
        Ok((config, origin))
    }
}

impl ServeArgs {
    /// The config by the lookup order, with these flags laid over it.
    pub fn resolve(&self) -> anyhow::Result<(ServeConfig, String)> {
        let (mut config, origin) = self.ipc.load()?;
        if let Some(v) = self.mode {
            config.serve.mode = v;
        }
        if let Some(v) = self.workers {
            config.serve.workers = v;
        }
        if let Some(v) = &self.predictor {
            config.predictor.name = v.clone();
        }
        if let Some(v) = self.heartbeat_ms {
            config.serve.heartbeat_ms = v;
        }
        config.check().context("command-line flags")?;
        Ok((config, origin))
    }
}

/// Set by SIGINT and SIGTERM once [`install_signal_handlers`] ran.
pub static STOP_REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP_REQUESTED.store(true, Ordering::SeqCst);
}

/// Makes SIGINT and SIGTERM set [`STOP_REQUESTED`] (without restarting interrupted
/// waits, so a sleeping WaitSet wakes at once).
pub fn install_signal_handlers() -> anyhow::Result<()> {
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction is valid; the handler only stores to an atomic,
        // which is async-signal-safe.
        let rc = unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_signal as *const () as usize;
            libc::sigemptyset(&mut action.sa_mask);
            action.sa_flags = 0;
            libc::sigaction(signal, &action, std::ptr::null_mut())
        };
        if rc != 0 {
            return Err(anyhow!(
                "installing the handler of signal {signal} failed: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    Ok(())
}

/// Runs `lampd serve` until SIGINT or SIGTERM.
pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    init_logging();
    let (config, origin) = args.resolve()?;
    tracing::info!(config = %origin, namespace = %config.ipc.namespace,
        predictor = %config.predictor.name, mode = ?config.serve.mode,
        workers = config.serve.workers, "lampd serve starting");
    install_signal_handlers()?;
    let summary = serve(&config, &STOP_REQUESTED, None)?;
    tracing::info!(?summary, "lampd serve stopped");
    Ok(())
}

/// Logs to stderr, filtered by `RUST_LOG` (default `info`); a second call does nothing.
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
    // iceoryx2 logs through its own logger: warnings and errors only.
    set_log_level(LogLevel::Warn);
}

/// Each publisher's last sequence number, so that the scenes that never reached the
/// daemon are counted (`scenes_missed`): iceoryx2's scene queue keeps the newest
/// `[ipc] scene_queue` samples and overwrites older ones while the daemon is busy, which
/// the subscriber is not told. A publisher numbers its scenes one after another
/// (`lamp-client` does), so a jump from `n` to `n + 1 + k` between two scenes received
/// from the same publisher (iceoryx2's id of the sending port, as time order uses) is
/// `k` scenes missed. A number that does not increase (a publisher renumbering) starts
/// the count again from there; scenes lost before a publisher's first received scene or
/// after its last are not seen. At most [`MAX_TIME_SOURCES`] publishers are remembered,
/// the one heard from least recently making room.
#[derive(Debug, Default)]
pub struct SequenceGaps {
    /// (publisher, last sequence number, when heard from: a counter of observations).
    sources: Vec<(u128, u64, u64)>,
    observed: u64,
}

impl SequenceGaps {
    /// Notes a scene `sequence` received from `source`; the scenes missed since its
    /// last one.
    pub fn observe(&mut self, source: u128, sequence: u64) -> u64 {
        self.observed += 1;
        let now = self.observed;
        if let Some(entry) = self.sources.iter_mut().find(|e| e.0 == source) {
            let missed = sequence.saturating_sub(entry.1).saturating_sub(1);
            entry.1 = sequence;
            entry.2 = now;
            return missed;
        }
        let entry = (source, sequence, now);
        if self.sources.len() < MAX_TIME_SOURCES {
            self.sources.push(entry);
        } else if let Some(oldest) = self.sources.iter_mut().min_by_key(|e| e.2) {
            *oldest = entry;
        }
        0
    }
}

/// Whose turn it is among the publishers whose scenes wait to be predicted: each
/// publisher's last turn, so that the one answered longest ago (or never) goes first.
/// Without it the queue kept the order scenes came in, and publishers that publish at the
/// same instant are delivered by iceoryx2 in the same order each time: the first of them
/// was answered at every period and the others every other one (a soak of three
/// publishers: 478, 307 and 302 answers of about 600 each). At most
/// [`MAX_TIME_SOURCES`] publishers are remembered, the one answered longest ago making
/// room.
#[derive(Debug, Default)]
pub struct PublisherTurns {
    /// (publisher, the turn it was last answered at).
    last: Vec<(u128, u64)>,
    /// Turns counted so far.
    turns: u64,
    /// The publishers of the jobs put in the workers' queue, in its order.
    queued: Vec<u128>,
}

impl PublisherTurns {
    /// The turn `source` was last answered at; 0 for one never answered.
    pub fn last_turn(&self, source: u128) -> u64 {
        self.last.iter().find(|e| e.0 == source).map_or(0, |e| e.1)
    }

    /// Counts a scene of `source` as taken to be predicted now.
    pub fn taken(&mut self, source: u128) {
        self.turns += 1;
        let turn = self.turns;
        if let Some(entry) = self.last.iter_mut().find(|e| e.0 == source) {
            entry.1 = turn;
        } else if self.last.len() < MAX_TIME_SOURCES {
            self.last.push((source, turn));
        } else if let Some(oldest) = self.last.iter_mut().min_by_key(|e| e.1) {
            *oldest = (source, turn);
        }
    }

    /// Notes a job of `source` put in the workers' queue, behind those noted since the
    /// last [`PublisherTurns::left_in_queue`].
    pub fn queued(&mut self, source: u128) {
        self.queued.push(source);
    }

    /// Of the publishers put in the queue since the last call, counts those whose jobs
    /// are no longer in it (`left`: true for the publishers still waiting there) as
    /// taken, in queue order (the workers take from its front), and starts the next
    /// round of [`PublisherTurns::queued`].
    pub fn left_in_queue(&mut self, left: impl Fn(u128) -> bool) {
        let mut queued = std::mem::take(&mut self.queued);
        for source in queued.drain(..) {
            if !left(source) {
                self.taken(source);
            }
        }
        self.queued = queued;
    }

    /// Sorts `items` (their publishers given by `source_of`) so that the publisher
    /// answered longest ago goes first; those answered alike keep their order.
    pub fn order<T>(&self, items: &mut [T], source_of: impl Fn(&T) -> u128) {
        items.sort_by_key(|item| self.last_turn(source_of(item)));
    }
}

/// Counters shared by the IPC thread and the workers.
#[derive(Debug, Default)]
pub struct Counters {
    /// Scenes taken from `<ns>/scene`.
    pub scenes_received: AtomicU64,
    /// Sets published.
    pub sets_published: AtomicU64,
    /// Scenes dropped because a newer one came first.
    pub scenes_dropped: AtomicU64,
    /// Scenes that never reached the daemon (gaps in a publisher's sequence numbers).
    pub scenes_missed: AtomicU64,
    /// Scenes answered with a status other than Ok.
    pub scenes_rejected: AtomicU64,
    /// Agents left out by validation.
    pub agents_rejected: AtomicU64,
    /// Requests answered.
    pub requests_answered: AtomicU64,
    /// Requests answered with a scene status other than Ok.
    pub requests_refused: AtomicU64,
    /// Last scene sequence predicted.
    pub last_sequence: AtomicU64,
    /// Workers that failed and were replaced.
    pub worker_restarts: AtomicU64,
    /// [`DaemonErrorCode`] of the last failure.
    pub last_error: AtomicU32,
    /// When it happened, `CLOCK_MONOTONIC` ns.
    pub last_error_time_ns: AtomicU64,
}

impl Counters {
    /// Records `code` as the last failure, now.
    pub fn report_error(&self, code: DaemonErrorCode) {
        self.last_error_time_ns
            .store(monotonic_ns(), Ordering::Relaxed);
        self.last_error.store(code.code(), Ordering::Relaxed);
    }
}

/// What a serve run did, returned when it stops.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeSummary {
    /// Scenes received.
    pub scenes_received: u64,
    /// Sets published.
    pub sets_published: u64,
    /// Scenes dropped (newest wins).
    pub scenes_dropped: u64,
    /// Scenes that never reached the daemon (see [`SequenceGaps`]).
    pub scenes_missed: u64,
    /// Scenes rejected.
    pub scenes_rejected: u64,
    /// Requests answered.
    pub requests_answered: u64,
    /// Workers that failed and were replaced.
    pub worker_restarts: u64,
    /// Receive-to-publish latency.
    pub latency: LatencySummary,
}

struct Shared {
    counters: Counters,
    latency_ns: Mutex<Histogram<u64>>,
}

impl Shared {
    fn record_latency(&self, ns: u64) {
        if let Ok(mut h) = self.latency_ns.lock() {
            h.saturating_record(ns.max(1));
        }
    }

    fn latency(&self) -> LatencySummary {
        match self.latency_ns.lock() {
            Ok(h) if !h.is_empty() => LatencySummary {
                p50_us: h.value_at_quantile(0.5) as f32 / 1000.0,
                p99_us: h.value_at_quantile(0.99) as f32 / 1000.0,
                p999_us: h.value_at_quantile(0.999) as f32 / 1000.0,
                max_us: h.max() as f32 / 1000.0,
                count: h.len(),
            },
            _ => LatencySummary::default(),
        }
    }

    fn summary(&self) -> ServeSummary {
        let c = &self.counters;
        ServeSummary {
            scenes_received: c.scenes_received.load(Ordering::Relaxed),
            sets_published: c.sets_published.load(Ordering::Relaxed),
            scenes_dropped: c.scenes_dropped.load(Ordering::Relaxed),
            scenes_missed: c.scenes_missed.load(Ordering::Relaxed),
            scenes_rejected: c.scenes_rejected.load(Ordering::Relaxed),
            requests_answered: c.requests_answered.load(Ordering::Relaxed),
            worker_restarts: c.worker_restarts.load(Ordering::Relaxed),
            latency: self.latency(),
        }
    }
}

/// A validated scene on its way to a worker; its buffers come back for reuse.
#[derive(Default)]
struct Job {
    received_ns: u64,
    /// The publisher it came from (iceoryx2's id of the sending port): a job waiting for
    /// a worker is replaced only by a newer one of the same publisher.
    source: u128,
    validated: Validated,
}

/// A scene as the IPC thread holds it between receiving and validating.
type SceneSample = iceoryx2::sample::Sample<ipc::Service, SceneSnapshot, ()>;

/// Most scene samples the daemon's subscriber holds at once (the scene service's
/// `subscriber_max_borrowed_samples`).
const SCENE_BORROWED: usize = 2;

/// A request as the IPC thread holds it until its answer is sent.
type ActiveRequest =
    iceoryx2::active_request::ActiveRequest<ipc::Service, SceneSnapshot, (), PredictionSet, ()>;

/// What a worker takes next.
enum Work {
    Scene(Box<Job>),
    Request(Box<RequestJob>),
}

/// Most validated requests waiting for a worker; one more is answered `Overloaded`.
pub const REQUEST_QUEUE: usize = 4;

/// A request on its way through a worker and back: the validated copy, then the answer.
#[derive(Default)]
struct RequestJob {
    /// Which pending request of the IPC thread it answers.
    token: u64,
    received_ns: u64,
    validated: Validated,
    /// What the worker's predictor did (set by the worker).
    outcome: Option<Outcome>,
    /// The predictions when the outcome is `Predicted`.
    out: Vec<AgentPrediction>,
    /// The model id of the worker's predictor.
    model_id: ModelId,
}

/// One predictor and what answering with it needs.
struct Engine {
    predictor: Box<dyn Predictor>,
    model_id: ModelId,
    header_only: bool,
    out: Vec<AgentPrediction>,
}

/// What [`Engine::predict`] produced for a scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Outcome {
    /// `Engine::out` holds the predictions.
    Predicted,
    /// The predictor answers from the targets alone (no-op): no trajectory.
    NoTrajectory,
    /// The predictor failed on the whole scene.
    Failed,
}

/// Whether every number of a prediction is finite (a predictor's output is checked
/// before it reaches shared memory: one bad target fails only itself).
fn is_finite_prediction(p: &AgentPrediction) -> bool {
    p.probs.iter().all(|v| v.is_finite())
        && p.modes
            .iter()
            .flatten()
            .all(|q| q[0].is_finite() && q[1].is_finite())
}

impl Engine {
    fn new(predictor: Box<dyn Predictor>) -> Engine {
        let header_only = predictor.model_id() == NoopPredictor::MODEL_ID;
        Engine {
            model_id: model_id_bytes(predictor.model_id()),
            predictor,
            header_only,
            out: Vec::with_capacity(lamp_shared::MAX_AGENTS),
        }
    }

    /// What validation must copy for this predictor: the no-op predictor answers from
    /// the targets alone, so its scenes are checked in place and not copied.
    fn histories(&self) -> Histories {
        if self.header_only {
            Histories::Skip
        } else {
            Histories::Copy
        }
    }

    /// Predicts a validated scene into `self.out`, touching no shared memory (so a
    /// predictor that panics leaves no half-written sample behind).
    fn predict(&mut self, v: &Validated) -> Outcome {
        if self.header_only {
            return Outcome::NoTrajectory;
        }
        self.out.clear();
        match self.predictor.predict(&v.scene, &mut self.out) {
            Ok(()) => Outcome::Predicted,
            Err(e) => {
                tracing::warn!(sequence = v.header.sequence, error = %e, "predictor failed");
                Outcome::Failed
            }
        }
    }

    /// Writes the whole answer of `outcome` into `dst` (in place): the header and every
    /// byte of each entry it counts.
    fn write(&self, dst: &mut PredictionSet, received_ns: u64, v: &Validated, outcome: Outcome) {
        write_answer(dst, received_ns, v, outcome, &self.out, &self.model_id);
    }
}

/// Writes the whole answer of `outcome` (with the predictions `preds` when it is
/// `Predicted`) into `dst` (in place): the header and every byte of each entry it counts.
fn write_answer(
    dst: &mut PredictionSet,
    received_ns: u64,
    v: &Validated,
    outcome: Outcome,
    preds: &[AgentPrediction],
    model_id: &ModelId,
) {
    {
        let header = &v.header;
        let mut next = 0usize;
        let count = v.targets.len().min(lamp_shared::MAX_AGENTS);
        for (slot, target) in dst.agents.iter_mut().zip(&v.targets[..count]) {
            let (id, index) = (target.track_id, target.agent_index);
            if target.status != AgentStatus::Ok {
                slot.write_without_trajectory(id, index, target.status, &[0.0; MODES]);
                continue;
            }
            match outcome {
                Outcome::NoTrajectory => slot.write_without_trajectory(
                    id,
                    index,
                    AgentStatus::NoTrajectory,
                    &UNIFORM_PROBS,
                ),
                Outcome::Failed => slot.write_without_trajectory(
                    id,
                    index,
                    AgentStatus::PredictorError,
                    &[0.0; MODES],
                ),
                Outcome::Predicted => {
                    // One prediction per accepted target, in order; tolerate a predictor
                    // that skipped or reordered by looking the track up.
                    let found = match preds.get(next) {
                        Some(p) if p.track_id == id => Some(p),
                        _ => preds.iter().find(|p| p.track_id == id),
                    };
                    next += 1;
                    match found {
                        Some(p) if is_finite_prediction(p) => slot.write(index, p),
                        Some(_) => {
                            tracing::warn!(
                                sequence = header.sequence,
                                track_id = id,
                                "the predictor's output for this target is not finite"
                            );
                            slot.write_without_trajectory(
                                id,
                                index,
                                AgentStatus::PredictorError,
                                &[0.0; MODES],
                            )
                        }
                        None => slot.write_without_trajectory(
                            id,
                            index,
                            AgentStatus::PredictorError,
                            &[0.0; MODES],
                        ),
                    }
                }
            }
        }
        let scene_status = if outcome == Outcome::Failed {
            SceneStatus::PredictorFailed
        } else {
            SceneStatus::Ok
        };
        dst.header = PredictionHeader {
            sequence: header.sequence,
            publisher_id: header.publisher_id,
            capture_time_ns: header.capture_time_ns,
            scene_publish_time_ns: header.publish_time_ns,
            received_time_ns: received_ns,
            finished_time_ns: monotonic_ns(),
            model_id: *model_id,
            scene_status: scene_status.code(),
            agent_count: count as u32,
            map_id: header.map_id,
            reserved: 0,
        };
    }
}

/// Writes the answer to a refused scene: its status and no agents.
fn answer_rejected(
    dst: &mut PredictionSet,
    header: &SceneHeader,
    received_ns: u64,
    model_id: &ModelId,
    status: SceneStatus,
) {
    dst.header = PredictionHeader {
        sequence: header.sequence,
        publisher_id: header.publisher_id,
        capture_time_ns: header.capture_time_ns,
        scene_publish_time_ns: header.publish_time_ns,
        received_time_ns: received_ns,
        finished_time_ns: monotonic_ns(),
        model_id: *model_id,
        scene_status: status.code(),
        agent_count: 0,
        map_id: header.map_id,
        reserved: 0,
    };
}

/// Writes the answer to a scene whose worker failed while holding it: scene status
/// `PredictorFailed`, every target listed, the accepted ones as `PredictorError`.
fn answer_failed(dst: &mut PredictionSet, held: &Held, model_id: &ModelId) {
    let count = held.targets.len().min(lamp_shared::MAX_AGENTS);
    for (slot, target) in dst.agents.iter_mut().zip(&held.targets[..count]) {
        let status = if target.status == AgentStatus::Ok {
            AgentStatus::PredictorError
        } else {
            target.status
        };
        slot.write_without_trajectory(target.track_id, target.agent_index, status, &[0.0; MODES]);
    }
    answer_rejected(
        dst,
        &held.header,
        held.received_ns,
        model_id,
        SceneStatus::PredictorFailed,
    );
    dst.header.agent_count = count as u32;
}

/// A publisher of prediction sets with its notifier.
struct SetPublisher {
    publisher: Publisher<ipc::Service, PredictionSet, ()>,
    notifier: Notifier<ipc::Service>,
}

impl SetPublisher {
    fn open(node: &Node<ipc::Service>, names: &ServiceNames) -> anyhow::Result<SetPublisher> {
        let name = service_name(&names.predictions)?;
        let publisher = node
            .service_builder(&name)
            .publish_subscribe::<PredictionSet>()
            .open()
            .map_err(|e| anyhow!("opening {}: {e:?}", names.predictions))?
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(|e| anyhow!("creating a publisher on {}: {e:?}", names.predictions))?;
        let notifier = node
            .service_builder(&name)
            .event()
            .open()
            .map_err(|e| anyhow!("opening event {}: {e:?}", names.predictions))?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("creating a notifier on {}: {e:?}", names.predictions))?;
        Ok(SetPublisher {
            publisher,
            notifier,
        })
    }

    /// Loans a set, lets `fill` write it in place, sends it and notifies the readers.
    fn publish(&self, fill: impl FnOnce(&mut PredictionSet)) -> anyhow::Result<()> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| anyhow!("loaning a prediction set: {e:?}"))?;
        // SAFETY: the loaned sample is ours until sent. `PredictionSet` is plain data
        // (every byte pattern valid, `lamp_shared::Plain`) and the sample lives in shared
        // memory the OS zeroed at creation, so a reference to it sees initialised bytes.
        // `fill` writes the header and every byte of the entries the header counts.
        let sample = unsafe {
            fill(&mut *sample.payload_mut().as_mut_ptr());
            sample.assume_init()
        };
        sample
            .send()
            .map_err(|e| anyhow!("sending a prediction set: {e:?}"))?;
        self.notifier
            .notify()
            .map_err(|e| anyhow!("notifying the readers: {e:?}"))?;
        Ok(())
    }
}

fn service_name(name: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("service name {name:?}: {e:?}"))
}

fn create_node(config: &ServeConfig, name: &str) -> anyhow::Result<Node<ipc::Service>> {
    let iox = config
        .ipc_settings()
        .iceoryx_config()
        .context("iceoryx2 settings")?;
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(|e| anyhow!("node name {name:?}: {e:?}"))?)
        .config(&iox)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow!("creating iceoryx2 node {name}: {e:?}"))
}

/// Every service the daemon creates and holds, with the IPC thread's ports.
struct Services {
    scene: iceoryx2::port::subscriber::Subscriber<ipc::Service, SceneSnapshot, ()>,
    server: iceoryx2::port::server::Server<ipc::Service, SceneSnapshot, (), PredictionSet, ()>,
    status: Publisher<ipc::Service, DaemonStatus, ()>,
    // Factories keep the services alive while the daemon runs.
    _factories: Vec<Box<dyn std::any::Any>>,
}

/// The IPC thread's listeners (apart from [`Services`], so a WaitSet can borrow them
/// while the loop works).
struct Listeners {
    scene: Listener<ipc::Service>,
    request: Listener<ipc::Service>,
}

/// The error of creating (or opening) `service`. A service that exists with other
/// settings than this daemon's (left by clients still attached from a daemon started
/// with another config, or by another version of lampd) says so plainly.
fn creating_failed(kind: &str, service: &str, e: &dyn std::fmt::Debug) -> anyhow::Error {
    let detail = format!("{e:?}");
    let other_settings = ["DoesNotSupport", "Incompatible", "VersionMismatch"]
        .iter()
        .any(|k| detail.contains(k));
    if other_settings {
        anyhow!(
            "{kind} service {service} already exists with other settings than this lampd's ({detail}): \
             clients attached since an earlier daemon with another [ipc] config (or another \
             lampd version) still hold it; restart them, or start lampd with the settings \
             it was created with"
        )
    } else {
        anyhow!("creating {kind} service {service}: {detail}")
    }
}

fn create_services(
    node: &Node<ipc::Service>,
    config: &ServeConfig,
    names: &ServiceNames,
) -> anyhow::Result<(Services, Listeners)> {
    let ipc = &config.ipc;
    let setters = config.serve.workers + 1;
    let scene_name = service_name(&names.scene)?;
    let scene_factory = node
        .service_builder(&scene_name)
        .publish_subscribe::<SceneSnapshot>()
        .max_publishers(ipc.max_scene_publishers)
        .max_subscribers(2)
        .subscriber_max_buffer_size(ipc.scene_queue)
        .subscriber_max_borrowed_samples(SCENE_BORROWED)
        .history_size(0)
        .enable_safe_overflow(true)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| creating_failed("publish-subscribe", &names.scene, &e))?;
    let scene = scene_factory
        .subscriber_builder()
        .buffer_size(ipc.scene_queue)
        .create()
        .map_err(|e| anyhow!("subscribing to {}: {e:?}", names.scene))?;
    let scene_event = node
        .service_builder(&scene_name)
        .event()
        .max_notifiers(ipc.max_scene_publishers + 1)
        .max_listeners(2)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| creating_failed("event", &names.scene, &e))?;
    let scene_listener = scene_event
        .listener_builder()
        .create()
        .map_err(|e| anyhow!("listening on {}: {e:?}", names.scene))?;

    let pred_name = service_name(&names.predictions)?;
    let pred_factory = node
        .service_builder(&pred_name)
        .publish_subscribe::<PredictionSet>()
        .max_publishers(setters + 1)
        .max_subscribers(ipc.max_prediction_readers)
        .subscriber_max_buffer_size(ipc.reader_buffer)
        // One more than a reader may hold, so a planner holding its views can still
        // take the next set (the reader compares two while it drains).
        .subscriber_max_borrowed_samples(ipc.reader_max_borrowed.max(2) + 1)
        .history_size(1)
        .enable_safe_overflow(true)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| creating_failed("publish-subscribe", &names.predictions, &e))?;
    let pred_event = node
        .service_builder(&pred_name)
        .event()
        .max_notifiers(setters + 1)
        .max_listeners(ipc.max_prediction_readers)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| creating_failed("event", &names.predictions, &e))?;

    let clients = ipc.max_prediction_readers + ipc.max_scene_publishers;
    let req_name = service_name(&names.predict)?;
    let req_factory = node
        .service_builder(&req_name)
        .request_response::<SceneSnapshot, PredictionSet>()
        .max_servers(2)
        .max_clients(clients)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| creating_failed("request-response", &names.predict, &e))?;
    let server = req_factory
        .server_builder()
        .create()
        .map_err(|e| anyhow!("serving {}: {e:?}", names.predict))?;
    let req_event = node
        .service_builder(&req_name)
        .event()
        // The clients, the daemon, and each worker (it wakes the IPC thread when the
        // answer to a request is ready).
        .max_notifiers(clients + 1 + config.serve.workers)
        .max_listeners(2)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| creating_failed("event", &names.predict, &e))?;
    let request_listener = req_event
        .listener_builder()
        .create()
        .map_err(|e| anyhow!("listening on {}: {e:?}", names.predict))?;

    let status_name = service_name(&names.status)?;
    let status_factory = node
        .service_builder(&status_name)
        .publish_subscribe::<DaemonStatus>()
        .max_publishers(2)
        .max_subscribers(ipc.max_prediction_readers + 4)
        .subscriber_max_buffer_size(2)
        .history_size(1)
        .enable_safe_overflow(true)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| creating_failed("publish-subscribe", &names.status, &e))?;
    let status = status_factory
        .publisher_builder()
        .create()
        .map_err(|e| anyhow!("publishing on {}: {e:?}", names.status))?;

    let listeners = Listeners {
        scene: scene_listener,
        request: request_listener,
    };
    Ok((
        Services {
            scene,
            server,
            status,
            _factories: vec![
                Box::new(scene_factory),
                Box::new(scene_event),
                Box::new(pred_factory),
                Box::new(pred_event),
                Box::new(req_factory),
                Box::new(req_event),
                Box::new(status_factory),
            ],
        },
        listeners,
    ))
}

/// What a worker holds while it answers a scene, kept where the IPC thread can see it:
/// when the worker fails, the IPC thread answers this scene with `PredictorFailed`.
#[derive(Debug, Default)]
struct Held {
    /// Whether a scene (or a request) is held now.
    active: bool,
    /// The pending request held, when it is a request (its token), not a scene.
    request: Option<u64>,
    header: SceneHeader,
    received_ns: u64,
    /// The scene's targets (buffer reused from scene to scene).
    targets: Vec<TargetSlot>,
}

impl Held {
    /// Holds the scene `validated` (the request `request`, where it is one), received at
    /// `received_ns`, while a worker predicts it.
    fn hold(&mut self, request: Option<u64>, validated: &Validated, received_ns: u64) {
        self.active = true;
        self.request = request;
        self.header = validated.header;
        self.received_ns = received_ns;
        self.targets.clear();
        self.targets.extend_from_slice(&validated.targets);
    }
}

/// The engine's prediction of `validated`, a failure counted as `PredictorFailed`.
fn predict_counted(engine: &mut Engine, validated: &Validated, shared: &Shared) -> Outcome {
    let outcome = engine.predict(validated);
    if outcome == Outcome::Failed {
        shared
            .counters
            .report_error(DaemonErrorCode::PredictorFailed);
    }
    outcome
}

/// Locks a mutex whose data stays consistent even when a holder panicked.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Everything a worker needs, to start the first ones and their replacements.
#[derive(Clone)]
struct WorkerKit {
    config: ServeConfig,
    factory: PredictorFactory,
    jobs: Receiver<Box<Job>>,
    recycle: Sender<Box<Job>>,
    requests: Receiver<Box<RequestJob>>,
    answers: Sender<Box<RequestJob>>,
    shared: Arc<Shared>,
}

/// A running worker as the IPC thread supervises it.
struct WorkerSlot {
    index: usize,
    handle: Option<std::thread::JoinHandle<()>>,
    held: Arc<Mutex<Held>>,
    /// When it was last started (replacements are at most one a second).
    started: Instant,
}

/// Starts worker `index` on its own thread; `ready` is told when it serves.
fn spawn_worker(
    index: usize,
    kit: &WorkerKit,
    ready: Sender<anyhow::Result<()>>,
) -> anyhow::Result<WorkerSlot> {
    let held = Arc::new(Mutex::new(Held {
        targets: Vec::with_capacity(lamp_shared::MAX_AGENTS),
        ..Held::default()
    }));
    let (k, h) = (kit.clone(), held.clone());
    let handle = std::thread::Builder::new()
        .name(format!("lampd-worker-{index}"))
        .spawn(move || worker(index, k, h, ready))
        .context("spawning a worker thread")?;
    Ok(WorkerSlot {
        index,
        handle: Some(handle),
        held,
        started: Instant::now(),
    })
}

/// The text of a panic payload.
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    }
}

/// What a worker takes next, waiting for it (spinning when `busy`); `None` once the IPC
/// thread has closed the scene channel (or, waiting, either channel). Scenes come first,
/// except right after a scene (`after_scene`), when a waiting request does: so under a
/// stream of scenes faster than the model, a request still has every other turn and is
/// answered, instead of waiting behind every newer scene until its client gives up.
fn next_work(
    jobs: &Receiver<Box<Job>>,
    requests: &Receiver<Box<RequestJob>>,
    busy: bool,
    after_scene: bool,
) -> Option<Work> {
    if busy {
        loop {
            if after_scene && let Ok(request) = requests.try_recv() {
                return Some(Work::Request(request));
            }
            match jobs.try_recv() {
                Ok(job) => return Some(Work::Scene(job)),
                Err(TryRecvError::Disconnected) => return None,
                Err(TryRecvError::Empty) => {}
            }
            if let Ok(request) = requests.try_recv() {
                return Some(Work::Request(request));
            }
            std::hint::spin_loop();
        }
    }
    if after_scene {
        crossbeam_channel::select_biased! {
            recv(requests) -> request => request.ok().map(Work::Request),
            recv(jobs) -> job => job.ok().map(Work::Scene),
        }
    } else {
        crossbeam_channel::select_biased! {
            recv(jobs) -> job => job.ok().map(Work::Scene),
            recv(requests) -> request => request.ok().map(Work::Request),
        }
    }
}

/// One inference worker: its own node and publisher; predicts jobs until the job
/// channel closes. What it holds is in `held` while it works on it.
fn worker(index: usize, kit: WorkerKit, held: Arc<Mutex<Held>>, ready: Sender<anyhow::Result<()>>) {
    let WorkerKit {
        config,
        factory,
        jobs,
        recycle,
        requests,
        answers,
        shared,
    } = kit;
    let setup = (|| {
        let names = ServiceNames::new(&config.ipc.namespace)?;
        let node = create_node(&config, &format!("lampd-worker-{index}"))?;
        let publisher = SetPublisher::open(&node, &names)?;
        // Wakes the IPC thread when an answer to a request is ready.
        let wake = node
            .service_builder(&service_name(&names.predict)?)
            .event()
            .open()
            .map_err(|e| anyhow!("opening event {}: {e:?}", names.predict))?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("creating a notifier on {}: {e:?}", names.predict))?;
        let engine = Engine::new(factory()?);
        anyhow::Ok((node, publisher, wake, engine))
    })();
    let (_node, publisher, wake, mut engine) = match setup {
        Ok(v) => {
            let _ = ready.send(Ok(()));
            v
        }
        Err(e) => {
            let e = e.context(format!("worker {index}"));
            tracing::error!(worker = index, error = %format!("{e:#}"), "a worker could not start");
            shared
                .counters
                .report_error(DaemonErrorCode::WorkerStartFailed);
            let _ = ready.send(Err(e));
            return;
        }
    };
    let busy = config.serve.mode == LoopMode::BusyPoll;
    let mut after_scene = false;
    while let Some(work) = next_work(&jobs, &requests, busy, after_scene) {
        after_scene = matches!(work, Work::Scene(_));
        let job = match work {
            Work::Scene(job) => job,
            Work::Request(mut request) => {
                lock(&held).hold(Some(request.token), &request.validated, request.received_ns);
                let outcome = predict_counted(&mut engine, &request.validated, &shared);
                request.outcome = Some(outcome);
                request.model_id = engine.model_id;
                // The answer takes the predictions; the engine keeps a buffer as large.
                std::mem::swap(&mut request.out, &mut engine.out);
                {
                    let mut h = lock(&held);
                    h.active = false;
                    h.request = None;
                }
                if answers.send(request).is_err() {
                    break;
                }
                if let Err(e) = wake.notify() {
                    tracing::warn!(worker = index, error = ?e, "waking the IPC thread failed");
                }
                continue;
            }
        };
        lock(&held).hold(None, &job.validated, job.received_ns);
        let outcome = predict_counted(&mut engine, &job.validated, &shared);
        let result =
            publisher.publish(|set| engine.write(set, job.received_ns, &job.validated, outcome));
        lock(&held).active = false;
        match result {
            Ok(()) => {
                shared
                    .counters
                    .sets_published
                    .fetch_add(1, Ordering::Relaxed);
                shared
                    .counters
                    .last_sequence
                    .store(job.validated.header.sequence, Ordering::Relaxed);
                shared.record_latency(monotonic_ns().saturating_sub(job.received_ns));
            }
            Err(e) => {
                shared.counters.report_error(DaemonErrorCode::PublishFailed);
                tracing::warn!(worker = index, error = %e, "publishing a prediction set failed")
            }
        }
        let _ = recycle.send(job);
    }
}

/// Runs the serve loop with `config` until `stop` is set; `ready` is told once every
/// service exists and every worker is up.
pub fn serve(
    config: &ServeConfig,
    stop: &AtomicBool,
    ready: Option<&Sender<()>>,
) -> anyhow::Result<ServeSummary> {
    config.check()?;
    let factory = predictor_factory(config)?;
    serve_with(config, factory, stop, ready)
}

/// [`serve`] with the predictors of `factory` (one per worker and one for the IPC
/// thread) instead of the configured one.
pub fn serve_with(
    config: &ServeConfig,
    factory: PredictorFactory,
    stop: &AtomicBool,
    ready: Option<&Sender<()>>,
) -> anyhow::Result<ServeSummary> {
    config.check()?;
    let names = ServiceNames::new(&config.ipc.namespace)?;
    let node = create_node(config, "lampd")?;
    let cleaned = node.try_cleanup_dead_nodes();
    if cleaned.cleanups > 0 || cleaned.failed_cleanups > 0 {
        tracing::info!(
            cleaned = cleaned.cleanups,
            failed = cleaned.failed_cleanups,
            "cleaned up the shared memory of dead nodes"
        );
    }
    refuse_if_served(&node, config, &names)?;
    let (services, listeners) = create_services(&node, config, &names)?;
    let own_publisher = SetPublisher::open(&node, &names)?;
    let shared = Arc::new(Shared {
        counters: Counters::default(),
        latency_ns: Mutex::new(
            Histogram::new_with_bounds(1, 60_000_000_000, 3).context("latency histogram")?,
        ),
    });

    // Workers.
    // One waiting scene per publisher at most (`IpcLoop::hand_over`).
    let (job_tx, job_rx) = crossbeam_channel::bounded::<Box<Job>>(config.ipc.max_scene_publishers);
    let (recycle_tx, recycle_rx) = crossbeam_channel::unbounded::<Box<Job>>();
    let (request_tx, request_rx) = crossbeam_channel::bounded::<Box<RequestJob>>(REQUEST_QUEUE);
    // Unbounded, but never holds more than the requests handed over.
    let (answer_tx, answer_rx) = crossbeam_channel::unbounded::<Box<RequestJob>>();
    let (ready_tx, ready_rx) = crossbeam_channel::unbounded();
    let kit = WorkerKit {
        config: config.clone(),
        factory: factory.clone(),
        jobs: job_rx.clone(),
        recycle: recycle_tx,
        requests: request_rx,
        answers: answer_tx,
        shared: shared.clone(),
    };
    let mut workers = Vec::new();
    for index in 0..config.serve.workers {
        workers.push(spawn_worker(index, &kit, ready_tx.clone())?);
    }
    let mut startup = Ok(());
    for _ in 0..config.serve.workers {
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => startup = Err(e),
            Err(_) => startup = Err(anyhow!("a worker thread ended during start-up")),
        }
    }
    let engine = startup.and_then(|()| Ok(Engine::new(factory()?)));
    let engine = match engine {
        Ok(engine) => engine,
        Err(e) => {
            drop((job_tx, job_rx, kit));
            for w in workers.iter_mut() {
                if let Some(h) = w.handle.take() {
                    let _ = h.join();
                }
            }
            return Err(e);
        }
    };

    let mut ipc = IpcLoop {
        config,
        services,
        own_publisher,
        engine,
        stream: Validator::stream(config.validation_limits()),
        gaps: SequenceGaps::default(),
        turns: PublisherTurns::default(),
        requests: Validator::independent(config.validation_limits()),
        job_tx,
        job_rx,
        recycle_rx,
        spare_job: None,
        held_scenes: Vec::with_capacity(SCENE_BORROWED),
        validated_scenes: Vec::with_capacity(config.ipc.max_scene_publishers + 1),
        waiting_jobs: Vec::with_capacity(config.ipc.max_scene_publishers + 1),
        request_tx,
        answer_rx,
        pending: Vec::new(),
        spare_requests: Vec::new(),
        next_token: 0,
        shared: shared.clone(),
        heartbeat: 0,
        workers,
        kit,
    };
    tracing::info!(namespace = %names.namespace, model = ipc.engine.predictor.model_id(), "serving");
    if let Some(r) = ready {
        let _ = r.send(());
    }
    let result = match config.serve.mode {
        LoopMode::Event => ipc.run_event(&listeners, stop),
        LoopMode::BusyPoll => ipc.run_busy(&listeners, stop),
    };
    // Closing the job channel ends the workers.
    let IpcLoop {
        job_tx,
        job_rx,
        request_tx,
        kit,
        mut workers,
        ..
    } = ipc;
    drop((job_tx, job_rx, request_tx, kit));
    for w in workers.iter_mut() {
        if let Some(h) = w.handle.take() {
            let _ = h.join();
        }
    }
    result?;
    Ok(shared.summary())
}

/// Refuses to start when another daemon serves the namespace: its status service has a
/// publisher (only daemons publish there, and the dead ones were just cleaned up). The
/// error names the live daemon by the pid and model of its last heartbeat.
fn refuse_if_served(
    node: &Node<ipc::Service>,
    config: &ServeConfig,
    names: &ServiceNames,
) -> anyhow::Result<()> {
    let name = service_name(&names.status)?;
    let Ok(status) = node
        .service_builder(&name)
        .publish_subscribe::<DaemonStatus>()
        .open()
    else {
        // Not there (no daemon), or there with another layout (the error of
        // `create_services` says so).
        return Ok(());
    };
    let publishers = status.dynamic_config().number_of_publishers();
    if publishers == 0 {
        return Ok(());
    }
    let mut last = None;
    if let Ok(subscriber) = status.subscriber_builder().create() {
        // History 1: the live daemon's last heartbeat, if one was sent yet.
        let deadline = Instant::now() + Duration::from_millis(500);
        while last.is_none() && Instant::now() < deadline {
            while let Ok(Some(sample)) = subscriber.receive() {
                last = Some(*sample.payload());
            }
            if last.is_none() {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }
    let who = match last {
        Some(s) => format!(
            "lampd pid {} serving {} (heartbeat {})",
            s.pid,
            lamp_shared::model_id_str(&s.model_id),
            s.heartbeat
        ),
        None => format!("{publishers} live status publisher(s), no heartbeat yet"),
    };
    anyhow::bail!(
        "namespace {:?} (iceoryx2 prefix {:?}, root {:?}) is already served by {who}; stop it first or use another --namespace",
        names.namespace,
        config.ipc.iceoryx_prefix,
        config.ipc.iceoryx_root
    )
}

/// Predicts on the IPC thread (scenes with `workers = 0`, and requests), so that a
/// predictor that panics fails only its scene: the panic is logged and counted like a
/// failed worker's, the scene is answered `PredictorFailed`, and a fresh predictor from
/// `factory` replaces the one that panicked.
fn predict_guarded(
    engine: &mut Engine,
    v: &Validated,
    factory: &PredictorFactory,
    shared: &Shared,
) -> Outcome {
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| engine.predict(v)));
    let outcome = match result {
        Ok(outcome) => outcome,
        Err(payload) => {
            let counters = &shared.counters;
            counters.worker_restarts.fetch_add(1, Ordering::Relaxed);
            counters.report_error(DaemonErrorCode::WorkerFailed);
            tracing::error!(sequence = v.header.sequence, reason = %panic_message(&*payload),
                "the predictor of the IPC thread panicked; starting a fresh one");
            match factory() {
                Ok(predictor) => *engine = Engine::new(predictor),
                Err(e) => {
                    counters.report_error(DaemonErrorCode::WorkerStartFailed);
                    tracing::error!(error = %format!("{e:#}"), "a fresh predictor could not be built; keeping the old one");
                }
            }
            return Outcome::Failed;
        }
    };
    if outcome == Outcome::Failed {
        shared
            .counters
            .report_error(DaemonErrorCode::PredictorFailed);
    }
    outcome
}

struct IpcLoop<'c> {
    config: &'c ServeConfig,
    services: Services,
    own_publisher: SetPublisher,
    engine: Engine,
    stream: Validator,
    /// Each publisher's last sequence number, for the scenes that never arrived.
    gaps: SequenceGaps,
    /// Each publisher's last turn: the one answered longest ago is predicted first.
    turns: PublisherTurns,
    requests: Validator,
    job_tx: Sender<Box<Job>>,
    job_rx: Receiver<Box<Job>>,
    recycle_rx: Receiver<Box<Job>>,
    spare_job: Option<Box<Job>>,
    /// The newest scene of each publisher received in this call of `take_scenes`, in the
    /// order its publisher was first heard from (kept here so that a call allocates nothing).
    held_scenes: Vec<SceneSample>,
    /// The scenes validated in this call of `take_scenes`, one per publisher, not yet
    /// predicted or handed over (kept, as above).
    #[allow(clippy::vec_box)]
    validated_scenes: Vec<Box<Job>>,
    /// The jobs waiting for a worker, while `hand_over` sorts them (kept, as above).
    #[allow(clippy::vec_box)]
    waiting_jobs: Vec<Box<Job>>,
    /// Requests handed to the workers.
    request_tx: Sender<Box<RequestJob>>,
    /// Their answers, back from the workers.
    answer_rx: Receiver<Box<RequestJob>>,
    /// Requests handed over and not yet answered, by token.
    pending: Vec<(u64, ActiveRequest)>,
    /// Request buffers to reuse (boxed: the same boxes travel to the workers and back).
    #[allow(clippy::vec_box)]
    spare_requests: Vec<Box<RequestJob>>,
    next_token: u64,
    shared: Arc<Shared>,
    heartbeat: u64,
    workers: Vec<WorkerSlot>,
    kit: WorkerKit,
}

impl IpcLoop<'_> {
    fn heartbeat_period(&self) -> Duration {
        Duration::from_millis(self.config.serve.heartbeat_ms)
    }

    fn run_event(&mut self, listeners: &Listeners, stop: &AtomicBool) -> anyhow::Result<()> {
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| anyhow!("creating the WaitSet: {e:?}"))?;
        let scene_guard = waitset
            .attach_notification(&listeners.scene)
            .map_err(|e| anyhow!("attaching the scene listener: {e:?}"))?;
        let request_guard = waitset
            .attach_notification(&listeners.request)
            .map_err(|e| anyhow!("attaching the request listener: {e:?}"))?;
        let _tick_guard = waitset
            .attach_interval(self.heartbeat_period())
            .map_err(|e| anyhow!("attaching the heartbeat interval: {e:?}"))?;
        let mut last_beat = Instant::now();
        self.publish_heartbeat();
        while !stop.load(Ordering::Relaxed) {
            let (mut scene_ready, mut request_ready) = (false, false);
            let woke = waitset
                .wait_and_process_once(|id| {
                    scene_ready |= id.has_event_from(&scene_guard);
                    request_ready |= id.has_event_from(&request_guard);
                    CallbackProgression::Continue
                })
                .map_err(|e| anyhow!("waiting on the WaitSet: {e:?}"))?;
            if matches!(
                woke,
                WaitSetRunResult::Interrupt | WaitSetRunResult::TerminationRequest
            ) {
                continue;
            }
            // A tick (or anything else) polls both services.
            let tick = !scene_ready && !request_ready;
            if scene_ready || tick {
                // Answer what is there first, then consume the notifications, then look
                // again: a sample sent after the notifications were consumed comes with
                // a notification of its own, and one sent before is taken now, so none
                // is missed and the answer does not wait for the consuming call.
                self.take_scenes();
                let _ = listeners.scene.try_wait(|_| {});
                self.take_scenes();
            }
            if request_ready || tick {
                self.take_answers();
                self.take_requests();
                let _ = listeners.request.try_wait(|_| {});
                self.take_answers();
                self.take_requests();
            }
            self.supervise();
            if last_beat.elapsed() >= self.heartbeat_period() {
                last_beat = Instant::now();
                self.publish_heartbeat();
            }
        }
        Ok(())
    }

    fn run_busy(&mut self, listeners: &Listeners, stop: &AtomicBool) -> anyhow::Result<()> {
        let mut last_beat = Instant::now();
        self.publish_heartbeat();
        let mut spins = 0u32;
        while !stop.load(Ordering::Relaxed) {
            if self.take_scenes() {
                // Keep the event buffer from filling; the answer is already out.
                let _ = listeners.scene.try_wait(|_| {});
            }
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) {
                let _ = listeners.request.try_wait(|_| {});
                self.take_answers();
                self.take_requests();
                self.supervise();
                if last_beat.elapsed() >= self.heartbeat_period() {
                    last_beat = Instant::now();
                    self.publish_heartbeat();
                }
            }
            std::hint::spin_loop();
        }
        Ok(())
    }

    /// Replaces every worker that ended (a panic, or a failed start): the failure is
    /// logged and counted, the scene it held is answered with `PredictorFailed`, and a
    /// fresh worker (node, publisher, predictor) takes its place, at most one a second
    /// per worker.
    fn supervise(&mut self) {
        for i in 0..self.workers.len() {
            let finished = self.workers[i]
                .handle
                .as_ref()
                .is_some_and(|h| h.is_finished());
            if finished && let Some(handle) = self.workers[i].handle.take() {
                let index = self.workers[i].index;
                let reason = match handle.join() {
                    Err(payload) => format!("panicked: {}", panic_message(&*payload)),
                    Ok(()) => "ended".to_string(),
                };
                let counters = &self.shared.counters;
                counters.worker_restarts.fetch_add(1, Ordering::Relaxed);
                counters.report_error(DaemonErrorCode::WorkerFailed);
                tracing::error!(worker = index, %reason, "worker failed; starting a fresh one");
                let held = std::mem::take(&mut *lock(&self.workers[i].held));
                if held.active
                    && let Some(token) = held.request
                {
                    let model_id = self.engine.model_id;
                    self.answer_pending(token, |set| answer_failed(set, &held, &model_id), true);
                } else if held.active {
                    let model_id = self.engine.model_id;
                    self.counters_rejected();
                    self.publish_own(held.received_ns, held.header.sequence, |set| {
                        answer_failed(set, &held, &model_id)
                    });
                }
            }
            let w = &mut self.workers[i];
            if w.handle.is_some() || w.started.elapsed() < Duration::from_secs(1) {
                // Running, or it failed within a second of its start: replaced later.
                continue;
            }
            // Nobody waits for a replacement to be ready: a start-up failure is logged
            // by the worker, and it is replaced again a second later.
            let (ready, _) = crossbeam_channel::bounded(1);
            match spawn_worker(w.index, &self.kit, ready) {
                Ok(fresh) => *w = fresh,
                Err(e) => {
                    self.shared
                        .counters
                        .report_error(DaemonErrorCode::WorkerStartFailed);
                    tracing::error!(worker = w.index, error = %e, "starting a replacement worker failed");
                    w.started = Instant::now();
                }
            }
        }
    }

    /// Counts the scenes of `source` that never arrived before `sequence`.
    fn count_missed(&mut self, source: u128, sequence: u64) {
        let missed = self.gaps.observe(source, sequence);
        if missed > 0 {
            self.shared
                .counters
                .scenes_missed
                .fetch_add(missed, Ordering::Relaxed);
        }
    }

    fn counters_rejected(&self) {
        self.shared
            .counters
            .scenes_rejected
            .fetch_add(1, Ordering::Relaxed);
    }

    /// Takes every delivered scene and answers the newest of each publisher; true when
    /// there was one.
    ///
    /// Under load the newest wins, for each publisher alone: a scene is dropped only for
    /// a newer one of its own publisher, so one publisher never starves another whose
    /// scenes happen to arrive just before its own. The subscriber may hold only
    /// [`SCENE_BORROWED`] samples, so when that many publishers' scenes are held, the
    /// one received first is validated (copied out) to make room. Nothing is predicted
    /// before every delivered scene has been taken, so the call ends however many
    /// publishers send, even when the scenes are predicted inline (`workers = 0`).
    fn take_scenes(&mut self) -> bool {
        let mut held = std::mem::take(&mut self.held_scenes);
        let mut validated = std::mem::take(&mut self.validated_scenes);
        let mut any = false;
        loop {
            if held.len() == SCENE_BORROWED {
                let first = held.remove(0);
                validated.extend(self.validate_scene(first));
            }
            match self.services.scene.receive() {
                Ok(Some(sample)) => {
                    any = true;
                    self.shared
                        .counters
                        .scenes_received
                        .fetch_add(1, Ordering::Relaxed);
                    let source = sample.header().publisher_id().value();
                    // A newer scene of a held publisher takes its place in line.
                    match held
                        .iter()
                        .position(|h| h.header().publisher_id().value() == source)
                    {
                        Some(i) => {
                            let older = std::mem::replace(&mut held[i], sample);
                            self.drop_unread(&older);
                        }
                        None => {
                            if let Some(i) = validated.iter().position(|j| j.source == source) {
                                let stale = validated.remove(i);
                                self.drop_job(stale);
                            }
                            held.push(sample);
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    self.shared
                        .counters
                        .report_error(DaemonErrorCode::ReceiveFailed);
                    tracing::warn!(error = ?e, "receiving scenes failed");
                    break;
                }
            }
        }
        for sample in held.drain(..) {
            validated.extend(self.validate_scene(sample));
        }
        if self.config.serve.workers > 0 {
            self.hand_over(&mut validated);
        } else {
            // Inline, every publisher's scene is predicted now: the one answered longest
            // ago first.
            self.turns.order(&mut validated, |job| job.source);
            for job in validated.drain(..) {
                self.turns.taken(job.source);
                self.predict_inline(job);
            }
        }
        self.held_scenes = held;
        self.validated_scenes = validated;
        any
    }

    /// Counts a scene dropped, while still held, for a newer one of its publisher, and
    /// the scenes of that publisher missed before it. Such a scene is never validated:
    /// its publisher and sequence number are read here, once each.
    fn drop_unread(&mut self, older: &SceneSample) {
        self.shared
            .counters
            .scenes_dropped
            .fetch_add(1, Ordering::Relaxed);
        let source = older.header().publisher_id().value();
        let shared: *const SceneSnapshot = older.payload();
        // SAFETY: the sample is held; one volatile read of a plain u64 inside it (any
        // bit pattern is a valid u64).
        let sequence =
            unsafe { std::ptr::read_volatile(std::ptr::addr_of!((*shared).header.sequence)) };
        self.count_missed(source, sequence);
    }

    /// Validates one received scene (copies it out) and releases the sample: a refused
    /// scene is answered at once with its status, a good one is returned as a job.
    fn validate_scene(&mut self, sample: SceneSample) -> Option<Box<Job>> {
        let received_ns = monotonic_ns();
        // Time order is kept per publisher: iceoryx2's id of the sending port (a
        // restarted publisher has a new one).
        let stamp = StreamStamp {
            source: sample.header().publisher_id().value(),
            now_ns: received_ns,
        };
        // iceoryx2 hands out the payload as a reference only: it becomes a raw pointer
        // at once, nothing is read through it, and validation reads each field of the
        // sample exactly once through raw pointers (`Validator::validate_shared`).
        let shared_snapshot: *const SceneSnapshot = sample.payload();
        // Reuse a job's buffers (the one kept from the last inline answer, or one a
        // worker gave back), so a scene allocates nothing.
        let mut job = self
            .spare_job
            .take()
            .or_else(|| self.recycle_rx.try_recv().ok())
            .unwrap_or_default();
        job.received_ns = received_ns;
        job.source = stamp.source;
        // SAFETY: the sample is held (mapped, not released) during validation.
        let validation = unsafe {
            self.stream.validate_shared(
                shared_snapshot,
                &mut job.validated,
                self.engine.histories(),
                stamp,
            )
        };
        // Everything from here on comes from validation's one copy of the header.
        drop(sample);
        self.count_missed(stamp.source, job.validated.header.sequence);
        self.shared
            .counters
            .agents_rejected
            .fetch_add(u64::from(job.validated.agents_rejected), Ordering::Relaxed);
        match validation {
            Err(e) => {
                tracing::debug!(error = %e, "scene refused");
                self.shared
                    .counters
                    .scenes_rejected
                    .fetch_add(1, Ordering::Relaxed);
                let model_id = self.engine.model_id;
                let header = job.validated.header;
                self.publish_own(received_ns, header.sequence, |set| {
                    answer_rejected(set, &header, received_ns, &model_id, e.status())
                });
                self.keep_spare(job);
            }
            Ok(()) => return Some(job),
        }
        None
    }

    /// Predicts a validated scene inline (`workers = 0`) and publishes its set.
    fn predict_inline(&mut self, job: Box<Job>) {
        let received_ns = job.received_ns;
        let outcome = predict_guarded(
            &mut self.engine,
            &job.validated,
            &self.kit.factory,
            &self.shared,
        );
        let engine = &self.engine;
        let result = self
            .own_publisher
            .publish(|set| engine.write(set, received_ns, &job.validated, outcome));
        self.count_published(result, received_ns, job.validated.header.sequence);
        self.keep_spare(job);
    }

    /// Puts the validated jobs of one `take_scenes` in the queue for the workers. Newest
    /// wins, for each publisher alone: a job of the same publisher still waiting is
    /// dropped for the new one. The waiting jobs are then ordered by their publishers'
    /// last turns ([`PublisherTurns`]), so a busy worker answers every publisher's newest
    /// scene in turn, whatever the phase of their clocks, and no publisher starves another.
    #[allow(clippy::vec_box)]
    fn hand_over(&mut self, jobs: &mut Vec<Box<Job>>) {
        // The IPC thread is the only sender: what it takes out here, it puts back.
        let mut waiting = std::mem::take(&mut self.waiting_jobs);
        while let Ok(queued) = self.job_rx.try_recv() {
            waiting.push(queued);
        }
        // What is no longer in the queue, a worker took.
        self.turns
            .left_in_queue(|source| waiting.iter().any(|w| w.source == source));
        for job in jobs.drain(..) {
            match waiting.iter().position(|w| w.source == job.source) {
                Some(i) => {
                    let stale = std::mem::replace(&mut waiting[i], job);
                    self.drop_job(stale);
                }
                None => waiting.push(job),
            }
        }
        self.turns.order(&mut waiting, |job| job.source);
        for queued in waiting.drain(..) {
            let source = queued.source;
            match self.job_tx.try_send(queued) {
                Ok(()) => self.turns.queued(source),
                // More publishers waiting than the queue holds (a restarted publisher
                // has a new id while its old scene may still wait): dropped, counted.
                Err(TrySendError::Full(back)) => self.drop_job(back),
                Err(TrySendError::Disconnected(_)) => {}
            }
        }
        self.waiting_jobs = waiting;
    }

    /// Counts a validated job dropped for a newer one; its buffers are kept for reuse.
    fn drop_job(&mut self, stale: Box<Job>) {
        self.shared
            .counters
            .scenes_dropped
            .fetch_add(1, Ordering::Relaxed);
        self.keep_spare(stale);
    }

    /// Keeps a job's buffers for the next scene: as the spare one, or, with a spare kept
    /// already, with those the workers give back (several publishers' scenes may be in
    /// hand at once).
    fn keep_spare(&mut self, job: Box<Job>) {
        match self.spare_job {
            None => self.spare_job = Some(job),
            Some(_) => {
                let _ = self.kit.recycle.send(job);
            }
        }
    }

    fn count_published(&self, result: anyhow::Result<()>, received_ns: u64, sequence: u64) {
        match result {
            Ok(()) => {
                let c = &self.shared.counters;
                c.sets_published.fetch_add(1, Ordering::Relaxed);
                c.last_sequence.store(sequence, Ordering::Relaxed);
                self.shared
                    .record_latency(monotonic_ns().saturating_sub(received_ns));
            }
            Err(e) => {
                self.shared
                    .counters
                    .report_error(DaemonErrorCode::PublishFailed);
                tracing::warn!(error = %e, "publishing a prediction set failed")
            }
        }
    }

    fn publish_own(&self, received_ns: u64, sequence: u64, fill: impl FnOnce(&mut PredictionSet)) {
        let result = self.own_publisher.publish(fill);
        self.count_published(result, received_ns, sequence);
    }

    /// Takes every delivered request: a bad one is answered at once with its status;
    /// a good one goes to the workers (answered `Overloaded` when their queue is full),
    /// or, with `workers = 0`, is predicted and answered inline.
    fn take_requests(&mut self) {
        loop {
            let active = match self.services.server.receive() {
                Ok(Some(active)) => active,
                Ok(None) => return,
                Err(e) => {
                    self.shared
                        .counters
                        .report_error(DaemonErrorCode::ReceiveFailed);
                    tracing::warn!(error = ?e, "receiving requests failed");
                    return;
                }
            };
            let received_ns = monotonic_ns();
            let mut job = self.spare_requests.pop().unwrap_or_default();
            job.received_ns = received_ns;
            job.outcome = None;
            // As for scenes: a raw pointer, each field read once by validation.
            let shared_snapshot: *const SceneSnapshot = active.payload();
            // SAFETY: the active request is held (mapped) during validation.
            let validation = unsafe {
                self.requests.validate_shared(
                    shared_snapshot,
                    &mut job.validated,
                    self.engine.histories(),
                    StreamStamp {
                        source: 0,
                        now_ns: received_ns,
                    },
                )
            };
            let model_id = self.engine.model_id;
            match validation {
                Err(e) => {
                    let header = job.validated.header;
                    self.respond(
                        active,
                        |set| answer_rejected(set, &header, received_ns, &model_id, e.status()),
                        true,
                    );
                    self.spare_requests.push(job);
                }
                Ok(()) if self.config.serve.workers == 0 => {
                    let outcome = predict_guarded(
                        &mut self.engine,
                        &job.validated,
                        &self.kit.factory,
                        &self.shared,
                    );
                    let refused = !matches!(outcome, Outcome::Predicted | Outcome::NoTrajectory);
                    let engine = &self.engine;
                    let v = &job.validated;
                    self.respond(
                        active,
                        |set| engine.write(set, received_ns, v, outcome),
                        refused,
                    );
                    self.spare_requests.push(job);
                }
                Ok(()) => {
                    self.next_token = self.next_token.wrapping_add(1);
                    job.token = self.next_token;
                    match self.request_tx.try_send(job) {
                        Ok(()) => self.pending.push((self.next_token, active)),
                        Err(TrySendError::Full(job) | TrySendError::Disconnected(job)) => {
                            tracing::debug!(
                                sequence = job.validated.header.sequence,
                                "request refused: the workers' queue is full"
                            );
                            let header = job.validated.header;
                            self.respond(
                                active,
                                |set| {
                                    answer_rejected(
                                        set,
                                        &header,
                                        received_ns,
                                        &model_id,
                                        SceneStatus::Overloaded,
                                    )
                                },
                                true,
                            );
                            self.spare_requests.push(job);
                        }
                    }
                }
            }
        }
    }

    /// Sends every answer the workers finished to its pending request.
    fn take_answers(&mut self) {
        while let Ok(job) = self.answer_rx.try_recv() {
            let outcome = job.outcome.unwrap_or(Outcome::Failed);
            let refused = !matches!(outcome, Outcome::Predicted | Outcome::NoTrajectory);
            let (received_ns, v, preds, model_id) =
                (job.received_ns, &job.validated, &job.out, &job.model_id);
            if !self.answer_pending(
                job.token,
                |set| write_answer(set, received_ns, v, outcome, preds, model_id),
                refused,
            ) {
                tracing::warn!(
                    token = job.token,
                    "an answer came back for no pending request"
                );
            }
            self.spare_requests.push(job);
        }
    }

    /// Answers the pending request `token` with what `fill` writes; false when no request
    /// of that token is pending.
    fn answer_pending(
        &mut self,
        token: u64,
        fill: impl FnOnce(&mut PredictionSet),
        refused: bool,
    ) -> bool {
        let Some(i) = self.pending.iter().position(|(t, _)| *t == token) else {
            return false;
        };
        let (_, active) = self.pending.swap_remove(i);
        self.respond(active, fill, refused);
        true
    }

    /// Loans the response of `active`, lets `fill` write it in place and sends it;
    /// counts it (`refused`: answered with a scene status other than Ok).
    fn respond(&self, active: ActiveRequest, fill: impl FnOnce(&mut PredictionSet), refused: bool) {
        let mut response = match active.loan_uninit() {
            Ok(r) => r,
            Err(e) => {
                self.shared
                    .counters
                    .report_error(DaemonErrorCode::ResponseFailed);
                tracing::warn!(error = ?e, "loaning a response failed");
                return;
            }
        };
        // SAFETY: as in `SetPublisher::publish`: plain data in OS-zeroed shared memory,
        // ours until sent; `fill` writes the header and the counted entries whole.
        let response = unsafe {
            fill(&mut *response.payload_mut().as_mut_ptr());
            response.assume_init()
        };
        match response.send() {
            Ok(()) => {
                let c = &self.shared.counters;
                c.requests_answered.fetch_add(1, Ordering::Relaxed);
                if refused {
                    c.requests_refused.fetch_add(1, Ordering::Relaxed);
                }
            }
            Err(e) => {
                self.shared
                    .counters
                    .report_error(DaemonErrorCode::ResponseFailed);
                tracing::warn!(error = ?e, "sending a response failed")
            }
        }
    }

    fn publish_heartbeat(&mut self) {
        self.heartbeat += 1;
        let c = &self.shared.counters;
        let status = DaemonStatus {
            heartbeat: self.heartbeat,
            time_ns: monotonic_ns(),
            pid: std::process::id(),
            mode: self.config.serve.mode.code(),
            workers: self.config.serve.workers as u32,
            last_error: c.last_error.load(Ordering::Relaxed),
            model_id: self.engine.model_id,
            scenes_received: c.scenes_received.load(Ordering::Relaxed),
            sets_published: c.sets_published.load(Ordering::Relaxed),
            scenes_dropped: c.scenes_dropped.load(Ordering::Relaxed),
            scenes_rejected: c.scenes_rejected.load(Ordering::Relaxed),
            agents_rejected: c.agents_rejected.load(Ordering::Relaxed),
            requests_answered: c.requests_answered.load(Ordering::Relaxed),
            last_sequence: c.last_sequence.load(Ordering::Relaxed),
            serve_latency: self.shared.latency(),
            worker_restarts: c.worker_restarts.load(Ordering::Relaxed),
            requests_refused: c.requests_refused.load(Ordering::Relaxed),
            last_error_time_ns: c.last_error_time_ns.load(Ordering::Relaxed),
            scenes_missed: c.scenes_missed.load(Ordering::Relaxed),
        };
        if let Err(e) = self.services.status.send_copy(status) {
            tracing::warn!(error = ?e, "publishing the heartbeat failed");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_gaps_count_the_scenes_between_two_received_ones_per_publisher() {
        let mut gaps = SequenceGaps::default();
        // A publisher's first scene is the start; 2 and 3 arrive, 4 to 6 never do.
        assert_eq!(gaps.observe(1, 1), 0);
        assert_eq!(gaps.observe(1, 2), 0);
        assert_eq!(gaps.observe(1, 3), 0);
        assert_eq!(gaps.observe(1, 7), 3);
        // Another publisher numbering alike has its own count.
        assert_eq!(gaps.observe(2, 1), 0);
        assert_eq!(gaps.observe(2, 3), 1);
        assert_eq!(gaps.observe(1, 8), 0);
        // A number that does not increase starts again from there (nothing counted);
        // an absurd jump saturates instead of wrapping.
        assert_eq!(gaps.observe(1, 8), 0);
        assert_eq!(gaps.observe(1, 2), 0);
        assert_eq!(gaps.observe(1, 4), 1);
        assert_eq!(gaps.observe(2, u64::MAX), u64::MAX - 4);
        // Past MAX_TIME_SOURCES publishers, the one heard from least recently is
        // forgotten: its next scene starts a new count.
        for source in 100..100 + MAX_TIME_SOURCES as u128 {
            assert_eq!(gaps.observe(source, 10), 0);
        }
        assert_eq!(gaps.sources.len(), MAX_TIME_SOURCES);
        assert_eq!(gaps.observe(1, 50), 0);
        assert_eq!(gaps.observe(1, 52), 1);
    }
    use lamp_client::{Attachment, synthetic};
    use lamp_predict::PredictError;
    use lamp_shared::{FUTURE_STEPS, Scene, zeroed_box};

    /// A snapshot of `n` synthetic agents, every one a target.
    fn snapshot(n: usize, sequence: u64) -> Box<SceneSnapshot> {
        let mut b = zeroed_box::<SceneSnapshot>();
        b.header.sequence = sequence;
        b.header.capture_time_ns = 1_000_000_000;
        b.header.agent_count = n as u32;
        for (i, a) in b.agents[..n].iter_mut().enumerate() {
            a.track_id = synthetic::track_id(i);
            a.predict = 1;
            synthetic::fill_history(i, 5.0, &mut a.history);
        }
        b
    }

    fn validated(s: &SceneSnapshot) -> Validated {
        let mut v = Validated::default();
        Validator::independent(Default::default())
            .validate_into(s, &mut v)
            .unwrap();
        v
    }

    /// Answers every target with all points at `value`; `bad` gets NaN points, `boom`
    /// makes it panic.
    struct Fake {
        value: f32,
        bad: Option<u64>,
        boom: Option<u64>,
    }

    impl Fake {
        /// Every point at 1, no bad track, no panic.
        fn plain() -> Fake {
            Fake {
                value: 1.0,
                bad: None,
                boom: None,
            }
        }
    }

    impl Predictor for Fake {
        fn model_id(&self) -> &str {
            "fake"
        }
        fn predict(
            &mut self,
            scene: &Scene,
            out: &mut Vec<AgentPrediction>,
        ) -> Result<(), PredictError> {
            for a in scene.agents.iter().filter(|a| a.predict) {
                if Some(a.track_id) == self.boom {
                    panic!("fake predictor: boom on track {}", a.track_id);
                }
                let mut p = AgentPrediction::empty(a.track_id, AgentStatus::Ok);
                p.probs = UNIFORM_PROBS;
                let v = if Some(a.track_id) == self.bad {
                    f32::NAN
                } else {
                    self.value
                };
                p.modes = [[[v; 2]; FUTURE_STEPS]; MODES];
                out.push(p);
            }
            Ok(())
        }
    }

    fn answer(engine: &mut Engine, dst: &mut PredictionSet, v: &Validated) {
        let outcome = engine.predict(v);
        engine.write(dst, 1, v, outcome);
    }

    fn all_modes_zero(p: &lamp_shared::WireAgentPrediction) -> bool {
        p.modes.iter().flatten().all(|q| *q == [0.0, 0.0])
    }

    #[test]
    fn a_non_finite_output_fails_only_its_target() {
        let mut engine = Engine::new(Box::new(Fake {
            value: 1.0,
            bad: Some(synthetic::track_id(1)),
            boom: None,
        }));
        let mut dst = zeroed_box::<PredictionSet>();
        answer(&mut engine, &mut dst, &validated(&snapshot(3, 1)));
        assert_eq!(dst.scene_status(), Some(SceneStatus::Ok));
        let statuses: Vec<_> = dst.predictions().iter().map(|p| p.agent_status()).collect();
        assert_eq!(
            statuses,
            [
                Some(AgentStatus::Ok),
                Some(AgentStatus::PredictorError),
                Some(AgentStatus::Ok)
            ]
        );
        let p = dst.predictions();
        assert!(all_modes_zero(&p[1]) && p[1].probs == [0.0; MODES]);
        assert!(p[0].modes.iter().flatten().all(|q| *q == [1.0, 1.0]));
    }

    #[test]
    fn rejected_and_noop_entries_are_written_whole() {
        let mut dst = zeroed_box::<PredictionSet>();
        let mut engine = Engine::new(Box::new(Fake {
            value: 7.0,
            bad: None,
            boom: None,
        }));
        answer(&mut engine, &mut dst, &validated(&snapshot(3, 1)));
        assert!(dst.agents[0].modes[0][0] == [7.0, 7.0]);
        // The same slots, now with target 0 rejected by validation: nothing of the
        // earlier set stays in its entry.
        let mut bad = snapshot(3, 2);
        bad.agents[0].history[40].x = f32::NAN;
        answer(&mut engine, &mut dst, &validated(&bad));
        let p = dst.predictions();
        assert_eq!(p[0].agent_status(), Some(AgentStatus::NonFinite));
        assert!(all_modes_zero(&p[0]) && p[0].probs == [0.0; MODES]);
        assert_eq!(p[1].agent_status(), Some(AgentStatus::Ok));
        // The no-op predictor says it carries no trajectory, and carries none.
        answer(&mut engine, &mut dst, &validated(&snapshot(3, 3)));
        // The no-op answer writes the entries it counts and no other: an entry past the
        // count keeps what it held (clients never read it: `predictions()` stops at the
        // count), so a set of n targets writes n entries, not MAX_AGENTS.
        dst.agents[3].track_id = 0xdead;
        dst.agents[3].modes[0][0] = [9.0, 9.0];
        let mut noop = Engine::new(Box::new(NoopPredictor));
        answer(&mut noop, &mut dst, &validated(&snapshot(3, 4)));
        assert_eq!(dst.predictions().len(), 3);
        for p in dst.predictions() {
            assert_eq!(p.agent_status(), Some(AgentStatus::NoTrajectory));
            assert!(!AgentStatus::NoTrajectory.has_prediction());
            assert!(all_modes_zero(p));
            assert!((p.probs.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
        assert_eq!(dst.agents[3].track_id, 0xdead);
        assert_eq!(dst.agents[3].modes[0][0], [9.0, 9.0]);
        // A predictor that fails the whole scene: every entry written, none stale.
        answer(&mut engine, &mut dst, &validated(&snapshot(3, 5)));
        engine.write(&mut dst, 1, &validated(&snapshot(3, 6)), Outcome::Failed);
        assert_eq!(dst.scene_status(), Some(SceneStatus::PredictorFailed));
        for p in dst.predictions() {
            assert_eq!(p.agent_status(), Some(AgentStatus::PredictorError));
            assert!(all_modes_zero(p));
        }
    }

    /// A config isolated in `dir`, with `workers` workers and a fast heartbeat.
    fn isolated(dir: &tempfile::TempDir, tag: &str, workers: usize) -> ServeConfig {
        let mut c = ServeConfig::builtin();
        let pid = std::process::id();
        c.ipc.namespace = format!("unit/{tag}_{pid}");
        c.ipc.iceoryx_prefix = format!("lu{tag}{pid}_");
        c.ipc.iceoryx_root = format!("{}/", dir.path().display());
        c.serve.workers = workers;
        c.serve.heartbeat_ms = 20;
        c
    }

    /// Removes what iceoryx2 left in /dev/shm under `config`'s prefix.
    fn remove_shm(config: &ServeConfig) {
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for e in entries.flatten() {
                if e.file_name()
                    .to_string_lossy()
                    .starts_with(&config.ipc.iceoryx_prefix)
                {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }

    /// Serves `config` with `factory` on a thread until the returned flag is set.
    fn start(
        config: &ServeConfig,
        factory: PredictorFactory,
    ) -> (
        Arc<AtomicBool>,
        std::thread::JoinHandle<anyhow::Result<ServeSummary>>,
    ) {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = crossbeam_channel::bounded(1);
        let (c, s) = (config.clone(), stop.clone());
        let handle = std::thread::spawn(move || serve_with(&c, factory, &s, Some(&ready_tx)));
        ready_rx
            .recv_timeout(Duration::from_secs(30))
            .expect("the daemon came up");
        (stop, handle)
    }

    /// Stops the daemon [`start`] began and waits for its summary.
    fn stop_serving(
        stop: &AtomicBool,
        handle: std::thread::JoinHandle<anyhow::Result<ServeSummary>>,
    ) -> ServeSummary {
        stop.store(true, Ordering::SeqCst);
        handle.join().unwrap().unwrap()
    }

    const WAIT: Duration = Duration::from_secs(20);
    const BOOM: u64 = 666;

    /// Publishes a scene of three synthetic agents (and the BOOM track when `boom`).
    fn publish(p: &lamp_client::ScenePublisher, seq: u64, boom: bool) -> lamp_shared::SceneId {
        let mut w = p.loan().unwrap();
        w.set_header(seq, monotonic_ns(), 0);
        synthetic::push_agents(&mut w, 3, 1, 5.0 + seq as f64 * 0.1).unwrap();
        if boom {
            w.push_agent(BOOM, lamp_shared::AgentType::Vehicle, true, |h| {
                synthetic::fill_history(9, 5.0, h)
            })
            .unwrap();
        }
        w.publish().unwrap()
    }

    /// Predictors that panic on the scenes `publish` marks bad.
    fn booming_factory() -> PredictorFactory {
        Arc::new(|| {
            Ok(Box::new(Fake {
                value: 1.0,
                bad: None,
                boom: Some(BOOM),
            }) as Box<dyn Predictor>)
        })
    }

    const GATE: u64 = 777;

    /// A gate the [`Gated`] predictor waits at on scenes with the GATE track: how many
    /// came to wait there, whether it is open, and how many may still pass while it is
    /// closed; and the sequence number of every scene and request the predictor was
    /// given, in order.
    #[derive(Default)]
    struct Gate {
        state: Mutex<(usize, bool, usize)>,
        changed: std::sync::Condvar,
        predicted: Mutex<Vec<u64>>,
    }

    /// Waits for a heartbeat that counts at least `n` scenes received.
    fn wait_received(status: &mut lamp_client::StatusReader, n: u64) {
        let mut beat = 0;
        loop {
            let s = status.wait_newer(beat, WAIT).unwrap();
            if s.scenes_received >= n {
                return;
            }
            beat = s.heartbeat;
        }
    }

    /// A request scene of one vehicle, track `track_id`, driving at 10 m/s.
    fn one_vehicle(sequence: u64, track_id: u64) -> Scene {
        Scene {
            sequence,
            capture_time_ns: monotonic_ns(),
            map_id: 0,
            agents: vec![lamp_shared::Agent {
                track_id,
                agent_type: lamp_shared::AgentType::Vehicle,
                predict: true,
                history: (0..lamp_shared::HISTORY_STEPS)
                    .map(|k| lamp_shared::AgentState {
                        x: k as f32,
                        y: 0.0,
                        heading: 0.0,
                        vx: 10.0,
                        vy: 0.0,
                        valid: true,
                    })
                    .collect(),
            }],
        }
    }

    impl Gate {
        /// How many wait at the gate, once `n` do or after [`WAIT`].
        fn wait_for_held(&self, n: usize) -> usize {
            let state = lock(&self.state);
            let (state, _) = self
                .changed
                .wait_timeout_while(state, WAIT, |s| s.0 < n)
                .unwrap();
            state.0
        }

        /// Publishes scene `sequence` with the GATE track on `publisher` and waits until
        /// the predictor holds it at the gate.
        fn hold(&self, publisher: &lamp_client::ScenePublisher, sequence: u64) {
            self.send(publisher, sequence);
            assert_eq!(
                self.wait_for_held(1),
                1,
                "the gated scene never reached the predictor"
            );
        }

        /// Publishes scene `sequence` with the GATE track on `publisher`, not waiting.
        fn send(&self, publisher: &lamp_client::ScenePublisher, sequence: u64) {
            let mut w = publisher.loan().unwrap();
            w.set_header(sequence, monotonic_ns(), 0);
            w.push_agent(GATE, lamp_shared::AgentType::Vehicle, true, |h| {
                synthetic::fill_history(0, 5.0, h)
            })
            .unwrap();
            w.publish().unwrap();
        }

        /// Lets the one scene waiting at the gate pass, and waits until the predictor
        /// holds the next: the `held`-th to come to the gate.
        fn pass_one(&self, held: usize) {
            {
                let mut state = lock(&self.state);
                state.2 += 1;
                self.changed.notify_all();
            }
            assert_eq!(self.wait_for_held(held), held, "no next scene at the gate");
        }

        /// Opens the gate for everyone waiting and to come.
        fn open(&self) {
            let mut state = lock(&self.state);
            state.1 = true;
            self.changed.notify_all();
        }
    }

    /// Predictors that wait at `gate` on scenes with the GATE track.
    fn gated(gate: &Arc<Gate>) -> PredictorFactory {
        let gate = gate.clone();
        Arc::new(move || Ok(Box::new(Gated { gate: gate.clone() }) as Box<dyn Predictor>))
    }

    /// Kinematic-like answers, but a scene with the GATE track waits for the gate.
    struct Gated {
        gate: Arc<Gate>,
    }

    impl Predictor for Gated {
        fn model_id(&self) -> &str {
            "gated"
        }
        fn predict(
            &mut self,
            scene: &Scene,
            out: &mut Vec<AgentPrediction>,
        ) -> Result<(), PredictError> {
            lock(&self.gate.predicted).push(scene.sequence);
            if scene.agents.iter().any(|a| a.track_id == GATE) {
                let mut state = lock(&self.gate.state);
                state.0 += 1;
                self.gate.changed.notify_all();
                while !state.1 && state.2 == 0 {
                    state = self
                        .gate
                        .changed
                        .wait(state)
                        .unwrap_or_else(|p| p.into_inner());
                }
                if !state.1 {
                    state.2 -= 1;
                }
            }
            Fake::plain().predict(scene, out)
        }
    }

    #[test]
    fn requests_go_through_the_workers_and_a_full_queue_is_refused_overloaded() {
        let dir = tempfile::tempdir().unwrap();
        let config = isolated(&dir, "reqq", 2);
        let gate = Arc::new(Gate::default());
        let factory = gated(&gate);
        let (stop, handle) = start(&config, factory);
        let settings = config.ipc_settings();
        // Requests with the GATE track, each from its own thread and client, until one
        // is refused: the two workers hold one each, REQUEST_QUEUE more wait.
        let (tx, rx) = crossbeam_channel::unbounded();
        let mut threads = Vec::new();
        let mut overloaded = 0;
        for i in 0..10u64 {
            let (settings, tx) = (settings.clone(), tx.clone());
            threads.push(std::thread::spawn(move || {
                let lamp = Attachment::attach(&settings).unwrap();
                let client = lamp.predict_client().unwrap();
                let scene = one_vehicle(100 + i, GATE);
                let answer = client.predict_once(&scene, WAIT).unwrap();
                tx.send((answer.header.sequence, answer.scene_status()))
                    .unwrap();
            }));
            if i == 1 {
                // Both workers hold a request before more come (predicted inline by the
                // IPC thread, only one would ever be held).
                assert_eq!(
                    gate.wait_for_held(2),
                    2,
                    "the two workers do not both hold a request"
                );
            }
            if let Ok((_, status)) = rx.recv_timeout(Duration::from_millis(200)) {
                assert_eq!(status, Some(SceneStatus::Overloaded));
                overloaded += 1;
                break;
            }
        }
        assert_eq!(
            overloaded, 1,
            "no request was refused while the workers were busy"
        );
        // Scenes are still taken in and answered at once (by the IPC thread: refused
        // ones) while both workers are held.
        let lamp = Attachment::attach(&settings).unwrap();
        let publisher = lamp.scene_publisher().unwrap();
        let reader = lamp.prediction_reader().unwrap();
        let mut w = publisher.loan().unwrap();
        w.set_header(1, monotonic_ns(), 0);
        w.force_agent_count(lamp_shared::MAX_AGENTS as u32 + 1);
        let refused = w.publish().unwrap();
        assert_eq!(
            reader.wait_for(refused, WAIT).unwrap().scene_status(),
            Some(SceneStatus::TooManyAgents)
        );
        // Open the gate: every accepted request is answered by a worker.
        gate.open();
        let accepted = threads.len() - overloaded;
        assert_eq!(accepted, 2 + REQUEST_QUEUE);
        for _ in 0..accepted {
            let (_, status) = rx.recv_timeout(WAIT).unwrap();
            assert_eq!(status, Some(SceneStatus::Ok));
        }
        for t in threads {
            t.join().unwrap();
        }
        let mut status = lamp.status_reader().unwrap();
        let beat = status.wait_newer(0, WAIT).unwrap();
        assert_eq!(beat.requests_refused, 1);
        assert_eq!(beat.requests_answered, (accepted + overloaded) as u64);
        stop.store(true, Ordering::Relaxed);
        handle.join().unwrap().unwrap();
        remove_shm(&config);
    }

    /// Two publishers numbering alike send scenes while the predictor is held at the
    /// gate: each one's newest scene is answered, and neither starves the other. With
    /// `workers = 0` the IPC thread itself is held, so the scenes wait together in the
    /// subscriber's queue; with a worker, they wait in the workers' queue one by one.
    fn each_publisher_has_its_newest_scene_answered_while_the_predictor_is_busy(workers: usize) {
        let dir = tempfile::tempdir().unwrap();
        let mut config = isolated(&dir, &format!("fair{workers}"), workers);
        // Every reader sees every set: room for all three, whatever order they come in.
        config.ipc.reader_buffer = 8;
        let gate = Arc::new(Gate::default());
        let factory = gated(&gate);
        let (stop, handle) = start(&config, factory);
        let lamp = Attachment::attach(&config.ipc_settings()).unwrap();
        let (held, a, b) = (
            lamp.scene_publisher().unwrap(),
            lamp.scene_publisher().unwrap(),
            lamp.scene_publisher().unwrap(),
        );
        // A reader for each publisher's answer, so that waiting for one releases
        // nothing the other waits for.
        let (reader_a, reader_b) = (
            lamp.prediction_reader().unwrap(),
            lamp.prediction_reader().unwrap(),
        );
        let mut status = lamp.status_reader().unwrap();
        gate.hold(&held, 1);
        // With a worker, each scene is taken in (and handed over) before the next comes.
        let mut taken = |n: u64| {
            if workers > 0 {
                wait_received(&mut status, n);
            }
        };
        publish(&a, 1, false);
        taken(2);
        let b1 = publish(&b, 1, false);
        taken(3);
        let a2 = publish(&a, 2, false);
        taken(4);
        gate.open();
        let set = reader_b.wait_for(b1, WAIT).unwrap();
        assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
        drop(set);
        let set = reader_a.wait_for(a2, WAIT).unwrap();
        assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
        drop(set);
        // A's first scene is dropped for its second, and counted; B's is answered.
        let s = status.wait_newer(0, WAIT).unwrap();
        let s = status.wait_newer(s.heartbeat, WAIT).unwrap();
        assert_eq!(s.scenes_received, 4, "{s:?}");
        assert_eq!(s.scenes_dropped, 1, "{s:?}");
        assert_eq!(s.sets_published, 3, "{s:?}");
        drop((status, reader_a, reader_b, held, a, b, lamp));
        stop_serving(&stop, handle);
        remove_shm(&config);
    }

    /// More publishers than the subscriber may hold samples of: with the IPC thread held
    /// at the gate (`workers = 0`), three publishers send two scenes each. Only each
    /// one's newest is predicted, and the others are counted dropped.
    #[test]
    fn three_publishers_have_only_their_newest_scenes_predicted_inline() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = isolated(&dir, "three", 0);
        // Every reader sees every set: room for all four, whatever order they come in.
        config.ipc.reader_buffer = 8;
        let gate = Arc::new(Gate::default());
        let factory = gated(&gate);
        let (stop, handle) = start(&config, factory);
        let lamp = Attachment::attach(&config.ipc_settings()).unwrap();
        let held = lamp.scene_publisher().unwrap();
        let publishers: Vec<_> = (0..3).map(|_| lamp.scene_publisher().unwrap()).collect();
        // A reader for each publisher's answer (waiting for one releases the others).
        let readers: Vec<_> = (0..3).map(|_| lamp.prediction_reader().unwrap()).collect();
        let mut status = lamp.status_reader().unwrap();
        gate.hold(&held, 7);
        let mut newest = Vec::new();
        for sequence in 1..=2 {
            newest = publishers
                .iter()
                .map(|p| publish(p, sequence, false))
                .collect();
        }
        gate.open();
        for (scene, reader) in newest.into_iter().zip(&readers) {
            let set = reader.wait_for(scene, WAIT).unwrap();
            assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
        }
        assert_eq!(*lock(&gate.predicted), [7, 2, 2, 2]);
        let s = status.wait_newer(0, WAIT).unwrap();
        let s = status.wait_newer(s.heartbeat, WAIT).unwrap();
        assert_eq!(
            (s.scenes_received, s.scenes_dropped, s.sets_published),
            (7, 3, 4),
            "{s:?}"
        );
        drop((status, readers, held, publishers, lamp));
        stop_serving(&stop, handle);
        remove_shm(&config);
    }

    /// Kinematic-like answers; for every scene or request it predicts, three publishers
    /// (on a thread of the test's, as ports are not `Send`) each send one more scene
    /// before it returns: a daemon that three publishers keep busy without end.
    struct Flooding {
        more: crossbeam_channel::Sender<crossbeam_channel::Sender<()>>,
    }

    impl Predictor for Flooding {
        fn model_id(&self) -> &str {
            "flooding"
        }
        fn predict(
            &mut self,
            scene: &Scene,
            out: &mut Vec<AgentPrediction>,
        ) -> Result<(), PredictError> {
            let (sent_tx, sent_rx) = crossbeam_channel::bounded(1);
            if self.more.send(sent_tx).is_ok() {
                let _ = sent_rx.recv_timeout(WAIT);
            }
            Fake::plain().predict(scene, out)
        }
    }

    /// Inline (`workers = 0`), with three publishers sending more while each scene is
    /// predicted, the IPC thread still comes back to its loop and answers a request: it
    /// takes every delivered scene in before it predicts any, so one call to take scenes
    /// in ends however many publishers keep sending. (Predicting the first of three
    /// publishers' scenes before the third was taken in, to free a sample, never ended.)
    #[test]
    fn three_publishers_sending_without_end_leave_room_for_a_request_inline() {
        let dir = tempfile::tempdir().unwrap();
        let config = isolated(&dir, "flood", 0);
        let settings = config.ipc_settings();
        let (more_tx, more_rx) = crossbeam_channel::unbounded::<crossbeam_channel::Sender<()>>();
        let stop_flood = Arc::new(AtomicBool::new(false));
        let factory: PredictorFactory = Arc::new(move || {
            Ok(Box::new(Flooding {
                more: more_tx.clone(),
            }) as Box<dyn Predictor>)
        });
        let (stop, handle) = start(&config, factory);
        let flood = {
            let (settings, stop_flood) = (settings.clone(), stop_flood.clone());
            std::thread::spawn(move || {
                let lamp = Attachment::attach(&settings).unwrap();
                let publishers: Vec<_> = (0..3).map(|_| lamp.scene_publisher().unwrap()).collect();
                let mut sequence = 0;
                while let Ok(sent) = more_rx.recv() {
                    if !stop_flood.load(Ordering::SeqCst) {
                        sequence += 1;
                        for p in &publishers {
                            publish(p, sequence, false);
                        }
                    }
                    let _ = sent.send(());
                }
                sequence
            })
        };
        let lamp = Attachment::attach(&settings).unwrap();
        // The first scene sets the flood going.
        let first = lamp.scene_publisher().unwrap();
        publish(&first, 1, false);
        let client = lamp.predict_client().unwrap();
        let answer = client.predict_once(&one_vehicle(500, 1), WAIT).unwrap();
        assert_eq!(answer.scene_status(), Some(SceneStatus::Ok));
        assert_eq!(answer.header.sequence, 500);
        stop_flood.store(true, Ordering::SeqCst);
        drop((answer, client, first, lamp));
        stop_serving(&stop, handle);
        let rounds = flood.join().unwrap();
        assert!(rounds >= 1, "the publishers never sent");
        remove_shm(&config);
    }

    #[test]
    fn each_publisher_has_its_newest_scene_answered_while_the_ipc_thread_predicts() {
        each_publisher_has_its_newest_scene_answered_while_the_predictor_is_busy(0);
    }

    #[test]
    fn each_publisher_has_its_newest_scene_answered_while_the_worker_predicts() {
        each_publisher_has_its_newest_scene_answered_while_the_predictor_is_busy(1);
    }

    #[test]
    fn publisher_turns_put_the_one_answered_longest_ago_first_and_stay_bounded() {
        let mut turns = PublisherTurns::default();
        let mut waiting = vec![1u128, 2, 3];
        turns.order(&mut waiting, |&s| s);
        assert_eq!(
            waiting,
            [1, 2, 3],
            "none answered yet: the order they came in"
        );
        for source in waiting {
            turns.queued(source);
        }
        // A worker took 1 and 2; 3 still waits.
        turns.left_in_queue(|s| s == 3);
        let mut waiting = vec![1u128, 2, 3];
        turns.order(&mut waiting, |&s| s);
        assert_eq!(waiting, [3, 1, 2]);
        turns.taken(3);
        turns.taken(1);
        let mut waiting = vec![1u128, 3, 2];
        turns.order(&mut waiting, |&s| s);
        assert_eq!(waiting, [2, 3, 1]);
        // Publishers come and go: the one answered longest ago is forgotten.
        for source in 100..100 + MAX_TIME_SOURCES as u128 {
            turns.taken(source);
        }
        assert_eq!(turns.last.len(), MAX_TIME_SOURCES);
        assert_eq!(turns.last_turn(2), 0, "forgotten");
        assert!(turns.last_turn(100) > 0);
    }

    /// Three publishers that publish at the same moments, the worker answering two of
    /// their scenes a period: the one answered longest ago goes first, so each has its
    /// turn. In order of arrival (before), the publisher delivered first among those that
    /// came after the one waiting was answered again before the third (A, B, C, A, B, A:
    /// in a soak, 478, 307 and 302 answers of about 600 each).
    #[test]
    fn publishers_sending_at_the_same_moments_take_turns() {
        let dir = tempfile::tempdir().unwrap();
        let mut config = isolated(&dir, "turns3", 1);
        config.ipc.reader_buffer = 16;
        let gate = Arc::new(Gate::default());
        let (stop, handle) = start(&config, gated(&gate));
        let lamp = Attachment::attach(&config.ipc_settings()).unwrap();
        let publishers = [
            lamp.scene_publisher().unwrap(),
            lamp.scene_publisher().unwrap(),
            lamp.scene_publisher().unwrap(),
        ];
        let mut status = lamp.status_reader().unwrap();
        // Scene `round` of publisher `p` (0, 1, 2: A, B, C) is sequence 100 (p + 1) + round.
        let sequence = |p: u64, round: u64| 100 * (p + 1) + round;
        let mut received = 0;
        let mut round = |round: u64, which: &[u64]| {
            for &p in which {
                gate.send(&publishers[p as usize], sequence(p, round));
            }
            received += which.len() as u64;
            wait_received(&mut status, received);
        };
        round(1, &[0]);
        assert_eq!(gate.wait_for_held(1), 1, "A1 never reached the worker");
        round(1, &[1, 2]);
        gate.pass_one(2); // A1 answered; B1 taken
        round(2, &[0, 1, 2]); // C1 dropped for C2
        gate.pass_one(3); // B1 answered; C2 taken
        gate.pass_one(4); // C2 answered; A2 taken, B2 waits
        round(3, &[0, 1, 2]); // B2 dropped for B3
        gate.pass_one(5); // A2 answered; B3 taken
        gate.pass_one(6); // B3 answered: C3, answered longer ago than A
        gate.open();
        let mut s = status.wait_newer(0, WAIT).unwrap();
        while s.sets_published < 7 {
            s = status.wait_newer(s.heartbeat, WAIT).unwrap();
        }
        let predicted = lock(&gate.predicted).clone();
        assert_eq!(
            predicted,
            [101, 201, 302, 102, 203, 303, 103],
            "A1 B1 C2 A2 B3, then C3 before A3"
        );
        assert_eq!(s.scenes_dropped, 2, "{s:?}");
        drop((status, publishers, lamp));
        stop_serving(&stop, handle);
        remove_shm(&config);
    }

    /// A request waiting for a busy worker is predicted right after the scene in hand,
    /// before a newer scene that waits too: under a stream of scenes faster than the
    /// model, requests still have every other turn (before, a request waited until no
    /// scene did, which under such a stream is never).
    #[test]
    fn a_waiting_request_is_taken_after_the_scene_in_hand_before_a_newer_scene() {
        let dir = tempfile::tempdir().unwrap();
        let config = isolated(&dir, "turns", 1);
        let gate = Arc::new(Gate::default());
        let factory = gated(&gate);
        let (stop, handle) = start(&config, factory);
        let settings = config.ipc_settings();
        let lamp = Attachment::attach(&settings).unwrap();
        let (held, newer) = (
            lamp.scene_publisher().unwrap(),
            lamp.scene_publisher().unwrap(),
        );
        let reader = lamp.prediction_reader().unwrap();
        let mut status = lamp.status_reader().unwrap();
        // The worker holds a scene at the gate.
        gate.hold(&held, 7);
        // Requests, one at a time, until one is refused: then REQUEST_QUEUE wait.
        let (tx, rx) = crossbeam_channel::unbounded();
        let mut threads = Vec::new();
        let mut refused = false;
        for i in 0..(REQUEST_QUEUE as u64 + 8) {
            let (settings, tx) = (settings.clone(), tx.clone());
            threads.push(std::thread::spawn(move || {
                let lamp = Attachment::attach(&settings).unwrap();
                let client = lamp.predict_client().unwrap();
                let answer = client.predict_once(&one_vehicle(100 + i, 1), WAIT).unwrap();
                tx.send(answer.scene_status()).unwrap();
            }));
            if let Ok(status) = rx.recv_timeout(Duration::from_millis(200)) {
                assert_eq!(status, Some(SceneStatus::Overloaded));
                refused = true;
                break;
            }
        }
        assert!(refused, "no request was refused while the worker was held");
        // A newer scene waits too, taken in before the gate opens.
        let a1 = publish(&newer, 1, false);
        wait_received(&mut status, 2);
        gate.open();
        let set = reader.wait_for(a1, WAIT).unwrap();
        assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
        drop(set);
        for _ in 0..REQUEST_QUEUE {
            assert_eq!(rx.recv_timeout(WAIT).unwrap(), Some(SceneStatus::Ok));
        }
        for t in threads {
            t.join().unwrap();
        }
        let predicted = lock(&gate.predicted).clone();
        assert_eq!(predicted.len(), 2 + REQUEST_QUEUE, "{predicted:?}");
        assert_eq!(predicted[0], 7, "{predicted:?}");
        assert!(
            predicted[1] >= 100,
            "a newer scene went before the waiting request: {predicted:?}"
        );
        assert_eq!(predicted[2], 1, "{predicted:?}");
        drop((status, reader, held, newer, lamp));
        stop_serving(&stop, handle);
        remove_shm(&config);
    }

    #[test]
    fn a_panicking_worker_is_reported_its_scene_answered_and_a_fresh_one_takes_over() {
        let dir = tempfile::tempdir().unwrap();
        let config = isolated(&dir, "panic", 1);
        let factory = booming_factory();
        let (stop, handle) = start(&config, factory);
        let lamp = Attachment::attach(&config.ipc_settings()).unwrap();
        let publisher = lamp.scene_publisher().unwrap();
        let reader = lamp.prediction_reader().unwrap();
        let seq = publish(&publisher, 1, false);
        let set = reader.wait_for(seq, WAIT).unwrap();
        assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
        drop(set);
        // The worker panics on this scene: it is answered, PredictorFailed, every target
        // listed.
        let seq = publish(&publisher, 2, true);
        let set = reader.wait_for(seq, WAIT).unwrap();
        assert_eq!(set.scene_status(), Some(SceneStatus::PredictorFailed));
        assert_eq!(set.predictions().len(), 4);
        assert!(
            set.predictions()
                .iter()
                .all(|p| p.agent_status() == Some(AgentStatus::PredictorError) && all_modes_zero(p))
        );
        drop(set);
        // A fresh worker answers the next scenes.
        let mut answered = false;
        for seq in 3..200 {
            let seq = publish(&publisher, seq, false);
            if let Ok(set) = reader.wait_for(seq, Duration::from_millis(100))
                && set.scene_status() == Some(SceneStatus::Ok)
            {
                answered = true;
                break;
            }
        }
        assert!(answered, "no scene answered after the worker failed");
        // The heartbeat says so.
        let mut status = lamp.status_reader().unwrap();
        let s = status.wait_newer(0, WAIT).unwrap();
        let s = status.wait_newer(s.heartbeat, WAIT).unwrap();
        assert_eq!(s.worker_restarts, 1, "{s:?}");
        assert_eq!(s.last_error(), Some(DaemonErrorCode::WorkerFailed), "{s:?}");
        assert!(s.last_error_time_ns > 0);
        drop((status, reader, publisher, lamp));
        let summary = stop_serving(&stop, handle);
        assert_eq!(summary.worker_restarts, 1);
        remove_shm(&config);
    }

    #[test]
    fn a_predictor_panicking_on_the_ipc_thread_fails_only_its_scene_and_request() {
        let dir = tempfile::tempdir().unwrap();
        let config = isolated(&dir, "inline_panic", 0);
        let factory = booming_factory();
        let (stop, handle) = start(&config, factory);
        let lamp = Attachment::attach(&config.ipc_settings()).unwrap();
        let publisher = lamp.scene_publisher().unwrap();
        let reader = lamp.prediction_reader().unwrap();
        let seq = publish(&publisher, 1, true);
        let set = reader.wait_for(seq, WAIT).unwrap();
        assert_eq!(set.scene_status(), Some(SceneStatus::PredictorFailed));
        drop(set);
        let seq = publish(&publisher, 2, false);
        let set = reader.wait_for(seq, WAIT).unwrap();
        assert_eq!(set.scene_status(), Some(SceneStatus::Ok));
        drop(set);
        // A request that makes the predictor panic is answered, and counted refused.
        let client = lamp.predict_client().unwrap();
        let mut scene = Scene {
            sequence: 77,
            capture_time_ns: monotonic_ns(),
            ..Scene::default()
        };
        let mut history = [lamp_shared::WireState::default(); lamp_shared::HISTORY_STEPS];
        synthetic::fill_history(0, 5.0, &mut history);
        scene.agents.push(lamp_shared::Agent {
            track_id: BOOM,
            agent_type: lamp_shared::AgentType::Vehicle,
            predict: true,
            history: history
                .iter()
                .map(|w| lamp_shared::AgentState {
                    x: w.x,
                    y: w.y,
                    heading: w.heading,
                    vx: w.vx,
                    vy: w.vy,
                    valid: true,
                })
                .collect(),
        });
        let answer = client.predict_once(&scene, WAIT).unwrap();
        assert_eq!(answer.scene_status(), Some(SceneStatus::PredictorFailed));
        drop(answer);
        let mut status = lamp.status_reader().unwrap();
        let s = status.wait_newer(0, WAIT).unwrap();
        let s = status.wait_newer(s.heartbeat, WAIT).unwrap();
        assert_eq!(s.worker_restarts, 2, "{s:?}");
        assert_eq!(s.requests_refused, 1, "{s:?}");
        assert_eq!(s.last_error(), Some(DaemonErrorCode::WorkerFailed), "{s:?}");
        drop((status, client, reader, publisher, lamp));
        stop_serving(&stop, handle);
        remove_shm(&config);
    }

    #[test]
    fn a_second_daemon_on_a_served_namespace_refuses_to_start() {
        let dir = tempfile::tempdir().unwrap();
        let config = isolated(&dir, "second", 0);
        let factory: PredictorFactory = Arc::new(|| {
            Ok(Box::new(Fake {
                value: 1.0,
                bad: None,
                boom: None,
            }) as Box<dyn Predictor>)
        });
        let (stop, handle) = start(&config, factory.clone());
        let never = AtomicBool::new(true);
        let e = serve_with(&config, factory, &never, None).unwrap_err();
        let text = format!("{e:#}");
        assert!(text.contains("already served by lampd pid"), "{text}");
        assert!(text.contains(&std::process::id().to_string()), "{text}");
        // The first keeps serving.
        let lamp = Attachment::attach(&config.ipc_settings()).unwrap();
        let publisher = lamp.scene_publisher().unwrap();
        let reader = lamp.prediction_reader().unwrap();
        let seq = publish(&publisher, 1, false);
        assert_eq!(
            reader.wait_for(seq, WAIT).unwrap().scene_status(),
            Some(SceneStatus::Ok)
        );
        drop((reader, publisher, lamp));
        stop_serving(&stop, handle);
        remove_shm(&config);
    }
}
