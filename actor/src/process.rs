//! `actor --run ID [--index K]`: the actor process. It joins the run with a Hello (the run token,
//! its instance), owns one environment, acts with the newest weights, and publishes chunks of
//! `chunk_len` steps tagged with the policy version used; newer weights are taken at chunk
//! boundaries. Each round it collects the share the weights ask for (`steps_per_actor`), then
//! waits for the next round. A heartbeat between chunks keeps its lease; it exits when evicted,
//! when the run stops, or when the orchestrator is gone.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use protocol::config::PpoConfig;
use protocol::wire::{ChunkHeader, Request, Response, Role, RunSpec};
use transport::{ActorLink, ActorPorts, Beat, ClientPorts, Control, ReceivedWeights, Side, Wake};

use crate::rollout::{Collector, CollectorState, actor_seeds};
use crate::task::{Env, EnvOptions, find_task_in};

/// Joins run `run` as actor `index` (or one the orchestrator assigns) and collects until the run
/// ends, this actor is evicted, or a termination signal arrives. `resume`: continue the episodes
/// this index left in the run dir when the run stopped ([`Kept`]).
pub fn run(
    run: &str,
    index: Option<u32>,
    token_file: Option<&Path>,
    resume: bool,
) -> anyhow::Result<()> {
    let control = ClientPorts::open(run, Side::Actor)?;
    let token = protocol::token::find(token_file, run).map_err(anyhow::Error::msg)?;
    let instance = protocol::wire::instance_id("actor");
    let hello = Request::hello(token, Role::Actor { index }, instance, None);
    let (spec, index, start) = match control.request(&hello, transport::CONTROL_TIMEOUT)? {
        Response::Welcome {
            spec,
            actor_index: Some(i),
            generation,
            iteration,
            ..
        } => (spec, i, (generation, iteration)),
        Response::Refused { reason } => bail!("the orchestrator refused this actor: {reason}"),
        other => bail!("unexpected answer to hello: {other:?}"),
    };
    let config = PpoConfig::from_toml(&spec.config_toml).context("the run's configuration")?;
    let mut collector = collector(&config, &spec, index, start)?;
    let mut kept = Kept::new(&spec, index, resume);
    // Data ports only once welcomed: a refused actor never touches a topic.
    let ports = ActorPorts::join(control)?;
    tracing::info!(index, run, "actor joined");
    let result = collect(
        &ports,
        &config,
        &spec,
        index,
        instance,
        &mut collector,
        &mut kept,
    );
    kept.write();
    result
}

/// The collector's state at the start of the last two rounds, written into the run dir when the
/// actor stops: the learner's checkpoint is of one of those rounds (the last completed update),
/// and a resumed run's actor with this index continues from that round's state, so that with
/// `max_policy_lag = 0` the resumed run learns as an uninterrupted one.
struct Kept {
    /// Where to write them: a local run dir (remote hosts have none).
    path: Option<PathBuf>,
    rounds: Vec<(u64, CollectorState)>,
    /// A resumed run's: the states a stopped actor of this index kept, until the first round.
    saved: Option<Vec<(u64, CollectorState)>>,
}

impl Kept {
    fn new(spec: &RunSpec, index: u32, resume: bool) -> Kept {
        let run_dir = protocol::run_dir::RunDir::new(Path::new(&spec.run_dir));
        let path = run_dir
            .config()
            .exists()
            .then(|| run_dir.actor_state(index));
        let saved = match (&path, resume) {
            (Some(p), true) => Self::read(p),
            _ => None,
        };
        Kept {
            path,
            rounds: Vec::new(),
            saved,
        }
    }

    /// The states a stopped actor wrote. The file stays: the resumed learner reads which rounds
    /// it holds too, and only a resumed run's first actors (`--resume`) read it; a stale one
    /// holds older rounds than any checkpoint after it.
    fn read(path: &Path) -> Option<Vec<(u64, CollectorState)>> {
        let text = std::fs::read_to_string(path).ok()?;
        match serde_json::from_str(&text) {
            Ok(rounds) => Some(rounds),
            Err(e) => {
                tracing::warn!(
                    "{}: not a saved collector ({e}); starting new episodes",
                    path.display()
                );
                None
            }
        }
    }

    /// Round `round` begins: a resumed actor first continues the stopped one's state of that
    /// round, then every round's start is kept.
    fn round_begins(&mut self, round: u64, collector: &mut Collector) {
        if let Some(saved) = self.saved.take() {
            match saved.iter().find(|(r, _)| *r == round) {
                Some((_, state)) => match collector.restore_state(state) {
                    Ok(()) => tracing::info!(round, "continuing the stopped actor's episodes"),
                    Err(e) => tracing::warn!("cannot continue the stopped actor's episodes: {e}"),
                },
                None => tracing::info!(
                    round,
                    "the stopped actor kept no state of this round; starting new episodes"
                ),
            }
        }
        self.rounds.retain(|(r, _)| *r != round);
        self.rounds.push((round, collector.save_state()));
        if self.rounds.len() > 2 {
            self.rounds.remove(0);
        }
    }

