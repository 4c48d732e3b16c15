//! `orchestrator up | attach | clean`: resolve the configuration and the run directory, then
//! train (distributed, or `--serial` in one process); add actors to a live run; remove what dead
//! runs left in shared memory.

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
    /// Start a training run: a learner and N actor processes (or --serial: one process).
    Up(UpArgs),
    /// Add actors to a live run; the run's orchestrator spawns and supervises them.
    Attach(AttachArgs),
    /// Run K actors on this host for a run whose learner is on another (`up --listen` there):
    /// supervises them here and bridges them to it over Zenoh. Ctrl-C removes them cleanly.
    Join(crate::join::JoinArgs),
    /// Run episodes with a trained policy (its mean action unless --stochastic); the last line
    /// is JSON with return_mean, return_std, length_mean, episodes.
    Eval(crate::eval::EvalArgs),
    /// Render a trained policy's deterministic episodes headless (MuJoCo's renderer, EGL) to an
    /// MP4 or animated GIF, with the task's Gymnasium camera at its frame rate; the last line is
    /// JSON with the frame counts and returns.
    Render(crate::render::RenderArgs),
    /// Draw learning curves of runs (one panel per task, the mean over seeds per config with a 95%
    /// bootstrap CI or ± std band) to PNG.
    Plot(crate::plot::PlotArgs),
    /// Tabulate a suite directory (scripts/suite.sh): per-seed CSV, and per task the mean,
    /// median, IQM and 95% bootstrap CIs over seeds, with every seed that did not complete named.
    Results(crate::results::ResultsArgs),
    /// Remove shared-memory resources that dead processes left behind (any run).
    Clean,
    /// Distributed vs serial env-steps/s on one config, 1M-step wall time, and the chunk
    /// topic's latency and throughput; the last line is JSON.
    Bench(crate::bench::BenchArgs),
}

