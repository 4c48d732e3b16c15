//! What the process loops see of a transport: its three small traits ([`Control`],
//! [`ActorLink`], [`LearnerLink`]), the orchestrator's side ([`ControlServer`]) and their errors.

use std::time::Duration;

use policy::layout::PolicyLayout;
use policy::rollout::Rollout;
use policy::snapshot::PolicySnapshot;
use protocol::config::PpoConfig;
use protocol::wire::{ChunkHeader, Member, Request, Response};

use crate::codec::{ChunkRejection, ChunkRules, ReceivedChunk, ReceivedWeights};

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
    #[error("the run's orchestrator is gone")]
    OrchestratorGone,
    #[error("a message from a peer could not be decoded (another build?)")]
    Undecodable,
    #[error("an unexpected answer from the orchestrator: {0}")]
    Unexpected(String),
    #[error("network: {0}")]
    Network(String),
    #[error(
        "no run '{run}' answers at {endpoint}: check --run and the credentials file (they must \
         be the run's that `up --listen` printed), and that the run is still going"
    )]
    NoRemoteRun { run: String, endpoint: String },
}

/// The answer to a heartbeat.
#[derive(Debug, Clone, PartialEq)]
pub enum Beat {
    /// The lease is renewed: the live actors, and whether the run is stopping.
    Lease { members: Vec<Member>, stop: bool },
    /// No longer a member: stop without writing anything the run owns.
    Evicted(String),
}

/// Service sizes of a run, derived from its configuration.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub max_actors: usize,
    /// Chunks one actor may have in flight: two rounds of its largest share. The learner's
    /// subscriber buffers this many per actor, and may hold as many (read in place).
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

    /// Shared memory one actor's chunk publisher preallocates, in bytes (one subscriber: its
    /// buffer and what it may hold, and one sample on loan).
    pub fn chunk_bytes_per_actor(&self) -> usize {
        let samples = 2 * self.chunk_buffer + 1;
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

/// A peer's line to the orchestrator, and its one way to sleep.
pub trait Control {
    /// Sends `req` and waits for the answer, at most `timeout`; fails early when the orchestrator
    /// is gone. A termination signal does not cut the exchange short.
    fn request(&self, req: &Request, timeout: Duration) -> Result<Response, TransportError>;
    /// Sleeps until something arrives for this peer or `timeout` passes.
    fn wait(&self, timeout: Duration) -> Result<Wake, TransportError>;
    /// SIGINT or SIGTERM arrived.
    fn termination_requested(&self) -> bool;

    /// A sign of life of member `instance`; waits at most `timeout` (a lease) for the answer.
    fn heartbeat(&self, instance: u64, timeout: Duration) -> Result<Beat, TransportError> {
        match self.request(&Request::Heartbeat { instance }, timeout)? {
            Response::Lease { members, stop } => Ok(Beat::Lease { members, stop }),
            Response::Evicted { reason } => Ok(Beat::Evicted(reason)),
            other => Err(TransportError::Unexpected(format!("{other:?}"))),
        }
    }
}

/// What an actor's loop needs besides [`Control`].
pub trait ActorLink: Control {
    /// Publishes `r` as one chunk (the header's describing fields are filled in here).
    fn publish_chunk(&self, r: &Rollout, header: ChunkHeader) -> Result<(), TransportError>;
    /// The newest weights waiting, if any (older ones are dropped unread). Weights that fail the
    /// codec's checks are an error naming the problem.
    fn latest_weights(&self, layout: &PolicyLayout) -> Result<Option<ReceivedWeights>, String>;
}

/// What the learner's loop needs besides [`Control`].
pub trait LearnerLink: Control {
    /// Publishes `snapshot` for collection round `round`, each actor collecting
    /// `steps_per_actor` steps of it.
    fn publish_weights(
        &self,
        snapshot: &PolicySnapshot,
        round: u64,
        steps_per_actor: u64,
    ) -> Result<(), TransportError>;
    /// Every chunk waiting, accepted or refused (with the reason) by the codec's checks.
    fn receive_chunks(
        &self,
        rules: &ChunkRules,
    ) -> Result<Vec<Result<ReceivedChunk, ChunkRejection>>, TransportError>;
    /// Takes in newly joined actors (connections made since the last call).
    fn refresh(&self) -> Result<(), TransportError>;
}

/// The orchestrator's side of the control line.
pub trait ControlServer {
    type Incoming<'a>: Incoming
    where
        Self: 'a;
    /// The next request waiting, if any.
    fn next_request(&self) -> Result<Option<Self::Incoming<'_>>, TransportError>;
    /// Sleeps until a request arrives or `timeout` passes.
    fn wait(&self, timeout: Duration) -> Result<Wake, TransportError>;
    /// Removes what dead peers left behind, so survivors never block on them; how many.
    fn cleanup_dead_peers(&self) -> usize;
}

/// One request as the orchestrator received it, with the means to answer it.
pub trait Incoming {
    /// The request, or `None` when it does not decode (a peer of another build).
    fn request(&self) -> Option<Request>;
    /// Answers, then wakes whoever waits for the answer.
    fn respond(self, response: &Response, wake: Notify) -> Result<(), TransportError>;
}

/// Whom an answer wakes: the learner and the actors (and clients) wait on separate events.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Notify {
    Learner,
    /// The actors and clients such as `attach`.
    Actors,
    /// Both: the asker is unknown (an undecodable request, or one from no member).
    Both,
}

/// How long a peer waits for the orchestrator to answer a request that does real work (attach
/// spawns processes); heartbeats wait one lease.
pub const CONTROL_TIMEOUT: Duration = Duration::from_secs(60);