    fn write(&self) {
        let Some(path) = &self.path else {
            return;
        };
        if self.rounds.is_empty() {
            return;
        }
        let write = || -> std::io::Result<()> {
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir)?;
            }
            let text = serde_json::to_string(&self.rounds).map_err(std::io::Error::other)?;
            protocol::file::write_atomic(path, text.as_bytes())
        };
        if let Err(e) = write() {
            tracing::warn!("keeping this actor's episodes in {}: {e}", path.display());
        }
    }
}

fn collector(
    config: &PpoConfig,
    spec: &RunSpec,
    index: u32,
    start: (u32, u64),
) -> anyhow::Result<Collector> {
    // A task file's copy in the run dir is named relative to it.
    let task = find_task_in(&config.task, Some(Path::new(&spec.run_dir)))?;
    let (env_seed, sampling_seed) = actor_seeds(config.seed, index, start);
    let options = EnvOptions {
        assets: spec.assets.as_ref().map(PathBuf::from),
        seed: env_seed,
        zero_reset_noise: false,
        max_episode_len: config.max_episode_len,
        params: config.task_params.clone(),
    };
    let env = Env::new(task.clone(), &options)?;
    if (env.obs_dim(), env.act_dim()) != (spec.obs_dim as usize, spec.act_dim as usize) {
        bail!(
            "this actor's {} has obs/act dims {}×{}, the run's are {}×{}",
            task.gym_id(),
            env.obs_dim(),
            env.act_dim(),
            spec.obs_dim,
            spec.act_dim
        );
    }
    Ok(Collector::new(env, index, sampling_seed))
}

/// The actor's loop over any transport.
fn collect(
    link: &impl ActorLink,
    config: &PpoConfig,
    spec: &RunSpec,
    index: u32,
    instance: u64,
    collector: &mut Collector,
    kept: &mut Kept,
) -> anyhow::Result<()> {
    let lease = config.lease();
    let beat_every = config.heartbeat_every();
    let layout = transport::run_layout(config, spec.obs_dim as usize, spec.act_dim as usize)
        .map_err(anyhow::Error::msg)?;
    let mut last_beat = Instant::now();
    let mut current: Option<ReceivedWeights> = None;
    let (mut round_steps, mut seq) = (0u64, 0u64);
    // Time waiting for weights and publishing, since the last chunk (its header reports them).
    let (mut waited, mut published) = (Duration::ZERO, Duration::ZERO);
    loop {
        if link.termination_requested() {
            return Ok(());
        }
        if last_beat.elapsed() >= beat_every {
            last_beat = Instant::now();
            match link.heartbeat(instance, lease) {
                Ok(Beat::Lease { stop: false, .. }) => {}
                Ok(Beat::Lease { stop: true, .. }) => return Ok(()),
                Ok(Beat::Evicted(reason)) => bail!("actor {index} was evicted: {reason}"),
                Err(e) => {
                    tracing::info!("the run's orchestrator is unreachable ({e}); exiting");
                    return Ok(());
                }
            }
        }
        match link.latest_weights(&layout) {
            Err(why) => bail!("refusing the run's weights: {why}"),
            Ok(Some(w)) => {
                let new_round = current.as_ref().is_none_or(|c| {
                    c.header.learner_instance != w.header.learner_instance
                        || c.header.round != w.header.round
                });
                if new_round {
                    round_steps = 0;
                    kept.round_begins(w.header.round, collector);
                }
                current = Some(w);
            }
            Ok(None) => {}
        }
        let share = current.as_ref().map_or(0, |w| w.header.steps_per_actor);
        let Some(w) = current
            .as_ref()
            .filter(|_| share == 0 || round_steps < share)
        else {
            // No weights yet, or this round's share is done: sleep until new weights.
            let start = Instant::now();
            let wake = link.wait(beat_every.min(Duration::from_millis(500)))?;
            waited += start.elapsed();
            if wake == Wake::Terminate {
                return Ok(());
            }
            continue;
        };
        let n = if share > 0 {
            (share - round_steps).min(config.chunk_len as u64)
        } else {
            config.chunk_len as u64
        };
        let rollout = collector.collect(&w.snapshot, n as usize)?;
        let times = collector.take_times();
        let nanos = |d: Duration| d.as_nanos().min(u64::MAX as u128) as u64;
        let header = ChunkHeader {
            physics_ns: nanos(times.physics),
            inference_ns: nanos(times.inference),
            publish_ns: nanos(std::mem::take(&mut published)),
            wait_ns: nanos(std::mem::take(&mut waited)),
            actor: index,
            layout_hash: w.snapshot.layout.layout_hash(),
            actor_instance: instance,
            learner_instance: w.header.learner_instance,
            policy_version: w.header.policy_version,
            seq,
            round: w.header.round,
            ..ChunkHeader::default()
        };
        let start = Instant::now();
        link.publish_chunk(&rollout, header)?;
        published += start.elapsed();
        seq += 1;
        round_steps += n;
    }
}
