//! `orchestrator bench remote`: what a second host costs, measured on this machine with the
//! "other host" in its own mount and PID namespace (private /dev/shm and /tmp; root, for
//! `unshare`), over Zenoh with TLS on 127.0.0.1. In one run: env-steps/s of `up --actors 2`
//! against `up --actors 1 --listen … --remote-actors 1` plus a joined actor (same seed, so the
//! learning is identical and only the speed may differ), and a 2048-step chunk's one-way latency
//! through both bridges beside the local topic's.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use protocol::config::PpoConfig;
use protocol::wire::ChunkHeader;
use serde_json::json;
use transport::net::{Credentials, Endpoint, Listener, Uplink};
use transport::{ActorLink, ActorPorts, ClientPorts, Control, LearnerLink, LearnerPorts, Side};

use protocol::run_dir::RunDir;

use super::harness::{
    ScratchDir, Workload, percentile, read_summary, run_up, steps_per_s, synthetic_chunk,
};

#[derive(Debug, Clone, clap::Args)]
pub struct RemoteArgs {
    #[command(flatten)]
    pub workload: Workload,
    /// Steps of each run.
    #[arg(long, default_value_t = 300_000)]
    pub steps: u64,
    /// Chunks timed for latency, over the bridges and on the local topic.
    #[arg(long, default_value_t = 1000)]
    pub chunks: usize,
}

/// The namespace half of the latency measurement.
#[derive(Debug, Clone, clap::Args)]
pub struct PeerArgs {
    /// The bench's listener.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: String,
    #[arg(long)]
    pub chunks: usize,
}

/// CLOCK_MONOTONIC in ns: the same clock in every PID namespace of this machine.
fn monotonic_ns() -> u64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

fn free_port() -> anyhow::Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("a free loopback port")?;
    Ok(l.local_addr()?.port())
}

/// This executable with `args` as another host sees it ([`crate::remote::other_host`]), the
/// credentials file at /tmp/credentials.toml there.
fn in_namespace(args: &[String], credentials: &Path, log: &Path) -> anyhow::Result<Child> {
    let exe = std::env::current_exe().context("this executable")?;
    let quoted: Vec<String> = args.iter().map(|a| format!("'{a}'")).collect();
    let bins = exe.parent().context("the executable's folder")?;
    let creds = std::fs::read_to_string(credentials).context("the credentials file")?;
    let then = format!("exec '{}' {}", exe.display(), quoted.join(" "));
    crate::remote::other_host(bins, &creds, &then)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log)?)
        .spawn()
        .context("unshare (bench remote needs root)")
}

