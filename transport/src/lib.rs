//! The processes' only window onto iceoryx2. Everything else speaks in [`Rollout`]s,
//! [`PolicySnapshot`]s and [`Request`]/[`Response`]s; a network bridge (Zenoh) carrying the same
//! topics would replace this crate alone.
//!
//! Ownership: the orchestrator creates every service of a run with the run's limits
//! ([`OrchestratorPorts::create`]); the learner and actors only open them. Settings that make the
//! chunk topic lossless: no safe overflow, `RetryUntilDelivered`, a subscriber buffer that holds
//! every chunk an actor can have in flight, and a handshake — an actor creates its chunk publisher
//! before its weights subscriber, and the learner refreshes its chunk subscriber's connections
//! before every weights delivery, so an actor that holds weights is known to the learner's
//! subscriber before it sends its first chunk.

use std::time::Duration;

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use policy::layout::PolicyLayout;
use policy::mlp::Activation;
use policy::normalizer::ObsStats;
use policy::rollout::Rollout;
use policy::snapshot::PolicySnapshot;
use protocol::PROTOCOL_VERSION;
use protocol::config::PpoConfig;
use protocol::wire::{
    ChunkHeader, ChunkLayout, Request, Response, WeightsHeader, build_id, decode, encode, services,
};

type Svc = ipc::Service;

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    #[error(
        "no run '{run}' is live on this machine (its services do not exist); \
         start it with `orchestrator up`, or check --run"
    )]
    NoSuchRun { run: String },
    #[error("a run named '{run}' is already live on this machine; choose another --name")]
    RunExists { run: String },
    #[error("the orchestrator did not answer within {0:?}")]
    Timeout(Duration),
    #[error("termination requested")]
    Terminated,
    #[error("the orchestrator refused: {0}")]
    Refused(String),
    #[error("a message from a peer could not be decoded (another build?)")]
    Undecodable,
}

fn iox(e: impl std::fmt::Debug) -> TransportError {
    TransportError::Iceoryx(format!("{e:?}"))
}

/// Service sizes of a run, derived from its configuration.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub max_actors: usize,
    /// Chunks one actor may have in flight: two rounds of its largest share.
    pub chunk_buffer: usize,
    /// Expected floats of one chunk (the publisher grows past it by powers of two).
    pub chunk_floats: usize,
}

impl Limits {
    pub fn of(config: &PpoConfig, layout: &PolicyLayout) -> Limits {
        let (o, a) = (layout.obs_dim, layout.act_dim);
        let chunks_per_round = config
            .rollout_len
            .div_ceil(config.chunk_len.min(config.rollout_len));
        Limits {
            max_actors: config.max_actors,
            chunk_buffer: 2 * chunks_per_round + 2,
            chunk_floats: config.chunk_len * (o + a + 4) + o + 64,
        }
    }

    /// Shared memory one actor's chunk publisher preallocates, in bytes (one subscriber).
    pub fn chunk_bytes_per_actor(&self) -> usize {
        let samples = self.chunk_buffer + 2 + 1;
        samples * (self.chunk_floats * 4).next_power_of_two()
    }
}

/// What a wait ended with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// A notification arrived (data or a response may be waiting).
    Event,
    /// The timeout passed.
    Timeout,
    /// SIGINT/SIGTERM: shut down in order.
    Terminate,
}

/// A listener in a WaitSet: the one way any process here waits.
struct Waiter {
    listener: iceoryx2::port::listener::Listener<Svc>,
    waitset: WaitSet<Svc>,
}

impl Waiter {
    fn new(listener: iceoryx2::port::listener::Listener<Svc>) -> Result<Waiter, TransportError> {
        let waitset = WaitSetBuilder::new().create::<Svc>().map_err(iox)?;
        Ok(Waiter { listener, waitset })
    }

    /// Sleeps until a notification or `timeout`, then drains the listener.
    fn wait(&self, timeout: Duration) -> Result<Wake, TransportError> {
        let guard = self
            .waitset
            .attach_notification(&self.listener)
            .map_err(iox)?;
        let mut woke = false;
        let result = self
            .waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&guard) {
                        woke = true;
                    }
                    CallbackProgression::Stop
                },
                timeout,
            )
            .map_err(iox)?;
        drop(guard);
        let _ = self.listener.try_wait(|_| {});
        Ok(match result {
            iceoryx2::waitset::WaitSetRunResult::TerminationRequest
            | iceoryx2::waitset::WaitSetRunResult::Interrupt => Wake::Terminate,
            _ if woke => Wake::Event,
            _ => Wake::Timeout,
        })
    }
}

