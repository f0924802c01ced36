//! lamp-client: what perception and planning processes link to talk to `lampd`.
//!
//! - [`Attachment`]: one iceoryx2 node attached to a namespace ([`IpcSettings`]).
//! - [`ScenePublisher`]: loans a [`SceneSnapshot`] in shared memory, lets the caller fill
//!   agents in place through a [`SceneWriter`] (nothing big on the stack), then publishes
//!   and notifies the daemon.
//! - [`PredictionReader`]: waits (event-driven, with a timeout) for the
//!   [`PredictionSet`] that answers a scene sequence number, or the newest one, and lends
//!   it in place as a [`PredictionView`] that tells how stale it is.
//! - [`PredictClient`]: one-shot request-response on `<ns>/predict`.
//! - [`StatusReader`]: the daemon's heartbeat.
//! - [`synthetic`]: straight and circling agents for demos, benchmarks and tests.
//!
//! The daemon creates every service; a client only opens them, so a daemon that is not
//! running is a quick [`AttachError::DaemonNotRunning`], never a hang.
//!
//! Ports of an [`Attachment`] are not `Send`: keep them on the thread that made them.
//!
//! ```no_run
//! use std::time::Duration;
//! use lamp_client::{Attachment, IpcSettings};
//! use lamp_shared::{AgentType, WireState};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let lamp = Attachment::attach(&IpcSettings::new("lamp"))?;
//! let publisher = lamp.scene_publisher()?;
//! let reader = lamp.prediction_reader()?;
//!
//! let mut scene = publisher.loan()?;
//! scene.set_header(1, lamp_shared::monotonic_ns(), 0);
//! scene.push_agent(7, AgentType::Vehicle, true, |history| {
//!     for (t, state) in history.iter_mut().enumerate() {
//!         *state = WireState { x: t as f32, vx: 10.0, valid: 1, ..WireState::default() };
//!     }
//! })?;
//! let scene_id = scene.publish()?;
//!
//! let set = reader.wait_for(scene_id, Duration::from_millis(100))?;
//! for p in set.predictions() {
//!     println!("track {} status {} p0 {}", p.track_id, p.status, p.probs[0]);
//! }
//! println!("stale by {:?}", set.staleness());
//! # Ok(())
//! # }
//! ```
#![warn(missing_docs)]

pub mod synthetic;

use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::response::Response;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use lamp_shared::{
    Agent, AgentType, DaemonStatus, HISTORY_STEPS, MAX_AGENTS, NamespaceError, PredictionSet,
    Scene, SceneHeader, SceneId, SceneSnapshot, ServiceNames, WireAgent, WireState, monotonic_ns,
};

/// A fresh publisher id: never 0, and different for every publisher of this process
/// (a counter) and of every other process or restart (the pid, both clocks and the
/// address space's layout, mixed by splitmix64), so two publishers that number their
/// scenes alike still name them apart.
fn new_publisher_id() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    fn mix(mut z: u64) -> u64 {
        z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    let wall = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let local = 0u8;
    let mut id = 0;
    for part in [
        u64::from(std::process::id()),
        monotonic_ns(),
        wall,
        COUNTER.fetch_add(1, Ordering::Relaxed),
        &local as *const u8 as u64,
    ] {
        id = mix(id ^ part);
    }
    id.max(1)
}

/// Where to attach: the LAMP namespace and the iceoryx2 file prefix and root folder.
///
/// Two daemons (or two tests) with different namespaces never see each other's
/// services; a different iceoryx2 prefix or root folder isolates them completely (their
/// node lists and clean-up too).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcSettings {
    /// The LAMP namespace, e.g. `lamp`.
    pub namespace: String,
    /// iceoryx2 `global.prefix` for every file it creates (`None`: iceoryx2's `iox2_`).
    pub iceoryx_prefix: Option<String>,
    /// iceoryx2 root folder (`None`: iceoryx2's `/tmp/iceoryx2/`); must end with `/`.
    pub iceoryx_root: Option<String>,
}

impl IpcSettings {
    /// Settings for `namespace` with iceoryx2's default prefix and root folder.
    pub fn new(namespace: &str) -> IpcSettings {
        IpcSettings {
            namespace: namespace.to_string(),
            iceoryx_prefix: None,
            iceoryx_root: None,
        }
    }

    /// The service names of the namespace.
    pub fn names(&self) -> Result<ServiceNames, NamespaceError> {
        ServiceNames::new(&self.namespace)
    }

