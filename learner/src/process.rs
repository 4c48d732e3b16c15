//! `learner --run ID`: the learner process. It joins the run (Hello with the run token), gathers
//! a round of chunks, runs the PPO update (asking the orchestrator after each epoch whether to go
//! on), checkpoints, reports the iteration and publishes the next weights.
//!
//! Rounds: round r is the rollout of iteration r. With max_policy_lag = 0 every actor collects
//! `ceil(rollout_len / actors)` steps with the newest weights and waits; the batch is assembled in
//! actor-index order and cut to exactly rollout_len steps, so runs are deterministic. With
//! max_policy_lag > 0 the learner releases the next round as soon as a round is complete, so
//! actors collect while it trains: with `pipelined` they collect all of it with that version (round
//! k with version k − 1, deterministic), otherwise they take the newer weights published after the
//! update mid-round.
//!
//! Chunks are admitted only from live members (the orchestrator's membership, refreshed by this
//! learner's heartbeats) and only for a round the learner can use; everything else is counted as
//! stale or invalid. When a member is evicted mid-round its share goes to the others at once.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use policy::normalizer::ObsStats;
use policy::rollout::{AsStream, Stream};
use protocol::config::PpoConfig;
use protocol::run_dir::RunDir;
use protocol::wire::{ActorTime, IterationReport, Member, Request, Response, Role};
use transport::{
    Beat, ChunkRules, ClientPorts, Control, LearnerLink, LearnerPorts, ReceivedChunk, Side,
    TransportError, Wake,
};

use crate::checkpoint;
use crate::ppo::{Behaviour, EpochGate, EpochReport, Learner, UpdateStats};

/// Why the epochs stopped other than by the orchestrator's decision.
enum GateFailure {
    Terminated,
    Evicted(String),
    Transport(TransportError),
}

/// Asks the orchestrator after each epoch whether to go on, when the run has a KL limit (the
/// decision is the orchestrator's); without one (max_kl_divergence = inf) there is nothing to
/// decide, and the epochs only keep the lease with a heartbeat now and then. A termination
/// signal or an unreachable orchestrator stops the epochs.
struct RemoteGate<'a, L: LearnerLink> {
    link: &'a L,
    instance: u64,
    timeout: Duration,
    /// Whether the run has a KL limit.
    ask: bool,
    beat_every: Duration,
    last_sign: Instant,
    failure: Option<GateFailure>,
}

impl<L: LearnerLink> EpochGate for RemoteGate<'_, L> {
    fn keep_going(&mut self, r: &EpochReport) -> bool {
        if self.link.termination_requested() {
            self.failure = Some(GateFailure::Terminated);
            return false;
        }
        // A NaN KL is the orchestrator's to judge even without a limit (it stops the epochs).
        if !self.ask && !r.approx_kl.is_nan() {
            if self.last_sign.elapsed() < self.beat_every {
                return true;
            }
            self.last_sign = Instant::now();
            return match self.link.heartbeat(self.instance, self.timeout) {
                Ok(Beat::Lease { .. }) => true,
                Ok(Beat::Evicted(reason)) => {
                    self.failure = Some(GateFailure::Evicted(reason));
                    false
                }
                Err(e) => {
                    self.failure = Some(GateFailure::Transport(e));
                    false
                }
            };
        }
        let req = Request::Epoch {
            instance: self.instance,
            iteration: r.iteration,
            epoch: r.epoch as u32,
            approx_kl: r.approx_kl,
            clip_frac: r.clip_frac,
        };
        match self.link.request(&req, self.timeout) {
            Ok(Response::Continue(go)) => go,
            Ok(Response::Evicted { reason }) => {
                self.failure = Some(GateFailure::Evicted(reason));
                false
            }
            Ok(other) => {
                tracing::warn!("unexpected answer to an epoch report: {other:?}");
                true
            }
            Err(e) => {
                self.failure = Some(GateFailure::Transport(e));
                false
            }
        }
    }
}

/// One environment stream of a round: consecutive chunks of one actor process and policy
/// version, read in place; the last one cut to `last_len` steps when the round was trimmed.
#[derive(Debug)]
pub struct StreamChunks {
    chunks: Vec<ReceivedChunk>,
    last_len: usize,
}

impl StreamChunks {
    fn new(first: ReceivedChunk) -> StreamChunks {
        StreamChunks {
            last_len: first.len(),
            chunks: vec![first],
        }
    }

    fn push(&mut self, c: ReceivedChunk) {
        self.last_len = c.len();
        self.chunks.push(c);
    }

    pub fn len(&self) -> usize {
        let whole = &self.chunks[..self.chunks.len() - 1];
        whole.iter().map(ReceivedChunk::len).sum::<usize>() + self.last_len
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn policy_version(&self) -> u64 {
        self.chunks[0].header.policy_version
    }

    /// Return and length of each episode that finished inside the kept steps, in step order.
    pub fn episodes(&self) -> impl Iterator<Item = (f64, u32)> + '_ {
        let last = self.chunks.len() - 1;
        self.chunks.iter().enumerate().flat_map(move |(i, c)| {
            let kept = if i == last {
                c.steps().ends_before(self.last_len)
            } else {
                c.header.episodes as usize
            };
            c.episodes().take(kept)
        })
    }

