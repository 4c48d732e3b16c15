//! `orchestrator bench chunks`: a 2048-step chunk's latency and the chunk topic's throughput,
//! from an actor thread to a learner thread through the run's real services and ports.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use policy::layout::PolicyLayout;
use protocol::config::PpoConfig;
use protocol::wire::ChunkHeader;
use serde_json::json;
use transport::{
    ActorLink, ActorPorts, ClientPorts, Control, LearnerLink, LearnerPorts, Limits,
    OrchestratorPorts, Side,
};

use super::harness::{percentile, synthetic_chunk};

#[derive(Debug, Clone, clap::Args)]
pub struct ChunksArgs {
    /// Chunks timed for latency (and sent for throughput).
    #[arg(long, default_value_t = 1000)]
    pub chunks: usize,
}

pub fn run(args: &ChunksArgs) -> anyhow::Result<()> {
    let (p50, p99, chunks_per_s, mb_per_s) = chunk_topic(args.chunks)?;
    println!(
        "2048-step chunk: latency p50 {p50:.0} µs, p99 {p99:.0} µs; {chunks_per_s:.0} chunks/s ({mb_per_s:.0} MB/s)"
    );
    println!(
        "{}",
        json!({"chunk_latency_p50_us": p50, "chunk_latency_p99_us": p99, "chunks_per_s": chunks_per_s, "chunk_mb_per_s": mb_per_s})
    );
    Ok(())
}

/// The bench's chunk shape: Hopper's sizes, one 2048-step chunk per round.
const OBS_DIM: usize = 11;
const ACT_DIM: usize = 3;
const STEPS: usize = 2048;

/// A learner thread receiving `n` chunks on `run`'s topic: it sends one instant when it is
/// ready and one per chunk received and decoded.
fn receiver(
    run: String,
    rules: transport::ChunkRules,
    n: usize,
    ready: mpsc::Receiver<()>,
    got: mpsc::Sender<Instant>,
) -> std::thread::JoinHandle<anyhow::Result<()>> {
    std::thread::spawn(move || -> anyhow::Result<()> {
        let ports = LearnerPorts::join(ClientPorts::open(&run, Side::Learner)?, 1)?;
        ready.recv().context("actor thread")?; // the actor's publisher exists
        ports.refresh()?;
        got.send(Instant::now()).ok();
        let mut received = 0;
        while received < n {
            ports.wait(Duration::from_millis(100))?;
            for c in ports.receive_chunks(&rules)? {
                c.map_err(|e| anyhow::anyhow!("{e:?}"))?;
                received += 1;
                got.send(Instant::now()).ok();
            }
        }
        Ok(())
    })
}

/// Publishes chunks `seqs`, and waits for each (`one_at_a_time`: each before the next is sent);
/// the microseconds from the first publish call to each arrival.
fn send(
    ports: &ActorPorts,
    header: ChunkHeader,
    seqs: std::ops::Range<usize>,
    one_at_a_time: bool,
    got: &mpsc::Receiver<Instant>,
) -> anyhow::Result<Vec<f64>> {
    let chunk = synthetic_chunk(STEPS, OBS_DIM, ACT_DIM);
    let arrival = || {
        got.recv_timeout(Duration::from_secs(10))
            .context("chunk not received")
    };
    let mut micros = Vec::with_capacity(seqs.len());
    let start = Instant::now();
    for seq in seqs.clone() {
        let sent = Instant::now();
        let seq = seq as u64;
        ports.publish_chunk(&chunk, ChunkHeader { seq, ..header })?;
        if one_at_a_time {
            micros.push(arrival()?.duration_since(sent).as_secs_f64() * 1e6);
        }
    }
    if !one_at_a_time {
        for _ in seqs {
            micros.push(arrival()?.duration_since(start).as_secs_f64() * 1e6);
        }
    }
    Ok(micros)
}

/// (p50 µs, p99 µs, chunks/s, MB/s) of 2048-step chunks from an actor thread to a learner
/// thread through the run's real services and ports, in this process: latency one chunk at a
/// time (publish call to received and decoded), then throughput back to back.
pub fn chunk_topic(chunks: usize) -> anyhow::Result<(f64, f64, f64, f64)> {
    let run = format!("bench-{}", std::process::id());
    let config = PpoConfig {
        rollout_len: STEPS,
        chunk_len: STEPS,
        ..PpoConfig::default()
    };
    let layout = PolicyLayout::new(OBS_DIM, ACT_DIM, policy::Activation::Tanh);
    let _owner = OrchestratorPorts::create(&run, &Limits::of(&config, &layout))?;
    let rules = transport::ChunkRules {
        layout,
        max_steps: STEPS,
    };
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let (got_tx, got_rx) = mpsc::channel::<Instant>();
    let learner = receiver(run.clone(), rules, 2 * chunks, ready_rx, got_tx);
    let ports = ActorPorts::join(ClientPorts::open(&run, Side::Actor)?)?;
    ready_tx.send(()).ok();
    got_rx
        .recv_timeout(Duration::from_secs(10))
        .context("learner thread did not start")?;
    let header = ChunkHeader {
        layout_hash: layout.layout_hash(),
        learner_instance: 1,
        ..ChunkHeader::default()
    };
    let mut latencies = send(&ports, header, 0..chunks, true, &got_rx)?;
    let back_to_back = send(&ports, header, chunks..2 * chunks, false, &got_rx)?;
    let secs = back_to_back.last().copied().unwrap_or(f64::NAN) / 1e6;
    learner
        .join()
        .map_err(|_| anyhow::anyhow!("learner thread panicked"))??;
    latencies.sort_by(f64::total_cmp);
    let bytes = protocol::wire::ChunkLayout::of(&ChunkHeader {
        steps: STEPS as u32,
        obs_dim: OBS_DIM as u32,
        act_dim: ACT_DIM as u32,
        ..ChunkHeader::default()
    })
    .len as f64
        * 4.0;
    let rate = chunks as f64 / secs;
    Ok((
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99),
        rate,
        rate * bytes / 1e6,
    ))
}