    /// The iceoryx2 config: built-in defaults (no config file is read) with this
    /// prefix and root folder.
    pub fn iceoryx_config(&self) -> Result<Config, AttachError> {
        let mut config = Config::default();
        if let Some(prefix) = &self.iceoryx_prefix {
            config.global.prefix =
                FileName::new(prefix.as_bytes()).map_err(|e| AttachError::BadSetting {
                    key: "iceoryx_prefix",
                    value: prefix.clone(),
                    detail: format!("{e:?}"),
                })?;
        }
        if let Some(root) = &self.iceoryx_root {
            let mut root = root.clone();
            if !root.ends_with('/') {
                root.push('/');
            }
            let path = Path::new(root.as_bytes()).map_err(|e| AttachError::BadSetting {
                key: "iceoryx_root",
                value: root.clone(),
                detail: format!("{e:?}"),
            })?;
            config.global.set_root_path(&path);
        }
        Ok(config)
    }
}

/// Why attaching, or opening a service, failed.
#[derive(Debug, thiserror::Error)]
pub enum AttachError {
    /// The namespace was refused.
    #[error(transparent)]
    Namespace(#[from] NamespaceError),
    /// An iceoryx2 setting was not a valid file name or path.
    #[error("bad {key} {value:?}: {detail}")]
    BadSetting {
        /// Which setting.
        key: &'static str,
        /// Its value.
        value: String,
        /// What iceoryx2 said.
        detail: String,
    },
    /// The service does not exist: no `lampd` serves this namespace.
    #[error("lampd is not running in namespace {namespace:?} (service {service} does not exist)")]
    DaemonNotRunning {
        /// The namespace.
        namespace: String,
        /// The service looked for.
        service: String,
    },
    /// The service exists with another payload layout: client and daemon were built
    /// from different versions of lamp-shared.
    #[error("service {service} carries another message layout than this client's ({detail})")]
    IncompatibleLayout {
        /// The service.
        service: String,
        /// What iceoryx2 said.
        detail: String,
    },
    /// Any other iceoryx2 failure, with the step that failed.
    #[error("{step} on service {service} failed: {detail}")]
    Ipc {
        /// The step (node creation, opening, port creation).
        step: &'static str,
        /// The service.
        service: String,
        /// What iceoryx2 said.
        detail: String,
    },
}

/// Why publishing a scene failed.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    /// No sample could be loaned from shared memory.
    #[error("loaning a scene sample failed: {0}")]
    Loan(String),
    /// Sending the sample failed.
    #[error("sending the scene failed: {0}")]
    Send(String),
    /// Notifying the daemon failed (the scene was sent).
    #[error("notifying the daemon failed: {0}")]
    Notify(String),
    /// The snapshot already holds [`MAX_AGENTS`] agents.
    #[error("the scene already holds {MAX_AGENTS} agents")]
    Full,
}

/// Why waiting for predictions (or a status) failed.
#[derive(Debug, thiserror::Error)]
pub enum WaitError {
    /// Nothing matching arrived in time.
    #[error("no prediction set {what} within {waited:?}")]
    Timeout {
        /// What was waited for.
        what: String,
        /// How long.
        waited: Duration,
    },
    /// Receiving from shared memory failed.
    #[error("receiving prediction sets failed: {0}")]
    Receive(String),
    /// Waiting on the event failed.
    #[error("waiting on the predictions event failed: {0}")]
    Listen(String),
    /// The caller holds as many views as the service lends one reader
    /// (`[ipc] reader_max_borrowed`), so no further set can be taken: drop one first.
    #[error("this reader holds every view it may ({what}): drop one before waiting for more")]
    HoldsTooMany {
        /// What was waited for.
        what: String,
    },
}

/// Why a one-shot prediction request failed.
#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    /// The scene held more agents than a snapshot can.
    #[error("the scene holds {0} agents, more than {MAX_AGENTS}")]
    TooManyAgents(usize),
    /// No request sample could be loaned.
    #[error("loaning a request failed: {0}")]
    Loan(String),
    /// Sending the request failed.
    #[error("sending the request failed: {0}")]
    Send(String),
    /// No daemon is connected to the request service.
    #[error("no lampd is answering requests on {service}")]
    NoServer {
        /// The service.
        service: String,
    },
    /// No answer came in time.
    #[error("no answer on {service} within {waited:?}")]
    Timeout {
        /// The service.
        service: String,
        /// How long.
        waited: Duration,
    },
    /// Receiving the answer failed.
    #[error("receiving the answer failed: {0}")]
    Receive(String),
}