    /// Keeps the first `len` steps (no-op when it has no more).
    fn truncate(&mut self, len: usize) {
        let mut left = len;
        let mut kept = 0;
        for c in &self.chunks {
            if left == 0 {
                break;
            }
            kept += 1;
            self.last_len = c.len().min(left);
            left -= self.last_len;
        }
        self.chunks.truncate(kept);
    }
}

impl AsStream for StreamChunks {
    fn stream(&self) -> Stream<'_> {
        let last = self.chunks.len() - 1;
        Stream {
            actor: self.chunks[0].stream,
            parts: self
                .chunks
                .iter()
                .enumerate()
                .map(|(i, c)| {
                    let steps = c.steps();
                    if i == last {
                        steps.prefix(self.last_len)
                    } else {
                        steps
                    }
                })
                .collect(),
        }
    }
}

/// Chunks of one round, in actor-index order, consecutive chunks of one actor process joined.
pub fn assemble(mut chunks: Vec<ReceivedChunk>) -> Vec<StreamChunks> {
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
    let mut streams: Vec<StreamChunks> = Vec::new();
    let mut last: Option<(u32, u64, u64)> = None;
    for c in chunks {
        let h = c.header;
        match (&mut streams.last_mut(), last) {
            // One stream is one policy version (with max_policy_lag > 0 an actor may switch
            // versions mid-round), so each is normalized with its own snapshot's statistics.
            (Some(stream), Some((a, inst, seq)))
                if a == h.actor
                    && inst == h.actor_instance
                    && seq + 1 == h.seq
                    && stream.policy_version() == h.policy_version =>
            {
                stream.push(c)
            }
            _ => streams.push(StreamChunks::new(c)),
        }
        last = Some((h.actor, h.actor_instance, h.seq));
    }
    streams
}

/// Cuts streams (in order) to exactly `len` steps in all: the tail past it is dropped, so every
/// iteration trains on rollout_len samples whatever the actor count.
pub fn trim(mut streams: Vec<StreamChunks>, len: usize) -> Vec<StreamChunks> {
    let mut left = len;
    streams.retain_mut(|s| {
        if left == 0 {
            return false;
        }
        s.truncate(left);
        left -= s.len();
        true
    });
    streams
}

/// The run's task hash from its task/manifest.json (which `up` writes before the learner starts).
fn task_hash(run_dir: &Path) -> Option<String> {
    let path = RunDir::new(run_dir).task_manifest();
    let text = std::fs::read_to_string(&path).ok()?;
    match protocol::task_bundle::TaskManifest::from_json(&text) {
        Ok(m) => Some(m.hash),
        Err(e) => {
            tracing::warn!(
                "{} is damaged ({e}); models will not record the task",
                path.display()
            );
            None
        }
    }
}

/// Whether the actor state file at `path` holds the state of round `round`, which the resumed
/// run's actor of that index continues (its rounds' numbers alone are read here).
fn kept_round(path: &Path, round: u64) -> bool {
    let Ok(text) = std::fs::read_to_string(path) else {
        return false;
    };
    serde_json::from_str::<Vec<(u64, serde::de::IgnoredAny)>>(&text)
        .is_ok_and(|rounds| rounds.iter().any(|(r, _)| *r == round))
}

fn quota(rollout_len: usize, actors: usize) -> u64 {
    rollout_len.div_ceil(actors.max(1)) as u64
}

/// Runs the learner of run `run` until the run ends. `resume`: start from the run's checkpoint.
pub fn run(run: &str, resume: bool, token_file: Option<&Path>) -> anyhow::Result<()> {
    let control = ClientPorts::open(run, Side::Learner)?;
    let token = protocol::token::find(token_file, run).map_err(anyhow::Error::msg)?;
    let instance = protocol::wire::instance_id("learner");
    let hello = Request::hello(token, Role::Learner, instance, None);
    let (spec, actors, generation) = match control.request(&hello, transport::CONTROL_TIMEOUT)? {
        Response::Welcome {
            spec,
            actors,
            generation,
            ..
        } => (spec, actors, generation),
        Response::Refused { reason } => bail!("the orchestrator refused this learner: {reason}"),
        other => bail!("unexpected answer to hello: {other:?}"),
    };
    let config = PpoConfig::from_toml(&spec.config_toml).context("the run's configuration")?;
    let run_dir = PathBuf::from(&spec.run_dir);
    let ckpt = RunDir::new(&run_dir).checkpoint();
    let learner = if resume && ckpt.exists() {
        let mut l = checkpoint::load(&ckpt)?;
        tracing::info!(
            iteration = l.iteration,
            global_step = l.global_step,
            "resumed from {}",
            ckpt.display()
        );
        if l.config.total_timesteps != config.total_timesteps {
            tracing::info!(
                "total_timesteps {} → {}: the lr and std schedules are re-planned over {} iterations",
                l.config.total_timesteps,
                config.total_timesteps,
                config.iterations()
            );
            l.replan(config.total_timesteps);
        }
        if generation == 0 {
            // `up --resume`: every actor is a new process; its episodes are new ones unless it
            // continues those its index kept at the checkpoint's round (actor::process::Kept).
            let files = RunDir::new(&run_dir);
            let round = l.iteration;
            l.reward_scaler
                .reset_streams_but(|stream| kept_round(&files.actor_state(stream), round));
        }
        l
    } else {
        Learner::new(&config, spec.obs_dim as usize, spec.act_dim as usize)
    };
    let mut learner = learner;
    learner.task_hash = task_hash(&run_dir);
    tracing::info!(
        "the update runs on {} thread(s) ({:?}, learner_threads = {})",
        learner.threads.count(learner.config.minibatch_size()),
        learner.threads,
        learner.config.learner_threads
    );
    // Data ports only once welcomed: a refused learner never touches a topic.
    let ports = LearnerPorts::join(control, instance)?;
    serve(
        &ports,
        instance,
        &config,
        learner,
        actors,
        &checkpoint::Writer::new(&ckpt),
    )
}

