//! What every benchmark mode shares: the workload flags, a scratch directory that cleans up
//! after itself, `orchestrator up` run to completion, percentiles and a synthetic chunk.
//!
//! Measures nothing itself; the modes print the figures.

use std::path::Path;
use std::process::Command;

use anyhow::{Context, bail};
use policy::rollout::Rollout;
use protocol::run_dir::RunDir;

/// `--config`: the config file every run of a benchmark trains with.
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigFile {
    /// Config of the runs [default: configs/default.toml, built in].
    #[arg(long = "config", value_name = "PATH")]
    pub path: Option<std::path::PathBuf>,
}

impl ConfigFile {
    /// How the figures name the config.
    pub fn label(&self) -> String {
        self.path.as_ref().map_or_else(
            || "configs/default.toml (built in)".to_string(),
            |p| p.display().to_string(),
        )
    }

    /// `up`'s `--config FILE`, or nothing for the built-in default (so a release, whose working
    /// directory has no configs/, benchmarks too).
    pub fn up_args(&self) -> Vec<String> {
        match &self.path {
            Some(p) => vec!["--config".to_string(), p.display().to_string()],
            None => Vec::new(),
        }
    }
}

/// The config and task a benchmark trains with.
#[derive(Debug, Clone, clap::Args)]
pub struct Workload {
    #[command(flatten)]
    pub config: ConfigFile,
    /// Task of the runs.
    #[arg(long, default_value = "Hopper")]
    pub task: String,
}

impl Workload {
    /// `up`'s arguments for `steps` steps of this workload.
    pub fn up_args(&self, steps: u64) -> Vec<String> {
        let mut args = self.config.up_args();
        args.extend([
            "--task".into(),
            self.task.clone(),
            "--total-steps".into(),
            steps.to_string(),
        ]);
        args
    }
}

/// env-steps/s of a run's summary.json.
pub fn steps_per_s(summary: &serde_json::Value) -> f64 {
    summary["total_steps"].as_f64().unwrap_or(0.0) / summary["wall_s"].as_f64().unwrap_or(f64::NAN)
}

pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

/// A Hopper-shaped chunk of `steps` steps.
pub fn synthetic_chunk(steps: usize, obs_dim: usize, act_dim: usize) -> Rollout {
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

/// A fresh directory for a benchmark's runs, removed when dropped, also when a run fails.
pub struct ScratchDir(pub std::path::PathBuf);

impl ScratchDir {
    pub fn new(prefix: &str) -> anyhow::Result<ScratchDir> {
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
pub fn run_up(args: &[String], dir: &Path) -> anyhow::Result<serde_json::Value> {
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
    read_summary(dir)
}

/// A finished run's summary.json.
pub fn read_summary(dir: &Path) -> anyhow::Result<serde_json::Value> {
    let path = RunDir::new(dir).summary();
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))
}
