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

use crate::rollout::{Collector, actor_seeds};
use crate::task::{Env, EnvOptions, find_task_in};

/// Joins run `run` as actor `index` (or one the orchestrator assigns) and collects until the run
/// ends, this actor is evicted, or a termination signal arrives.
pub fn run(run: &str, index: Option<u32>, token_file: Option<&Path>) -> anyhow::Result<()> {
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
    let collector = collector(&config, &spec, index, start)?;
    // Data ports only once welcomed: a refused actor never touches a topic.
    let ports = ActorPorts::join(control)?;
    tracing::info!(index, run, "actor joined");
    collect(&ports, &config, &spec, index, instance, collector)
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
    mut collector: Collector,
) -> anyhow::Result<()> {
    let lease = Duration::from_secs_f64(config.lease_s);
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