/// One node attached to a LAMP namespace; opens the daemon's services.
#[derive(Debug)]
pub struct Attachment {
    node: Node<ipc::Service>,
    names: ServiceNames,
}

/// A service name, checked by iceoryx2.
fn service_name(name: &str) -> Result<ServiceName, AttachError> {
    ServiceName::new(name).map_err(|e| AttachError::Ipc {
        step: "naming the service",
        service: name.to_string(),
        detail: format!("{e:?}"),
    })
}

impl Attachment {
    /// Attaches to the namespace of `settings` (creates the node; opens nothing yet).
    pub fn attach(settings: &IpcSettings) -> Result<Attachment, AttachError> {
        Self::attach_named(settings, "lamp-client")
    }

    /// Like [`Attachment::attach`], with the node name shown by iceoryx2 tools.
    pub fn attach_named(
        settings: &IpcSettings,
        node_name: &str,
    ) -> Result<Attachment, AttachError> {
        let names = settings.names()?;
        let config = settings.iceoryx_config()?;
        let name = NodeName::new(node_name).map_err(|e| AttachError::BadSetting {
            key: "node name",
            value: node_name.to_string(),
            detail: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| AttachError::Ipc {
                step: "creating the node",
                service: names.namespace.clone(),
                detail: format!("{e:?}"),
            })?;
        Ok(Attachment { node, names })
    }

    /// The service names of this attachment.
    pub fn names(&self) -> &ServiceNames {
        &self.names
    }

    /// The iceoryx2 node (for callers that open more ports themselves).
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    fn not_running(&self, service: &str) -> AttachError {
        AttachError::DaemonNotRunning {
            namespace: self.names.namespace.clone(),
            service: service.to_string(),
        }
    }

    fn open_event(&self, service: &str) -> Result<PortFactoryEvent, AttachError> {
        let name = service_name(service)?;
        self.node
            .service_builder(&name)
            .event()
            .open()
            .map_err(|e| match e {
                iceoryx2::service::builder::event::EventOpenError::DoesNotExist => {
                    self.not_running(service)
                }
                e => AttachError::Ipc {
                    step: "opening the event service",
                    service: service.to_string(),
                    detail: format!("{e:?}"),
                },
            })
    }

    fn open_pubsub<T: std::fmt::Debug + ZeroCopySend>(
        &self,
        service: &str,
    ) -> Result<PortFactoryPubSub<T>, AttachError> {
        use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as E;
        let name = service_name(service)?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .open()
            .map_err(|e| match e {
                E::DoesNotExist => self.not_running(service),
                E::IncompatibleTypes => AttachError::IncompatibleLayout {
                    service: service.to_string(),
                    detail: format!("{e:?}"),
                },
                e => AttachError::Ipc {
                    step: "opening the publish-subscribe service",
                    service: service.to_string(),
                    detail: format!("{e:?}"),
                },
            })
    }

    /// Opens `<ns>/scene` for publishing.
    pub fn scene_publisher(&self) -> Result<ScenePublisher, AttachError> {
        let service = &self.names.scene;
        let factory = self.open_pubsub::<SceneSnapshot>(service)?;
        let publisher = factory
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(|e| AttachError::Ipc {
                step: "creating the scene publisher",
                service: service.clone(),
                detail: format!("{e:?}"),
            })?;
        let notifier = self
            .open_event(service)?
            .notifier_builder()
            .create()
            .map_err(|e| AttachError::Ipc {
                step: "creating the scene notifier",
                service: service.clone(),
                detail: format!("{e:?}"),
            })?;
        Ok(ScenePublisher {
            publisher,
            notifier,
            id: new_publisher_id(),
            next_sequence: std::cell::Cell::new(1),
        })
    }

    /// Opens `<ns>/predictions` for reading.
    pub fn prediction_reader(&self) -> Result<PredictionReader, AttachError> {
        let service = &self.names.predictions;
        let factory = self.open_pubsub::<PredictionSet>(service)?;
        let subscriber = factory
            .subscriber_builder()
            .create()
            .map_err(|e| AttachError::Ipc {
                step: "creating the predictions subscriber",
                service: service.clone(),
                detail: format!("{e:?}"),
            })?;
        let listener = self
            .open_event(service)?
            .listener_builder()
            .create()
            .map_err(|e| AttachError::Ipc {
                step: "creating the predictions listener",
                service: service.clone(),
                detail: format!("{e:?}"),
            })?;
        Ok(PredictionReader {
            subscriber,
            listener,
        })
    }

    /// Opens `<ns>/predict` for one-shot requests.
    pub fn predict_client(&self) -> Result<PredictClient, AttachError> {
        use iceoryx2::service::builder::request_response::RequestResponseOpenError as E;
        let service = &self.names.predict;
        let name = service_name(service)?;
        let factory = self
            .node
            .service_builder(&name)
            .request_response::<SceneSnapshot, PredictionSet>()
            .open()
            .map_err(|e| match e {
                E::DoesNotExist => self.not_running(service),
                E::IncompatibleRequestOrResponseType => AttachError::IncompatibleLayout {
                    service: service.clone(),
                    detail: format!("{e:?}"),
                },
                e => AttachError::Ipc {
                    step: "opening the request-response service",
                    service: service.clone(),
                    detail: format!("{e:?}"),
                },
            })?;
        let client = factory
            .client_builder()
            .create()
            .map_err(|e| AttachError::Ipc {
                step: "creating the request client",
                service: service.clone(),
                detail: format!("{e:?}"),
            })?;
        let notifier = self
            .open_event(service)?
            .notifier_builder()
            .create()
            .map_err(|e| AttachError::Ipc {
                step: "creating the request notifier",
                service: service.clone(),
                detail: format!("{e:?}"),
            })?;
        Ok(PredictClient {
            client,
            notifier,
            service: service.clone(),
        })
    }

    /// Opens `<ns>/status` for reading the heartbeat.
    pub fn status_reader(&self) -> Result<StatusReader, AttachError> {
        let service = &self.names.status;
        let factory = self.open_pubsub::<DaemonStatus>(service)?;
        let subscriber = factory
            .subscriber_builder()
            .create()
            .map_err(|e| AttachError::Ipc {
                step: "creating the status subscriber",
                service: service.clone(),
                detail: format!("{e:?}"),
            })?;
        Ok(StatusReader {
            subscriber,
            latest: None,
        })
    }
}

type PortFactoryEvent = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;
type PortFactoryPubSub<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;

/// Publishes scenes on `<ns>/scene`.
#[derive(Debug)]
pub struct ScenePublisher {
    publisher: Publisher<ipc::Service, SceneSnapshot, ()>,
    notifier: Notifier<ipc::Service>,
    id: u64,
    next_sequence: std::cell::Cell<u64>,
}

impl ScenePublisher {
    /// Loans a snapshot in shared memory. Its header starts with this publisher's id
    /// ([`ScenePublisher::id`]), the next sequence number (1, 2, ...), the current
    /// [`monotonic_ns`] as capture time, map 0 and no agents.
    pub fn loan(&self) -> Result<SceneWriter<'_>, PublishError> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| PublishError::Loan(format!("{e:?}")))?;
        let ptr = sample.payload_mut().as_mut_ptr();
        // SAFETY: `ptr` points to a loaned sample of the right size and alignment that no
        // one else reads until it is sent. The header is written whole before any read.
        unsafe {
            core::ptr::addr_of_mut!((*ptr).header).write(SceneHeader {
                sequence: self.next_sequence.get(),
                publisher_id: self.id,
                capture_time_ns: monotonic_ns(),
                ..SceneHeader::default()
            });
        }
        Ok(SceneWriter {
            publisher: self,
            sample,
            count: 0,
            forced_count: None,
        })
    }

