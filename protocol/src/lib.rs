//! Wire contract between the actor, learner and orchestrator processes: the run configuration
//! every process reads ([`config`]) and the protocol version. The service names and `#[repr(C)]`
//! chunk and weight headers arrive with the distributed runtime.

pub mod config;

/// Bumped on any change to a wire type or service name; processes of different versions refuse
/// to talk.
pub const PROTOCOL_VERSION: u32 = 1;