/// How one gathering of a round ended.
enum Gathered {
    Round(Vec<ReceivedChunk>),
    /// The orchestrator says the run is stopping.
    Stop,
    /// SIGINT/SIGTERM.
    Terminate,
}

/// The learner's loop over any transport: gather a round, update, report (and checkpoint).
fn serve(
    link: &impl LearnerLink,
    instance: u64,
    config: &PpoConfig,
    mut learner: Learner,
    actors: u32,
    ckpt: &checkpoint::Writer,
) -> anyhow::Result<()> {
    let iterations = config.iterations();
    let mut gather = Gather::new(config, instance, &learner, actors as usize);
    let mut published = Published::default();
    published.publish(link, &learner, gather.round, gather.share)?;
    let mut keys = StreamKeys::default();
    while learner.iteration < iterations {
        let iteration_start = Instant::now();
        // 1. Gather round `round`.
        let chunks = match gather.round(link, &learner) {
            Ok(Gathered::Round(chunks)) => chunks,
            Ok(Gathered::Stop) => return finish(link, instance, &learner, ckpt),
            Ok(Gathered::Terminate) => return shutdown(&learner, ckpt),
            Err(e) if e.downcast_ref::<Evicted>().is_some() => return Err(e),
            Err(e) => {
                shutdown(&learner, ckpt)?;
                return Err(e);
            }
        };
        if config.max_policy_lag > 0 {
            published.publish(link, &learner, gather.round + 1, gather.share)?;
        }
        let round = Round::of(chunks, &mut keys, &published, &learner);

        // 2. Update; the orchestrator decides after each epoch.
        let update_start = Instant::now();
        let Some(stats) = update(link, instance, &mut learner, &round, ckpt)? else {
            return Ok(());
        };
        let update_s = update_start.elapsed().as_secs_f64();
        for &key in &round.replaced {
            learner.reward_scaler.reset_stream(key);
        }

        // 3. Checkpoint, report, next weights.
        let done = learner.iteration >= iterations;
        if done || learner.iteration.is_multiple_of(config.checkpoint_every) {
            ckpt.submit(&learner)?;
        }
        checkpoint::save_policies_if_due(&learner, run_dir_of(ckpt));
        let report = round.report(&learner, &mut gather, stats, update_s, iteration_start);
        let stop = match link.request(&Request::Iteration { instance, report }, config.lease()) {
            Ok(Response::Ack { actors: n, stop }) => {
                gather.next_round(n as usize);
                stop
            }
            Ok(Response::Evicted { reason }) => bail!(Evicted(reason)),
            Ok(other) => bail!("unexpected answer to an iteration report: {other:?}"),
            Err(e) => {
                shutdown(&learner, ckpt)?;
                return Err(e).context("reporting an iteration");
            }
        };
        if done || stop {
            return finish(link, instance, &learner, ckpt);
        }
        // Pipelined: the round the actors collect now was released with the version before this
        // update, and stays so; otherwise the new weights go out (mid-round with a lag > 0).
        if !config.pipelined {
            published.publish(link, &learner, gather.round, gather.share)?;
        }
    }
    finish(link, instance, &learner, ckpt)
}

/// One gathered round, assembled into streams, with the figures its report needs.
struct Round {
    streams: Vec<StreamChunks>,
    behaviour: Vec<Behaviour>,
    /// Streams whose actor was replaced: their reward scaling restarts after the update.
    replaced: Vec<u32>,
    returns: Vec<f64>,
    lengths: Vec<u32>,
    per_actor: BTreeMap<u32, u64>,
    policy_lag: u64,
    actor_time: ActorTime,
    chunks_received: u64,
    steps_collected: u64,
}