    /// Publishes a checked scene (copied into a loaned sample; its own sequence number,
    /// capture time and map id are kept). At most [`MAX_AGENTS`] agents.
    pub fn publish_scene(&self, scene: &Scene) -> Result<SceneId, PublishError> {
        if scene.agents.len() > MAX_AGENTS {
            return Err(PublishError::Full);
        }
        let mut w = self.loan()?;
        w.set_header(scene.sequence, scene.capture_time_ns, scene.map_id);
        for agent in &scene.agents {
            w.push_checked_agent(agent)?;
        }
        w.publish()
    }

    /// The sequence number the next [`ScenePublisher::loan`] starts with.
    pub fn next_sequence(&self) -> u64 {
        self.next_sequence.get()
    }

    /// This publisher's id, drawn when it was created and written into every scene it
    /// loans ([`SceneHeader::publisher_id`]): unique across publishers and restarts.
    pub fn id(&self) -> u64 {
        self.id
    }
}

/// A loaned snapshot being filled in place; [`SceneWriter::publish`] sends it.
/// Dropping it without publishing gives the sample back unsent.
pub struct SceneWriter<'p> {
    publisher: &'p ScenePublisher,
    sample: SampleMutUninit<ipc::Service, core::mem::MaybeUninit<SceneSnapshot>, ()>,
    count: usize,
    forced_count: Option<u32>,
}