/// iceoryx2 warns on every start that it runs with its default config; IOX2_LOG_LEVEL=Info
/// brings its messages back.
fn quiet() {
    set_log_level_from_env_or(LogLevel::Error);
}

fn node(role: &str) -> Result<Node<Svc>, TransportError> {
    quiet();
    let name = NodeName::new(role).map_err(iox)?;
    NodeBuilder::new().name(&name).create::<Svc>().map_err(iox)
}

fn name(s: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(s).map_err(iox)
}

type ChunkService = publish_subscribe::PortFactory<Svc, [f32], ChunkHeader>;
type WeightsService = publish_subscribe::PortFactory<Svc, [f32], WeightsHeader>;
type ControlService = request_response::PortFactory<Svc, [u8], (), [u8], ()>;
type EventService = event::PortFactory<Svc>;

/// The run's services, opened (learner, actors) or created (orchestrator).
struct Services {
    chunks: ChunkService,
    weights: WeightsService,
    control: ControlService,
    learner_wake: EventService,
    actor_wake: EventService,
    orchestrator_wake: EventService,
}

impl Services {
    /// Whether the run's orchestrator is still there (after clearing dead nodes' registrations).
    fn orchestrator_alive(&self, node: &Node<Svc>) -> bool {
        let _ = node.try_cleanup_dead_nodes();
        self.control.dynamic_config().number_of_servers() > 0
    }

    fn create(node: &Node<Svc>, run: &str, limits: &Limits) -> Result<Services, TransportError> {
        let n = limits.max_actors;
        let nodes = n + 8;
        let exists = |e: &dyn std::fmt::Debug| {
            if format!("{e:?}").contains("AlreadyExists") {
                TransportError::RunExists {
                    run: run.to_string(),
                }
            } else {
                TransportError::Iceoryx(format!("{e:?}"))
            }
        };
        let event = |s: String, notifiers: usize, listeners: usize| {
            node.service_builder(&name(&s)?)
                .event()
                .max_notifiers(notifiers)
                .max_listeners(listeners)
                .max_nodes(nodes)
                .create()
                .map_err(|e| exists(&e))
        };
        Ok(Services {
            chunks: node
                .service_builder(&name(&services::chunks(run))?)
                .publish_subscribe::<[f32]>()
                .user_header::<ChunkHeader>()
                .max_publishers(n)
                .max_subscribers(2)
                .max_nodes(nodes)
                .subscriber_max_buffer_size(limits.chunk_buffer)
                .subscriber_max_borrowed_samples(2)
                .history_size(0)
                .enable_safe_overflow(false)
                .create()
                .map_err(|e| exists(&e))?,
            weights: node
                .service_builder(&name(&services::weights(run))?)
                .publish_subscribe::<[f32]>()
                .user_header::<WeightsHeader>()
                .max_publishers(2)
                .max_subscribers(n + 4)
                .max_nodes(nodes)
                .subscriber_max_buffer_size(2)
                .subscriber_max_borrowed_samples(1)
                .history_size(1)
                // Only the newest snapshot matters: a slow actor must never block the learner.
                .enable_safe_overflow(true)
                .create()
                .map_err(|e| exists(&e))?,
            control: node
                .service_builder(&name(&services::control(run))?)
                .request_response::<[u8], [u8]>()
                .max_clients(n + 8)
                .max_servers(1)
                .max_nodes(nodes)
                .max_active_requests_per_client(2)
                .max_response_buffer_size(2)
                .enable_safe_overflow_for_requests(false)
                .enable_safe_overflow_for_responses(false)
                .create()
                .map_err(|e| exists(&e))?,
            learner_wake: event(services::learner_wake(run), n + 8, 4)?,
            actor_wake: event(services::actor_wake(run), 8, n + 8)?,
            orchestrator_wake: event(services::orchestrator_wake(run), n + 8, 2)?,
        })
    }