#[derive(Args, Debug)]
pub struct AttachArgs {
    /// The live run's id (printed by `up`, and in its run dir's run.json).
    #[arg(long)]
    pub run: String,
    /// How many actors to add.
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub actors: u32,
    /// The run token [default: $PPO_RUN_TOKEN, else runs/<ID>/token]; `up` writes it into the
    /// run dir (owner-only) and prints where.
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct UpArgs {
    /// Run environment stepping and learning in this one process (the in-process baseline).
    #[arg(long, conflicts_with_all = ["actors", "name", "resume"])]
    pub serial: bool,
    /// Number of actor processes [default: 2].
    #[arg(long, value_name = "N")]
    pub actors: Option<u32>,
    /// Run id: names the run's shared-memory services [default: <task>-s<seed>-<unix time>].
    #[arg(long, value_name = "ID")]
    pub name: Option<String>,
    /// Continue the stopped run in this run dir (its config.toml, run.json and checkpoint). With
    /// a larger --total-steps the lr and std schedules are re-planned over the new total.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "sets", "task", "seed", "run_dir", "name"])]
    pub resume: Option<PathBuf>,
    /// Task, as `actor tasks` lists them (e.g. Hopper, Humanoid; "-v5" accepted); overrides the
    /// config's `task`.
    #[arg(long)]
    pub task: Option<String>,
    /// TOML config file (configs/default.toml, configs/paper.toml, configs/optimized.toml);
    /// without it configs/default.toml, built in. A file's [per_task.<task>] table applies when
    /// the run's task matches; --set wins over both.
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
    /// Record one deterministic episode every N iterations into <run dir>/videos/ as MP4 (the
    /// config's `video_every`); rendering shares the cores with the run.
    #[arg(long, value_name = "N")]
    pub video_every: Option<u64>,
    /// Run directory (must be new or empty) [default: runs/<task>-s<seed>-<unix time>].
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    /// Folder with Gymnasium's model files [default: $PPO_ASSETS_DIR, else the one set up at build].
    #[arg(long, value_name = "DIR")]
    pub assets: Option<PathBuf>,
    /// Take actors from other hosts (`orchestrator join`) on this endpoint: tls/ADDR:PORT (mutual
    /// TLS with certificates generated for the run) or tcp/ADDR:PORT (trusted networks only).
    /// Without it nothing listens.
    #[arg(long, value_name = "ENDPOINT", conflicts_with = "serial")]
    pub listen: Option<String>,
    /// Wait for K actors from other hosts before starting the learner, so the first round is
    /// shared among them too (needs --listen; others may join at any time regardless).
    #[arg(long, value_name = "K", default_value_t = 0, requires = "listen")]
    pub remote_actors: u32,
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
    transport::init_logging();
    // SAFETY: first thing in main; no thread and no model exist yet.
    unsafe { actor::task::route_mujoco_log() };
    let result = match cli.command {
        Command::Up(args) if args.serial => up_serial(&args),
        Command::Up(args) => up(&args),
        Command::Attach(args) => attach(&args),
        Command::Join(args) => crate::join::run(&args).map_err(|e| Failure {
            code: e.code,
            error: e.error,
        }),
        Command::Eval(args) if args.curve => crate::eval::run_curve(&args)
            .map(|(path, n)| {
                let json = serde_json::json!({ "curve": path, "policies": n });
                transport::print_stdout(&format!("{json}\n"));
            })
            .map_err(usage),
        Command::Eval(args) => crate::eval::run(&args)
            .map(|r| crate::eval::print(&r))
            .map_err(usage),
        Command::Render(args) => crate::render::prepare(&args)
            .map_err(usage)
            .and_then(|runner| {
                crate::render::run(&args, runner)
                    .map(|r| crate::render::print(&r))
                    .map_err(|error| Failure { code: 1, error })
            }),
        Command::Plot(args) => crate::plot::run(&args).map_err(usage),
        Command::Results(args) => crate::results::run(&args).map_err(usage),
        Command::Clean => clean(),
        Command::Bench(args) => {
            crate::bench::run(&args).map_err(|error| Failure { code: 1, error })
        }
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
/// A `[per_task.<name>]` table names a task, and its task_params are that task's.
pub fn check_task(name: &str, config: &PpoConfig) -> Result<(), String> {
    let spec = actor::task::find_task(name).map_err(|e| format!("names no task: {e}"))?;
    spec.resolve_params(&config.task_params)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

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
    if let Some(n) = args.video_every {
        sets.push(format!("video_every={n}"));
    }
    let config = PpoConfig::load_checking_tasks(args.config.as_deref(), &sets, &check_task)?;
    let spec = actor::task::find_task(&config.task)?;
    spec.resolve_params(&config.task_params)?;
    Ok(config)
}

fn up_serial(args: &UpArgs) -> Result<(), Failure> {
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

fn default_run_id(config: &PpoConfig) -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    format!("{}-s{}-{secs}", config.task, config.seed)
}

fn default_run_dir(config: &PpoConfig) -> PathBuf {
    PathBuf::from("runs").join(default_run_id(config))
}

/// run.json: what `--resume` and `attach` need to find a run again.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct RunInfo {
    run: String,
    actors: u32,
    assets: Option<PathBuf>,
}

fn up(args: &UpArgs) -> Result<(), Failure> {
    let (config, run, run_dir, actors, assets, resume) = match &args.resume {
        Some(dir) => {
            let info_path = dir.join("run.json");
            let text = std::fs::read_to_string(&info_path).map_err(|e| {
                usage(anyhow::anyhow!(
                    "{} cannot be read ({e}); is {} a run dir?",
                    info_path.display(),
                    dir.display()
                ))
            })?;
            let info: RunInfo = serde_json::from_str(&text)
                .map_err(|e| usage(anyhow::anyhow!("{} is damaged: {e}", info_path.display())))?;
            let mut sets = Vec::new();
            if let Some(n) = args.total_steps {
                sets.push(format!("total_timesteps={n}"));
            }
            let config = PpoConfig::load(Some(&dir.join("config.toml")), &sets).map_err(usage)?;
            let ckpt = learner::checkpoint::path_in(dir);
            if !ckpt.exists() {
                return Err(usage(anyhow::anyhow!(
                    "{} has no checkpoint.bin to resume from",
                    dir.display()
                )));
            }
            // Refuse a damaged checkpoint here, before any process starts.
            learner::checkpoint::load(&ckpt).map_err(usage)?;
            let actors = args.actors.unwrap_or(info.actors);
            let assets = args.assets.clone().or(info.assets);
            (config, info.run, dir.clone(), actors, assets, true)
        }
        None => {
            let config = resolve_config(args).map_err(usage)?;
            let run = args.name.clone().unwrap_or_else(|| default_run_id(&config));
            let run_dir = args
                .run_dir
                .clone()
                .unwrap_or_else(|| PathBuf::from("runs").join(&run));
            (
                config,
                run,
                run_dir,
                args.actors.unwrap_or(2),
                args.assets.clone(),
                false,
            )
        }
    };
    if !protocol::wire::valid_run_id(&run) {
        return Err(usage(anyhow::anyhow!(
            "run id '{run}': use 1–64 letters, digits, '-' or '_'"
        )));
    }
    if actors == 0 || actors as usize > config.max_actors {
        return Err(usage(anyhow::anyhow!(
            "--actors {actors}: must be in [1, max_actors = {}] (raise max_actors with --set)",
            config.max_actors
        )));
    }
    let listen = args
        .listen
        .as_deref()
        .map(transport::net::Endpoint::parse)
        .transpose()
        .map_err(|e| usage(anyhow::anyhow!("--listen {e}")))?;
    let spec = actor::task::find_task(&config.task).map_err(usage)?;
    let probe = actor::task::Env::new(
        spec,
        &actor::task::EnvOptions {
            assets: assets.clone(),
            params: config.task_params.clone(),
            ..Default::default()
        },
    )
    .map_err(usage)?;
    if !resume {
        check_run_dir_free(&run_dir).map_err(usage)?;
    }
    let token = match std::fs::read_to_string(run_dir.join(protocol::token::TOKEN_FILE)) {
        Ok(text) if resume && protocol::token::valid(text.trim()) => text.trim().to_string(),
        _ => protocol::token::generate()
            .map_err(|e| usage(anyhow::anyhow!("cannot make a run token: {e}")))?,
    };
    let mut plan = crate::runtime::RunPlan {
        run: run.clone(),
        run_dir: run_dir.clone(),
        config,
        actors,
        assets,
        obs_dim: probe.obs_dim(),
        act_dim: probe.act_dim(),
        resume,
        token,
        remote_actors: args.remote_actors,
        host: crate::remote::hostname(),
    };
    // Claim the run's name before writing anything: a refused `up` leaves no file behind.
    let ports = crate::runtime::claim(&plan).map_err(|e| {
        let code = if e
            .downcast_ref::<transport::TransportError>()
            .is_some_and(|t| matches!(t, transport::TransportError::RunExists { .. }))
        {
            2
        } else {
            1
        };
        Failure { code, error: e }
    })?;
    write_run_dir(&plan).map_err(usage)?;
    plan.run_dir = std::fs::canonicalize(&run_dir).unwrap_or(run_dir);
    println!(
        "run: {run}\nrun dir: {}\nrun token: {}/{} (owner-only; `actor --run {run} --token-file …` joins by hand)",
        plan.run_dir.display(),
        plan.run_dir.display(),
        protocol::token::TOKEN_FILE
    );
    let listener = match &listen {
        Some(endpoint) => Some(
            crate::remote::listen(&plan.run_dir, &run, &plan.token, endpoint, plan.actors)
                .map_err(|error| Failure { code: 1, error })?,
        ),
        None => None,
    };
    let runtime =
        crate::runtime::Runtime::new(plan, ports).map_err(|error| Failure { code: 1, error })?;
    let s = runtime.run().map_err(|error| Failure { code: 1, error })?;
    drop(listener);
    println!(
        "{}: {} steps in {:.1} s, final episode_return_mean {:.1}, {} KL early stops, {} actor and {} learner restarts, {} evictions{}",
        s.base.task,
        s.base.total_steps,
        s.base.wall_s,
        s.base.final_episode_return_mean,
        s.base.kl_early_stops,
        s.actor_restarts,
        s.learner_restarts,
        s.evictions,
        if s.completed {
            ""
        } else {
            " (stopped early; continue with --resume)"
        }
    );
    match (&s.stopped, s.completed) {
        (_, true) => Ok(()),
        (Some(crate::runtime::StopReason::Failed(why)), _) => Err(Failure {
            code: 3,
            error: anyhow::anyhow!("the run failed: {why}; the checkpoint and model are kept"),
        }),
        _ => Err(Failure {
            code: 1,
            error: anyhow::anyhow!("the run did not complete"),
        }),
    }
}

/// Writes config.toml, run.json and the run token (a resumed run: config.toml again, with its
/// new total_timesteps). A new run dir that cannot be written is removed again.
fn write_run_dir(plan: &crate::runtime::RunPlan) -> anyhow::Result<()> {
    let dir = &plan.run_dir;
    let existed = dir.exists();
    let write = || -> anyhow::Result<()> {
        if !plan.resume {
            prepare_run_dir(dir)?;
        }
        std::fs::write(dir.join("config.toml"), plan.config.to_toml())
            .map_err(|e| anyhow::anyhow!("writing {}/config.toml: {e}", dir.display()))?;
        if plan.resume {
            if !dir.join(protocol::token::TOKEN_FILE).exists() {
                protocol::token::write(dir, &plan.token)?;
            }
            return Ok(());
        }
        let info = RunInfo {
            run: plan.run.clone(),
            actors: plan.actors,
            assets: plan.assets.clone(),
        };
        crate::metrics::write_json_atomic(&dir.join("run.json"), &info)?;
        protocol::token::write(dir, &plan.token)
            .map_err(|e| anyhow::anyhow!("writing the run token into {}: {e}", dir.display()))?;
        Ok(())
    };
    let result = write();
    if result.is_err() && !plan.resume {
        if existed {
            for f in ["config.toml", "run.json", protocol::token::TOKEN_FILE] {
                let _ = std::fs::remove_file(dir.join(f));
            }
        } else {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
    result
}

fn attach(args: &AttachArgs) -> Result<(), Failure> {
    use protocol::wire::{Request, Response, Role, build_id};
    use transport::Control;
    if args.actors == 0 {
        return Err(usage(anyhow::anyhow!("--actors must be ≥ 1")));
    }
    let ports = transport::ClientPorts::open(&args.run, transport::Side::Client).map_err(usage)?;
    let token = protocol::token::find(args.token_file.as_deref(), &args.run)
        .map_err(|e| usage(anyhow::anyhow!(e)))?;
    let failure = |e: transport::TransportError| Failure {
        code: 1,
        error: e.into(),
    };
    let hello = Request::Hello {
        protocol_version: protocol::PROTOCOL_VERSION,
        build_id: build_id(),
        token: token.clone(),
        role: Role::Attacher,
        instance: protocol::wire::instance_id("attach"),
        pid: std::process::id(),
        host: None,
    };
    match ports
        .request(&hello, transport::CONTROL_TIMEOUT)
        .map_err(failure)?
    {
        Response::Welcome { .. } => {}
        Response::Refused { reason } => {
            return Err(usage(anyhow::anyhow!("the run refused: {reason}")));
        }
        other => {
            return Err(Failure {
                code: 1,
                error: anyhow::anyhow!("unexpected answer: {other:?}"),
            });
        }
    }
    let req = Request::Attach {
        token,
        actors: args.actors,
    };
    match ports
        .request(&req, transport::CONTROL_TIMEOUT)
        .map_err(failure)?
    {
        Response::Attached { indices } => {
            println!("attached actors {indices:?} to run {}", args.run);
            Ok(())
        }
        Response::Refused { reason } => Err(usage(anyhow::anyhow!("the run refused: {reason}"))),
        other => Err(Failure {
            code: 1,
            error: anyhow::anyhow!("unexpected answer: {other:?}"),
        }),
    }
}

fn clean() -> Result<(), Failure> {
    let removed = transport::cleanup_stale().map_err(|e| Failure {
        code: 1,
        error: e.into(),
    })?;
    println!("removed the stale resources of {removed} dead iceoryx2 node(s)");
    Ok(())
}

/// A run dir must be new or empty, so no run is overwritten; nothing is created here.
fn check_run_dir_free(dir: &Path) -> anyhow::Result<()> {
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
    Ok(())
}

/// Creates the run directory (checked free first) and checks that it is writable.
fn prepare_run_dir(dir: &Path) -> anyhow::Result<()> {
    check_run_dir_free(dir)?;
    std::fs::create_dir_all(dir)
        .map_err(|e| anyhow::anyhow!("cannot create run dir {}: {e}", dir.display()))?;
    let probe = dir.join(".write-test");
    std::fs::write(&probe, b"")
        .map_err(|e| anyhow::anyhow!("run dir {} is not writable: {e}", dir.display()))?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

/// A list argument, "1 2 4 8" or "1,2,4,8", each item parsed; `what` names the flag in errors.
pub fn list<T: std::str::FromStr>(text: &str, what: &str) -> anyhow::Result<Vec<T>> {
    text.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|w| !w.is_empty())
        .map(|w| {
            w.parse()
                .map_err(|_| anyhow::anyhow!("{what}: {w:?} is not valid"))
        })
        .collect()
}

#[cfg(test)]
mod list_tests {
    #[test]
    fn a_list_argument_splits_on_commas_and_spaces_and_names_a_bad_item() {
        assert_eq!(
            super::list::<u32>("1, 2 4", "x").expect("list"),
            vec![1, 2, 4]
        );
        let e = super::list::<u32>("1 two", "--seeds").expect_err("two");
        assert_eq!(e.to_string(), "--seeds: \"two\" is not valid");
    }
}