impl core::fmt::Debug for SceneWriter<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SceneWriter")
            .field("count", &self.count)
            .field("forced_count", &self.forced_count)
            .finish_non_exhaustive()
    }
}

impl SceneWriter<'_> {
    fn ptr(&mut self) -> *mut SceneSnapshot {
        self.sample.payload_mut().as_mut_ptr()
    }

    /// Sets the sequence number, capture time (ns) and map id.
    pub fn set_header(&mut self, sequence: u64, capture_time_ns: u64, map_id: u32) {
        let h = self.header_mut();
        h.sequence = sequence;
        h.capture_time_ns = capture_time_ns;
        h.map_id = map_id;
    }

    /// The header, writable. `agent_count` and `publish_time_ns` are overwritten by
    /// [`SceneWriter::publish`] (see [`SceneWriter::force_agent_count`]);
    /// `publisher_id` holds the publisher's id, which a test may overwrite.
    pub fn header_mut(&mut self) -> &mut SceneHeader {
        // SAFETY: the header was written whole in `loan`; the sample is ours until sent.
        unsafe { &mut (*self.ptr()).header }
    }

    /// Agents pushed so far.
    pub fn len(&self) -> usize {
        self.count
    }

    /// Whether no agent was pushed yet.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Appends an agent: its history starts all unobserved ([`WireState::default`]) and
    /// `fill` writes it in place (oldest first; the last step is the capture time).
    /// Returns the agent's index.
    pub fn push_agent(
        &mut self,
        track_id: u64,
        agent_type: AgentType,
        predict: bool,
        fill: impl FnOnce(&mut [WireState; HISTORY_STEPS]),
    ) -> Result<usize, PublishError> {
        let agent = self.push_raw()?;
        agent.track_id = track_id;
        agent.agent_type = agent_type.code();
        agent.predict = u8::from(predict);
        fill(&mut agent.history);
        Ok(self.count - 1)
    }

    /// Appends a checked agent (its history copied; missing steps unobserved).
    pub fn push_checked_agent(&mut self, agent: &Agent) -> Result<usize, PublishError> {
        self.push_raw()?.write(agent);
        Ok(self.count - 1)
    }

    /// Appends an agent with every field zero and hands out the raw wire entry, for
    /// writers that set codes themselves (a test of the daemon's validation, say).
    pub fn push_raw(&mut self) -> Result<&mut WireAgent, PublishError> {
        if self.count >= MAX_AGENTS {
            return Err(PublishError::Full);
        }
        let index = self.count;
        self.count += 1;
        let ptr = self.ptr();
        // SAFETY: index < MAX_AGENTS; the sample is ours until sent; the entry is written
        // whole before a reference to it is made.
        unsafe {
            let agent = core::ptr::addr_of_mut!((*ptr).agents[index]);
            agent.write(WireAgent {
                track_id: 0,
                agent_type: 0,
                predict: 0,
                reserved: [0; 6],
                history: [WireState::default(); HISTORY_STEPS],
            });
            Ok(&mut *agent)
        }
    }

    /// Makes [`SceneWriter::publish`] write `count` as `agent_count` instead of the number
    /// of agents pushed: for tests that send a bad count on purpose.
    pub fn force_agent_count(&mut self, count: u32) {
        self.forced_count = Some(count);
    }

    /// Sends the snapshot and notifies the daemon; returns its identity (publisher id and
    /// sequence number), what [`PredictionReader::wait_for`] waits for.
    pub fn publish(mut self) -> Result<SceneId, PublishError> {
        let count = self.forced_count.unwrap_or(self.count as u32);
        let header = self.header_mut();
        header.agent_count = count;
        header.publish_time_ns = monotonic_ns();
        let id = header.id();
        let sequence = id.sequence;
        // SAFETY: the header and the first `count` agents were written whole; the entries
        // after them are never read as meaningful (the count bounds every reader) and,
        // like all shared memory, hold bytes a valid `SceneSnapshot` can hold (every
        // byte pattern is one: `lamp_shared::Plain`).
        let sample = unsafe { self.sample.assume_init() };
        sample
            .send()
            .map_err(|e| PublishError::Send(format!("{e:?}")))?;
        // The next loan continues after the sequence just sent.
        self.publisher.next_sequence.set(sequence.wrapping_add(1));
        self.publisher
            .notifier
            .notify()
            .map_err(|e| PublishError::Notify(format!("{e:?}")))?;
        Ok(id)
    }
}

