//! `orchestrator up`: first [`resolve`] (the configuration, a new or resumed run directory, the
//! task's sizes, the run token; nothing written, nothing started), then [`launch`] (claim the
//! run's name, write the run dir's launch files, listen for other hosts, run).
//!
//! Must not touch: what a run does once it started (the run's modules).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use actor::task::TaskSpec;

use clap::Args;
use protocol::config::PpoConfig;
use protocol::run_dir::RunDir;
use transport::net::Endpoint;

use crate::exit::{Failure, error, failed, usage};
use crate::run::{RunPlan, StopReason};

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
    /// Task, as `actor tasks` lists them (e.g. Hopper, Humanoid; "-v5" accepted), or a task
    /// file's path ending in .toml (docs/TASKS.md); overrides the config's `task`.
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
    /// An rl-baselines3-zoo PPO hyperparameter file (hyperparams/ppo.yml): the --task's entry
    /// (T-v5, T-v4, … or T) mapped onto our keys over the config, SB3's defaults for what it
    /// leaves out; --set still applies after it, and its n_envs is the actor count unless
    /// --actors says otherwise.
    #[arg(
        long,
        value_name = "FILE.yml",
        requires = "task",
        conflicts_with = "resume"
    )]
    pub zoo: Option<PathBuf>,
    /// Print the resolved config.toml (and with --zoo the mapping table), start nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Overrides the config's `seed`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Overrides the config's `total_timesteps`.
    #[arg(long, value_name = "N")]
    pub total_steps: Option<u64>,
    /// Stop after the first iteration past S seconds of the run's wall clock, with the checkpoint
    /// and model, exit 0 (the config's `max_wall_s`); with --resume, a larger S continues a run
    /// that stopped at its budget
    #[arg(long, value_name = "S")]
    pub max_wall_s: Option<f64>,
    /// Record one deterministic episode every N iterations into <run dir>/videos/ as MP4 (the
    /// config's `video_every`); rendering shares the cores with the run.
    #[arg(long, value_name = "N")]
    pub video_every: Option<u64>,
    /// Run directory (must be new or empty) [default: runs/<task>-s<seed>-<unix time>].
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
    #[command(flatten)]
    pub assets: actor::cli::Assets,
    /// Take actors from other hosts (`orchestrator join`) on this endpoint: tls/ADDR:PORT (mutual
    /// TLS with certificates generated for the run) or tcp/ADDR:PORT (trusted networks only).
    /// Without it nothing listens.
    #[arg(long, value_name = "ENDPOINT", conflicts_with = "serial")]
    pub listen: Option<String>,
    /// Listen with the credentials `orchestrator credentials --out DIR` made (needs --listen):
    /// the run takes its id and token from them; unreadable or mismatched files are refused
    /// before anything starts [default: new ones, written into <run dir>/remote/].
    #[arg(long, value_name = "DIR", requires = "listen")]
    pub credentials: Option<PathBuf>,
    /// Wait for K actors from other hosts before starting the learner, so the first round is
    /// shared among them too (needs --listen; others may join at any time regardless).
    #[arg(long, value_name = "K", default_value_t = 0, requires = "listen")]
    pub remote_actors: u32,
}

/// run.json: what `--resume` and `attach` need to find a run again.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct RunInfo {
    run: String,
    actors: u32,
    assets: Option<PathBuf>,
}