impl Round {
    fn of(
        mut chunks: Vec<ReceivedChunk>,
        keys: &mut StreamKeys,
        published: &Published,
        learner: &Learner,
    ) -> Round {
        let mut per_actor: BTreeMap<u32, u64> = BTreeMap::new();
        let mut policy_lag = 0;
        let mut actor_time = ActorTime::default();
        for c in &chunks {
            actor_time.add(&c.header);
            *per_actor.entry(c.header.actor).or_default() += 1;
            policy_lag = policy_lag.max(learner.iteration.saturating_sub(c.header.policy_version));
        }
        let chunks_received = chunks.len() as u64;
        let steps_collected = chunks.iter().map(ReceivedChunk::len).sum::<usize>() as u64;
        let replaced = keys.assign(&mut chunks);
        let streams = trim(assemble(chunks), learner.config.rollout_len);
        let behaviour = streams
            .iter()
            .map(|s| {
                let version = s.policy_version();
                Behaviour {
                    version,
                    obs: published.stats(version, learner),
                }
            })
            .collect();
        // Episodes in stream (actor-index) order, not arrival order: deterministic metrics.
        let (returns, lengths) = streams.iter().flat_map(StreamChunks::episodes).unzip();
        Round {
            streams,
            behaviour,
            replaced,
            returns,
            lengths,
            per_actor,
            policy_lag,
            actor_time,
            chunks_received,
            steps_collected,
        }
    }

    fn report(
        self,
        learner: &Learner,
        gather: &mut Gather,
        update: UpdateStats,
        update_s: f64,
        iteration_start: Instant,
    ) -> IterationReport {
        let (chunks_stale, chunks_invalid) = gather.take_counts();
        IterationReport {
            iteration: learner.iteration,
            global_step: learner.global_step,
            episode_returns: self.returns,
            episode_lengths: self.lengths,
            update,
            chunks_received: self.chunks_received,
            chunks_stale,
            chunks_invalid,
            chunks_per_actor: self.per_actor.into_iter().collect(),
            policy_lag: self.policy_lag,
            steps_collected: self.steps_collected,
            update_s,
            iteration_s: iteration_start.elapsed().as_secs_f64(),
            actor_time: self.actor_time,
        }
    }
}

/// One update of `learner` on `round`, asking the orchestrator after each epoch. `None`: a signal
/// came mid-update, which discards it (the checkpoint written is of the last completed iteration).
fn update(
    link: &impl LearnerLink,
    instance: u64,
    learner: &mut Learner,
    round: &Round,
    ckpt: &checkpoint::Writer,
) -> anyhow::Result<Option<UpdateStats>> {
    let before = learner.clone();
    let config = &before.config;
    let mut gate = RemoteGate {
        link,
        instance,
        timeout: config.lease(),
        ask: config.max_kl_divergence.is_finite(),
        beat_every: config.heartbeat_every(),
        last_sign: Instant::now(),
        failure: None,
    };
    let stats = learner.update_with(&round.streams, &round.behaviour, &mut gate);
    match gate.failure {
        None => Ok(Some(stats)),
        Some(GateFailure::Terminated) => shutdown(&before, ckpt).map(|()| None),
        Some(GateFailure::Evicted(reason)) => bail!(Evicted(reason)),
        Some(GateFailure::Transport(e)) => {
            shutdown(&before, ckpt)?;
            Err(e).context("asking the orchestrator after an epoch")
        }
    }
}

/// The observation statistics of the snapshots this learner published, by policy version: a
/// stale rollout (max_policy_lag > 0) is normalized with the statistics it was collected with.
#[derive(Default)]
struct Published(BTreeMap<u64, ObsStats>);

impl Published {
    fn publish(
        &mut self,
        link: &impl LearnerLink,
        learner: &Learner,
        round: u64,
        share: u64,
    ) -> anyhow::Result<()> {
        let snapshot = learner.snapshot();
        self.0.insert(snapshot.version, snapshot.obs.clone());
        // Versions older than the lag allows are never used again.
        let oldest = snapshot
            .version
            .saturating_sub(learner.config.max_policy_lag + 1);
        self.0.retain(|&v, _| v >= oldest);
        link.publish_weights(&snapshot, round, share)?;
        Ok(())
    }

    fn stats(&self, version: u64, learner: &Learner) -> ObsStats {
        self.0.get(&version).cloned().unwrap_or_else(|| {
            tracing::warn!("no statistics of policy version {version}; using the current ones");
            learner.snapshot().obs
        })
    }
}

/// Reward scaling's stream of each actor process. The first process of an index keeps the index
/// as its stream (so a fault-free run is what it always was); one that takes an index over
/// (a restart) gets a stream of its own, and its predecessor's accumulator is dropped after the
/// update that last used it (its chunks after eviction are refused, so it never comes back).
#[derive(Default)]
struct StreamKeys {
    by_instance: HashMap<u64, u32>,
    holder: HashMap<u32, u64>,
    next: u32,
}

impl StreamKeys {
    /// Sets each chunk's stream; returns the streams replaced, to be forgotten after the update.
    fn assign(&mut self, chunks: &mut [ReceivedChunk]) -> Vec<u32> {
        let mut replaced = Vec::new();
        for c in chunks.iter_mut() {
            let (index, instance) = (c.header.actor, c.header.actor_instance);
            let key = match self.by_instance.get(&instance) {
                Some(&key) => key,
                None => {
                    let key = match self.holder.insert(index, instance) {
                        None => index,
                        Some(old) => {
                            replaced.extend(self.by_instance.get(&old).copied());
                            self.next += 1;
                            (1 << 31) + self.next
                        }
                    };
                    self.by_instance.insert(instance, key);
                    key
                }
            };
            c.stream = key;
        }
        replaced
    }
}

