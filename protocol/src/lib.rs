//! Wire contract between the actor, learner and orchestrator processes.
//!
//! Only the version lives here so far: the service names and `#[repr(C)]` chunk and weight headers
//! arrive with the distributed runtime. Every process compares [`PROTOCOL_VERSION`] before talking.

/// Bumped on any change to a wire type or service name; processes of different versions refuse
/// to talk.
pub const PROTOCOL_VERSION: u32 = 1;