/// A `[per_task.<name>]` table names a task, and its task_params are that task's.
fn check_task(name: &str, config: &PpoConfig) -> Result<(), String> {
    let spec = actor::task::find_task(name).map_err(|e| format!("names no task: {e}"))?;
    spec.resolve_params(&config.task_params)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

/// What `up`'s config file, `--zoo`, `--set` and flags resolve to, once: what launch, `--serial`
/// and `--dry-run` all use (nothing started, nothing written).
pub struct Settings {
    /// learner_threads as the run records it ([`learner_threads`]).
    pub config: PpoConfig,
    /// The config's task, found and its parameters checked.
    pub task: Arc<TaskSpec>,
    /// Actor processes (`--serial`: the one in-process collector).
    pub actors: u32,
    pub zoo: Option<crate::zoo::ZooMapping>,
}

/// [`Settings`] of `args`: the config file, then the zoo entry, then --set, then the flag
/// shorthands.
pub fn settings(args: &UpArgs) -> anyhow::Result<Settings> {
    let zoo = match (&args.zoo, &args.task) {
        (Some(file), Some(task)) => Some(crate::zoo::read(file, task)?),
        _ => None,
    };
    let mut sets = zoo.as_ref().map(|z| z.sets.clone()).unwrap_or_default();
    sets.extend(args.sets.iter().cloned());
    if let Some(task) = &args.task {
        sets.push(format!("task=\"{task}\""));
    }
    if let Some(seed) = args.seed {
        sets.push(format!("seed={seed}"));
    }
    sets.extend(budget_sets(args));
    if let Some(n) = args.video_every {
        sets.push(format!("video_every={n}"));
    }
    let config = PpoConfig::load_checking_tasks(args.config.as_deref(), &sets, &check_task)?;
    let task = actor::task::find_task(&config.task)?;
    task.resolve_params(&config.task_params)?;
    check_video(&config)?;
    // As the one-actor distributed run it equals, a serial run resolves with one actor.
    let actors = match args.serial {
        true => 1,
        false => args.actors.or(zoo.as_ref().map(|z| z.actors)).unwrap_or(2),
    };
    let config = PpoConfig {
        learner_threads: learner_threads(&config, actors),
        ..config
    };
    Ok(Settings {
        config,
        task,
        actors,
        zoo,
    })
}

/// `up --dry-run`: the resolved settings (and the zoo mapping) on stdout; nothing started.
pub fn dry_run(args: &UpArgs) -> Result<(), Failure> {
    let settings = settings(args).map_err(usage)?;
    let mut out = String::new();
    if let Some(z) = &settings.zoo {
        out.push_str(&crate::zoo::describe(z));
    }
    out.push_str(&format!(
        "# actors = {}\n{}",
        settings.actors,
        settings.config.to_toml()
    ));
    stdio::print_stdout(&out);
    Ok(())
}

/// A run that records videos (`video_every`) needs rendering's system packages: checked before
/// anything starts, so it fails at once with the command that installs them.
fn check_video(config: &PpoConfig) -> anyhow::Result<()> {
    if config.video_every > 0 {
        crate::replay::render::check_system(true)?;
    }
    Ok(())
}

/// The run's task built once, as its actors will: the model loads, every name resolves and the
/// parameters fit, or the error, before anything is written.
fn probe(
    task: &Arc<TaskSpec>,
    config: &PpoConfig,
    assets: Option<PathBuf>,
) -> anyhow::Result<actor::task::Env> {
    let options = actor::task::EnvOptions {
        assets,
        params: config.task_params.clone(),
        ..Default::default()
    };
    Ok(actor::task::Env::new(task.clone(), &options)?)
}

/// `up --serial`: the whole run in this process.
pub fn serial(args: &UpArgs) -> Result<(), Failure> {
    let Settings { config, task, .. } = settings(args).map_err(usage)?;
    crate::run::serial::check(&config).map_err(usage)?;
    // The model loads and every name resolves before the run dir is made.
    probe(&task, &config, args.assets.dir.clone()).map_err(usage)?;
    let run_dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(default_run_id(&config, &task)));
    prepare_run_dir(&run_dir).map_err(usage)?;
    println!("run dir: {}", run_dir.display());
    let outcome = crate::run::serial::run(&config, &task, &run_dir, args.assets.dir.as_deref())
        .map_err(error)?;
    let s = &outcome.summary;
    println!(
        "{}: {} steps in {:.1} s, final episode_return_mean {:.1} (last {} episodes), {} KL early stops",
        s.task,
        s.total_steps,
        s.wall_s,
        s.final_episode_return_mean,
        crate::run::metrics::EPISODE_WINDOW.min(s.episodes as usize),
        s.kl_early_stops
    );
    Ok(())
}

/// `<task>-s<seed>-<unix seconds>`, the task by its name (a task file's `name`).
fn default_run_id(config: &PpoConfig, task: &TaskSpec) -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let name: String = (task.name.chars())
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("{name}-s{}-{secs}", config.seed)
}

/// Where a run starts from: a run dir to continue, or new settings.
enum Start {
    Resume(PathBuf),
    New(Box<Settings>),
}

