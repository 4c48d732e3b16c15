//! `actor step` (drive a task over stdin/stdout JSON lines) and `actor bench` (task cost over physics).

use std::io::{BufRead, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;
use serde_json::json;

use crate::task::{Env, EnvOptions, TaskSpec, builtin, find_task};

#[derive(Parser, Debug)]
#[command(
    name = "actor",
    version = protocol::long_version(env!("PPO_COMMIT")),
    about = "Actor process: owns one Gymnasium-v5 MuJoCo environment",
    long_about = "Actor process: owns one Gymnasium-v5 MuJoCo environment.\n\n\
        `actor --run ID` joins a live run (started by `orchestrator up`) and collects for it;\n\
        without --index the orchestrator assigns one. `actor step` and `actor bench` work alone.",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    /// Join this live run as an actor.
    #[arg(long)]
    pub run: Option<String>,
    /// Actor index within the run [default: assigned by the orchestrator].
    #[arg(long, requires = "run")]
    pub index: Option<u32>,
    /// Join as the run's evaluator instead (the orchestrator starts it when eval_every > 0):
    /// score the learner's policies in deterministic episodes; never collect training data.
    #[arg(long, requires = "run", conflicts_with = "index")]
    pub evaluate: bool,
    /// Continue the episodes this index left in the run dir when the run stopped (`up` passes it
    /// to a resumed run's first actors).
    #[arg(long, requires = "run", conflicts_with = "evaluate")]
    pub resume: bool,
    /// The run token [default: $PPO_RUN_TOKEN, else runs/<ID>/token]; `up` writes it into the
    /// run dir (owner-only).
    #[arg(long, value_name = "FILE", requires = "run")]
    pub token_file: Option<std::path::PathBuf>,
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Step a task with actions read from stdin, one JSON array per line; writes JSON lines.
    ///
    /// Output: first {"reset":true,"obs":[...]}, then for each action
    /// {"obs":[...],"reward":r,"terminated":b,"truncated":b,"reward_terms":{name:value,...}};
    /// after a step that terminated or truncated, another {"reset":true,"obs":[...]} line. Floats
    /// round-trip exactly.
    Step(StepArgs),
    /// Env-steps/s of a task against a bare loop of frame_skip mj_step calls on the same model.
    Bench(BenchArgs),
    /// The tasks: Gymnasium id, observation and action sizes, action bounds, frame skip, dt,
    /// time limit and every parameter with its default (the names `task_params.*` takes).
    ///
    /// With --file, one task file resolved against its model: each observation part with its
    /// size, the action's size and bounds, the reward terms, the health rule and reset steps.
    /// With --show, a built-in's task file, to start a task of one's own from.
    Tasks(TasksArgs),
}