    fn open(node: &Node<Svc>, run: &str) -> Result<Services, TransportError> {
        let missing = |e: &dyn std::fmt::Debug| {
            if format!("{e:?}").contains("DoesNotExist") {
                TransportError::NoSuchRun {
                    run: run.to_string(),
                }
            } else {
                TransportError::Iceoryx(format!("{e:?}"))
            }
        };
        let event = |s: String| {
            node.service_builder(&name(&s)?)
                .event()
                .open()
                .map_err(|e| missing(&e))
        };
        Ok(Services {
            chunks: node
                .service_builder(&name(&services::chunks(run))?)
                .publish_subscribe::<[f32]>()
                .user_header::<ChunkHeader>()
                .enable_safe_overflow(false)
                .open()
                .map_err(|e| missing(&e))?,
            weights: node
                .service_builder(&name(&services::weights(run))?)
                .publish_subscribe::<[f32]>()
                .user_header::<WeightsHeader>()
                .enable_safe_overflow(true)
                .open()
                .map_err(|e| missing(&e))?,
            control: node
                .service_builder(&name(&services::control(run))?)
                .request_response::<[u8], [u8]>()
                .enable_safe_overflow_for_requests(false)
                .enable_safe_overflow_for_responses(false)
                .open()
                .map_err(|e| missing(&e))?,
            learner_wake: event(services::learner_wake(run))?,
            actor_wake: event(services::actor_wake(run))?,
            orchestrator_wake: event(services::orchestrator_wake(run))?,
        })
    }
}

/// A control client: requests to the orchestrator, waiting on `waiter` for the response.
struct ControlClient {
    client: iceoryx2::port::client::Client<Svc, [u8], (), [u8], ()>,
    notify_orchestrator: iceoryx2::port::notifier::Notifier<Svc>,
}

impl ControlClient {
    fn new(s: &Services) -> Result<ControlClient, TransportError> {
        Ok(ControlClient {
            client: s
                .control
                .client_builder()
                .initial_max_slice_len(4096)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
                .map_err(iox)?,
            notify_orchestrator: s
                .orchestrator_wake
                .notifier_builder()
                .create()
                .map_err(iox)?,
        })
    }

    fn request(
        &self,
        waiter: &Waiter,
        req: &Request,
        timeout: Duration,
    ) -> Result<Response, TransportError> {
        let bytes = encode(req);
        let sample = self.client.loan_slice_uninit(bytes.len()).map_err(iox)?;
        let pending = sample.write_from_slice(&bytes).send().map_err(iox)?;
        self.notify_orchestrator.notify().map_err(iox)?;
        let start = std::time::Instant::now();
        loop {
            if let Some(response) = pending.receive().map_err(iox)? {
                return decode(response.payload()).ok_or(TransportError::Undecodable);
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(TransportError::Timeout(timeout));
            }
            // Re-notify now and then: a notification sent before the server attached is lost.
            if waiter.wait(left.min(Duration::from_millis(200)))? == Wake::Terminate {
                return Err(TransportError::Terminated);
            }
            self.notify_orchestrator.notify().map_err(iox)?;
        }
    }
}

/// A control client and a waiter on `wake`: what every process but the orchestrator needs to ask
/// the orchestrator and sleep until it answers.
fn client_side(
    services: &Services,
    wake: &EventService,
) -> Result<(ControlClient, Waiter), TransportError> {
    let control = ControlClient::new(services)?;
    let waiter = Waiter::new(wake.listener_builder().create().map_err(iox)?)?;
    Ok((control, waiter))
}

/// Every process of a run logs to stderr the same way; RUST_LOG filters (default info).
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// How long a process waits for the orchestrator to answer one request.
pub const CONTROL_TIMEOUT: Duration = Duration::from_secs(60);

/// Checks a peer's header fields against ours; the message names the first difference.
fn check_peer(protocol_version: u32, peer_build: u64) -> Result<(), String> {
    if protocol_version != PROTOCOL_VERSION {
        return Err(format!(
            "protocol version {protocol_version}, ours is {PROTOCOL_VERSION}"
        ));
    }
    if peer_build != build_id() {
        return Err(format!(
            "build {peer_build:016x}, ours is {:016x}",
            build_id()
        ));
    }
    Ok(())
}

/// The learner's ports.
pub struct LearnerPorts {
    node: Node<Svc>,
    _services: Services,
    chunks: iceoryx2::port::subscriber::Subscriber<Svc, [f32], ChunkHeader>,
    weights: iceoryx2::port::publisher::Publisher<Svc, [f32], WeightsHeader>,
    notify_actors: iceoryx2::port::notifier::Notifier<Svc>,
    control: ControlClient,
    waiter: Waiter,
    pub instance: u64,
}