/// What `up` decided before anything starts.
pub struct Resolved {
    plan: RunPlan,
    listen: Option<Endpoint>,
    credentials: Option<crate::remote::CredentialFiles>,
    /// A resumed run whose checkpoint is its last iteration: there is nothing to run.
    /// A resumed run that has nothing left to run: why (its last iteration, or its wall budget).
    complete: Option<String>,
}

/// A stopped run to continue: its config.toml (with a new total), run.json and checkpoint, and
/// the task its copy holds, and whether that checkpoint is already the run's last iteration
/// (nothing is left to do), or its wall budget is spent: why.
fn resume_run(
    args: &UpArgs,
    dir: &Path,
) -> Result<(PpoConfig, Arc<TaskSpec>, RunInfo, Option<String>), Failure> {
    let files = RunDir::new(dir);
    let info_path = files.run_info();
    let text = std::fs::read_to_string(&info_path).map_err(|e| {
        usage(anyhow::anyhow!(
            "{} cannot be read ({e}); is {} a run dir?",
            info_path.display(),
            dir.display()
        ))
    })?;
    let info: RunInfo = serde_json::from_str(&text)
        .map_err(|e| usage(anyhow::anyhow!("{} is damaged: {e}", info_path.display())))?;
    let config = PpoConfig::load(Some(&files.config()), &budget_sets(args)).map_err(usage)?;
    check_video(&config).map_err(usage)?;
    let ckpt = files.checkpoint();
    if !ckpt.exists() {
        return Err(usage(anyhow::anyhow!(
            "{} has no {} to resume from",
            dir.display(),
            protocol::run_dir::CHECKPOINT
        )));
    }
    // Refuse a damaged checkpoint, or a task copy that changed, here, before any process starts.
    let learner = learner::checkpoint::load(&ckpt).map_err(usage)?;
    let (spec, hash) = crate::run::task::of_run(&config.task, dir).map_err(usage)?;
    if let Some(now) = &hash {
        let hash = learner.task_hash.as_deref();
        crate::run::task::check_hash(&ckpt, &config.task, hash, &spec, now).map_err(usage)?;
    }
    let complete = if learner.iteration >= config.iterations() {
        Some(format!("{} iterations", config.iterations()))
    } else {
        let wall = crate::run::reporter::wall_so_far(dir).map_err(usage)?;
        config.past_wall_budget(wall).then(|| {
            format!(
                "its wall budget: {wall:.0} s of max_wall_s = {}",
                config.max_wall_s
            )
        })
    };
    Ok((config, spec, info, complete))
}

/// The run's length as the command line sets it: --total-steps and --max-wall-s (the keys a
/// resumed run may change).
fn budget_sets(args: &UpArgs) -> Vec<String> {
    let steps = args.total_steps.map(|n| format!("total_timesteps={n}"));
    let wall = args.max_wall_s.map(|s| format!("max_wall_s={s}"));
    steps.into_iter().chain(wall).collect()
}

/// learner_threads as the run records it (a resumed run keeps it, and with it its numbers):
/// as set, or for 0 this host's cores; where actors collect while the learner trains
/// (max_policy_lag > 0), those the `actors` spawned here leave it, at least 2.
fn learner_threads(config: &PpoConfig, actors: u32) -> usize {
    if config.learner_threads > 0 {
        return config.learner_threads;
    }
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    if config.max_policy_lag == 0 {
        cores
    } else {
        cores.saturating_sub(actors as usize).max(2)
    }
}

