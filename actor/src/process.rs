//! `actor --run ID [--index K]`: the actor process. It owns one environment, acts with the newest
//! weights, and publishes chunks of `chunk_len` steps tagged with the policy version used; newer
//! weights are taken at chunk boundaries. Each round it collects the share the weights ask for
//! (`steps_per_actor`), then waits for the next round.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use protocol::PROTOCOL_VERSION;
use protocol::config::PpoConfig;
use protocol::wire::{ChunkHeader, Request, Response, Role, build_id};
use transport::{ActorPorts, ReceivedWeights, Wake};

use crate::rollout::{Collector, actor_seeds};
use crate::task::{Env, EnvOptions, find_task};

/// Joins run `run` as actor `index` (or one the orchestrator assigns) and collects until the run
/// ends or a termination signal arrives.
pub fn run(run: &str, index: Option<u32>) -> anyhow::Result<()> {
    let ports = ActorPorts::open(run)?;
    let hello = Request::Hello {
        protocol_version: PROTOCOL_VERSION,
        build_id: build_id(),
        role: Role::Actor { index },
        pid: std::process::id(),
    };
    let (spec, index) = match ports.request(&hello)? {
        Response::Welcome {
            spec,
            actor_index: Some(i),
            ..
        } => (spec, i),
        Response::Refused { reason } => bail!("the orchestrator refused this actor: {reason}"),
        other => bail!("unexpected answer to hello: {other:?}"),
    };
    let config = PpoConfig::from_toml(&spec.config_toml).context("the run's configuration")?;
    let task = find_task(&config.task)?;
    let (env_seed, sampling_seed) = actor_seeds(config.seed, index);
    let options = EnvOptions {
        assets: spec.assets.as_ref().map(PathBuf::from),
        seed: env_seed,
        zero_reset_noise: false,
        max_episode_len: config.max_episode_len,
        params: config.task_params,
    };
    let env = Env::new(task, &options)?;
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
    let mut collector = Collector::new(env, index, sampling_seed);
    let instance = protocol::wire::instance_id("actor");
    let mut current: Option<ReceivedWeights> = None;
    let (mut round_steps, mut seq) = (0u64, 0u64);
    let mut idle_since: Option<std::time::Instant> = None;
    tracing::info!(index, run, "actor joined");
    loop {
        // Idle for a while: make sure the run still exists (its orchestrator may be gone).
        if idle_since.is_some_and(|t| t.elapsed() > Duration::from_secs(2)) {
            if !ports.orchestrator_alive() {
                tracing::info!("the run's orchestrator is gone; exiting");
                return Ok(());
            }
            idle_since = Some(std::time::Instant::now());
        }
        if ports.termination_requested() {
            return Ok(());
        }
        match ports.latest_weights() {
            Err(why) => bail!("refusing the run's weights: {why}"),
            Ok(Some(w)) => {
                let (o, a) = (w.snapshot.layout.obs_dim, w.snapshot.layout.act_dim);
                if (o, a) != (spec.obs_dim as usize, spec.act_dim as usize) {
                    bail!(
                        "weights for obs/act dims {o}×{a}, the run's are {}×{}",
                        spec.obs_dim,
                        spec.act_dim
                    );
                }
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
        let Some(w) = &current else {
            idle_since.get_or_insert_with(std::time::Instant::now);
            if ports.wait(Duration::from_millis(200))? == Wake::Terminate {
                return Ok(());
            }
            continue;
        };
        let share = w.header.steps_per_actor;
        if share > 0 && round_steps >= share {
            // This round's share is done: sleep until new weights or a new round.
            idle_since.get_or_insert_with(std::time::Instant::now);
            if ports.wait(Duration::from_millis(500))? == Wake::Terminate {
                return Ok(());
            }
            continue;
        }
        let n = if share > 0 {
            (share - round_steps).min(config.chunk_len as u64)
        } else {
            config.chunk_len as u64
        };
        idle_since = None;
        let rollout = collector.collect(&w.snapshot, n as usize)?;
        let header = ChunkHeader {
            actor: index,
            layout_hash: w.snapshot.layout.layout_hash(),
            actor_instance: instance,
            learner_instance: w.header.learner_instance,
            policy_version: w.header.policy_version,
            seq,
            round: w.header.round,
            ..ChunkHeader::default()
        };
        ports.publish_chunk(&rollout, header)?;
        seq += 1;
        round_steps += n;
    }
}
