//! `lampd serve`: the serve loop.
//!
//! The IPC thread creates and holds every service of the namespace, cleans up what dead
//! nodes of an earlier run left, and then loops (on a WaitSet in event mode, spinning in
//! busy-poll mode):
//! 1. takes every scene delivered on `<ns>/scene`, keeps the newest (the older ones are
//!    counted as dropped), and validates it while it still borrows the sample;
//! 2. answers a bad scene itself (a set with the scene status and no agents), and hands a
//!    good one to the inference workers over a crossbeam slot of one: a scene still
//!    waiting there when a newer one comes is dropped and counted (newest wins). With
//!    `workers = 0` it predicts inline;
//! 3. answers requests on `<ns>/predict` itself, writing the answer into the response
//!    sample in place;
//! 4. publishes the heartbeat on `<ns>/status`.
//!
//! Each worker thread owns its own iceoryx2 node and its own publisher on
//! `<ns>/predictions` (ports are not `Send`): it loans a sample, writes the set straight
//! into shared memory, sends it and notifies the readers.
//!
//! SIGINT and SIGTERM set a flag; the loop ends, the workers are joined and every port
//! and node is dropped cleanly.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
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
    AgentPrediction, AgentStatus, DaemonStatus, Histories, LatencySummary, MODES, ModelId,
    PredictionHeader, PredictionSet, SceneHeader, SceneSnapshot, SceneStatus, ServiceNames,
    Validated, Validator, model_id_bytes, monotonic_ns,
};

use crate::config::{LoopMode, ServeConfig};
use crate::predictors::{NoopPredictor, PredictorFactory, UNIFORM_PROBS, predictor_factory};

/// Arguments of `lampd serve`; flags override the config file.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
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
    /// "event" or "busy-poll" ([serve] mode).
    #[arg(long)]
    pub mode: Option<LoopMode>,
    /// Inference worker threads, 0 for inline ([serve] workers).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Predictor name ([predictor] name).
    #[arg(long)]
    pub predictor: Option<String>,
    /// Heartbeat period in ms ([serve] heartbeat_ms).
    #[arg(long)]
    pub heartbeat_ms: Option<u64>,
}

impl ServeArgs {
    /// The config by the lookup order, with these flags laid over it.
    pub fn resolve(&self) -> anyhow::Result<(ServeConfig, String)> {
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

/// Counters shared by the IPC thread and the workers.
#[derive(Debug, Default)]
pub struct Counters {
    /// Scenes taken from `<ns>/scene`.
    pub scenes_received: AtomicU64,
    /// Sets published.
    pub sets_published: AtomicU64,
    /// Scenes dropped because a newer one came first.
    pub scenes_dropped: AtomicU64,
    /// Scenes answered with a status other than Ok.
    pub scenes_rejected: AtomicU64,
    /// Agents left out by validation.
    pub agents_rejected: AtomicU64,
    /// Requests answered.
    pub requests_answered: AtomicU64,
    /// Last scene sequence predicted.
    pub last_sequence: AtomicU64,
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
    /// Scenes rejected.
    pub scenes_rejected: u64,
    /// Requests answered.
    pub requests_answered: u64,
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
            scenes_rejected: c.scenes_rejected.load(Ordering::Relaxed),
            requests_answered: c.requests_answered.load(Ordering::Relaxed),
            latency: self.latency(),
        }
    }
}

/// A validated scene on its way to a worker; its buffers come back for reuse.
#[derive(Default)]
struct Job {
    header: SceneHeader,
    received_ns: u64,
    validated: Validated,
}

/// One predictor and what answering with it needs.
struct Engine {
    predictor: Box<dyn Predictor>,
    model_id: ModelId,
    header_only: bool,
    out: Vec<AgentPrediction>,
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