/// A chunk as received: its header and the rollout it carries.
#[derive(Debug, Clone)]
pub struct ReceivedChunk {
    pub header: ChunkHeader,
    pub rollout: Rollout,
}

/// Why a chunk was not accepted.
#[derive(Debug, Clone, PartialEq)]
pub enum ChunkRejection {
    /// Another protocol version or build.
    Incompatible(String),
    /// Dimensions, layout or payload length do not match the run.
    Malformed(String),
}

impl LearnerPorts {
    /// Opens run `run`. `instance` identifies this learner process in every snapshot it sends.
    pub fn open(run: &str, instance: u64) -> Result<LearnerPorts, TransportError> {
        let node = node("learner")?;
        let services = Services::open(&node, run)?;
        // The buffer defaults to the service's: every chunk an actor may have in flight.
        let chunks = services.chunks.subscriber_builder().create().map_err(iox)?;
        let weights = services
            .weights
            .publisher_builder()
            .initial_max_slice_len(1 << 14)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(iox)?;
        let notify_actors = services
            .actor_wake
            .notifier_builder()
            .create()
            .map_err(iox)?;
        let (control, waiter) = client_side(&services, &services.learner_wake)?;
        Ok(LearnerPorts {
            node,
            _services: services,
            chunks,
            weights,
            notify_actors,
            control,
            waiter,
            instance,
        })
    }

    pub fn request(&self, req: &Request) -> Result<Response, TransportError> {
        self.control.request(&self.waiter, req, CONTROL_TIMEOUT)
    }

    /// Refreshes connections: new actors' chunk publishers, then history for new weights
    /// subscribers (in this order: the handshake).
    pub fn refresh(&self) -> Result<(), TransportError> {
        self.chunks.update_connections().map_err(iox)?;
        self.weights.update_connections().map_err(iox)?;
        Ok(())
    }

    /// Publishes a snapshot for collection round `round`, each actor collecting `steps_per_actor`.
    pub fn publish_weights(
        &self,
        snapshot: &PolicySnapshot,
        round: u64,
        steps_per_actor: u64,
    ) -> Result<(), TransportError> {
        self.chunks.update_connections().map_err(iox)?;
        let layout = &snapshot.layout;
        let header = WeightsHeader {
            protocol_version: PROTOCOL_VERSION,
            activation: match layout.activation {
                Activation::Tanh => 1,
                Activation::Relu => 2,
            },
            build_id: build_id(),
            layout_hash: layout.layout_hash(),
            learner_instance: self.instance,
            policy_version: snapshot.version,
            steps_per_actor,
            param_count: snapshot.params.len() as u64,
            obs_dim: layout.obs_dim as u32,
            act_dim: layout.act_dim as u32,
            normalize_obs: snapshot.obs.enabled as u32,
            _reserved: 0,
            round,
        };
        let mut sample = self
            .weights
            .loan_slice_uninit(header.payload_len())
            .map_err(iox)?;
        *sample.user_header_mut() = header;
        let payload = snapshot
            .params
            .iter()
            .chain(&snapshot.obs.mean)
            .chain(&snapshot.obs.inv_std)
            .copied();
        let mut values = payload;
        let sample = sample.write_from_fn(|_| values.next().unwrap_or(0.0));
        sample.send().map_err(iox)?;
        self.notify_actors.notify().map_err(iox)?;
        Ok(())
    }

    /// Every chunk waiting, accepted or rejected (with the reason), checked against `layout`.
    pub fn receive_chunks(
        &self,
        layout: &PolicyLayout,
    ) -> Result<Vec<Result<ReceivedChunk, ChunkRejection>>, TransportError> {
        let mut out = Vec::new();
        while let Some(sample) = self.chunks.receive().map_err(iox)? {
            out.push(decode_chunk(sample.user_header(), sample.payload(), layout));
        }
        Ok(out)
    }

    pub fn wait(&self, timeout: Duration) -> Result<Wake, TransportError> {
        self.waiter.wait(timeout)
    }

    /// SIGINT or SIGTERM arrived.
    pub fn termination_requested(&self) -> bool {
        self.node.wait(Duration::ZERO).is_err()
    }

