//! The orchestrator: resolves a run's configuration and directory, then spawns and supervises the
//! learner and actor processes, or brings actors of this host into a run on another; replays,
//! reports and measures what runs wrote. The folders follow those concerns:
//!
//! - [`cli`]: parsing and dispatch; `up`'s resolving apart from its launch; `attach`, `clean`;
//! - [`run`]: a training run on this host: the runtime (membership, supervision, the control
//!   service, the reporter of metrics, progress, videos and summary) and the serial runner;
//! - [`remote`]: other hosts: `up --listen`'s credentials and listener, and `join`;
//! - [`replay`]: a trained policy again: `eval` and `render`;
//! - [`report`]: what run directories hold, as tables and plots: `results`, `plot`, statistics;
//! - [`bench`]: `bench runtime | chunks | scaling | remote`, on a shared harness;
//! - [`args`], [`exit`]: argument groups and exit codes the commands share (leaves).
//!
//! The run directory's file names are protocol's ([`protocol::run_dir`]).

pub mod args;
pub mod bench;
pub mod cli;
pub mod exit;
pub mod remote;
pub mod replay;
pub mod report;
pub mod run;
pub mod zoo;
