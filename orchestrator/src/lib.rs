//! The orchestrator: resolves a run's configuration and directory and trains. Today it runs the
//! serial (one-process) runner ([`serial`]); spawning and supervising actor and learner processes
//! is the distributed runtime's work.

pub mod bench;
pub mod cli;
pub mod metrics;
pub mod runtime;
pub mod serial;
