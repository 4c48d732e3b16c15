//! A training run on this host: the distributed runtime ([`runtime::Runtime`], which spawns and
//! supervises the learner and actor processes and answers their control requests), or the whole
//! run in one process ([`serial`]).
//!
//! - [`membership`]: who is in the run, with leases;
//! - [`supervise`]: child processes and the restart loop, shared with `join`;
//! - [`task`]: the task's bundle in the run dir, written at the start and checked on every reuse;
//! - [`reporter`]: metrics.csv, the progress bar, videos and summary.json of a distributed run
//!   ([`metrics`], [`progress`], [`video`], [`tensorboard`] are its parts, shared with serial runs).
//!
//! Must not touch: argument parsing (the cli's), other hosts' links (remote's).

pub mod best;
pub mod control;
pub mod membership;
pub mod metrics;
pub mod progress;
pub mod reporter;
pub mod runtime;
pub mod serial;
pub mod supervise;
pub mod table;
pub mod task;
pub mod tensorboard;
pub mod video;

use std::path::PathBuf;

use protocol::config::PpoConfig;
use transport::OrchestratorPorts;

/// What `up` starts with.
#[derive(Debug, Clone)]
pub struct RunPlan {
    pub run: String,
    pub run_dir: PathBuf,
    pub config: PpoConfig,
    /// The config's task, found once (a resumed run's: its run dir's copy, checked).
    pub task: std::sync::Arc<actor::task::TaskSpec>,
    pub actors: u32,
    pub assets: Option<PathBuf>,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Continue from the run dir's checkpoint.
    pub resume: bool,
    /// The run token every peer presents.
    pub token: String,
    /// Actors from other hosts (`join`) the run waits for before its learner starts, so the
    /// first round is split among them too (0: start at once; they may join at any time).
    pub remote_actors: u32,
    /// This host's name in `actors_per_host`.
    pub host: String,
}

/// Why a run stopped before completing.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// SIGINT/SIGTERM: resumable, exit 1.
    Signal,
    /// The run's wall clock passed max_wall_s: an end as planned, exit 0 (a resume with a larger
    /// `--max-wall-s` continues it).
    WallBudget,
    /// The run cannot go on (the learner crash-looped, every actor was given up): exit 3.
    Failed(String),
}

/// The run's shared memory fits in /dev/shm: its actors' chunk samples (what `up` reports per
/// actor; each actor's buffer fills as the run goes) against the free space, checked before
/// anything is made or written. Past this, an actor that cannot back its memory dies of SIGBUS,
/// which the logs then name ([`supervise::describe`]).
pub fn check_shared_memory(plan: &RunPlan) -> anyhow::Result<()> {
    let per_actor = limits(plan)?.chunk_bytes_per_actor() as u64;
    let need = per_actor * u64::from(plan.actors);
    let Some((free, total)) = supervise::shm_bytes() else {
        return Ok(());
    };
    let mb = |b: u64| b as f64 / 1e6;
    anyhow::ensure!(
        need <= free,
        "the run needs {:.1} MB of shared memory ({} actor(s) × {:.2} MB of chunk samples), but /dev/shm has {:.1} MB free of {:.1} MB: run fewer actors, free /dev/shm (`orchestrator clean` removes dead runs' files), or give it more (in a container, as Docker's --shm-size=1g)",
        mb(need),
        plan.actors,
        mb(per_actor),
        mb(free),
        mb(total)
    );
    Ok(())
}

/// The sizes of `plan`'s services: its layout's chunk samples and buffers.
fn limits(plan: &RunPlan) -> anyhow::Result<transport::Limits> {
    let layout = transport::run_layout(&plan.config, plan.obs_dim, plan.act_dim)
        .map_err(anyhow::Error::msg)?;
    Ok(transport::Limits::of(&plan.config, &layout))
}

/// Claims run `plan.run` on this machine: its services, created by this orchestrator. Refused
/// (`RunExists`) when a live run has the name. Nothing is written to the run dir here.
pub fn claim(plan: &RunPlan) -> anyhow::Result<OrchestratorPorts> {
    let removed = transport::cleanup_stale().unwrap_or(0);
    if removed > 0 {
        tracing::info!("removed stale resources of {removed} dead iceoryx2 node(s)");
    }
    supervise::bins()?;
    let limits = limits(plan)?;
    let ports = OrchestratorPorts::create(&plan.run, &limits)?;
    tracing::info!(
        "shared memory per actor: {:.2} MB of chunk samples",
        limits.chunk_bytes_per_actor() as f64 / 1e6
    );
    Ok(ports)
}
