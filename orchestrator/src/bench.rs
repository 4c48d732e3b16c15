//! `orchestrator bench`: the distributed runtime against the serial runner on the same config in
//! the same run, and the chunk topic's latency and throughput. Prints figures; the last line is
//! one JSON object.

use std::path::Path;
use std::process::Command;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use policy::layout::PolicyLayout;
use policy::rollout::Rollout;
use protocol::config::PpoConfig;
use protocol::wire::ChunkHeader;
use serde_json::json;
use transport::{
    ActorLink, ActorPorts, ClientPorts, Control, LearnerLink, LearnerPorts, Limits,
    OrchestratorPorts, Side,
};

/// Arguments of `orchestrator bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Config of both runs.
    #[arg(long, default_value = "configs/default.toml")]
    pub config: std::path::PathBuf,
    /// Task of both runs.
    #[arg(long, default_value = "Hopper")]
    pub task: String,
    /// Steps of the distributed run (1M: the wall time of a full benchmark run).
    #[arg(long, default_value_t = 1_000_000)]
    pub steps: u64,
    /// Steps of the serial run (its rate is steady long before 1M).
    #[arg(long, default_value_t = 200_000)]
    pub serial_steps: u64,
    /// Actor processes of the distributed run.
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    /// Chunks timed for latency (and sent for throughput).
    #[arg(long, default_value_t = 1000)]
    pub chunks: usize,
    /// Only the chunk topic's latency and throughput (no training runs).
    #[arg(long)]
    pub chunks_only: bool,
    /// How the cost grows instead: short runs (--scaling-steps) of each task, width and actor
    /// count, synchronous and pipelined, with --config; a table, the floor and where the time
    /// went.
    #[arg(long)]
    pub scaling: bool,
    /// Tasks of --scaling.
    #[arg(long, default_value = "Hopper HalfCheetah Humanoid")]
    pub scaling_tasks: String,
    /// Actor counts of --scaling (more than the cores shows oversubscription).
    #[arg(long, default_value = "1 2 4 8")]
    pub scaling_actors: String,
    /// Hidden widths of --scaling (both networks 2 layers of this width).
    #[arg(long, default_value = "64 256")]
    pub scaling_widths: String,
    /// Steps of each --scaling run.
    #[arg(long, default_value_t = 102_400)]
    pub scaling_steps: u64,
    /// With --scaling: also draw env-steps/s against actors to this PNG.
    #[arg(long, value_name = "FILE")]
    pub plot: Option<std::path::PathBuf>,
    /// What a second host costs instead: env-steps/s of 2 local actors against 1 local + 1
    /// joined from a separate mount+PID namespace (Zenoh, TLS, 127.0.0.1), and a chunk's latency
    /// over the bridges beside the local topic's. Needs root (unshare).
    #[arg(long)]
    pub remote: bool,
    /// Steps of each --remote run.
    #[arg(long, default_value_t = 300_000)]
    pub remote_steps: u64,
    /// The namespace half of --remote's latency bench (internal).
    #[arg(long, hide = true, value_name = "ENDPOINT")]
    pub remote_peer: Option<String>,
}

pub(crate) fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

/// A Hopper-shaped chunk of `steps` steps.
pub(crate) fn synthetic_chunk(steps: usize, obs_dim: usize, act_dim: usize) -> Rollout {
    let mut r = Rollout::new(0, 0, obs_dim, act_dim);
    r.obs = (0..steps * obs_dim).map(|i| i as f32 * 1e-3).collect();
    r.actions = vec![0.1; steps * act_dim];
    r.log_probs = vec![-1.0; steps];
    r.rewards = vec![1.0; steps];
    r.terminated = vec![false; steps];
    r.truncated = vec![false; steps];
    r.next_obs = vec![0.0; obs_dim];
    r
}