    /// Predicts a validated scene and writes the whole answer into `dst` (in place).
    fn answer(
        &mut self,
        dst: &mut PredictionSet,
        header: &SceneHeader,
        received_ns: u64,
        v: &Validated,
    ) {
        let mut scene_status = SceneStatus::Ok;
        let predictions: Option<&[AgentPrediction]> = if self.header_only {
            None
        } else {
            self.out.clear();
            match self.predictor.predict(&v.scene, &mut self.out) {
                Ok(()) => Some(&self.out),
                Err(e) => {
                    tracing::warn!(sequence = header.sequence, error = %e, "predictor failed");
                    scene_status = SceneStatus::PredictorFailed;
                    Some(&[])
                }
            }
        };
        let mut next = 0usize;
        let count = v.targets.len().min(lamp_shared::MAX_AGENTS);
        for (slot, target) in dst.agents.iter_mut().zip(&v.targets[..count]) {
            if target.status != AgentStatus::Ok {
                slot.write_header(
                    target.track_id,
                    target.agent_index,
                    target.status,
                    &[0.0; MODES],
                );
                continue;
            }
            match predictions {
                None => slot.write_header(
                    target.track_id,
                    target.agent_index,
                    AgentStatus::Ok,
                    &UNIFORM_PROBS,
                ),
                Some(preds) => {
                    // One prediction per accepted target, in order; tolerate a predictor
                    // that skipped or reordered by looking the track up.
                    let found = match preds.get(next) {
                        Some(p) if p.track_id == target.track_id => Some(p),
                        _ => preds.iter().find(|p| p.track_id == target.track_id),
                    };
                    next += 1;
                    match found {
                        Some(p) => slot.write(target.agent_index, p),
                        None => slot.write_header(
                            target.track_id,
                            target.agent_index,
                            AgentStatus::PredictorError,
                            &[0.0; MODES],
                        ),
                    }
                }
            }
        }
        dst.header = PredictionHeader {
            sequence: header.sequence,
            capture_time_ns: header.capture_time_ns,
            scene_publish_time_ns: header.publish_time_ns,
            received_time_ns: received_ns,
            finished_time_ns: monotonic_ns(),
            model_id: self.model_id,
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
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .enable_safe_overflow(true)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| anyhow!("creating {}: {e:?}", names.scene))?;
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
        .map_err(|e| anyhow!("creating event {}: {e:?}", names.scene))?;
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
        .subscriber_max_borrowed_samples(ipc.reader_max_borrowed.max(2))
        .history_size(1)
        .enable_safe_overflow(true)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| anyhow!("creating {}: {e:?}", names.predictions))?;
    let pred_event = node
        .service_builder(&pred_name)
        .event()
        .max_notifiers(setters + 1)
        .max_listeners(ipc.max_prediction_readers)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| anyhow!("creating event {}: {e:?}", names.predictions))?;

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
        .map_err(|e| anyhow!("creating {}: {e:?}", names.predict))?;
    let server = req_factory
        .server_builder()
        .create()
        .map_err(|e| anyhow!("serving {}: {e:?}", names.predict))?;
    let req_event = node
        .service_builder(&req_name)
        .event()
        .max_notifiers(clients + 1)
        .max_listeners(2)
        .max_nodes(ipc.max_nodes)
        .open_or_create()
        .map_err(|e| anyhow!("creating event {}: {e:?}", names.predict))?;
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
        .map_err(|e| anyhow!("creating {}: {e:?}", names.status))?;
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

