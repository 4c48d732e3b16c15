//! How bytes move between the processes of a run, and nothing else. The process loops speak in
//! [`Rollout`]s, [`PolicySnapshot`]s and [`Request`]/[`Response`]s through three small traits —
//! [`Control`] (a peer's line to the orchestrator), [`ActorLink`] and [`LearnerLink`] — so a
//! second backend is one new module and no loop changes.
//!
//! - [`codec`]: chunk and weights payloads ⇄ rollouts and snapshots, with every check a received
//!   payload must pass (no transport in it);
//! - [`link`]: the traits, their limits and errors;
//! - [`iox`]: the iceoryx2 backend (shared memory on one machine);
//! - [`frame`]: the little-endian bytes of a chunk or snapshot between hosts;
//! - [`net`]: the Zenoh bridges that carry a run's traffic between hosts.

pub mod codec;
pub mod frame;
pub mod iox;
pub mod link;
pub mod net;
pub mod stop;

pub use codec::{
    ChunkRejection, ChunkRules, ReceivedChunk, ReceivedWeights, check_peer, run_layout,
};
pub use iox::{
    ActorPorts, Cleanup, ClientPorts, IncomingRequest, LearnerPorts, OrchestratorPorts, Side,
    cleanup_stale, cleanup_stale_nodes,
};
pub use link::{
    ActorLink, Beat, CONTROL_TIMEOUT, Control, ControlServer, Incoming, LearnerLink, Limits,
    Notify, TransportError, Wake,
};