/// `--assets DIR`, the same wherever a task's model files are loaded (here and in the
/// orchestrator's up, join, eval and render).
#[derive(Args, Debug, Clone, Default)]
pub struct Assets {
    /// Folder with Gymnasium's model files [default: $PPO_ASSETS_DIR, else a release's
    /// share/ppo-iox/third_party/assets beside the binary, else the one set up at build].
    #[arg(long = "assets", value_name = "DIR")]
    pub dir: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct TasksArgs {
    /// Only the names, one per line (for scripts).
    #[arg(long, conflicts_with_all = ["json", "file", "show"])]
    pub names: bool,
    /// Describe this task file (a path ending in .toml) instead of the built-in tasks.
    #[arg(long, value_name = "FILE", conflicts_with = "show")]
    pub file: Option<PathBuf>,
    /// Print the task file of this built-in task (e.g. Hopper).
    #[arg(long, value_name = "TASK", conflicts_with = "json")]
    pub show: Option<String>,
    /// One JSON object per line and task.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub assets: Assets,
}

#[derive(Args, Debug)]
pub struct TaskArgs {
    /// Task name, as `actor tasks --names` lists them (case-insensitive, "-v5" suffix accepted),
    /// or a task file's path ending in .toml.
    #[arg(long)]
    pub task: String,
    /// Seed of the reset-noise RNG.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub assets: Assets,
}

#[derive(Args, Debug)]
pub struct StepArgs {
    #[command(flatten)]
    pub task: TaskArgs,
    /// Every reset puts qpos = qpos0 and qvel = 0 exactly (Reacher's goal at its qpos0 too).
    #[arg(long)]
    pub zero_reset_noise: bool,
    /// Time limit in steps [default: Gymnasium's, 1000 or Reacher's 50].
    #[arg(long, value_name = "N")]
    pub max_episode_len: Option<usize>,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    pub task: TaskArgs,
    /// Env steps per measured round (three rounds each for the task and the bare loop).
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
}

/// An error with the exit code it deserves: 2 for usage and input errors, 1 otherwise.
#[derive(Debug)]
pub struct Failure {
    pub code: u8,
    pub error: anyhow::Error,
}

impl Failure {
    fn usage(error: impl Into<anyhow::Error>) -> Failure {
        Failure {
            code: 2,
            error: error.into(),
        }
    }
}

impl From<anyhow::Error> for Failure {
    /// Exit 1, or [`protocol::exit::INCURABLE`] when a file cannot be written for a reason no
    /// restart cures (the supervisor then stops instead of restarting into it).
    fn from(error: anyhow::Error) -> Failure {
        let cause: &(dyn std::error::Error + 'static) = error.as_ref();
        let code = if protocol::exit::is_incurable(cause) {
            protocol::exit::INCURABLE
        } else {
            1
        };
        Failure { code, error }
    }
}

/// Runs the parsed command line and reports a failure on stderr.
pub fn main_with(cli: Cli) -> ExitCode {
    transport::stop::install();
    stdio::init_logging();
    // SAFETY: first thing in main; no thread and no model exist yet.
    unsafe { crate::task::route_mujoco_log() };
    let result = match (cli.command, cli.run) {
        (Some(Command::Step(args)), _) => step(&args),
        (Some(Command::Bench(args)), _) => bench(&args),
        (Some(Command::Tasks(args)), _) => tasks(&args),
        (None, Some(run)) if cli.evaluate => {
            crate::evaluate::run(&run, cli.token_file.as_deref()).map_err(Failure::from)
        }
        (None, Some(run)) => {
            crate::process::run(&run, cli.index, cli.token_file.as_deref(), cli.resume)
                .map_err(Failure::from)
        }
        (None, None) => Err(Failure::usage(anyhow::anyhow!(
            "pass --run ID to join a run, or a subcommand (step, bench, tasks); see --help"
        ))),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            stdio::print_stderr(&format!("actor: error: {:#}", f.error));
            ExitCode::from(f.code)
        }
    }
}

fn make_env(args: &TaskArgs, options: EnvOptions) -> Result<Env, Failure> {
    let spec = find_task(&args.task).map_err(Failure::usage)?;
    let options = EnvOptions {
        assets: args.assets.dir.clone(),
        seed: args.seed,
        ..options
    };
    Env::new(spec, &options).map_err(env_failure)
}

/// An environment error with its exit code: 2 where the user's input is at fault.
fn env_failure(e: crate::task::EnvError) -> Failure {
    if e.is_usage() {
        Failure::usage(e)
    } else {
        Failure::from(anyhow::Error::new(e))
    }
}

fn tasks(args: &TasksArgs) -> Result<(), Failure> {
    if let Some(name) = &args.show {
        stdio::print_stdout(builtin::text(name).map_err(Failure::usage)?);
        return Ok(());
    }
    let specs = match &args.file {
        Some(file) => vec![std::sync::Arc::new(
            TaskSpec::load(file).map_err(Failure::usage)?,
        )],
        None => builtin::all().to_vec(),
    };
    let mut out = String::new();
    for spec in specs {
        if args.names {
            out += &format!("{}\n", spec.name);
            continue;
        }
        let options = EnvOptions {
            assets: args.assets.dir.clone(),
            ..EnvOptions::default()
        };
        let env = Env::new(spec.clone(), &options).map_err(env_failure)?;
        out += &if args.json {
            format!("{}\n", describe(&spec, &env))
        } else if args.file.is_some() {
            describe_text(&spec, &env)
        } else {
            summary_line(&spec, &env)
        };
    }
    stdio::print_stdout(&out);
    Ok(())
}

/// A task resolved against its model, as JSON.
fn describe(spec: &TaskSpec, env: &Env) -> serde_json::Value {
    let (low, high) = env.action_bounds();
    let params: serde_json::Map<String, serde_json::Value> = spec
        .params
        .0
        .iter()
        .map(|p| {
            // Every value as the text `--set task_params.NAME=` takes; a string unquoted.
            let text = match &p.default {
                crate::task::ParamValue::Text(t) => t.clone(),
                other => other.to_string(),
            };
            (p.name.clone(), json!(text))
        })
        .collect();
    let parts: Vec<serde_json::Value> = env
        .obs_parts()
        .into_iter()
        .map(|(kind, size)| json!({"kind": kind, "size": size}))
        .collect();
    let rewards: Vec<serde_json::Value> = spec
        .reward
        .iter()
        .map(|t| json!({"name": t.name(), "kind": t.kind()}))
        .collect();
    json!({
        "task": spec.name,
        "gym_id": spec.gym_id(),
        "obs_dim": env.obs_dim(),
        "act_dim": env.act_dim(),
        "action_low": low,
        "action_high": high,
        "frame_skip": env.frame_skip(),
        "dt": env.dt(),
        "max_episode_len": spec.max_episode_len(),
        "params": params,
        "observation": parts,
        "reward": rewards,
        "health": spec.health.require.iter().map(|c| c.kind()).collect::<Vec<_>>(),
        "terminate_when_unhealthy": env.terminates_when_unhealthy(),
        "reset": spec.reset.iter().map(|r| r.kind()).collect::<Vec<_>>(),
    })
}

/// `actor tasks --file`: the task part by part.
fn describe_text(spec: &TaskSpec, env: &Env) -> String {
    let (low, high) = env.action_bounds();
    let kinds = |kinds: Vec<&str>| kinds.join(", ");
    let parts: Vec<String> = env
        .obs_parts()
        .into_iter()
        .map(|(kind, size)| format!("{kind} {size}"))
        .collect();
    let rewards: Vec<String> = spec
        .reward
        .iter()
        .map(|t| format!("{} ({})", t.name(), t.kind()))
        .collect();
    let bounds: Vec<String> = low
        .iter()
        .zip(high)
        .map(|(l, h)| format!("[{l}, {h}]"))
        .collect();
    let params: Vec<String> = spec
        .params
        .0
        .iter()
        .map(|p| format!("{} = {}", p.name, p.default))
        .collect();
    let none = |s: String| if s.is_empty() { "none".to_string() } else { s };
    format!(
        "{} ({}), {}\n  observation {}: {}\n  action {}: {}\n  frame_skip {}  dt {}  \
         limit {}\n  reward: {}\n  health: {}\n  reset: {}\n  \
         task_params: {}\n",
        spec.gym_id(),
        spec.origin.label(),
        spec.model_label(env.params()),
        env.obs_dim(),
        parts.join(", "),
        env.act_dim(),
        bounds.join(" "),
        env.frame_skip(),
        env.dt(),
        spec.max_episode_len(),
        rewards.join(", "),
        health(spec, env),
        none(kinds(spec.reset.iter().map(|r| r.kind()).collect())),
        none(params.join(", ")),
    )
}

/// The health rules and what an unhealthy step does; "none" for a task without rules (which
/// never terminates, whatever its `terminate` setting says).
fn health(spec: &TaskSpec, env: &Env) -> String {
    let rules: Vec<&str> = spec.health.require.iter().map(|c| c.kind()).collect();
    match (rules.is_empty(), env.terminates_when_unhealthy()) {
        (true, _) => "none".to_string(),
        (false, true) => format!(
            "{} (an unhealthy step terminates the episode)",
            rules.join(", ")
        ),
        (false, false) => format!(
            "{} (an unhealthy step only loses the healthy bonus)",
            rules.join(", ")
        ),
    }
}

/// `actor tasks`: one built-in per two lines.
fn summary_line(spec: &TaskSpec, env: &Env) -> String {
    let (low, high) = env.action_bounds();
    let bounds = if low.iter().all(|&l| l == low[0]) && high.iter().all(|&h| h == high[0]) {
        format!("[{}, {}]", low[0], high[0])
    } else {
        "per actuator".to_string()
    };
    let params: Vec<String> = spec
        .params
        .0
        .iter()
        .map(|p| format!("{} = {}", p.name, p.default))
        .collect();
    format!(
        "{:<26} obs {:>3}  act {:>2} {bounds:<12} frame_skip {}  dt {:<6} limit {:>4}\n  \
         task_params: {}\n",
        spec.gym_id(),
        env.obs_dim(),
        env.act_dim(),
        env.frame_skip(),
        env.dt(),
        spec.max_episode_len(),
        params.join(", ")
    )
}

fn step(args: &StepArgs) -> Result<(), Failure> {
    let options = EnvOptions {
        zero_reset_noise: args.zero_reset_noise,
        max_episode_len: args.max_episode_len,
        ..EnvOptions::default()
    };
    let mut env = make_env(&args.task, options)?;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut emit = |value: serde_json::Value| -> Result<(), Failure> {
        writeln!(out, "{value}")
            .and_then(|_| out.flush())
            .context("writing to stdout")?;
        Ok(())
    };
    emit(json!({"reset": true, "obs": env.reset()}))?;
    for (i, line) in std::io::stdin().lock().lines().enumerate() {
        let number = i + 1;
        let line = line.with_context(|| format!("reading stdin line {number}"))?;
        if line.trim().is_empty() {
            continue;
        }
        let action: Vec<f64> = serde_json::from_str(&line).map_err(|e| {
            Failure::usage(anyhow::anyhow!(
                "stdin line {number}: expected a JSON array of {} numbers ({e})",
                env.act_dim()
            ))
        })?;
        let step = env
            .step(&action)
            .map_err(|e| Failure::usage(anyhow::anyhow!("stdin line {number}: {e}")))?;
        let terms: serde_json::Map<String, serde_json::Value> = env
            .reward_info()
            .iter()
            .map(|(name, value)| (name.clone(), json!(value)))
            .collect();
        emit(json!({
            "obs": env.obs(),
            "reward": step.reward,
            "terminated": step.terminated,
            "truncated": step.truncated,
            "reward_terms": terms,
        }))?;
        if step.terminated || step.truncated {
            emit(json!({"reset": true, "obs": env.reset()}))?;
        }
    }
    Ok(())
}

fn bench(args: &BenchArgs) -> Result<(), Failure> {
    if args.steps == 0 {
        return Err(Failure::usage(anyhow::anyhow!("--steps must be ≥ 1")));
    }
    let mut env = make_env(&args.task, EnvOptions::default())?;
    let mut bare = make_env(&args.task, EnvOptions::default())?;
    let (low, high) = env.action_bounds();
    let (low, high) = (low.to_vec(), high.to_vec());
    let act_dim = env.act_dim();
    let mut rng = Pcg64::seed_from_u64(args.task.seed);
    let actions: Vec<f64> = (0..args.steps * act_dim)
        .map(|i| {
            let k = i % act_dim;
            low[k] + (high[k] - low[k]) * rng.random::<f64>()
        })
        .collect();

    // The bare loop resets where the task did, so both see the same kind of states.
    let mut resets = Vec::new();
    let mut env_best = f64::INFINITY;
    let mut bare_best = f64::INFINITY;
    let frame_skip = env.frame_skip();
    for _round in 0..3 {
        resets.clear();
        let start = Instant::now();
        env.reset();
        for (t, action) in actions.chunks_exact(act_dim).enumerate() {
            let step = env.step(action).context("stepping the task")?;
            if step.terminated || step.truncated {
                env.reset();
                resets.push(t);
            }
        }
        env_best = env_best.min(start.elapsed().as_secs_f64());

        let data = bare.mujoco();
        let start = Instant::now();
        data.reset();
        data.forward();
        let mut next_reset = resets.iter().peekable();
        for (t, action) in actions.chunks_exact(act_dim).enumerate() {
            data.ctrl_mut().copy_from_slice(action);
            for _ in 0..frame_skip {
                data.step();
            }
            if next_reset.peek() == Some(&&t) {
                next_reset.next();
                data.reset();
                data.forward();
            }
        }
        bare_best = bare_best.min(start.elapsed().as_secs_f64());
    }
    let env_sps = args.steps as f64 / env_best;
    let bare_sps = args.steps as f64 / bare_best;
    let ratio = env_sps / bare_sps;
    let task = env.spec().gym_id();
    let line = format!(
        "{task}: task {env_sps:.0} env-steps/s, bare mj_step loop {bare_sps:.0} env-steps/s \
         (frame_skip {frame_skip}), ratio {ratio:.3}; best of 3 rounds of {} steps, {} resets a round",
        args.steps,
        resets.len()
    );
    stdio::print_stdout(&format!(
        "{line}\n{}\n",
        json!({
            "task": task,
            "steps": args.steps,
            "resets": resets.len(),
            "env_steps_per_s": env_sps,
            "bare_steps_per_s": bare_sps,
            "ratio": ratio,
        })
    ));
    Ok(())
}
