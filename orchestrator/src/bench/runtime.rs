//! `orchestrator bench` (or `bench runtime`): the distributed runtime against the serial runner on
//! one config in the same session (synchronous: max_policy_lag 0, deterministic; overlapped: lag
//! 1; pipelined: lag 1, deterministic) and the chunk topic. Prints figures; the last line is one
//! JSON object.

use serde_json::json;

use super::chunks::chunk_topic;
use super::harness::{ScratchDir, Workload, run_up, steps_per_s};

#[derive(Debug, Clone, clap::Args)]
pub struct RuntimeArgs {
    #[command(flatten)]
    pub workload: Workload,
    /// Steps of each distributed run (1M: the wall time of a full benchmark run).
    #[arg(long, default_value_t = 1_000_000)]
    pub steps: u64,
    /// Steps of the serial run (its rate is steady long before 1M).
    #[arg(long, default_value_t = 200_000)]
    pub serial_steps: u64,
    /// Actor processes of the distributed runs.
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    /// Chunks timed for latency (and sent for throughput).
    #[arg(long, default_value_t = 1000)]
    pub chunks: usize,
}

/// One distributed run's figures.
#[derive(Clone, Copy)]
struct Figures {
    steps_per_s: f64,
    steps: f64,
    wall_s: f64,
    final_return: f64,
}

/// Synchronous (max_policy_lag 0, deterministic), overlapped (lag 1: actors collect the next
/// rollout while the learner trains on this one, taking new weights mid-round), and pipelined
/// (lag 1, each round wholly with the version before: overlapped and deterministic).
const MODES: [(&str, &[&str]); 3] = [
    ("sync", &["max_policy_lag=0"]),
    ("overlapped", &["max_policy_lag=1"]),
    ("pipelined", &["max_policy_lag=1", "pipelined=true"]),
];

fn distributed(
    args: &RuntimeArgs,
    dir: &std::path::Path,
    mode: &str,
    sets: &[&str],
) -> anyhow::Result<Figures> {
    let mut a = args.workload.up_args(args.steps);
    a.extend([
        "--actors".into(),
        args.actors.to_string(),
        "--name".into(),
        format!("bench-up-{}-{mode}", std::process::id()),
    ]);
    for set in sets {
        a.extend(["--set".to_string(), set.to_string()]);
    }
    let summary = run_up(&a, &dir.join(format!("distributed-{mode}")))?;
    Ok(Figures {
        steps_per_s: steps_per_s(&summary),
        steps: summary["total_steps"].as_f64().unwrap_or(0.0),
        wall_s: summary["wall_s"].as_f64().unwrap_or(f64::NAN),
        final_return: summary["final_episode_return_mean"]
            .as_f64()
            .unwrap_or(f64::NAN),
    })
}

pub fn run(args: &RuntimeArgs) -> anyhow::Result<()> {
    let scratch = ScratchDir::new("ppo-bench")?;
    let mut serial_args = args.workload.up_args(args.serial_steps);
    serial_args.push("--serial".into());
    let serial_sps = steps_per_s(&run_up(&serial_args, &scratch.0.join("serial"))?);
    let mut dist = Vec::new();
    for (mode, sets) in MODES {
        dist.push(distributed(args, &scratch.0, mode, sets)?);
    }
    let chunk = chunk_topic(args.chunks)?;
    drop(scratch);
    print(args, serial_sps, [dist[0], dist[1], dist[2]], chunk);
    Ok(())
}

fn print(args: &RuntimeArgs, serial_sps: f64, dist: [Figures; 3], chunk: (f64, f64, f64, f64)) {
    let (p50, p99, chunks_per_s, mb_per_s) = chunk;
    let config = args.workload.config.label();
    println!(
        "{}, {config}:\n  serial runner:          {serial_sps:.0} env-steps/s ({} steps)",
        args.workload.task, args.serial_steps
    );
    for ((label, f), width) in ["lag 0:", "lag 1:", "pipelined:"]
        .iter()
        .zip(&dist)
        .zip([5, 5, 1])
    {
        println!(
            "  distributed, {label}{:width$}{:.0} env-steps/s ({:.2}x), {:.0} steps in {:.1} s, return {:.1}",
            "",
            f.steps_per_s,
            f.steps_per_s / serial_sps,
            f.steps,
            f.wall_s,
            f.final_return
        );
    }
    println!(
        "  2048-step chunk ({:.0} KB): latency p50 {p50:.0} µs, p99 {p99:.0} µs; \
         throughput {chunks_per_s:.0} chunks/s ({mb_per_s:.0} MB/s)",
        mb_per_s / chunks_per_s * 1e3
    );
    let [sync, lag, pipe] = dist;
    println!(
        "{}",
        json!({
            "task": args.workload.task,
            "config": config,
            "actors": args.actors,
            "serial_steps_per_s": serial_sps,
            "distributed_steps_per_s": sync.steps_per_s,
            "speedup": sync.steps_per_s / serial_sps,
            "distributed_wall_s": sync.wall_s,
            "distributed_return": sync.final_return,
            "overlapped_steps_per_s": lag.steps_per_s,
            "overlapped_speedup": lag.steps_per_s / serial_sps,
            "overlapped_wall_s": lag.wall_s,
            "overlapped_return": lag.final_return,
            "pipelined_steps_per_s": pipe.steps_per_s,
            "pipelined_speedup": pipe.steps_per_s / serial_sps,
            "pipelined_wall_s": pipe.wall_s,
            "pipelined_return": pipe.final_return,
            "distributed_steps": sync.steps,
            "chunk_latency_p50_us": p50,
            "chunk_latency_p99_us": p99,
            "chunks_per_s": chunks_per_s,
            "chunk_mb_per_s": mb_per_s,
        })
    );
}