/// Reads prediction sets on `<ns>/predictions`, in place.
#[derive(Debug)]
pub struct PredictionReader {
    subscriber: Subscriber<ipc::Service, PredictionSet, ()>,
    listener: Listener<ipc::Service>,
}

/// A prediction set lent in place from shared memory; derefs to [`PredictionSet`].
/// Release it (drop) soon: each reader may hold only a few at once.
#[derive(Debug)]
pub struct PredictionView {
    sample: Sample<ipc::Service, PredictionSet, ()>,
    received_ns: u64,
}

impl core::ops::Deref for PredictionView {
    type Target = PredictionSet;
    fn deref(&self) -> &PredictionSet {
        self.sample.payload()
    }
}

impl PredictionView {
    /// How long ago the daemon finished this set.
    pub fn staleness(&self) -> Duration {
        Duration::from_nanos(monotonic_ns().saturating_sub(self.header.finished_time_ns))
    }

    /// From the scene's publish time to this reader taking the set.
    pub fn publish_to_receive(&self) -> Duration {
        Duration::from_nanos(
            self.received_ns
                .saturating_sub(self.header.scene_publish_time_ns),
        )
    }

    /// When this reader took the set, [`monotonic_ns`].
    pub fn received_ns(&self) -> u64 {
        self.received_ns
    }
}

/// Whether `candidate` answers a later scene than `current`: the daemon's receipt time
/// of the scene first (one clock for every publisher, perception's and the daemon's
/// own), then the sequence. Sets come from several daemon publishers (the IPC thread
/// and each worker), so the order they are drained in is not the order of their scenes.
fn is_newer(candidate: &PredictionSet, current: Option<&PredictionSet>) -> bool {
    current.is_none_or(|c| {
        (candidate.header.received_time_ns, candidate.header.sequence)
            > (c.header.received_time_ns, c.header.sequence)
    })
}

impl PredictionReader {
    /// The newest set already delivered (the latest scene, [`PredictionReader::wait_newest`]),
    /// if any; older delivered sets are released.
    pub fn try_newest(&self) -> Result<Option<PredictionView>, WaitError> {
        Ok(self
            .drain(|_| true, "at all")?
            .map(|sample| PredictionView {
                sample,
                received_ns: monotonic_ns(),
            }))
    }

    /// Waits up to `timeout` for a set: the one answering the latest scene (by the
    /// daemon's receipt time, then sequence) when several are delivered. Views the
    /// caller still holds stay valid: a planner may hold the current set while it waits
    /// for the next (up to `[ipc] reader_max_borrowed` views).
    pub fn wait_newest(&self, timeout: Duration) -> Result<PredictionView, WaitError> {
        self.wait_until(timeout, "at all", |_| true)
    }

    /// Waits up to `timeout` for the set answering scene `scene` (what
    /// [`SceneWriter::publish`] returned: the publisher's id and the sequence, so a set
    /// answering another publisher's scene of the same sequence is never taken for it);
    /// other sets that arrive meanwhile are released.
    pub fn wait_for(&self, scene: SceneId, timeout: Duration) -> Result<PredictionView, WaitError> {
        self.wait_until(timeout, &format!("for scene {scene}"), |set| {
            set.header.scene_id() == scene
        })
    }