/// One inference worker: its own node and publisher; predicts jobs until the job
/// channel closes.
fn worker(
    index: usize,
    config: ServeConfig,
    factory: PredictorFactory,
    jobs: Receiver<Box<Job>>,
    recycle: Sender<Box<Job>>,
    shared: Arc<Shared>,
    ready: Sender<anyhow::Result<()>>,
) {
    let setup = (|| {
        let names = ServiceNames::new(&config.ipc.namespace)?;
        let node = create_node(&config, &format!("lampd-worker-{index}"))?;
        let publisher = SetPublisher::open(&node, &names)?;
        let engine = Engine::new(factory()?);
        anyhow::Ok((node, publisher, engine))
    })();
    let (_node, publisher, mut engine) = match setup {
        Ok(v) => {
            let _ = ready.send(Ok(()));
            v
        }
        Err(e) => {
            let _ = ready.send(Err(e.context(format!("worker {index}"))));
            return;
        }
    };
    let busy = config.serve.mode == LoopMode::BusyPoll;
    loop {
        let job = if busy {
            match jobs.try_recv() {
                Ok(job) => job,
                Err(TryRecvError::Empty) => {
                    std::hint::spin_loop();
                    continue;
                }
                Err(TryRecvError::Disconnected) => break,
            }
        } else {
            match jobs.recv() {
                Ok(job) => job,
                Err(_) => break,
            }
        };
        let result = publisher
            .publish(|set| engine.answer(set, &job.header, job.received_ns, &job.validated));
        match result {
            Ok(()) => {
                shared
                    .counters
                    .sets_published
                    .fetch_add(1, Ordering::Relaxed);
                shared
                    .counters
                    .last_sequence
                    .store(job.header.sequence, Ordering::Relaxed);
                shared.record_latency(monotonic_ns().saturating_sub(job.received_ns));
            }
            Err(e) => {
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
    let names = ServiceNames::new(&config.ipc.namespace)?;
    let factory = predictor_factory(config)?;
    let node = create_node(config, "lampd")?;
    let cleaned = node.try_cleanup_dead_nodes();
    if cleaned.cleanups > 0 || cleaned.failed_cleanups > 0 {
        tracing::info!(
            cleaned = cleaned.cleanups,
            failed = cleaned.failed_cleanups,
            "cleaned up the shared memory of dead nodes"
        );
    }
    let (services, listeners) = create_services(&node, config, &names)?;
    let own_publisher = SetPublisher::open(&node, &names)?;
    let shared = Arc::new(Shared {
        counters: Counters::default(),
        latency_ns: Mutex::new(
            Histogram::new_with_bounds(1, 60_000_000_000, 3).context("latency histogram")?,
        ),
    });

    // Workers.
    let (job_tx, job_rx) = crossbeam_channel::bounded::<Box<Job>>(1);
    let (recycle_tx, recycle_rx) = crossbeam_channel::unbounded::<Box<Job>>();
    let (ready_tx, ready_rx) = crossbeam_channel::unbounded();
    let mut handles = Vec::new();
    for index in 0..config.serve.workers {
        let (c, f, rx, tx, s, r) = (
            config.clone(),
            factory.clone(),
            job_rx.clone(),
            recycle_tx.clone(),
            shared.clone(),
            ready_tx.clone(),
        );
        handles.push(
            std::thread::Builder::new()
                .name(format!("lampd-worker-{index}"))
                .spawn(move || worker(index, c, f, rx, tx, s, r))
                .context("spawning a worker thread")?,
        );
    }
    for _ in 0..config.serve.workers {
        ready_rx
            .recv()
            .map_err(|_| anyhow!("a worker thread ended during start-up"))??;
    }

    let mut ipc = IpcLoop {
        config,
        services,
        own_publisher,
        engine: Engine::new(factory()?),
        stream: Validator::stream(config.validation_limits()),
        requests: Validator::independent(config.validation_limits()),
        request_buffer: Validated::default(),
        job_tx,
        job_rx,
        recycle_rx,
        spare_job: None,
        shared: shared.clone(),
        heartbeat: 0,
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
    let IpcLoop { job_tx, job_rx, .. } = ipc;
    drop(job_tx);
    drop(job_rx);
    for h in handles {
        let _ = h.join();
    }
    result?;
    Ok(shared.summary())
}

struct IpcLoop<'c> {
    config: &'c ServeConfig,
    services: Services,
    own_publisher: SetPublisher,
    engine: Engine,
    stream: Validator,
    requests: Validator,
    request_buffer: Validated,
    job_tx: Sender<Box<Job>>,
    job_rx: Receiver<Box<Job>>,
    recycle_rx: Receiver<Box<Job>>,
    spare_job: Option<Box<Job>>,
    shared: Arc<Shared>,
    heartbeat: u64,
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
                self.take_requests();
                let _ = listeners.request.try_wait(|_| {});
                self.take_requests();
            }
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
                self.take_requests();
                if last_beat.elapsed() >= self.heartbeat_period() {
                    last_beat = Instant::now();
                    self.publish_heartbeat();
                }
            }
            std::hint::spin_loop();
        }
        Ok(())
    }

    /// Takes every delivered scene, answers the newest; true when there was one.
    fn take_scenes(&mut self) -> bool {
        let mut newest = None;
        loop {
            match self.services.scene.receive() {
                Ok(Some(sample)) => {
                    self.shared
                        .counters
                        .scenes_received
                        .fetch_add(1, Ordering::Relaxed);
                    if newest.replace(sample).is_some() {
                        self.shared
                            .counters
                            .scenes_dropped
                            .fetch_add(1, Ordering::Relaxed);
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "receiving scenes failed");
                    break;
                }
            }
        }
        let Some(sample) = newest else {
            return false;
        };
        let received_ns = monotonic_ns();
        let snapshot: &SceneSnapshot = sample.payload();
        // Reuse a job's buffers (the one kept from the last inline answer, or one a
        // worker gave back), so a scene allocates nothing.
        let mut job = self
            .spare_job
            .take()
            .or_else(|| self.recycle_rx.try_recv().ok())
            .unwrap_or_default();
        job.header = snapshot.header;
        job.received_ns = received_ns;
        let validation =
            self.stream
                .validate_with(snapshot, &mut job.validated, self.engine.histories());
        drop(sample);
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
                let header = job.header;
                self.publish_own(received_ns, header.sequence, |set| {
                    answer_rejected(set, &header, received_ns, &model_id, e.status())
                });
                self.spare_job = Some(job);
            }
            Ok(()) if self.config.serve.workers == 0 => {
                let engine = &mut self.engine;
                let result = self
                    .own_publisher
                    .publish(|set| engine.answer(set, &job.header, received_ns, &job.validated));
                self.count_published(result, received_ns, job.header.sequence);
                self.spare_job = Some(job);
            }
            Ok(()) => self.hand_over(job),
        }
        true
    }

    /// Puts a job in the slot; a job still waiting there is dropped (newest wins).
    fn hand_over(&mut self, job: Box<Job>) {
        let mut job = job;
        loop {
            match self.job_tx.try_send(job) {
                Ok(()) => return,
                Err(TrySendError::Full(back)) => {
                    job = back;
                    if let Ok(stale) = self.job_rx.try_recv() {
                        self.shared
                            .counters
                            .scenes_dropped
                            .fetch_add(1, Ordering::Relaxed);
                        drop(stale);
                    }
                }
                Err(TrySendError::Disconnected(_)) => return,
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
            Err(e) => tracing::warn!(error = %e, "publishing a prediction set failed"),
        }
    }

    fn publish_own(&self, received_ns: u64, sequence: u64, fill: impl FnOnce(&mut PredictionSet)) {
        let result = self.own_publisher.publish(fill);
        self.count_published(result, received_ns, sequence);
    }

    /// Answers every pending request in place.
    fn take_requests(&mut self) {
        loop {
            let active = match self.services.server.receive() {
                Ok(Some(active)) => active,
                Ok(None) => return,
                Err(e) => {
                    tracing::warn!(error = ?e, "receiving requests failed");
                    return;
                }
            };
            let received_ns = monotonic_ns();
            let snapshot: &SceneSnapshot = active.payload();
            let header = snapshot.header;
            let validation = self.requests.validate_with(
                snapshot,
                &mut self.request_buffer,
                self.engine.histories(),
            );
            let mut response = match active.loan_uninit() {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!(error = ?e, "loaning a response failed");
                    continue;
                }
            };
            // SAFETY: as in `SetPublisher::publish`: plain data in OS-zeroed shared
            // memory, ours until sent; the header and counted entries are written whole.
            let response = unsafe {
                let set = &mut *response.payload_mut().as_mut_ptr();
                match &validation {
                    Ok(()) => self
                        .engine
                        .answer(set, &header, received_ns, &self.request_buffer),
                    Err(e) => answer_rejected(
                        set,
                        &header,
                        received_ns,
                        &self.engine.model_id,
                        e.status(),
                    ),
                }
                response.assume_init()
            };
            match response.send() {
                Ok(()) => {
                    self.shared
                        .counters
                        .requests_answered
                        .fetch_add(1, Ordering::Relaxed);
                }
                Err(e) => tracing::warn!(error = ?e, "sending a response failed"),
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
            reserved: 0,
            model_id: self.engine.model_id,
            scenes_received: c.scenes_received.load(Ordering::Relaxed),
            sets_published: c.sets_published.load(Ordering::Relaxed),
            scenes_dropped: c.scenes_dropped.load(Ordering::Relaxed),
            scenes_rejected: c.scenes_rejected.load(Ordering::Relaxed),
            agents_rejected: c.agents_rejected.load(Ordering::Relaxed),
            requests_answered: c.requests_answered.load(Ordering::Relaxed),
            last_sequence: c.last_sequence.load(Ordering::Relaxed),
            serve_latency: self.shared.latency(),
        };
        if let Err(e) = self.services.status.send_copy(status) {
            tracing::warn!(error = ?e, "publishing the heartbeat failed");
        }
    }
}