/// Everything `up` needs, checked: the configuration, a valid run id and actor count, the task's
/// sizes (the model loads), a free run dir (or the resumed one: `--resume D`, or a run dir that
/// holds this very run, as a requeued job finds it) and the run token.
pub fn resolve(args: &UpArgs) -> Result<Resolved, Failure> {
    let listen = args
        .listen
        .as_deref()
        .map(Endpoint::parse)
        .transpose()
        .map_err(|e| usage(anyhow::anyhow!("--listen {e}")))?;
    let premade = match (&args.credentials, &listen) {
        (Some(dir), Some(endpoint)) => {
            Some(crate::remote::read_premade(dir, endpoint.is_tls()).map_err(usage)?)
        }
        _ => None,
    };
    let named = args
        .name
        .clone()
        .or_else(|| premade.as_ref().map(|p| p.joiners.run.clone()));
    // A new run's settings; a resumed run's (--resume, or a requeued job's) come from its run dir.
    let start = match &args.resume {
        Some(dir) => Start::Resume(dir.clone()),
        None => {
            let fresh = settings(args).map_err(usage)?;
            match requeued(args, named.as_deref(), &fresh)? {
                Some(dir) => Start::Resume(dir),
                None => Start::New(Box::new(fresh)),
            }
        }
    };
    let resume = matches!(start, Start::Resume(_));
    let mut complete = None;
    let (config, task, run, run_dir, actors, assets) = match start {
        Start::Resume(dir) => {
            let (config, task, info, done) = resume_run(args, &dir)?;
            complete = done;
            let actors = args.actors.unwrap_or(info.actors);
            let assets = args.assets.dir.clone().or(info.assets);
            (config, task, info.run, dir, actors, assets)
        }
        Start::New(fresh) => {
            let Settings {
                config,
                task,
                actors,
                ..
            } = *fresh;
            let run = named
                .clone()
                .unwrap_or_else(|| default_run_id(&config, &task));
            let run_dir = args
                .run_dir
                .clone()
                .unwrap_or_else(|| PathBuf::from("runs").join(&run));
            let assets = args.assets.dir.clone();
            (config, task, run, run_dir, actors, assets)
        }
    };
    check_identity(&run, named.as_deref(), &run_dir, args, premade.as_ref())?;
    if actors == 0 || actors as usize > config.max_actors {
        return Err(usage(anyhow::anyhow!(
            "--actors {actors}: must be in [1, max_actors = {}] (raise max_actors with --set)",
            config.max_actors
        )));
    }
    let probe = probe(&task, &config, assets.clone()).map_err(usage)?;
    if !resume {
        check_run_dir_free(&run_dir).map_err(usage)?;
    }
    let token = run_token(&run_dir, resume, premade.as_ref())?;
    let plan = RunPlan {
        run,
        run_dir,
        config,
        task,
        actors,
        assets,
        obs_dim: probe.obs_dim(),
        act_dim: probe.act_dim(),
        resume,
        token,
        remote_actors: args.remote_actors,
        host: crate::remote::hostname(),
    };
    Ok(Resolved {
        plan,
        listen,
        credentials: premade,
        complete,
    })
}

/// The run's id is valid, and the one `--name` or the credentials name.
fn check_identity(
    run: &str,
    named: Option<&str>,
    run_dir: &Path,
    args: &UpArgs,
    premade: Option<&crate::remote::CredentialFiles>,
) -> Result<(), Failure> {
    if !protocol::wire::valid_run_id(run) {
        return Err(usage(anyhow::anyhow!(
            "run id '{run}': use 1–64 letters, digits, '-' or '_'"
        )));
    }
    if let Some(name) = named.filter(|n| *n != run) {
        return Err(usage(anyhow::anyhow!(
            "{} holds run '{run}', not '{name}' (--name or the credentials' run); choose another --run-dir",
            run_dir.display()
        )));
    }
    if let (Some(p), Some(dir)) = (premade, args.credentials.as_ref())
        && p.joiners.run != run
    {
        return Err(usage(anyhow::anyhow!(
            "--credentials {} are run '{}'s, not run '{run}'s; leave --name out (the run takes the credentials' id), or make credentials for '{run}'",
            dir.display(),
            p.joiners.run
        )));
    }
    Ok(())
}

/// The run token: premade credentials' (a resumed run's must be the same), else a resumed
/// run's own, else a new one.
fn run_token(
    run_dir: &Path,
    resume: bool,
    premade: Option<&crate::remote::CredentialFiles>,
) -> Result<String, Failure> {
    let path = RunDir::new(run_dir).token();
    let kept = std::fs::read_to_string(&path).ok();
    let kept = kept
        .as_deref()
        .map(str::trim)
        .filter(|t| resume && protocol::token::valid(t));
    match (premade, kept) {
        (Some(p), Some(kept)) if !protocol::token::matches(&p.joiners.token, kept) => {
            Err(usage(anyhow::anyhow!(
                "--credentials hold another token than the run's {}: pass the credentials the run started with",
                path.display()
            )))
        }
        (Some(p), _) => Ok(p.joiners.token.clone()),
        (None, Some(kept)) => Ok(kept.to_string()),
        (None, None) => protocol::token::generate()
            .map_err(|e| usage(anyhow::anyhow!("cannot make a run token: {e}"))),
    }
}

