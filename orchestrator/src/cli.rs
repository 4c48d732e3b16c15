//! `orchestrator up`: resolve the configuration and the run directory, then train.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use protocol::config::PpoConfig;

#[derive(Parser, Debug)]
#[command(
    name = "orchestrator",
    version,
    about = "Runs PPO training on the Gymnasium-v5 MuJoCo tasks"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Start a training run.
    Up(UpArgs),
}

#[derive(Args, Debug)]
pub struct UpArgs {
    /// Run environment stepping and learning in this one process (the in-process baseline).
    /// Today the only mode: the distributed runtime (--actors N) is the next piece of work.
    #[arg(long)]
    pub serial: bool,
    /// Number of actor processes (distributed runtime; not built yet).
    #[arg(long, value_name = "N")]
    pub actors: Option<usize>,
    /// Task (Hopper, HalfCheetah, Walker2d, Swimmer, Reacher, InvertedPendulum,
    /// InvertedDoublePendulum); overrides the config's `task`.
    #[arg(long)]
    pub task: Option<String>,
    /// TOML config file (configs/default.toml, configs/paper.toml, configs/optimized.toml);
    /// without it the built-in defaults (= configs/default.toml).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override any config key, e.g. --set lr=1e-3 --set task_params.ctrl_cost_weight=0.01.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Overrides the config's `seed`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Overrides the config's `total_timesteps`.
    #[arg(long, value_name = "N")]
    pub total_steps: Option<u64>,
    /// Run directory (must be new or empty) [default: runs/<task>-s<seed>-<unix time>].
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    /// Folder with Gymnasium's model files [default: $PPO_ASSETS_DIR, else the one set up at build].
    #[arg(long, value_name = "DIR")]
    pub assets: Option<PathBuf>,
}

/// An error with its exit code: 2 for usage and configuration errors, 1 otherwise.
struct Failure {
    code: u8,
    error: anyhow::Error,
}

fn usage(error: impl Into<anyhow::Error>) -> Failure {
    Failure {
        code: 2,
        error: error.into(),
    }
}

pub fn main_with(cli: Cli) -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match cli.command {
        Command::Up(args) => up(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            eprintln!("orchestrator: error: {:#}", f.error);
            ExitCode::from(f.code)
        }
    }
}

/// The resolved configuration of `up`: file, then --set, then the flag shorthands.
pub fn resolve_config(args: &UpArgs) -> anyhow::Result<PpoConfig> {
    let mut sets = args.sets.clone();
    if let Some(task) = &args.task {
        sets.push(format!("task=\"{task}\""));
    }
    if let Some(seed) = args.seed {
        sets.push(format!("seed={seed}"));
    }
    if let Some(n) = args.total_steps {
        sets.push(format!("total_timesteps={n}"));
    }
    let config = PpoConfig::load(args.config.as_deref(), &sets)?;
    let spec = actor::task::find_task(&config.task)?;
    spec.resolve_params(&config.task_params)?;
    Ok(config)
}

fn up(args: &UpArgs) -> Result<(), Failure> {
    if !args.serial {
        return Err(usage(anyhow::anyhow!(
            "the distributed runtime (actor and learner processes) is not built yet; \
             run in one process with --serial"
        )));
    }
    if args.actors.is_some() {
        return Err(usage(anyhow::anyhow!(
            "--actors needs the distributed runtime; drop it with --serial"
        )));
    }
    let config = resolve_config(args).map_err(usage)?;
    let run_dir = match &args.run_dir {
        Some(dir) => dir.clone(),
        None => default_run_dir(&config),
    };
    prepare_run_dir(&run_dir).map_err(usage)?;
    println!("run dir: {}", run_dir.display());
    let outcome = crate::serial::run(&config, &run_dir, args.assets.as_deref())
        .map_err(|error| Failure { code: 1, error })?;
    let s = &outcome.summary;
    println!(
        "{}: {} steps in {:.1} s, final episode_return_mean {:.1} (last {} episodes), {} KL early stops",
        s.task,
        s.total_steps,
        s.wall_s,
        s.final_episode_return_mean,
        crate::metrics::EPISODE_WINDOW.min(s.episodes as usize),
        s.kl_early_stops
    );
    Ok(())
}

fn default_run_dir(config: &PpoConfig) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from("runs").join(format!("{}-s{}-{secs}", config.task, config.seed))
}

/// Creates the run directory; one that already holds files is refused so no run is overwritten.
fn prepare_run_dir(dir: &Path) -> anyhow::Result<()> {
    if dir.exists() {
        let mut entries = std::fs::read_dir(dir)
            .map_err(|e| anyhow::anyhow!("run dir {} cannot be read: {e}", dir.display()))?;
        if entries.next().is_some() {
            anyhow::bail!(
                "run dir {} already holds files; choose another --run-dir (nothing was overwritten)",
                dir.display()
            );
        }
    }
    std::fs::create_dir_all(dir)
        .map_err(|e| anyhow::anyhow!("cannot create run dir {}: {e}", dir.display()))?;
    let probe = dir.join(".write-test");
    std::fs::write(&probe, b"")
        .map_err(|e| anyhow::anyhow!("run dir {} is not writable: {e}", dir.display()))?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}