fn wait_for_file(path: &Path, child: &mut Child) -> anyhow::Result<()> {
    let start = Instant::now();
    while !path.exists() {
        if let Some(status) = child.try_wait()? {
            bail!(
                "orchestrator up exited ({status}) before writing {}",
                path.display()
            );
        }
        if start.elapsed() > Duration::from_secs(60) {
            bail!("{} never appeared", path.display());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    Ok(())
}

/// env-steps/s of 1 local + 1 joined actor, and the run's summary.
fn split_run(dir: &Path, common: &[String]) -> anyhow::Result<serde_json::Value> {
    let endpoint = format!("tls/127.0.0.1:{}", free_port()?);
    let run = format!("bench-remote-{}", std::process::id());
    let exe = std::env::current_exe()?;
    let mut up = Command::new(exe)
        .arg("up")
        .args(common)
        .args([
            "--actors",
            "1",
            "--remote-actors",
            "1",
            "--listen",
            &endpoint,
            "--name",
            &run,
        ])
        .arg("--run-dir")
        .arg(dir)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .context("orchestrator up --listen")?;
    let creds = protocol::run_dir::RunDir::new(dir).credentials();
    wait_for_file(&creds, &mut up)?;
    let shared =
        std::env::temp_dir().join(format!("ppo-bench-remote-creds-{}", std::process::id()));
    std::fs::copy(&creds, &shared)?;
    let join = [
        "join",
        "--connect",
        &endpoint,
        "--run",
        &run,
        "--credentials",
        "/tmp/credentials.toml",
        "--actors",
        "1",
        "--index-base",
        "1",
        "--host",
        "bench-remote",
    ]
    .map(String::from);
    let joined = in_namespace(&join, &shared, &dir.with_extension("join.log"));
    let _ = std::fs::remove_file(&shared);
    let mut joined = joined?;
    let status = up.wait()?;
    let _ = joined.wait();
    if !status.success() {
        bail!(
            "the split run failed ({status}); see {}",
            dir.with_extension("join.log").display()
        );
    }
    read_summary(dir)
}

/// The peer half of the latency bench, inside the namespace (`bench remote-peer`): an actor
/// that sends one 2048-step chunk per acknowledgement (weights of the next round), each stamped
/// with the monotonic clock.
pub fn peer(connect: &str, chunks: usize) -> anyhow::Result<()> {
    let endpoint = Endpoint::parse(connect).map_err(anyhow::Error::msg)?;
    let credentials = Credentials::from_toml(&std::fs::read_to_string("/tmp/credentials.toml")?)
        .map_err(anyhow::Error::msg)?;
    let (config, layout) = latency_config();
    let uplink = Uplink::connect(&endpoint, &credentials, config.lease_s)?;
    let _owner = transport::OrchestratorPorts::create(
        &credentials.run,
        &transport::Limits::of(&config, &layout),
    )?;
    let _relay = uplink.relay(config.relay_every())?;
    let ports = ActorPorts::join(ClientPorts::open(&credentials.run, Side::Actor)?)?;
    let chunk = synthetic_chunk(2048, layout.obs_dim, layout.act_dim);
    let mut round = 0;
    let deadline = Instant::now() + Duration::from_secs(120);
    // Until the acknowledgement of the last chunk: leaving earlier could take that chunk down with
    // this process's bridge before it left.
    loop {
        if Instant::now() > deadline {
            bail!("no acknowledgement for chunk {round}");
        }
        let Some(w) = ports.latest_weights(&layout).map_err(anyhow::Error::msg)? else {
            ports.wait(Duration::from_millis(50))?;
            continue;
        };
        if w.header.round < round {
            continue;
        }
        round = w.header.round;
        if round >= chunks as u64 {
            return Ok(());
        }
        let header = ChunkHeader {
            layout_hash: layout.layout_hash(),
            learner_instance: w.header.learner_instance,
            seq: round,
            round,
            wait_ns: monotonic_ns(),
            ..ChunkHeader::default()
        };
        ports.publish_chunk(&chunk, header)?;
        round += 1;
    }
}

fn latency_config() -> (PpoConfig, policy::layout::PolicyLayout) {
    let config = PpoConfig {
        rollout_len: 2048,
        chunk_len: 2048,
        ..PpoConfig::default()
    };
    let layout = transport::run_layout(&config, 11, 3).expect("the default layout");
    (config, layout)
}

/// One-way latencies (µs) of `chunks` chunks through both bridges.
fn bridged_latency(chunks: usize, dir: &Path) -> anyhow::Result<Vec<f64>> {
    let (config, layout) = latency_config();
    let run = format!("bench-latency-{}", std::process::id());
    let endpoint =
        Endpoint::parse(&format!("tls/127.0.0.1:{}", free_port()?)).map_err(anyhow::Error::msg)?;
    let _owner =
        transport::OrchestratorPorts::create(&run, &transport::Limits::of(&config, &layout))?;
    let (listener_tls, joiner_tls) =
        transport::net::generate_tls(&run).map_err(anyhow::Error::msg)?;
    let credentials = Credentials {
        run: run.clone(),
        token: "0".repeat(32),
        tls: Some(joiner_tls),
    };
    let ports = LearnerPorts::join(ClientPorts::open(&run, Side::Learner)?, 1)?;
    let max_chunk = transport::frame::max_chunk_frame(11, 3, config.chunk_len);
    let tls = Some(&listener_tls);
    let _listener = Listener::start(&run, &endpoint, tls, config.lease_s, max_chunk)?;
    let creds_file = dir.join("latency-credentials.toml");
    std::fs::write(&creds_file, credentials.to_toml())?;
    let peer_args = [
        "bench",
        "remote-peer",
        "--connect",
        &endpoint.to_string(),
        "--chunks",
        &chunks.to_string(),
    ]
    .map(String::from);
    let mut peer = in_namespace(&peer_args, &creds_file, &dir.join("latency-peer.log"))?;
    let snapshot = learner::ppo::Learner::new(&config, 11, 3).snapshot();
    let rules = transport::ChunkRules {
        layout,
        max_steps: 2048,
    };
    let mut latencies = Vec::with_capacity(chunks);
    let mut round = 0u64;
    let mut last_publish = Instant::now() - Duration::from_secs(1);
    let deadline = Instant::now() + Duration::from_secs(120);
    while latencies.len() < chunks {
        let exited = peer.try_wait()?;
        if Instant::now() > deadline || exited.is_some() {
            // The scratch dir goes with the error: quote the peer's last lines.
            let log = std::fs::read_to_string(dir.join("latency-peer.log")).unwrap_or_default();
            let tail: Vec<&str> = log.lines().rev().take(5).collect();
            bail!(
                "the latency peer stopped ({}) after {} chunks; its last lines:\n{}",
                exited.map_or("timed out".to_string(), |s| s.to_string()),
                latencies.len(),
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            );
        }
        // The first weights are re-sent until the peer's bridge is up; later ones acknowledge.
        if latencies.is_empty() && last_publish.elapsed() > Duration::from_millis(500) {
            ports.refresh()?;
            ports.publish_weights(&snapshot, 0, 0)?;
            last_publish = Instant::now();
        }
        ports.wait(Duration::from_millis(20))?;
        ports.refresh()?;
        for c in ports.receive_chunks(&rules)? {
            let c = c.map_err(|e| anyhow::anyhow!("a bridged chunk was refused: {e}"))?;
            let now = monotonic_ns();
            if c.header.round < round {
                continue;
            }
            latencies.push(now.saturating_sub(c.header.wait_ns) as f64 / 1e3);
            round = c.header.round + 1;
            ports.publish_weights(&snapshot, round, 0)?;
        }
    }
    let _ = peer.wait();
    latencies.sort_by(f64::total_cmp);
    Ok(latencies)
}

pub fn run(args: &RemoteArgs) -> anyhow::Result<()> {
    let scratch = ScratchDir::new("ppo-bench-remote")?;
    let tmp = scratch.0.clone();
    let config = args.workload.config.label();
    let mut common = args.workload.up_args(args.steps);
    common.extend(["--seed".into(), "1".into()]);
    let mut local_args = common.clone();
    local_args.extend([
        "--actors".into(),
        "2".into(),
        "--name".into(),
        format!("bench-local-{}", std::process::id()),
    ]);
    let local = run_up(&local_args, &tmp.join("local"))?;
    let split = split_run(&tmp.join("split"), &common)?;
    let (local_sps, split_sps) = (steps_per_s(&local), steps_per_s(&split));
    let metrics = |run: &str| strip(&RunDir::new(tmp.join(run)).metrics());
    let same = metrics("local") == metrics("split");
    let bridged = bridged_latency(args.chunks, &tmp)?;
    let (p50, p99, _, _) = super::chunks::chunk_topic(args.chunks)?;
    let (b50, b99) = (percentile(&bridged, 0.5), percentile(&bridged, 0.99));
    println!(
        "{task}, {config}, {steps} steps, seed 1:\n  2 local actors:            {local_sps:.0} env-steps/s\n  \
         1 local + 1 remote (TLS):  {split_sps:.0} env-steps/s ({:.2}x); metrics.csv {}\n  \
         2048-step chunk, one way:  local p50 {p50:.0} µs, p99 {p99:.0} µs; over the bridges p50 {b50:.0} µs, p99 {b99:.0} µs",
        split_sps / local_sps,
        if same {
            "identical (wall-clock and placement columns aside)"
        } else {
            "DIFFERS"
        },
        task = args.workload.task,
        steps = args.steps,
    );
    println!(
        "{}",
        json!({
            "task": args.workload.task,
            "steps": args.steps,
            "local_steps_per_s": local_sps,
            "split_steps_per_s": split_sps,
            "ratio": split_sps / local_sps,
            "metrics_identical": same,
            "local_chunk_latency_p50_us": p50,
            "local_chunk_latency_p99_us": p99,
            "bridged_chunk_latency_p50_us": b50,
            "bridged_chunk_latency_p99_us": b99,
        })
    );
    Ok(())
}

/// metrics.csv without its wall-clock and placement columns.
fn strip(path: &Path) -> Option<Vec<Vec<String>>> {
    let table = crate::run::table::Table::read(path).ok()?;
    Some(table.without(|c| {
        crate::run::metrics::WALL_CLOCK_COLUMNS.contains(&c)
            || crate::run::metrics::PLACEMENT_COLUMNS.contains(&c)
    }))
}
