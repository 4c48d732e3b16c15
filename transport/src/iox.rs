//! The iceoryx2 backend: every process of a run on one machine, over shared memory.
//!
//! Ownership: the orchestrator creates every service of a run with the run's limits
//! ([`OrchestratorPorts::create`]); the learner and actors only open them, and open their data
//! ports only once the orchestrator has welcomed them ([`ActorPorts::join`],
//! [`LearnerPorts::join`]), so a refused peer never touches a topic. Settings that make the
//! chunk topic lossless: no safe overflow, `RetryUntilDelivered`, a subscriber buffer that holds
//! every chunk an actor can have in flight, and a handshake — an actor creates its chunk publisher
//! before its weights subscriber, and the learner refreshes its chunk subscriber's connections
//! before every weights delivery, so an actor that holds weights is known to the learner's
//! subscriber before it sends its first chunk.

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;
use std::time::{Duration, Instant};

use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use policy::layout::PolicyLayout;
use policy::rollout::Rollout;
use policy::snapshot::PolicySnapshot;
use protocol::wire::{
    ChunkHeader, ChunkLayout, Request, Response, WeightsHeader, decode, encode, services,
};

use crate::codec::{self, ChunkRejection, ChunkRules, ReceivedChunk, ReceivedWeights};
use crate::link::{ActorLink, Control, LearnerLink, Limits, TransportError, Wake};

type Svc = ipc::Service;