    /// Whether the run's orchestrator is still there.
    pub fn orchestrator_alive(&self) -> bool {
        self._services.orchestrator_alive(&self.node)
    }
}

fn decode_chunk(
    h: &ChunkHeader,
    payload: &[f32],
    layout: &PolicyLayout,
) -> Result<ReceivedChunk, ChunkRejection> {
    check_peer(h.protocol_version, h.build_id).map_err(ChunkRejection::Incompatible)?;
    if h.layout_hash != layout.layout_hash()
        || h.obs_dim as usize != layout.obs_dim
        || h.act_dim as usize != layout.act_dim
    {
        return Err(ChunkRejection::Malformed(format!(
            "dims {}×{} / layout {:016x}, the run's are {}×{} / {:016x}",
            h.obs_dim,
            h.act_dim,
            h.layout_hash,
            layout.obs_dim,
            layout.act_dim,
            layout.layout_hash()
        )));
    }
    let l = ChunkLayout::of(h);
    if payload.len() != l.len {
        return Err(ChunkRejection::Malformed(format!(
            "payload of {} floats, header says {}",
            payload.len(),
            l.len
        )));
    }
    let t = h.steps as usize;
    let flags = |at: usize| {
        payload[at..at + t]
            .iter()
            .map(|&x| x != 0.0)
            .collect::<Vec<bool>>()
    };
    let rollout = Rollout {
        actor: h.actor,
        policy_version: h.policy_version,
        obs_dim: layout.obs_dim,
        act_dim: layout.act_dim,
        obs: payload[l.obs..l.actions].to_vec(),
        actions: payload[l.actions..l.log_probs].to_vec(),
        log_probs: payload[l.log_probs..l.rewards].to_vec(),
        rewards: payload[l.rewards..l.terminated].to_vec(),
        terminated: flags(l.terminated),
        truncated: flags(l.truncated),
        final_obs: payload[l.final_obs..l.next_obs].to_vec(),
        next_obs: payload[l.next_obs..l.episode_returns].to_vec(),
        episode_returns: payload[l.episode_returns..l.episode_lengths]
            .iter()
            .map(|&r| r as f64)
            .collect(),
        episode_lengths: payload[l.episode_lengths..l.len]
            .iter()
            .map(|&n| n as u32)
            .collect(),
    };
    let trunc = rollout.truncated.iter().filter(|&&x| x).count();
    if trunc != h.truncations as usize {
        return Err(ChunkRejection::Malformed(format!(
            "{trunc} truncated steps, header says {}",
            h.truncations
        )));
    }
    Ok(ReceivedChunk {
        header: *h,
        rollout,
    })
}

/// Writes `values` into `dst`; they must be exactly as many (a rollout's arrays agree with the
/// header computed from them).
fn fill(dst: &mut [std::mem::MaybeUninit<f32>], values: impl ExactSizeIterator<Item = f32>) {
    assert_eq!(dst.len(), values.len(), "chunk segment length");
    for (d, v) in dst.iter_mut().zip(values) {
        d.write(v);
    }
}

/// Weights as an actor receives them.
#[derive(Debug, Clone)]
pub struct ReceivedWeights {
    pub header: WeightsHeader,
    pub snapshot: PolicySnapshot,
}

/// An actor's ports.
pub struct ActorPorts {
    node: Node<Svc>,
    _services: Services,
    chunks: iceoryx2::port::publisher::Publisher<Svc, [f32], ChunkHeader>,
    weights: iceoryx2::port::subscriber::Subscriber<Svc, [f32], WeightsHeader>,
    notify_learner: iceoryx2::port::notifier::Notifier<Svc>,
    control: ControlClient,
    waiter: Waiter,
}

impl ActorPorts {
    /// Opens run `run`. The chunk publisher is created before the weights subscriber (handshake).
    pub fn open(run: &str) -> Result<ActorPorts, TransportError> {
        let node = node("actor")?;
        let services = Services::open(&node, run)?;
        let chunks = services
            .chunks
            .publisher_builder()
            .initial_max_slice_len(1 << 14)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(iox)?;
        let weights = services
            .weights
            .subscriber_builder()
            .buffer_size(2)
            .history_request(1)
            .create()
            .map_err(iox)?;
        let notify_learner = services
            .learner_wake
            .notifier_builder()
            .create()
            .map_err(iox)?;
        let (control, waiter) = client_side(&services, &services.actor_wake)?;
        Ok(ActorPorts {
            node,
            _services: services,
            chunks,
            weights,
            notify_learner,
            control,
            waiter,
        })
    }

