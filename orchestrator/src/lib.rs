//! The orchestrator: resolves a run's configuration and directory, then spawns and supervises the
//! learner and actor processes ([`runtime`]) or runs everything in one process ([`serial`]).
//! [`metrics`] writes the run dir's files; [`bench`] measures the runtime. [`remote`] lets a run
//! take actors from other hosts (`up --listen`), and [`join`] is those hosts' side.

pub mod bench;
pub mod cli;
pub mod eval;
pub mod join;
pub mod membership;
pub mod metrics;
pub mod plot;
pub mod progress;
pub mod remote;
pub mod remote_bench;
pub mod render;
pub mod results;
pub mod runtime;
pub mod scaling;
pub mod serial;
pub mod stats;
pub mod supervise;
pub mod tensorboard;
pub mod video;
