//! `learner --run ID`: the learner process. It gathers a round of chunks, runs the PPO update
//! (asking the orchestrator after each epoch whether to go on), checkpoints, reports the
//! iteration and publishes the next weights.
//!
//! Rounds: round r is the rollout of iteration r. With max_policy_lag = 0 every actor collects
//! `ceil(rollout_len / actors)` steps with the newest weights and waits; the batch is assembled in
//! actor-index order, so runs are deterministic. With max_policy_lag > 0 the learner releases the
//! next round as soon as a round is complete, so actors collect while it trains.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use policy::rollout::Rollout;
use protocol::PROTOCOL_VERSION;
use protocol::config::PpoConfig;
use protocol::wire::{IterationReport, Request, Response, Role, build_id};
use transport::{LearnerPorts, ReceivedChunk, TransportError, Wake};

use crate::checkpoint;
use crate::ppo::{EpochGate, EpochReport, Learner};

/// Asks the orchestrator after each epoch; an unreachable orchestrator stops the epochs.
struct RemoteGate<'a> {
    ports: &'a LearnerPorts,
    failure: Option<TransportError>,
}

impl EpochGate for RemoteGate<'_> {
    fn keep_going(&mut self, r: &EpochReport) -> bool {
        let req = Request::Epoch {
            iteration: r.iteration,
            epoch: r.epoch as u32,
            approx_kl: r.approx_kl,
            clip_frac: r.clip_frac,
        };
        match self.ports.request(&req) {
            Ok(Response::Continue(go)) => go,
            Ok(other) => {
                tracing::warn!("unexpected answer to an epoch report: {other:?}");
                true
            }
            Err(e) => {
                self.failure = Some(e);
                false
            }
        }
    }
}

/// Chunks of one round, in actor-index order, consecutive chunks of one actor process joined.
pub fn assemble(mut chunks: Vec<ReceivedChunk>) -> Vec<Rollout> {
    // Instance order: first arrival, so a restarted actor's stretch follows its predecessor's.
    let mut first_seen: BTreeMap<(u32, u64), usize> = BTreeMap::new();
    for (i, c) in chunks.iter().enumerate() {
        first_seen
            .entry((c.header.actor, c.header.actor_instance))
            .or_insert(i);
    }
    chunks.sort_by_key(|c| {
        let h = &c.header;
        (h.actor, first_seen[&(h.actor, h.actor_instance)], h.seq)
    });
    let mut streams: Vec<Rollout> = Vec::new();
    let mut last: Option<(u32, u64, u64)> = None;
    for c in chunks {
        let h = c.header;
        match (&mut streams.last_mut(), last) {
            (Some(stream), Some((a, inst, seq)))
                if a == h.actor && inst == h.actor_instance && seq + 1 == h.seq =>
            {
                stream.append(&c.rollout)
            }
            _ => streams.push(c.rollout),
        }
        last = Some((h.actor, h.actor_instance, h.seq));
    }
    streams
}

fn quota(rollout_len: usize, actors: u32) -> u64 {
    rollout_len.div_ceil(actors.max(1) as usize) as u64
}