fn iox(e: impl std::fmt::Debug) -> TransportError {
    TransportError::Iceoryx(format!("{e:?}"))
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
        if crate::stop::take_wake() {
            return Ok(Wake::Terminate);
        }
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
            // SIGINT and SIGTERM: iceoryx2 checks its termination flag before it waits; ours
            // keeps one that a later signal overwrote there (see crate::stop).
            iceoryx2::waitset::WaitSetRunResult::TerminationRequest => Wake::Terminate,
            _ if crate::stop::take_wake() => Wake::Terminate,
            // Any other signal cut the wait short (EINTR: SIGCONT after a SIGSTOP, SIGCHLD…):
            // a spurious wake-up, not a request to stop. A SIGINT that interrupts lands here too,
            // and the next wait reports it.
            iceoryx2::waitset::WaitSetRunResult::Interrupt => Wake::Event,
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
type ChunkPublisher = iceoryx2::port::publisher::Publisher<Svc, [f32], ChunkHeader>;
type ChunkSubscriber = iceoryx2::port::subscriber::Subscriber<Svc, [f32], ChunkHeader>;
type WeightsPublisher = iceoryx2::port::publisher::Publisher<Svc, [f32], WeightsHeader>;
type WeightsSubscriber = iceoryx2::port::subscriber::Subscriber<Svc, [f32], WeightsHeader>;

/// Loans a sample of `len` floats from `publisher`, sets `header`, lets `write` fill the payload
/// (this module's writers write every element and check the length), sends it and wakes `wake`.
fn send_sample<H: std::fmt::Debug + Default + ZeroCopySend + 'static>(
    publisher: &iceoryx2::port::publisher::Publisher<Svc, [f32], H>,
    header: H,
    len: usize,
    write: impl FnOnce(&mut [std::mem::MaybeUninit<f32>]),
    wake: &iceoryx2::port::notifier::Notifier<Svc>,
) -> Result<(), TransportError> {
    let mut sample = publisher.loan_slice_uninit(len).map_err(iox)?;
    *sample.user_header_mut() = header;
    write(sample.payload_mut());
    // SAFETY: the writers passed here write every element of the loaned slice.
    let sample = unsafe { sample.assume_init() };
    sample.send().map_err(iox)?;
    wake.notify().map_err(iox)?;
    Ok(())
}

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

    /// A chunk publisher as every sender of chunks has it: lossless (`RetryUntilDelivered`).
    fn chunk_publisher(&self) -> Result<ChunkPublisher, TransportError> {
        self.chunks
            .publisher_builder()
            .initial_max_slice_len(1 << 14)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(iox)
    }

    /// The chunk subscriber; its buffer is the service's: every chunk an actor may have in flight.
    fn chunk_subscriber(&self) -> Result<ChunkSubscriber, TransportError> {
        self.chunks.subscriber_builder().create().map_err(iox)
    }

    fn weights_publisher(&self) -> Result<WeightsPublisher, TransportError> {
        self.weights
            .publisher_builder()
            .initial_max_slice_len(1 << 14)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(iox)
    }

    /// A weights subscriber that gets the newest snapshot at once (history 1).
    fn weights_subscriber(&self) -> Result<WeightsSubscriber, TransportError> {
        self.weights
            .subscriber_builder()
            .buffer_size(2)
            .history_request(1)
            .create()
            .map_err(iox)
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
        // The control service first: it claims the run's name, so a second `up` with a live
        // run's name fails here before creating anything.
        let control = node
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
            .map_err(|e| exists(&e))?;
        Ok(Services {
            chunks: node
                .service_builder(&name(&services::chunks(run))?)
                .publish_subscribe::<[f32]>()
                .user_header::<ChunkHeader>()
                .max_publishers(n)
                .max_subscribers(2)
                .max_nodes(nodes)
                .subscriber_max_buffer_size(limits.chunk_buffer)
                // The learner reads a round's chunks in place until its update: it may hold
                // every chunk an actor has in flight.
                .subscriber_max_borrowed_samples(limits.chunk_buffer)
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
            control,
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

/// Which process a [`ClientPorts`] belongs to: whose wake-up events it listens to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Learner,
    Actor,
    /// `orchestrator attach` and other one-shot clients (they share the actors' wake-ups).
    Client,
}

/// A peer's control line: requests to the orchestrator and a waiter for its answers. Every
/// process but the orchestrator starts with one; actors and the learner then join the data
/// topics on top of it.
pub struct ClientPorts {
    node: Node<Svc>,
    services: Services,
    client: iceoryx2::port::client::Client<Svc, [u8], (), [u8], ()>,
    notify_orchestrator: iceoryx2::port::notifier::Notifier<Svc>,
    waiter: Waiter,
}

impl ClientPorts {
    pub fn open(run: &str, side: Side) -> Result<ClientPorts, TransportError> {
        let node = node(match side {
            Side::Learner => "learner",
            Side::Actor => "actor",
            Side::Client => "client",
        })?;
        let services = Services::open(&node, run)?;
        let client = services
            .control
            .client_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(iox)?;
        let notify_orchestrator = services
            .orchestrator_wake
            .notifier_builder()
            .create()
            .map_err(iox)?;
        let wake = match side {
            Side::Learner => &services.learner_wake,
            Side::Actor | Side::Client => &services.actor_wake,
        };
        let waiter = Waiter::new(wake.listener_builder().create().map_err(iox)?)?;
        Ok(ClientPorts {
            node,
            services,
            client,
            notify_orchestrator,
            waiter,
        })
    }
}

impl Control for ClientPorts {
    fn request(&self, req: &Request, timeout: Duration) -> Result<Response, TransportError> {
        let bytes = encode(req);
        let sample = self.client.loan_slice_uninit(bytes.len()).map_err(iox)?;
        let pending = sample.write_from_slice(&bytes).send().map_err(iox)?;
        self.notify_orchestrator.notify().map_err(iox)?;
        let start = Instant::now();
        let mut last_alive_check = Instant::now();
        loop {
            if let Some(response) = pending.receive().map_err(iox)? {
                return decode(response.payload()).ok_or(TransportError::Undecodable);
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(TransportError::Timeout(timeout));
            }
            if last_alive_check.elapsed() > Duration::from_secs(1) {
                last_alive_check = Instant::now();
                if !self.services.orchestrator_alive(&self.node) {
                    return Err(TransportError::OrchestratorGone);
                }
            }
            // Re-notify now and then: a notification sent before the server attached is lost.
            // After SIGINT/SIGTERM the WaitSet returns at once, so poll: the exchange still
            // completes (the orchestrator answers while it stops), and callers that want to
            // stop check `termination_requested`.
            if self.waiter.wait(left.min(Duration::from_millis(200)))? == Wake::Terminate {
                std::thread::sleep(Duration::from_millis(1));
            }
            self.notify_orchestrator.notify().map_err(iox)?;
        }
    }

    fn wait(&self, timeout: Duration) -> Result<Wake, TransportError> {
        self.waiter.wait(timeout)
    }

    fn termination_requested(&self) -> bool {
        crate::stop::requested() || self.node.wait(Duration::ZERO).is_err()
    }
}

/// The learner's ports: a control line, the chunk subscriber and the weights publisher.
pub struct LearnerPorts {
    control: ClientPorts,
    chunks: ChunkSubscriber,
    held: Held,
    weights: WeightsPublisher,
    notify_actors: iceoryx2::port::notifier::Notifier<Svc>,
    /// This learner process; every snapshot it sends carries it.
    pub instance: u64,
}

impl LearnerPorts {
    /// Joins the data topics once welcomed. `instance` identifies this learner process.
    pub fn join(control: ClientPorts, instance: u64) -> Result<LearnerPorts, TransportError> {
        let s = &control.services;
        let chunks = s.chunk_subscriber()?;
        let weights = s.weights_publisher()?;
        let notify_actors = s.actor_wake.notifier_builder().create().map_err(iox)?;
        let held = Held::new(s.chunks.static_config().subscriber_max_borrowed_samples());
        Ok(LearnerPorts {
            control,
            chunks,
            held,
            weights,
            notify_actors,
            instance,
        })
    }
}

/// Ports built on a [`ClientPorts`] talk to the orchestrator through it.
macro_rules! control_through_client {
    ($ports:ty) => {
        impl Control for $ports {
            fn request(
                &self,
                req: &Request,
                timeout: Duration,
            ) -> Result<Response, TransportError> {
                self.control.request(req, timeout)
            }
            fn wait(&self, timeout: Duration) -> Result<Wake, TransportError> {
                self.control.wait(timeout)
            }
            fn termination_requested(&self) -> bool {
                self.control.termination_requested()
            }
        }
    };
}

control_through_client!(LearnerPorts);
control_through_client!(ActorPorts);

impl LearnerLink for LearnerPorts {
    fn publish_weights(
        &self,
        snapshot: &PolicySnapshot,
        round: u64,
        steps_per_actor: u64,
    ) -> Result<(), TransportError> {
        // The handshake: actors holding these weights are known to the chunk subscriber.
        self.chunks.update_connections().map_err(iox)?;
        let header = codec::weights_header(snapshot, self.instance, round, steps_per_actor);
        send_sample(
            &self.weights,
            header,
            header.payload_len(),
            |p| codec::write_weights(snapshot, p),
            &self.notify_actors,
        )
    }

    fn receive_chunks(
        &self,
        rules: &ChunkRules,
    ) -> Result<Vec<Result<ReceivedChunk, ChunkRejection>>, TransportError> {
        let mut out = Vec::new();
        while let Some(sample) = self.chunks.receive().map_err(iox)? {
            let header = *sample.user_header();
            out.push(match self.held.take(sample) {
                Ok(held) => codec::accept_chunk(&header, Box::new(held), rules),
                Err(sample) => codec::decode_chunk(&header, sample.payload(), rules),
            });
        }
        Ok(out)
    }

    fn refresh(&self) -> Result<(), TransportError> {
        // New actors' chunk publishers first, then history for new weights subscribers.
        self.chunks.update_connections().map_err(iox)?;
        self.weights.update_connections().map_err(iox)?;
        Ok(())
    }
}

type ChunkSample = iceoryx2::sample::Sample<Svc, [f32], ChunkHeader>;

/// The chunk samples the learner holds, per publisher. A round's chunks are read in place until
/// its update has built the batch (the one copy), but iceoryx2 stops delivering a publisher's
/// samples once `limit` of them are borrowed: one short of that, a chunk is copied out and its
/// sample released instead, so receiving never stalls.
#[derive(Clone)]
struct Held {
    limit: usize,
    count: Rc<RefCell<HashMap<UniquePublisherId, usize>>>,
}

impl Held {
    fn new(limit: usize) -> Held {
        Held {
            limit,
            count: Rc::default(),
        }
    }

    /// `sample` to hold, or back when its publisher has as many held as may be.
    fn take(&self, sample: ChunkSample) -> Result<HeldSample, ChunkSample> {
        let origin = sample.origin();
        let mut count = self.count.borrow_mut();
        let n = count.entry(origin).or_default();
        if *n + 1 >= self.limit {
            return Err(sample);
        }
        *n += 1;
        Ok(HeldSample {
            sample,
            origin,
            held: self.clone(),
        })
    }
}

/// A chunk's sample while the learner reads it; dropping it releases the sample.
struct HeldSample {
    sample: ChunkSample,
    origin: UniquePublisherId,
    held: Held,
}

impl codec::ChunkPayload for HeldSample {
    fn floats(&self) -> &[f32] {
        self.sample.payload()
    }
}

impl Drop for HeldSample {
    fn drop(&mut self) {
        let mut count = self.held.count.borrow_mut();
        if let Some(n) = count.get_mut(&self.origin) {
            *n -= 1;
            if *n == 0 {
                count.remove(&self.origin);
            }
        }
    }
}

/// An actor's ports: a control line, the chunk publisher and the weights subscriber.
pub struct ActorPorts {
    control: ClientPorts,
    chunks: ChunkPublisher,
    weights: WeightsSubscriber,
    notify_learner: iceoryx2::port::notifier::Notifier<Svc>,
}

impl ActorPorts {
    /// Joins the data topics once welcomed: the chunk publisher before the weights subscriber
    /// (the handshake).
    pub fn join(control: ClientPorts) -> Result<ActorPorts, TransportError> {
        let s = &control.services;
        let chunks = s.chunk_publisher()?;
        let weights = s.weights_subscriber()?;
        let notify_learner = s.learner_wake.notifier_builder().create().map_err(iox)?;
        Ok(ActorPorts {
            control,
            chunks,
            weights,
            notify_learner,
        })
    }
}

impl ActorLink for ActorPorts {
    fn publish_chunk(&self, r: &Rollout, header: ChunkHeader) -> Result<(), TransportError> {
        let header = codec::chunk_header(r, header);
        let l = ChunkLayout::of(&header);
        send_sample(
            &self.chunks,
            header,
            l.len,
            |p| codec::write_chunk(r, &l, p),
            &self.notify_learner,
        )
    }

    fn latest_weights(&self, layout: &PolicyLayout) -> Result<Option<ReceivedWeights>, String> {
        let mut newest = None;
        while let Some(sample) = self.weights.receive().map_err(|e| format!("{e:?}"))? {
            newest = Some(codec::decode_weights(
                sample.user_header(),
                sample.payload(),
                layout,
            )?);
        }
        Ok(newest)
    }
}

/// A request as the orchestrator sees it, with the means to answer.
pub struct IncomingRequest<'a> {
    active: iceoryx2::active_request::ActiveRequest<Svc, [u8], (), [u8], ()>,
    ports: &'a OrchestratorPorts,
}

impl crate::link::Incoming for IncomingRequest<'_> {
    fn request(&self) -> Option<Request> {
        decode(self.active.payload())
    }

    fn respond(self, response: &Response, wake: crate::link::Notify) -> Result<(), TransportError> {
        let bytes = encode(response);
        let sample = self.active.loan_slice_uninit(bytes.len()).map_err(iox)?;
        sample.write_from_slice(&bytes).send().map_err(iox)?;
        if wake != crate::link::Notify::Actors {
            self.ports.notify_learner.notify().map_err(iox)?;
        }
        if wake != crate::link::Notify::Learner {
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
    /// Creates run `run`'s services; [`TransportError::RunExists`] when a live run has the name.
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
}

impl crate::link::ControlServer for OrchestratorPorts {
    type Incoming<'a> = IncomingRequest<'a>;

    fn next_request(&self) -> Result<Option<IncomingRequest<'_>>, TransportError> {
        Ok(self
            .server
            .receive()
            .map_err(iox)?
            .map(|active| IncomingRequest {
                active,
                ports: self,
            }))
    }

    fn wait(&self, timeout: Duration) -> Result<Wake, TransportError> {
        self.waiter.wait(timeout)
    }

    fn cleanup_dead_peers(&self) -> usize {
        self.node.try_cleanup_dead_nodes().cleanups as usize
    }
}

/// Removes stale resources of dead nodes on this machine (any run); returns how many nodes.
pub fn cleanup_stale() -> Result<usize, TransportError> {
    Ok(cleanup_stale_nodes()?.removed)
}

/// Where iceoryx2's default configuration (the one every process here uses) keeps its nodes.
pub const NODES_DIR: &str = "/tmp/iceoryx2/nodes";

/// What [`cleanup_stale_nodes`] did, and what it had to leave.
#[derive(Debug, Clone, Default)]
pub struct Cleanup {
    /// Dead nodes whose resources were removed.
    pub removed: usize,
    /// Nodes iceoryx2 lists as `Undefined`: their files are incomplete (their process was killed
    /// while iceoryx2 created the node), so it cannot tell whether they live, and leaves them.
    pub undefined: usize,
    /// Nodes of processes this user may not inspect.
    pub inaccessible: usize,
    /// Dead nodes whose resources could not be removed, with the first one's reason.
    pub not_removed: usize,
    pub not_removed_why: Option<String>,
    /// Node folders in [`NODES_DIR`] that iceoryx2 does not list at all: a process killed
    /// before iceoryx2 wrote its node's details leaves them (a tag file or two and its monitor
    /// files, no shared memory), and iceoryx2 never removes them.
    pub unlisted: usize,
}

/// [`cleanup_stale`], with the nodes it could not remove counted.
pub fn cleanup_stale_nodes() -> Result<Cleanup, TransportError> {
    quiet();
    let mut cleanup = Cleanup::default();
    let (mut dead, mut listed) = (Vec::new(), 0);
    Node::<Svc>::list(Config::global_config(), |state| {
        listed += 1;
        match state {
            NodeState::Dead(view) => dead.push(view),
            NodeState::Undefined(_) => cleanup.undefined += 1,
            NodeState::Inaccessible(_) => cleanup.inaccessible += 1,
            NodeState::Alive(_) => {}
        }
        CallbackProgression::Continue
    })
    .map_err(iox)?;
    for view in dead {
        match view.try_remove_stale_resources() {
            Ok(()) => cleanup.removed += 1,
            Err(e) => {
                cleanup.not_removed += 1;
                cleanup
                    .not_removed_why
                    .get_or_insert_with(|| format!("{e:?}"));
            }
        }
    }
    let folders = std::fs::read_dir(NODES_DIR)
        .map(|d| d.flatten().filter(|e| e.path().is_dir()).count())
        .unwrap_or(0);
    cleanup.unlisted = folders.saturating_sub(listed - cleanup.removed);
    Ok(cleanup)
}

/// A node of its own and the run's services, for a bridge thread (ports stay on the thread that
/// made them).
fn bridge_services(role: &str, run: &str) -> Result<(Node<Svc>, Services), TransportError> {
    let node = node(role)?;
    let services = Services::open(&node, run)?;
    Ok((node, services))
}

/// The learner host's bridge into the chunk topic: remote chunks are published as a local actor
/// publishes its own (lossless, and the learner woken).
pub struct ChunkSink {
    _node: Node<Svc>,
    chunks: ChunkPublisher,
    notify_learner: iceoryx2::port::notifier::Notifier<Svc>,
}

impl ChunkSink {
    pub fn open(run: &str) -> Result<ChunkSink, TransportError> {
        let (node, s) = bridge_services("bridge", run)?;
        let chunks = s.chunk_publisher()?;
        let notify_learner = s.learner_wake.notifier_builder().create().map_err(iox)?;
        Ok(ChunkSink {
            _node: node,
            chunks,
            notify_learner,
        })
    }

    /// Copies the frame's payload into a loaned sample (the receiving hop's one copy) and sends it.
    pub fn publish(
        &self,
        frame: &crate::frame::Frame<'_, ChunkHeader>,
    ) -> Result<(), TransportError> {
        send_sample(
            &self.chunks,
            frame.header,
            frame.len(),
            |p| frame.write_payload(p),
            &self.notify_learner,
        )
    }
}

/// The learner host's view of the weights topic, as an actor has it, for other hosts.
pub struct WeightsTap {
    _node: Node<Svc>,
    weights: WeightsSubscriber,
    waiter: Waiter,
}

impl WeightsTap {
    pub fn open(run: &str) -> Result<WeightsTap, TransportError> {
        let (node, s) = bridge_services("bridge", run)?;
        let weights = s.weights_subscriber()?;
        let waiter = Waiter::new(s.actor_wake.listener_builder().create().map_err(iox)?)?;
        Ok(WeightsTap {
            _node: node,
            weights,
            waiter,
        })
    }

    /// The newest snapshot published since the last call, as a frame; waits at most `timeout`.
    pub fn newest(&self, timeout: Duration) -> Result<Option<Vec<u8>>, TransportError> {
        let take = || -> Result<Option<Vec<u8>>, TransportError> {
            let mut newest = None;
            while let Some(sample) = self.weights.receive().map_err(iox)? {
                newest = Some(crate::frame::weights_frame(
                    sample.user_header(),
                    sample.payload(),
                ));
            }
            Ok(newest)
        };
        if let Some(frame) = take()? {
            return Ok(Some(frame));
        }
        self.waiter.wait(timeout)?;
        take()
    }
}

/// A joining host's bridge: it stands where the learner stands on the learner's host, taking
/// the local actors' chunks and publishing the weights that arrive from the network.
pub struct ChunkTap {
    _node: Node<Svc>,
    chunks: ChunkSubscriber,
    weights: WeightsPublisher,
    notify_actors: iceoryx2::port::notifier::Notifier<Svc>,
    waiter: Waiter,
}

impl ChunkTap {
    pub fn open(run: &str) -> Result<ChunkTap, TransportError> {
        let (node, s) = bridge_services("bridge", run)?;
        let chunks = s.chunk_subscriber()?;
        let weights = s.weights_publisher()?;
        let notify_actors = s.actor_wake.notifier_builder().create().map_err(iox)?;
        let waiter = Waiter::new(s.learner_wake.listener_builder().create().map_err(iox)?)?;
        Ok(ChunkTap {
            _node: node,
            chunks,
            weights,
            notify_actors,
            waiter,
        })
    }

    /// Hands every waiting chunk to `send` as a frame (the sending hop's one copy).
    pub fn drain(&self, mut send: impl FnMut(Vec<u8>)) -> Result<(), TransportError> {
        while let Some(sample) = self.chunks.receive().map_err(iox)? {
            send(crate::frame::chunk_frame(
                sample.user_header(),
                sample.payload(),
            ));
        }
        Ok(())
    }

    /// Publishes weights that arrived from the learner's host, after the handshake (see the
    /// module's doc).
    pub fn publish_weights(
        &self,
        frame: &crate::frame::Frame<'_, WeightsHeader>,
    ) -> Result<(), TransportError> {
        self.chunks.update_connections().map_err(iox)?;
        self.weights.update_connections().map_err(iox)?;
        send_sample(
            &self.weights,
            frame.header,
            frame.len(),
            |p| frame.write_payload(p),
            &self.notify_actors,
        )
    }

    /// Sleeps until a chunk or a wake-up arrives, or `timeout`; refreshes connections.
    pub fn wait(&self, timeout: Duration) -> Result<Wake, TransportError> {
        let wake = self.waiter.wait(timeout)?;
        self.chunks.update_connections().map_err(iox)?;
        self.weights.update_connections().map_err(iox)?;
        Ok(wake)
    }
}

/// Wakes, from another thread, whoever waits on a run's learner or orchestrator wake-up event
/// (a [`ChunkTap`], or `join`'s control loop, which owns [`OrchestratorPorts`]).
pub struct Waker {
    _node: Node<Svc>,
    notifier: iceoryx2::port::notifier::Notifier<Svc>,
}

impl Waker {
    /// Wakes the learner's side (a [`ChunkTap`] stands there on a joining host).
    pub fn learner(run: &str) -> Result<Waker, TransportError> {
        Waker::open(run, |s| &s.learner_wake)
    }

    /// Wakes the orchestrator's side.
    pub fn orchestrator(run: &str) -> Result<Waker, TransportError> {
        Waker::open(run, |s| &s.orchestrator_wake)
    }

    fn open(run: &str, event: fn(&Services) -> &EventService) -> Result<Waker, TransportError> {
        let (node, s) = bridge_services("bridge", run)?;
        let notifier = event(&s).notifier_builder().create().map_err(iox)?;
        Ok(Waker {
            _node: node,
            notifier,
        })
    }

    pub fn wake(&self) -> Result<(), TransportError> {
        self.notifier.notify().map(|_| ()).map_err(iox)
    }
}