    pub fn request(&self, req: &Request) -> Result<Response, TransportError> {
        self.control.request(&self.waiter, req, CONTROL_TIMEOUT)
    }

    /// The newest weights waiting, if any (older ones are dropped unread). An incompatible
    /// snapshot is an error naming the difference.
    pub fn latest_weights(&self) -> Result<Option<ReceivedWeights>, String> {
        let mut newest = None;
        while let Some(sample) = self.weights.receive().map_err(|e| format!("{e:?}"))? {
            let h = *sample.user_header();
            check_peer(h.protocol_version, h.build_id)?;
            if sample.payload().len() != h.payload_len() {
                return Err(format!(
                    "weights of {} floats, header says {}",
                    sample.payload().len(),
                    h.payload_len()
                ));
            }
            newest = Some((h, sample.payload().to_vec()));
        }
        Ok(newest.map(|(h, payload)| {
            let (o, p) = (h.obs_dim as usize, h.param_count as usize);
            let activation = if h.activation == 2 {
                Activation::Relu
            } else {
                Activation::Tanh
            };
            let layout = PolicyLayout {
                obs_dim: o,
                act_dim: h.act_dim as usize,
                activation,
            };
            ReceivedWeights {
                header: h,
                snapshot: PolicySnapshot {
                    version: h.policy_version,
                    layout,
                    params: payload[..p].to_vec(),
                    obs: ObsStats {
                        enabled: h.normalize_obs != 0,
                        mean: payload[p..p + o].to_vec(),
                        inv_std: payload[p + o..p + 2 * o].to_vec(),
                    },
                },
            }
        }))
    }

    /// SIGINT or SIGTERM arrived.
    pub fn termination_requested(&self) -> bool {
        self.node.wait(Duration::ZERO).is_err()
    }

    /// Whether the run's orchestrator is still there.
    pub fn orchestrator_alive(&self) -> bool {
        self._services.orchestrator_alive(&self.node)
    }

    /// Publishes `r` as one chunk and wakes the learner.
    pub fn publish_chunk(
        &self,
        r: &Rollout,
        mut header: ChunkHeader,
    ) -> Result<(), TransportError> {
        header.protocol_version = PROTOCOL_VERSION;
        header.build_id = build_id();
        header.obs_dim = r.obs_dim as u32;
        header.act_dim = r.act_dim as u32;
        header.steps = r.len() as u32;
        header.truncations = r.truncated.iter().filter(|&&x| x).count() as u32;
        header.episodes = r.episode_returns.len() as u32;
        let l = ChunkLayout::of(&header);
        let mut sample = self.chunks.loan_slice_uninit(l.len).map_err(iox)?;
        *sample.user_header_mut() = header;
        // Segment by segment into shared memory: plain copies, which vectorize.
        let payload = sample.payload_mut();
        let flag = |b: &bool| if *b { 1.0 } else { 0.0 };
        fill(&mut payload[l.obs..l.actions], r.obs.iter().copied());
        fill(
            &mut payload[l.actions..l.log_probs],
            r.actions.iter().copied(),
        );
        fill(
            &mut payload[l.log_probs..l.rewards],
            r.log_probs.iter().copied(),
        );
        fill(
            &mut payload[l.rewards..l.terminated],
            r.rewards.iter().copied(),
        );
        fill(
            &mut payload[l.terminated..l.truncated],
            r.terminated.iter().map(flag),
        );
        fill(
            &mut payload[l.truncated..l.final_obs],
            r.truncated.iter().map(flag),
        );
        fill(
            &mut payload[l.final_obs..l.next_obs],
            r.final_obs.iter().copied(),
        );
        fill(
            &mut payload[l.next_obs..l.episode_returns],
            r.next_obs.iter().copied(),
        );
        fill(
            &mut payload[l.episode_returns..l.episode_lengths],
            r.episode_returns.iter().map(|&x| x as f32),
        );
        fill(
            &mut payload[l.episode_lengths..l.len],
            r.episode_lengths.iter().map(|&n| n as f32),
        );
        // SAFETY: the segments above cover 0..l.len, the whole loaned slice, and each `fill`
        // wrote every element of its segment (the rollout's arrays have the header's lengths).
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(iox)?;
        self.notify_learner.notify().map_err(iox)?;
        Ok(())
    }