/// Runs the learner of run `run` until the run ends. `resume`: start from the run's checkpoint.
pub fn run(run: &str, resume: bool) -> anyhow::Result<()> {
    let instance = protocol::wire::instance_id("learner");
    let ports = LearnerPorts::open(run, instance)?;
    let hello = Request::Hello {
        protocol_version: PROTOCOL_VERSION,
        build_id: build_id(),
        role: Role::Learner,
        pid: std::process::id(),
    };
    let (spec, mut actors) = match ports.request(&hello)? {
        Response::Welcome { spec, actors, .. } => (spec, actors),
        Response::Refused { reason } => bail!("the orchestrator refused this learner: {reason}"),
        other => bail!("unexpected answer to hello: {other:?}"),
    };
    let config = PpoConfig::from_toml(&spec.config_toml).context("the run's configuration")?;
    let run_dir = PathBuf::from(&spec.run_dir);
    let ckpt = checkpoint::path_in(&run_dir);
    let mut learner = if resume && ckpt.exists() {
        let l = checkpoint::load(&ckpt)?;
        tracing::info!(
            iteration = l.iteration,
            global_step = l.global_step,
            "resumed from {}",
            ckpt.display()
        );
        l
    } else {
        Learner::new(&config, spec.obs_dim as usize, spec.act_dim as usize)
    };
    let layout = learner.layout;
    let lag = config.max_policy_lag;
    let iterations = config.iterations();
    let mut round = learner.iteration;
    let mut share = quota(config.rollout_len, actors);
    ports.publish_weights(&learner.snapshot(), round, share)?;
    let mut pending: BTreeMap<u64, Vec<ReceivedChunk>> = BTreeMap::new();
    let (mut stale, mut invalid) = (0u64, 0u64);
    let mut seqs = ChunkSeqs::default();

    while learner.iteration < iterations {
        let iteration_start = Instant::now();
        // 1. Gather round `round`.
        let mut last_chunk = Instant::now();
        let mut last_alive_check = Instant::now();
        loop {
            for received in ports.receive_chunks(&layout)? {
                match received {
                    Err(why) => {
                        invalid += 1;
                        tracing::warn!("chunk refused: {why:?}");
                    }
                    Ok(c) => {
                        last_chunk = Instant::now();
                        let h = &c.header;
                        if !seqs.accept(h.actor_instance, h.seq) {
                            invalid += 1;
                            tracing::warn!(
                                actor = h.actor,
                                seq = h.seq,
                                "duplicate chunk (seq not after the last); dropped"
                            );
                            continue;
                        }
                        if h.learner_instance != instance
                            || h.policy_version + lag < learner.iteration
                            || h.round < round
                        {
                            stale += 1;
                        } else {
                            pending.entry(h.round).or_default().push(c);
                        }
                    }
                }
            }
            let have: usize = pending
                .get(&round)
                .map_or(0, |cs| cs.iter().map(|c| c.rollout.len()).sum());
            if have >= config.rollout_len {
                break;
            }
            // Chunks wake us; the timeout only paces connection refreshes for joining actors, so
            // it grows while nothing arrives (idle: < 1% of a core).
            let idle = last_chunk.elapsed();
            let timeout = if idle > Duration::from_secs(1) {
                250
            } else {
                20
            };
            if ports.wait(Duration::from_millis(timeout))? == Wake::Terminate
                || ports.termination_requested()
            {
                return shutdown(&learner, &ckpt);
            }
            ports.refresh()?;
            if idle > Duration::from_secs(2) && last_alive_check.elapsed() > Duration::from_secs(1)
            {
                last_alive_check = Instant::now();
                if !ports.orchestrator_alive() {
                    bail!(
                        "the run's orchestrator is gone; the last checkpoint is in {}",
                        run_dir.display()
                    );
                }
            }
            if last_chunk.elapsed() > Duration::from_secs(5) {
                // An actor died or gave up mid-round: ask the others for the rest.
                let contributors = pending.get(&round).map_or(0, |cs| {
                    cs.iter()
                        .map(|c| c.header.actor)
                        .collect::<std::collections::BTreeSet<_>>()
                        .len()
                });
                share += quota(config.rollout_len - have, contributors.max(1) as u32);
                tracing::warn!(
                    round,
                    have,
                    share,
                    "round stalled for 5 s; raising each actor's share"
                );
                ports.publish_weights(&learner.snapshot(), round, share)?;
                last_chunk = Instant::now();
            }
        }
        if lag > 0 {
            ports.publish_weights(&learner.snapshot(), round + 1, share)?;
        }
        let chunks = pending.remove(&round).unwrap_or_default();
        let mut per_actor: BTreeMap<u32, u64> = BTreeMap::new();
        let mut policy_lag = 0;
        for c in &chunks {
            *per_actor.entry(c.header.actor).or_default() += 1;
            policy_lag = policy_lag.max(learner.iteration.saturating_sub(c.header.policy_version));
        }
        let chunks_received = chunks.len() as u64;
        let streams = assemble(chunks);
        // Episodes in stream (actor-index) order, not arrival order: deterministic metrics.
        let returns: Vec<f64> = streams
            .iter()
            .flat_map(|s| s.episode_returns.iter().copied())
            .collect();
        let lengths: Vec<u32> = streams
            .iter()
            .flat_map(|s| s.episode_lengths.iter().copied())
            .collect();
        let steps_collected: usize = streams.iter().map(Rollout::len).sum();

        // 2. Update; the orchestrator decides after each epoch.
        let update_start = Instant::now();
        let mut gate = RemoteGate {
            ports: &ports,
            failure: None,
        };
        let stats = learner.update(&streams, &mut gate);
        if let Some(e) = gate.failure {
            return Err(e).context("asking the orchestrator after an epoch");
        }
        let update_s = update_start.elapsed().as_secs_f64();

        // 3. Checkpoint, report, next weights.
        let done = learner.iteration >= iterations;
        if done || learner.iteration % config.checkpoint_every == 0 {
            checkpoint::save(&learner, &ckpt)?;
        }
        let report = IterationReport {
            iteration: learner.iteration,
            global_step: learner.global_step,
            episode_returns: returns,
            episode_lengths: lengths,
            update: stats,
            chunks_received,
            chunks_stale: std::mem::take(&mut stale) + std::mem::take(&mut invalid),
            chunks_per_actor: per_actor.into_iter().collect(),
            policy_lag,
            steps_collected: steps_collected as u64,
            update_s,
            iteration_s: iteration_start.elapsed().as_secs_f64(),
        };
        let stop = match ports.request(&Request::Iteration(report))? {
            Response::Ack { actors: n, stop } => {
                actors = n;
                stop
            }
            other => bail!("unexpected answer to an iteration report: {other:?}"),
        };
        if done || stop {
            return finish(&ports, &learner, &ckpt);
        }
        round += 1;
        share = quota(config.rollout_len, actors);
        ports.publish_weights(&learner.snapshot(), round, share)?;
    }
    finish(&ports, &learner, &ckpt)
}