/// This learner is no longer the run's: it stops without writing anything.
#[derive(Debug, thiserror::Error)]
#[error("this learner was evicted from the run ({0}); it wrote nothing")]
struct Evicted(String);

/// One round's gathering: what is pending, who may send, and each actor's share.
struct Gather {
    rules: ChunkRules,
    rollout_len: usize,
    lag: u64,
    instance: u64,
    lease: Duration,
    beat_every: Duration,
    /// The round being gathered, and the steps each actor collects for it.
    round: u64,
    share: u64,
    pending: BTreeMap<u64, Vec<ReceivedChunk>>,
    seqs: ChunkSeqs,
    /// Live actors by instance, as of the last heartbeat.
    members: HashMap<u64, u32>,
    /// A member left since the shares were last balanced.
    members_changed: bool,
    last_beat: Instant,
    stale: u64,
    invalid: u64,
}

impl Gather {
    fn new(config: &PpoConfig, instance: u64, learner: &Learner, actors: usize) -> Gather {
        Gather {
            rules: ChunkRules {
                layout: learner.layout,
                max_steps: config.chunk_len,
            },
            rollout_len: config.rollout_len,
            lag: config.max_policy_lag,
            instance,
            lease: config.lease(),
            beat_every: config.heartbeat_every(),
            round: learner.iteration,
            share: quota(config.rollout_len, actors),
            pending: BTreeMap::new(),
            seqs: ChunkSeqs::default(),
            members: HashMap::new(),
            members_changed: false,
            last_beat: Instant::now(),
            stale: 0,
            invalid: 0,
        }
    }

    fn next_round(&mut self, actors: usize) {
        self.round += 1;
        self.share = quota(self.rollout_len, actors);
        let round = self.round;
        // Rounds before this one can never be used.
        self.pending.retain(|&r, chunks| {
            if r < round {
                self.stale += chunks.len() as u64;
            }
            r >= round
        });
    }

    /// (stale, invalid) since the last call.
    fn take_counts(&mut self) -> (u64, u64) {
        (
            std::mem::take(&mut self.stale),
            std::mem::take(&mut self.invalid),
        )
    }

    fn have(&self) -> usize {
        self.pending
            .get(&self.round)
            .map_or(0, |cs| cs.iter().map(ReceivedChunk::len).sum())
    }

    /// Gathers until round `round` holds rollout_len steps.
    fn round(&mut self, link: &impl LearnerLink, learner: &Learner) -> anyhow::Result<Gathered> {
        let mut last_chunk = Instant::now();
        loop {
            let received = link.receive_chunks(&self.rules)?;
            if !received.is_empty() {
                last_chunk = Instant::now();
            }
            let mut refreshed = false;
            for chunk in received {
                match chunk {
                    Err(why) => {
                        self.invalid += 1;
                        tracing::warn!("chunk refused: {why}");
                    }
                    Ok(c) => {
                        if !self.members.contains_key(&c.header.actor_instance) && !refreshed {
                            // A newcomer: the orchestrator welcomed it before it got weights.
                            refreshed = true;
                            if let Some(g) = self.beat(link)? {
                                return Ok(g);
                            }
                        }
                        self.admit(c, learner);
                    }
                }
            }
            if self.have() >= self.rollout_len {
                return Ok(Gathered::Round(
                    self.pending.remove(&self.round).unwrap_or_default(),
                ));
            }
            // Chunks wake us; the timeout only paces heartbeats and connection refreshes for
            // joining actors, so it grows while nothing arrives (idle: < 1% of a core).
            let idle = last_chunk.elapsed();
            let timeout = if idle > Duration::from_secs(1) {
                Duration::from_millis(250)
            } else {
                Duration::from_millis(20)
            };
            if link.wait(timeout)? == Wake::Terminate || link.termination_requested() {
                return Ok(Gathered::Terminate);
            }
            link.refresh()?;
            if self.last_beat.elapsed() >= self.beat_every
                && let Some(g) = self.beat(link)?
            {
                return Ok(g);
            }
            if last_chunk.elapsed() > self.lease {
                // No chunk for a whole lease though every member renewed its own: ask them all
                // for the rest. A lease, not less: raising shares changes what the round holds,
                // so on a busy machine it must take as long as an eviction would (lease_s).
                let have = self.have();
                self.share += quota(self.rollout_len - have, self.members.len());
                tracing::warn!(
                    round = self.round,
                    have,
                    share = self.share,
                    "round stalled for a lease ({:.1} s); raising each actor's share",
                    self.lease.as_secs_f64()
                );
                link.publish_weights(&learner.snapshot(), self.round, self.share)?;
                last_chunk = Instant::now();
            }
            if self.members_changed {
                self.members_changed = false;
                self.rebalance(link, learner)?;
            }
        }
    }