    pub fn wait(&self, timeout: Duration) -> Result<Wake, TransportError> {
        self.waiter.wait(timeout)
    }
}

/// A process that only talks to the orchestrator (`orchestrator attach`).
pub struct ClientPorts {
    _node: Node<Svc>,
    _services: Services,
    control: ControlClient,
    waiter: Waiter,
}

impl ClientPorts {
    pub fn open(run: &str) -> Result<ClientPorts, TransportError> {
        let node = node("client")?;
        let services = Services::open(&node, run)?;
        let (control, waiter) = client_side(&services, &services.actor_wake)?;
        Ok(ClientPorts {
            _node: node,
            _services: services,
            control,
            waiter,
        })
    }

    pub fn request(&self, req: &Request) -> Result<Response, TransportError> {
        self.control.request(&self.waiter, req, CONTROL_TIMEOUT)
    }
}

/// A request as the orchestrator sees it, with the means to answer.
pub struct IncomingRequest<'a> {
    active: iceoryx2::active_request::ActiveRequest<Svc, [u8], (), [u8], ()>,
    ports: &'a OrchestratorPorts,
}

impl IncomingRequest<'_> {
    /// The request, or `None` when it does not decode (a peer of another build).
    pub fn request(&self) -> Option<Request> {
        decode(self.active.payload())
    }

    pub fn respond(self, response: &Response, to_learner: bool) -> Result<(), TransportError> {
        let bytes = encode(response);
        let sample = self.active.loan_slice_uninit(bytes.len()).map_err(iox)?;
        sample.write_from_slice(&bytes).send().map_err(iox)?;
        if to_learner {
            self.ports.notify_learner.notify().map_err(iox)?;
        } else {
            self.ports.notify_actors.notify().map_err(iox)?;
        }
        Ok(())
    }
}

/// The orchestrator's side: it creates (and so owns) every service of the run.
pub struct OrchestratorPorts {
    node: Node<Svc>,
    _services: Services,
    server: iceoryx2::port::server::Server<Svc, [u8], (), [u8], ()>,
    notify_learner: iceoryx2::port::notifier::Notifier<Svc>,
    notify_actors: iceoryx2::port::notifier::Notifier<Svc>,
    waiter: Waiter,
}

impl OrchestratorPorts {
    pub fn create(run: &str, limits: &Limits) -> Result<OrchestratorPorts, TransportError> {
        let node = node("orchestrator")?;
        let services = Services::create(&node, run, limits)?;
        let server = services
            .control
            .server_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(iox)?;
        let notify_learner = services
            .learner_wake
            .notifier_builder()
            .create()
            .map_err(iox)?;
        let notify_actors = services
            .actor_wake
            .notifier_builder()
            .create()
            .map_err(iox)?;
        let waiter = Waiter::new(
            services
                .orchestrator_wake
                .listener_builder()
                .create()
                .map_err(iox)?,
        )?;
        Ok(OrchestratorPorts {
            node,
            _services: services,
            server,
            notify_learner,
            notify_actors,
            waiter,
        })
    }

    /// The next request waiting, if any.
    pub fn next_request(&self) -> Result<Option<IncomingRequest<'_>>, TransportError> {
        Ok(self
            .server
            .receive()
            .map_err(iox)?
            .map(|active| IncomingRequest {
                active,
                ports: self,
            }))
    }

    pub fn wait(&self, timeout: Duration) -> Result<Wake, TransportError> {
        self.waiter.wait(timeout)
    }

    /// Removes what dead processes left behind, so survivors never block on them.
    pub fn cleanup_dead_nodes(&self) -> usize {
        let state = self.node.try_cleanup_dead_nodes();
        state.cleanups as usize
    }
}

/// Checks that a Hello is from a compatible build.
pub fn check_hello(protocol_version: u32, peer_build: u64) -> Result<(), String> {
    check_peer(protocol_version, peer_build)
}

/// Removes stale resources of dead nodes on this machine (any run); returns how many nodes.
pub fn cleanup_stale() -> Result<usize, TransportError> {
    quiet();
    let mut removed = 0;
    let mut dead = Vec::new();
    Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(iox)?;
    for view in dead {
        if view.try_remove_stale_resources().is_ok() {
            removed += 1;
        }
    }
    Ok(removed)
}