    /// Takes every delivered set, keeping the one `accept` takes that answers the latest
    /// scene; the others are released at once. When the caller's views leave no room to
    /// take another, what was found so far is kept (the rest stays queued for the next
    /// call); with nothing found, that is [`WaitError::HoldsTooMany`].
    fn drain(
        &self,
        mut accept: impl FnMut(&PredictionSet) -> bool,
        what: &str,
    ) -> Result<Option<Sample<ipc::Service, PredictionSet, ()>>, WaitError> {
        let mut found: Option<Sample<ipc::Service, PredictionSet, ()>> = None;
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    if accept(sample.payload())
                        && is_newer(sample.payload(), found.as_ref().map(|f| f.payload()))
                    {
                        found = Some(sample);
                    }
                }
                Ok(None) => return Ok(found),
                Err(iceoryx2::port::ReceiveError::ExceedsMaxBorrows) => {
                    return match found {
                        Some(f) => Ok(Some(f)),
                        None => Err(WaitError::HoldsTooMany {
                            what: what.to_string(),
                        }),
                    };
                }
                Err(e) => return Err(WaitError::Receive(format!("{e:?}"))),
            }
        }
    }

    /// Waits up to `timeout` for a set that `accept` takes (the one answering the latest
    /// scene when several are delivered).
    pub fn wait_until(
        &self,
        timeout: Duration,
        what: &str,
        accept: impl FnMut(&PredictionSet) -> bool,
    ) -> Result<PredictionView, WaitError> {
        let start = Instant::now();
        let mut accept = accept;
        loop {
            if let Some(sample) = self.drain(&mut accept, what)? {
                return Ok(PredictionView {
                    sample,
                    received_ns: monotonic_ns(),
                });
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(WaitError::Timeout {
                    what: what.to_string(),
                    waited: timeout,
                });
            }
            self.listener
                .timed_wait(|_| {}, left)
                .map_err(|e| WaitError::Listen(format!("{e:?}")))?;
        }
    }
}

/// One-shot prediction requests on `<ns>/predict`.
#[derive(Debug)]
pub struct PredictClient {
    client: Client<ipc::Service, SceneSnapshot, (), PredictionSet, ()>,
    notifier: Notifier<ipc::Service>,
    service: String,
}

/// The answer to a request, lent in place; derefs to [`PredictionSet`].
#[derive(Debug)]
pub struct PredictResponse {
    response: Response<ipc::Service, PredictionSet, ()>,
}

impl core::ops::Deref for PredictResponse {
    type Target = PredictionSet;
    fn deref(&self) -> &PredictionSet {
        self.response.payload()
    }
}

impl PredictClient {
    /// Sends `scene` (copied into the request sample in place) and waits up to `timeout`
    /// for the daemon's answer. The answer echoes `scene.sequence`.
    pub fn predict_once(
        &self,
        scene: &Scene,
        timeout: Duration,
    ) -> Result<PredictResponse, RequestError> {
        if scene.agents.len() > MAX_AGENTS {
            return Err(RequestError::TooManyAgents(scene.agents.len()));
        }
        self.request_with(timeout, |snapshot_header, agents| {
            *snapshot_header = SceneHeader {
                sequence: scene.sequence,
                publisher_id: 0,
                capture_time_ns: scene.capture_time_ns,
                publish_time_ns: 0,
                map_id: scene.map_id,
                agent_count: scene.agents.len() as u32,
            };
            for (slot, agent) in agents.iter_mut().zip(&scene.agents) {
                slot.write(agent);
            }
        })
    }

    /// Sends a request whose header and agents `fill` writes in place (only the first
    /// `agent_count` agents need writing), and waits up to `timeout` for the answer.
    pub fn request_with(
        &self,
        timeout: Duration,
        fill: impl FnOnce(&mut SceneHeader, &mut [WireAgent; MAX_AGENTS]),
    ) -> Result<PredictResponse, RequestError> {
        let mut request = self
            .client
            .loan_uninit()
            .map_err(|e| RequestError::Loan(format!("{e:?}")))?;
        let ptr = request.payload_mut().as_mut_ptr();
        // SAFETY: the loaned request is ours until sent; every byte pattern is a valid
        // `SceneSnapshot` (`lamp_shared::Plain`), and the memory is shared memory the OS
        // zeroed at creation, so references into it see initialised bytes.
        let request = unsafe {
            let snapshot = &mut *ptr;
            fill(&mut snapshot.header, &mut snapshot.agents);
            snapshot.header.publish_time_ns = monotonic_ns();
            request.assume_init()
        };
        let pending = request
            .send()
            .map_err(|e| RequestError::Send(format!("{e:?}")))?;
        if pending.number_of_server_connections() == 0 {
            return Err(RequestError::NoServer {
                service: self.service.clone(),
            });
        }
        self.notifier
            .notify()
            .map_err(|e| RequestError::Send(format!("notify: {e:?}")))?;
        let start = Instant::now();
        let mut spins = 0u32;
        loop {
            // Sampled before receiving: a server drops its side of the request only after
            // sending the answer, so when it was gone before `receive`, no answer can
            // still come. (Asked after `receive`, an answer sent in between would be
            // taken for a lost server.)
            let connected = pending.is_connected();
            match pending.receive() {
                Ok(Some(response)) => return Ok(PredictResponse { response }),
                Ok(None) => {}
                Err(e) => return Err(RequestError::Receive(format!("{e:?}"))),
            }
            if !connected {
                return Err(RequestError::NoServer {
                    service: self.service.clone(),
                });
            }
            if start.elapsed() >= timeout {
                return Err(RequestError::Timeout {
                    service: self.service.clone(),
                    waited: timeout,
                });
            }
            // Spin briefly (answers take microseconds), then back off.
            spins += 1;
            if spins < 2000 {
                std::hint::spin_loop();
            } else if spins < 4000 {
                std::thread::yield_now();
            } else {
                std::thread::sleep(Duration::from_micros(200));
            }
        }
    }
}