    /// A heartbeat: renews this learner's lease and refreshes the live members.
    fn beat(&mut self, link: &impl LearnerLink) -> anyhow::Result<Option<Gathered>> {
        self.last_beat = Instant::now();
        match link.heartbeat(self.instance, self.lease) {
            Ok(Beat::Lease { members, stop }) => {
                let live: HashMap<u64, u32> = members
                    .iter()
                    .map(|&Member { index, instance }| (instance, index))
                    .collect();
                if self.members.keys().any(|k| !live.contains_key(k)) {
                    self.members_changed = true;
                }
                self.members = live;
                Ok(stop.then_some(Gathered::Stop))
            }
            Ok(Beat::Evicted(reason)) => Err(Evicted(reason).into()),
            Err(e) => Err(anyhow::Error::new(e).context("the orchestrator is unreachable")),
        }
    }

    /// Takes a chunk that passed the codec's checks into its round, or counts it: invalid when
    /// it repeats an earlier one, comes from no live member or is for a round not yet released;
    /// stale when it is for another learner or an older round or policy.
    fn admit(&mut self, c: ReceivedChunk, learner: &Learner) {
        let h = c.header;
        if !self.seqs.accept(h.actor_instance, h.seq) {
            self.invalid += 1;
            tracing::warn!(
                actor = h.actor,
                seq = h.seq,
                "duplicate chunk (seq not after the last); refused"
            );
            return;
        }
        if self.members.get(&h.actor_instance) != Some(&h.actor) {
            self.invalid += 1;
            tracing::warn!(
                "a chunk from actor {} instance {:016x}, which is no live member; refused",
                h.actor,
                h.actor_instance
            );
            return;
        }
        if h.learner_instance != self.instance
            || h.policy_version + self.lag < learner.iteration
            || h.round < self.round
        {
            self.stale += 1;
            return;
        }
        let newest = self.round + u64::from(self.lag > 0);
        if h.round > newest {
            self.invalid += 1;
            tracing::warn!(
                "a chunk for round {} while gathering round {}; refused",
                h.round,
                self.round
            );
            return;
        }
        self.pending.entry(h.round).or_default().push(c);
    }