/// A job started again with the same command (a requeue, a preemption) finds its run dir
/// holding a run: that run is continued when its config.toml is this command's configuration
/// (learner_threads = 0 takes the run's), refused when it differs. `None`: the run dir is new
/// (or empty), or none was named (the default's name holds the time, so it is always new).
fn requeued(
    args: &UpArgs,
    name: Option<&str>,
    fresh: &Settings,
) -> Result<Option<PathBuf>, Failure> {
    let dir = match (&args.run_dir, name) {
        (Some(dir), _) => dir.clone(),
        (None, Some(name)) => PathBuf::from("runs").join(name),
        (None, None) => return Ok(None),
    };
    let files = RunDir::new(&dir);
    if !files.config().exists() || !files.run_info().exists() {
        return Ok(None);
    }
    let wanted = &fresh.config;
    let stored = PpoConfig::load(Some(&files.config()), &[]).map_err(|e| {
        usage(anyhow::anyhow!(
            "{} holds a run whose config.toml does not load ({e}); choose another --run-dir",
            dir.display()
        ))
    })?;
    let wanted = PpoConfig {
        learner_threads: match wanted.learner_threads {
            0 => stored.learner_threads,
            n => n,
        },
        task: same_task(fresh, &stored, &dir, args.assets.dir.as_deref())
            .map_err(usage)?
            .unwrap_or(wanted.task.clone()),
        ..wanted.clone()
    };
    if let Some(key) = first_difference(&wanted, &stored) {
        return Err(usage(anyhow::anyhow!(
            "run dir {} holds a run of another configuration ({key} differs); to continue that run use `up --resume {}`, else choose another --run-dir (nothing was changed)",
            dir.display(),
            dir.display()
        )));
    }
    println!("run dir {} holds this run: resuming it", dir.display());
    Ok(Some(dir))
}

/// A task file's run names its copy (`task/…`): `stored.task` when `wanted`'s task file and
/// its model files hash as that copy does, so the same command finds the same task.
fn same_task(
    wanted: &Settings,
    stored: &PpoConfig,
    run_dir: &Path,
    assets: Option<&Path>,
) -> anyhow::Result<Option<String>> {
    if wanted.config.task == stored.task {
        return Ok(None);
    }
    let (_, Some(recorded)) = crate::run::task::of_run(&stored.task, run_dir)? else {
        return Ok(None);
    };
    let bundle = actor::task::bundle::collect(&wanted.task, &wanted.config.task_params, assets)?;
    Ok((bundle.hash() == recorded).then(|| stored.task.clone()))
}

/// The first key whose value differs between two configurations, as config.toml spells it.
fn first_difference(a: &PpoConfig, b: &PpoConfig) -> Option<String> {
    let table = |c: &PpoConfig| toml::from_str::<toml::Table>(&c.to_toml()).unwrap_or_default();
    let (a, b) = (table(a), table(b));
    let keys = a.keys().chain(b.keys().filter(|k| !a.contains_key(*k)));
    keys.filter(|k| a.get(*k) != b.get(*k))
        .map(|k| k.to_string())
        .next()
}

