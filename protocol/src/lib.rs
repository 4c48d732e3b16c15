//! Wire contract between the actor, learner and orchestrator processes: the run configuration
//! every process reads ([`config`]), and the service names, `#[repr(C)]` headers and control
//! messages of the topics between them ([`wire`]), the run directory's layout ([`run_dir`]) and a task's bundle of files ([`task_bundle`]).

pub mod config;
pub mod run_dir;
pub mod task_bundle;
pub mod token;
pub mod wire;

/// Bumped on any change to a wire type or service name; processes of different versions refuse
/// to talk.
pub const PROTOCOL_VERSION: u32 = 7;