    /// A member left mid-round: raise every live actor's share so that, with what is pending,
    /// the round fills.
    fn rebalance(&mut self, link: &impl LearnerLink, learner: &Learner) -> anyhow::Result<()> {
        let mut contributed: HashMap<u64, u64> = HashMap::new();
        for c in self.pending.get(&self.round).into_iter().flatten() {
            *contributed.entry(c.header.actor_instance).or_default() += c.len() as u64;
        }
        let have = self.have();
        let coming: u64 = self
            .members
            .keys()
            .map(|i| {
                self.share
                    .saturating_sub(contributed.get(i).copied().unwrap_or(0))
            })
            .sum();
        let expected = have + coming as usize;
        if expected >= self.rollout_len || self.members.is_empty() {
            return Ok(());
        }
        self.share += quota(self.rollout_len - expected, self.members.len());
        tracing::warn!(
            round = self.round,
            have,
            share = self.share,
            "an actor left mid-round; its share goes to the {} live ones",
            self.members.len()
        );
        link.publish_weights(&learner.snapshot(), self.round, self.share)?;
        Ok(())
    }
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

/// The run directory: the checkpoint's folder.
fn run_dir_of(ckpt: &checkpoint::Writer) -> &Path {
    ckpt.path().parent().unwrap_or(Path::new("."))
}

/// model.safetensors and model.onnx beside the checkpoint.
fn save_model(learner: &Learner, ckpt: &checkpoint::Writer) -> anyhow::Result<()> {
    checkpoint::save_run_model(learner, run_dir_of(ckpt))?;
    Ok(())
}

/// The run ended (or was told to stop): final checkpoint and model, then tell the orchestrator.
fn finish(
    link: &impl LearnerLink,
    instance: u64,
    learner: &Learner,
    ckpt: &checkpoint::Writer,
) -> anyhow::Result<()> {
    ckpt.save(learner)?;
    save_model(learner, ckpt)?;
    let req = Request::Finished {
        instance,
        global_step: learner.global_step,
    };
    let timeout = learner.config.lease();
    if let Err(e) = link.request(&req, timeout) {
        tracing::warn!("could not tell the orchestrator the run is finished: {e}");
    }
    Ok(())
}

/// SIGINT/SIGTERM or a lost orchestrator: write `learner` (the last completed iteration) so the
/// run can be resumed.
fn shutdown(learner: &Learner, ckpt: &checkpoint::Writer) -> anyhow::Result<()> {
    ckpt.save(learner)?;
    save_model(learner, ckpt)?;
    tracing::info!(
        iteration = learner.iteration,
        "stopped; checkpoint and model written"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{ChunkSeqs, Gather, trim};
    use crate::ppo::Learner;
    use policy::rollout::{AsStream, Rollout};
    use protocol::config::PpoConfig;
    use protocol::wire::ChunkHeader;
    use transport::ReceivedChunk;

    fn chunk(actor: u32, instance: u64, seq: u64, round: u64) -> ReceivedChunk {
        let header = ChunkHeader {
            actor,
            actor_instance: instance,
            learner_instance: 99,
            policy_version: round,
            seq,
            round,
            ..ChunkHeader::default()
        };
        ReceivedChunk::of_rollout(&stream(actor, 8), header)
    }

    #[test]
    fn chunks_are_admitted_only_from_live_members_and_for_a_usable_round() {
        for lag in [0, 1] {
            let config = PpoConfig {
                max_policy_lag: lag,
                ..PpoConfig::default()
            };
            let mut learner = Learner::new(&config, 1, 1);
            learner.iteration = 3;
            let mut g = Gather::new(&config, 99, &learner, 2);
            g.members.insert(10, 0);
            g.members.insert(11, 1);
            g.admit(chunk(0, 10, 0, 3), &learner);
            assert_eq!(g.have(), 8, "a member's chunk of this round");
            g.admit(chunk(0, 10, 0, 3), &learner);
            assert_eq!((g.have(), g.invalid), (8, 1), "the same seq twice");
            g.admit(chunk(2, 12, 0, 3), &learner);
            g.admit(chunk(0, 11, 1, 3), &learner);
            assert_eq!(
                g.invalid, 3,
                "no member, and a member's instance under another index"
            );
            g.admit(chunk(1, 11, 2, 2), &learner);
            assert_eq!(g.stale, 1, "an older round");
            let mut other = chunk(1, 11, 3, 3);
            other.header.learner_instance = 98;
            g.admit(other, &learner);
            assert_eq!(g.stale, 2, "another learner's weights");
            g.admit(chunk(1, 11, 4, 4), &learner);
            g.admit(chunk(1, 11, 5, 5), &learner);
            let next = g.pending.get(&4).map_or(0, Vec::len);
            if lag == 0 {
                assert_eq!((g.invalid, next), (5, 0), "no round after this one is out");
            } else {
                assert_eq!(
                    (g.invalid, next),
                    (4, 1),
                    "the next round is out; the one after not"
                );
            }
            g.next_round(2);
            assert!(
                g.pending.keys().all(|&r| r >= 4),
                "older rounds are dropped"
            );
        }
    }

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

    fn stream(actor: u32, len: usize) -> Rollout {
        let mut r = Rollout::new(actor, 0, 1, 1);
        for t in 0..len {
            r.obs.push(t as f32);
            r.actions.push(0.0);
            r.log_probs.push(0.0);
            r.rewards.push(1.0);
            r.terminated.push(false);
            r.truncated.push(false);
        }
        r.next_obs = vec![len as f32];
        r
    }

    #[test]
    fn a_process_that_takes_an_index_over_gets_a_reward_stream_of_its_own() {
        let mut keys = super::StreamKeys::default();
        let mut round = vec![chunk(0, 10, 0, 0), chunk(1, 11, 0, 0), chunk(0, 10, 1, 0)];
        assert!(keys.assign(&mut round).is_empty());
        let streams: Vec<u32> = round.iter().map(|c| c.stream).collect();
        assert_eq!(streams, vec![0, 1, 0], "first processes keep their index");
        // Actor 0 was restarted: its old instance's last chunk, then the new one's.
        let mut round = vec![chunk(0, 10, 2, 1), chunk(0, 12, 0, 1), chunk(1, 11, 1, 1)];
        assert_eq!(
            keys.assign(&mut round),
            vec![0],
            "the old stream is forgotten after"
        );
        let new_key = round[1].stream;
        assert!(new_key != 0 && new_key != 1);
        assert_eq!((round[0].stream, round[2].stream), (0, 1));
        let mut again = vec![chunk(0, 12, 1, 2)];
        assert!(keys.assign(&mut again).is_empty());
        assert_eq!(again[0].stream, new_key);
    }

    /// `len` steps of actor `actor` from step `from` on: obs = [t], a truncation every 7th step
    /// and a termination every 11th, each ending an episode.
    fn steps(actor: u32, from: usize, len: usize) -> Rollout {
        let mut r = Rollout::new(actor, 0, 1, 1);
        for t in from..from + len {
            let (terminated, truncated) = (t % 11 == 10, t % 7 == 6 && t % 11 != 10);
            r.obs.push(t as f32);
            r.actions.push(-(t as f32));
            r.log_probs.push(0.25);
            r.rewards.push(t as f32 * 0.5);
            r.terminated.push(terminated);
            r.truncated.push(truncated);
            if truncated {
                r.final_obs.push(1000.0 + t as f32);
            }
            if terminated || truncated {
                r.episode_returns.push(t as f64);
                r.episode_lengths.push(t as u32 + 1);
            }
        }
        r.next_obs = vec![(from + len) as f32];
        r
    }

    /// What the learner trains on from `s`, owned (the reference's form).
    fn owned(s: &super::StreamChunks) -> Rollout {
        let view = s.stream();
        let mut r = Rollout::new(view.actor, s.policy_version(), 1, 1);
        for p in &view.parts {
            r.obs.extend_from_slice(p.obs);
            r.actions.extend_from_slice(p.actions);
            r.log_probs.extend_from_slice(p.log_probs);
            r.rewards.extend_from_slice(p.rewards);
            r.terminated.extend(p.terminated.to_vec());
            r.truncated.extend(p.truncated.to_vec());
            r.final_obs.extend_from_slice(p.final_obs);
            r.next_obs = p.next_obs.to_vec();
        }
        (r.episode_returns, r.episode_lengths) = s.episodes().unzip();
        r
    }

    /// The reference join: `next`, which continues `r`, appended to it, owned.
    fn append(r: &mut Rollout, next: &Rollout) {
        r.obs.extend_from_slice(&next.obs);
        r.actions.extend_from_slice(&next.actions);
        r.log_probs.extend_from_slice(&next.log_probs);
        r.rewards.extend_from_slice(&next.rewards);
        r.terminated.extend_from_slice(&next.terminated);
        r.truncated.extend_from_slice(&next.truncated);
        r.final_obs.extend_from_slice(&next.final_obs);
        r.next_obs.clone_from(&next.next_obs);
        r.episode_returns.extend_from_slice(&next.episode_returns);
        r.episode_lengths.extend_from_slice(&next.episode_lengths);
        r.policy_version = r.policy_version.min(next.policy_version);
    }

    /// The reference cut: the first `len` steps of `r`, owned; the bootstrap of the cut is the
    /// observation before step `len`, and only the final observations and episodes of the kept
    /// steps stay.
    fn truncate(r: &mut Rollout, len: usize) {
        if len >= r.len() {
            return;
        }
        let (o, a) = (r.obs_dim, r.act_dim);
        r.next_obs = r.obs[len * o..(len + 1) * o].to_vec();
        r.obs.truncate(len * o);
        r.actions.truncate(len * a);
        r.log_probs.truncate(len);
        r.rewards.truncate(len);
        r.terminated.truncate(len);
        r.truncated.truncate(len);
        let truncations = r.truncated.iter().filter(|&&t| t).count();
        r.final_obs.truncate(truncations * o);
        let ends = (0..len)
            .filter(|&t| r.terminated[t] || r.truncated[t])
            .count();
        r.episode_returns.truncate(ends);
        r.episode_lengths.truncate(ends);
    }

    /// Chunks of `lens` steps per actor (in seq order, shuffled across actors as arrival would),
    /// and each actor's whole stretch joined by [`append`], the reference.
    fn round_of(lens: &[&[usize]]) -> (Vec<ReceivedChunk>, Vec<Rollout>) {
        let (mut chunks, mut whole) = (Vec::new(), Vec::new());
        for (actor, lens) in lens.iter().enumerate() {
            let actor = actor as u32;
            let mut stretch = Rollout::new(actor, 0, 1, 1);
            let mut from = 0;
            for (seq, &len) in lens.iter().enumerate() {
                let piece = steps(actor, from, len);
                append(&mut stretch, &piece);
                let header = ChunkHeader {
                    actor,
                    actor_instance: 10 + actor as u64,
                    seq: seq as u64,
                    ..ChunkHeader::default()
                };
                chunks.push(ReceivedChunk::of_rollout(&piece, header));
                from += len;
            }
            whole.push(stretch);
        }
        chunks.reverse();
        (chunks, whole)
    }

    #[test]
    fn streams_read_in_place_equal_joined_and_cut_rollouts() {
        let cases: [(&[&[usize]], usize); 4] = [
            (&[&[5, 8, 3], &[16]], 24),
            (&[&[5, 8, 3], &[16]], 32),
            (&[&[12, 12], &[12, 12], &[12]], 30),
            (&[&[9], &[4, 4, 4]], 9),
        ];
        for (lens, len) in cases {
            let (chunks, whole) = round_of(lens);
            let got: Vec<Rollout> = trim(super::assemble(chunks), len)
                .iter()
                .map(owned)
                .collect();
            let mut left = len;
            let mut want = Vec::new();
            for mut r in whole {
                if left == 0 {
                    break;
                }
                truncate(&mut r, left);
                left -= r.len();
                want.push(r);
            }
            assert_eq!(got, want, "{lens:?} cut to {len}");
        }
    }

    #[test]
    fn three_actors_shares_are_cut_to_exactly_rollout_len() {
        // rollout_len 1024 over 3 actors: shares of 342 make 1026 steps.
        let lens = |streams: &[super::StreamChunks]| -> Vec<usize> {
            streams.iter().map(super::StreamChunks::len).collect()
        };
        let (chunks, _) = round_of(&[&[342], &[342], &[342]]);
        let streams = trim(super::assemble(chunks), 1024);
        assert_eq!(lens(&streams), vec![342, 342, 340]);
        assert_eq!(streams[2].stream().parts[0].next_obs, &[340.0]);
        let (chunks, _) = round_of(&[&[600], &[600], &[10]]);
        let streams = trim(super::assemble(chunks), 1024);
        assert_eq!(
            lens(&streams),
            vec![600, 424],
            "a stream past the cut is dropped"
        );
        let (chunks, _) = round_of(&[&[512], &[512]]);
        assert_eq!(lens(&trim(super::assemble(chunks), 1024)), vec![512, 512]);
    }
}