/// Reads the daemon's heartbeat on `<ns>/status`.
#[derive(Debug)]
pub struct StatusReader {
    subscriber: Subscriber<ipc::Service, DaemonStatus, ()>,
    latest: Option<DaemonStatus>,
}

impl StatusReader {
    /// The newest heartbeat received so far (a copy), if any.
    pub fn latest(&mut self) -> Result<Option<DaemonStatus>, WaitError> {
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => self.latest = Some(*sample.payload()),
                Ok(None) => break,
                Err(e) => return Err(WaitError::Receive(format!("{e:?}"))),
            }
        }
        Ok(self.latest)
    }

    /// Waits up to `timeout` for a heartbeat newer than `after` (a heartbeat counter).
    pub fn wait_newer(&mut self, after: u64, timeout: Duration) -> Result<DaemonStatus, WaitError> {
        let start = Instant::now();
        loop {
            if let Some(s) = self.latest()?
                && s.heartbeat > after
            {
                return Ok(s);
            }
            if start.elapsed() >= timeout {
                return Err(WaitError::Timeout {
                    what: format!("status heartbeat after {after}"),
                    waited: timeout,
                });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Settings isolated in a fresh iceoryx2 root folder and prefix.
    fn isolated(dir: &tempfile::TempDir, ns: &str) -> IpcSettings {
        IpcSettings {
            namespace: ns.to_string(),
            iceoryx_prefix: Some(format!("lampc{}_", std::process::id())),
            iceoryx_root: Some(format!("{}/", dir.path().display())),
        }
    }

    #[test]
    fn settings_become_an_iceoryx_config() {
        let dir = tempfile::tempdir().unwrap();
        let s = isolated(&dir, "t");
        let c = s.iceoryx_config().unwrap();
        assert_eq!(
            c.global.prefix.as_bytes(),
            s.iceoryx_prefix.as_ref().unwrap().as_bytes()
        );
        assert!(
            c.global
                .root_path()
                .to_string()
                .starts_with(&dir.path().display().to_string())
        );
        let bad = IpcSettings {
            iceoryx_prefix: Some("a/b".into()),
            ..IpcSettings::new("t")
        };
        assert!(matches!(
            bad.iceoryx_config(),
            Err(AttachError::BadSetting {
                key: "iceoryx_prefix",
                ..
            })
        ));
        assert!(matches!(
            Attachment::attach(&IpcSettings::new("bad ns")),
            Err(AttachError::Namespace(_))
        ));
    }

    #[test]
    fn no_daemon_is_a_quick_typed_error() {
        let dir = tempfile::tempdir().unwrap();
        let settings = isolated(&dir, "client-test/none");
        let lamp = Attachment::attach(&settings).unwrap();
        match lamp.scene_publisher() {
            Err(AttachError::DaemonNotRunning { namespace, service }) => {
                assert_eq!(namespace, "client-test/none");
                assert_eq!(service, "client-test/none/scene");
            }
            other => panic!("expected DaemonNotRunning, got {other:?}"),
        }
        assert!(matches!(
            lamp.prediction_reader(),
            Err(AttachError::DaemonNotRunning { .. })
        ));
        assert!(matches!(
            lamp.predict_client(),
            Err(AttachError::DaemonNotRunning { .. })
        ));
        assert!(matches!(
            lamp.status_reader(),
            Err(AttachError::DaemonNotRunning { .. })
        ));
        drop(lamp);
        // iceoryx2 leaves files named with the prefix in /dev/shm.
        let prefix = settings.iceoryx_prefix.unwrap();
        for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}