/// Claims the run's name, writes the run dir's launch files, listens for other hosts when asked,
/// and runs to the end; the exit code says how it ended.
pub fn launch(resolved: Resolved) -> Result<(), Failure> {
    let Resolved {
        mut plan,
        listen,
        credentials,
        complete,
    } = resolved;
    if let Some(why) = complete {
        // A requeued job of a run that already ended: done, and nothing is touched.
        println!(
            "run {} in {} is complete ({why}); nothing to do (a larger --total-steps or --max-wall-s with --resume extends it)",
            plan.run,
            plan.run_dir.display(),
        );
        return Ok(());
    }
    crate::run::check_shared_memory(&plan).map_err(usage)?;
    if let Some(endpoint) = &listen {
        crate::remote::check_listen(&plan, endpoint, credentials.as_ref()).map_err(usage)?;
    }
    // Claim the run's name before writing anything: a refused `up` leaves no file behind.
    let ports = crate::run::claim(&plan).map_err(|e| {
        let taken = e
            .downcast_ref::<transport::TransportError>()
            .is_some_and(|t| matches!(t, transport::TransportError::RunExists { .. }));
        if taken { usage(e) } else { error(e) }
    })?;
    write_run_dir(&mut plan).map_err(usage)?;
    let run_dir = std::mem::take(&mut plan.run_dir);
    plan.run_dir = std::fs::canonicalize(&run_dir).unwrap_or(run_dir);
    let (run, dir) = (plan.run.clone(), plan.run_dir.display().to_string());
    println!(
        "run: {run}\nrun dir: {dir}\nrun token: {dir}/{} (owner-only; `actor --run {run} --token-file …` joins by hand)",
        protocol::run_dir::TOKEN
    );
    let listener = match &listen {
        Some(endpoint) => {
            let listener = crate::remote::listen(&plan, endpoint, credentials.as_ref());
            Some(listener.map_err(error)?)
        }
        None => None,
    };
    let plan_budget = plan.config.max_wall_s;
    let runtime = crate::run::runtime::Runtime::new(plan, ports)
        .map_err(error)?
        .with_listener(listener);
    let s = runtime.run().map_err(error)?;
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
        match (&s.stopped, s.completed) {
            (_, true) => String::new(),
            (Some(StopReason::WallBudget), _) => format!(
                " (stopped at its wall budget, max_wall_s = {}; --resume with a larger --max-wall-s continues it)",
                plan_budget
            ),
            _ => " (stopped early; continue with --resume)".into(),
        }
    );
    match (&s.stopped, s.completed) {
        (_, true) | (Some(StopReason::WallBudget), _) => Ok(()),
        (Some(StopReason::Failed(why)), _) => Err(failed(anyhow::anyhow!(
            "the run failed: {why}; the checkpoint and model are kept"
        ))),
        _ => Err(error(anyhow::anyhow!("the run did not complete"))),
    }
}

/// Writes the task's bundle (config.task then names its copy), config.toml, run.json and the
/// run token (a resumed run: config.toml again, with its new total_timesteps). A new run dir that
/// cannot be written is removed again.
fn write_run_dir(plan: &mut RunPlan) -> anyhow::Result<()> {
    let dir = plan.run_dir.clone();
    let dir = &dir;
    let files = RunDir::new(dir);
    let existed = dir.exists();
    let mut write = || -> anyhow::Result<()> {
        if !plan.resume {
            prepare_run_dir(dir)?;
            crate::run::task::install(&mut plan.config, &plan.task, dir, plan.assets.as_deref())?;
        }
        protocol::file::write_atomic(&files.config(), plan.config.to_toml().as_bytes())
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", files.config().display()))?;
        if plan.resume {
            if !files.token().exists() {
                protocol::token::write(dir, &plan.token)?;
            }
            return Ok(());
        }
        let info = RunInfo {
            run: plan.run.clone(),
            actors: plan.actors,
            assets: plan.assets.clone(),
        };
        crate::run::metrics::write_json_atomic(&files.run_info(), &info)?;
        protocol::token::write(dir, &plan.token)
            .map_err(|e| anyhow::anyhow!("writing the run token into {}: {e}", dir.display()))?;
        Ok(())
    };
    let result = write();
    if result.is_err() && !plan.resume {
        if existed {
            for f in files.launch_files() {
                let _ = std::fs::remove_file(f);
            }
            let _ = std::fs::remove_dir_all(files.task());
        } else {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
    result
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learner_threads_is_kept_when_set_and_otherwise_leaves_overlapping_actors_their_cores() {
        let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
        let sync = PpoConfig::default();
        let lagged = PpoConfig {
            max_policy_lag: 1,
            pipelined: true,
            ..PpoConfig::default()
        };
        for config in [&sync, &lagged] {
            let set = PpoConfig {
                learner_threads: 3,
                ..config.clone()
            };
            assert_eq!(learner_threads(&set, 2), 3, "as set");
        }
        // Synchronous rounds: the actors wait while the learner trains.
        assert_eq!(learner_threads(&sync, 2), cores);
        assert_eq!(learner_threads(&lagged, 1), cores.saturating_sub(1).max(2));
        assert_eq!(
            learner_threads(&lagged, 64),
            2,
            "at least the two networks' threads"
        );
    }
}