/// (p50 µs, p99 µs, chunks/s, MB/s) of 2048-step chunks from an actor thread to a learner
/// thread through the run's real services and ports, in this process.
pub fn chunk_topic(chunks: usize) -> anyhow::Result<(f64, f64, f64, f64)> {
    let (obs_dim, act_dim, steps) = (11, 3, 2048);
    let run = format!("bench-{}", std::process::id());
    let config = PpoConfig {
        rollout_len: steps,
        chunk_len: steps,
        ..PpoConfig::default()
    };
    let layout = PolicyLayout::new(obs_dim, act_dim, policy::Activation::Tanh);
    let limits = Limits::of(&config, &layout);
    let rules = transport::ChunkRules {
        layout,
        max_steps: steps,
    };
    let _owner = OrchestratorPorts::create(&run, &limits)?;
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let (got_tx, got_rx) = mpsc::channel::<Instant>();
    let run_l = run.clone();
    let learner = std::thread::spawn(move || -> anyhow::Result<()> {
        let ports = LearnerPorts::join(ClientPorts::open(&run_l, Side::Learner)?, 1)?;
        ready_rx.recv().context("actor thread")?; // the actor's publisher exists
        ports.refresh()?;
        got_tx.send(Instant::now()).ok();
        let mut received = 0;
        while received < 2 * chunks {
            ports.wait(Duration::from_millis(100))?;
            for c in ports.receive_chunks(&rules)? {
                c.map_err(|e| anyhow::anyhow!("{e:?}"))?;
                received += 1;
                got_tx.send(Instant::now()).ok();
            }
        }
        Ok(())
    });
    let ports = ActorPorts::join(ClientPorts::open(&run, Side::Actor)?)?;
    ready_tx.send(()).ok();
    got_rx
        .recv_timeout(Duration::from_secs(10))
        .context("learner thread did not start")?;
    let chunk = synthetic_chunk(steps, obs_dim, act_dim);
    let header = ChunkHeader {
        layout_hash: layout.layout_hash(),
        learner_instance: 1,
        ..ChunkHeader::default()
    };
    // Latency: one chunk at a time, publish call to received and decoded.
    let mut latencies = Vec::with_capacity(chunks);
    for seq in 0..chunks {
        let start = Instant::now();
        ports.publish_chunk(
            &chunk,
            ChunkHeader {
                seq: seq as u64,
                ..header
            },
        )?;
        let got = got_rx
            .recv_timeout(Duration::from_secs(10))
            .context("chunk not received")?;
        latencies.push(got.duration_since(start).as_secs_f64() * 1e6);
    }
    // Throughput: back to back.
    let start = Instant::now();
    for seq in 0..chunks {
        ports.publish_chunk(
            &chunk,
            ChunkHeader {
                seq: (chunks + seq) as u64,
                ..header
            },
        )?;
    }
    for _ in 0..chunks {
        got_rx
            .recv_timeout(Duration::from_secs(10))
            .context("chunk not received")?;
    }
    let secs = start.elapsed().as_secs_f64();
    learner
        .join()
        .map_err(|_| anyhow::anyhow!("learner thread panicked"))??;
    latencies.sort_by(f64::total_cmp);
    let bytes = protocol::wire::ChunkLayout::of(&ChunkHeader {
        steps: steps as u32,
        obs_dim: obs_dim as u32,
        act_dim: act_dim as u32,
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

/// A fresh directory for a benchmark's runs, removed when dropped, also when a run fails.
pub(crate) struct ScratchDir(pub std::path::PathBuf);

impl ScratchDir {
    pub(crate) fn new(prefix: &str) -> anyhow::Result<ScratchDir> {
        let dir = std::env::temp_dir().join(format!("{prefix}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(ScratchDir(dir))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Runs `orchestrator up` (this executable) to completion; returns summary.json.
pub(crate) fn run_up(args: &[String], dir: &Path) -> anyhow::Result<serde_json::Value> {
    let exe = std::env::current_exe().context("this executable")?;
    let status = Command::new(exe)
        .arg("up")
        .args(args)
        .arg("--run-dir")
        .arg(dir)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .status()
        .context("running orchestrator up")?;
    if !status.success() {
        bail!("orchestrator up {args:?} failed ({status})");
    }
    let text = std::fs::read_to_string(dir.join("summary.json")).context("summary.json")?;
    Ok(serde_json::from_str(&text)?)
}

pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    if let Some(endpoint) = &args.remote_peer {
        return crate::remote_bench::peer(endpoint, args.chunks);
    }
    if args.remote {
        return crate::remote_bench::run(args);
    }
    if args.scaling {
        let tasks: Vec<String> = crate::cli::list(&args.scaling_tasks, "--scaling-tasks")?;
        return crate::scaling::run(&crate::scaling::Scaling {
            config: &args.config,
            tasks: &tasks,
            widths: &crate::cli::list(&args.scaling_widths, "--scaling-widths")?,
            actors: &crate::cli::list(&args.scaling_actors, "--scaling-actors")?,
            steps: args.scaling_steps,
            plot: args.plot.as_deref(),
        });
    }
    if args.chunks_only {
        let (p50, p99, chunks_per_s, mb_per_s) = chunk_topic(args.chunks)?;
        println!(
            "2048-step chunk: latency p50 {p50:.0} µs, p99 {p99:.0} µs; {chunks_per_s:.0} chunks/s ({mb_per_s:.0} MB/s)"
        );
        println!(
            "{}",
            json!({"chunk_latency_p50_us": p50, "chunk_latency_p99_us": p99, "chunks_per_s": chunks_per_s, "chunk_mb_per_s": mb_per_s})
        );
        return Ok(());
    }
    let scratch = ScratchDir::new("ppo-bench")?;
    let tmp = scratch.0.clone();
    let config = args.config.display().to_string();
    let common = |steps: u64| {
        vec![
            "--config".to_string(),
            config.clone(),
            "--task".into(),
            args.task.clone(),
            "--total-steps".into(),
            steps.to_string(),
        ]
    };

    let mut serial_args = common(args.serial_steps);
    serial_args.push("--serial".into());
    let serial = run_up(&serial_args, &tmp.join("serial"))?;
    let serial_sps = serial["total_steps"].as_f64().unwrap_or(0.0)
        / serial["wall_s"].as_f64().unwrap_or(f64::NAN);

    // Synchronous (max_policy_lag 0, deterministic), overlapped (lag 1: actors collect the next
    // rollout while the learner trains on this one, taking new weights mid-round), and pipelined
    // (lag 1, each round wholly with the version before: overlapped and deterministic).
    let mut dist = Vec::new();
    for (mode, sets) in [
        ("sync", vec!["max_policy_lag=0"]),
        ("overlapped", vec!["max_policy_lag=1"]),
        ("pipelined", vec!["max_policy_lag=1", "pipelined=true"]),
    ] {
        let mut a = common(args.steps);
        a.extend([
            "--actors".into(),
            args.actors.to_string(),
            "--name".into(),
            format!("bench-up-{}-{mode}", std::process::id()),
        ]);
        for set in sets {
            a.extend(["--set".to_string(), set.to_string()]);
        }
        let summary = run_up(&a, &tmp.join(format!("distributed-{mode}")))?;
        let wall = summary["wall_s"].as_f64().unwrap_or(f64::NAN);
        let steps = summary["total_steps"].as_f64().unwrap_or(0.0);
        let ret = summary["final_episode_return_mean"]
            .as_f64()
            .unwrap_or(f64::NAN);
        dist.push((steps / wall, steps, wall, ret));
    }
    let (p50, p99, chunks_per_s, mb_per_s) = chunk_topic(args.chunks)?;
    drop(scratch);

    let [
        (sync_sps, sync_steps, sync_wall, sync_ret),
        (lag_sps, lag_steps, lag_wall, lag_ret),
        (pipe_sps, pipe_steps, pipe_wall, pipe_ret),
    ] = [dist[0], dist[1], dist[2]];
    println!(
        "{task}, {config}:\n  serial runner:          {serial_sps:.0} env-steps/s ({} steps)\n  \
         distributed, lag 0:     {sync_sps:.0} env-steps/s ({:.2}x), {sync_steps:.0} steps in {sync_wall:.1} s, return {sync_ret:.1}\n  \
         distributed, lag 1:     {lag_sps:.0} env-steps/s ({:.2}x), {lag_steps:.0} steps in {lag_wall:.1} s, return {lag_ret:.1}\n  \
         distributed, pipelined: {pipe_sps:.0} env-steps/s ({:.2}x), {pipe_steps:.0} steps in {pipe_wall:.1} s, return {pipe_ret:.1}\n  \
         2048-step chunk ({:.0} KB): latency p50 {p50:.0} µs, p99 {p99:.0} µs; \
         throughput {chunks_per_s:.0} chunks/s ({mb_per_s:.0} MB/s)",
        args.serial_steps,
        sync_sps / serial_sps,
        lag_sps / serial_sps,
        pipe_sps / serial_sps,
        mb_per_s / chunks_per_s * 1e3,
        task = args.task,
    );
    println!(
        "{}",
        json!({
            "task": args.task,
            "config": config,
            "actors": args.actors,
            "serial_steps_per_s": serial_sps,
            "distributed_steps_per_s": sync_sps,
            "speedup": sync_sps / serial_sps,
            "distributed_wall_s": sync_wall,
            "distributed_return": sync_ret,
            "overlapped_steps_per_s": lag_sps,
            "overlapped_speedup": lag_sps / serial_sps,
            "overlapped_wall_s": lag_wall,
            "overlapped_return": lag_ret,
            "pipelined_steps_per_s": pipe_sps,
            "pipelined_speedup": pipe_sps / serial_sps,
            "pipelined_wall_s": pipe_wall,
            "pipelined_return": pipe_ret,
            "distributed_steps": sync_steps,
            "chunk_latency_p50_us": p50,
            "chunk_latency_p99_us": p99,
            "chunks_per_s": chunks_per_s,
            "chunk_mb_per_s": mb_per_s,
        })
    );
    Ok(())
}
