//! Wire contract between the actor, learner and orchestrator processes: the run configuration
//! every process reads ([`config`]), and the service names, `#[repr(C)]` headers and control
//! messages of the topics between them ([`wire`]), the run directory's layout ([`run_dir`]) and a task's bundle of files ([`task_bundle`]).

pub mod config;
pub mod run_dir;
pub mod task_bundle;
pub mod token;
pub mod wire;

/// Bumped on any change to a wire type or service name, or to the configuration's keys (the
/// Welcome carries the run's config.toml, which a peer without a key would refuse); processes of
/// different versions refuse to talk. 8: learner_threads.
pub const PROTOCOL_VERSION: u32 = 8;