/// The last chunk seq of each actor process: a chunk is used at most once, even if a transport
/// (or a future network bridge) delivered it twice or out of order.
#[derive(Debug, Default)]
pub struct ChunkSeqs(HashMap<u64, u64>);

impl ChunkSeqs {
    /// True for a chunk whose seq comes after every earlier one of its actor process.
    pub fn accept(&mut self, actor_instance: u64, seq: u64) -> bool {
        match self.0.get(&actor_instance) {
            Some(&last) if seq <= last => false,
            _ => {
                self.0.insert(actor_instance, seq);
                true
            }
        }
    }
}

/// model.safetensors beside the checkpoint.
fn save_model(learner: &Learner, ckpt: &Path) -> anyhow::Result<()> {
    let dir = ckpt.parent().unwrap_or(Path::new("."));
    checkpoint::save_model(learner, &checkpoint::model_path_in(dir))?;
    Ok(())
}

/// The run ended: final checkpoint and model, then tell the orchestrator.
fn finish(ports: &LearnerPorts, learner: &Learner, ckpt: &Path) -> anyhow::Result<()> {
    checkpoint::save(learner, ckpt)?;
    save_model(learner, ckpt)?;
    ports.request(&Request::Finished {
        global_step: learner.global_step,
    })?;
    Ok(())
}

/// SIGINT/SIGTERM: write a final checkpoint so the run can be resumed.
fn shutdown(learner: &Learner, ckpt: &Path) -> anyhow::Result<()> {
    checkpoint::save(learner, ckpt)?;
    save_model(learner, ckpt)?;
    tracing::info!(
        iteration = learner.iteration,
        "terminated; checkpoint written"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::ChunkSeqs;

    #[test]
    fn a_chunk_seq_is_accepted_once_per_actor_process() {
        let mut seqs = ChunkSeqs::default();
        assert!(seqs.accept(7, 0));
        assert!(seqs.accept(7, 1));
        assert!(!seqs.accept(7, 1), "the same chunk again");
        assert!(!seqs.accept(7, 0), "an older chunk");
        assert!(
            seqs.accept(8, 0),
            "another actor process (a restart) starts over"
        );
        assert!(seqs.accept(7, 5), "gaps are fine: chunks of other rounds");
    }
}
