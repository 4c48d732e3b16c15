//! `orchestrator bench`: figures, never pass/fail. One subcommand per mode, each printing a
//! table and, as its last line, one JSON object:
//!
//! - [`runtime`] (the default): the distributed runtime against the serial runner;
//! - [`chunks`]: the chunk topic's latency and throughput;
//! - [`scaling`]: how the cost grows with task, width and actors, and the floor;
//! - [`remote`]: what a second host costs (root, for namespaces).
//!
//! [`harness`] is what they share. Must not touch a run's internals: every mode runs the real
//! binaries (or the real transport ports) and reads what they write.

pub mod chunks;
pub mod harness;
pub mod remote;
pub mod runtime;
pub mod scaling;

/// Arguments of `orchestrator bench`: a mode, or the runtime's flags directly.
#[derive(Debug, Clone, clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub mode: Option<Mode>,
    /// Without a mode: `bench runtime` with these.
    #[command(flatten)]
    pub runtime: runtime::RuntimeArgs,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum Mode {
    /// The distributed runtime (synchronous, overlapped, pipelined) against the serial runner
    /// on one config, 1M-step wall times, and the chunk topic (the default).
    Runtime(runtime::RuntimeArgs),
    /// Only the chunk topic's latency and throughput (no training runs).
    Chunks(chunks::ChunksArgs),
    /// How the cost grows: short runs of each task, width and actor count, synchronous and
    /// pipelined; a table, the floor and where the time went.
    Scaling(scaling::ScalingArgs),
    /// What a second host costs: env-steps/s of 2 local actors against 1 local + 1 joined from
    /// a separate mount+PID namespace (Zenoh, TLS, 127.0.0.1), and a chunk's latency over the
    /// bridges beside the local topic's. Needs root (unshare).
    Remote(remote::RemoteArgs),
    /// The namespace half of `bench remote`'s latency measurement (internal).
    #[command(hide = true)]
    RemotePeer(remote::PeerArgs),
}

pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    match &args.mode {
        None => runtime::run(&args.runtime),
        Some(Mode::Runtime(a)) => runtime::run(a),
        Some(Mode::Chunks(a)) => chunks::run(a),
        Some(Mode::Scaling(a)) => scaling::run(a),
        Some(Mode::Remote(a)) => remote::run(a),
        Some(Mode::RemotePeer(a)) => remote::peer(&a.connect, a.chunks),
    }
}
