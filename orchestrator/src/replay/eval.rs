//! `orchestrator eval`: episodes with a saved policy, deterministic (the mean action) by default.

use std::path::{Path, PathBuf};

use actor::evaluate::{PolicyDriver, Score};
use actor::task::{Env, EnvOptions, find_task};

use super::source::PolicySource;
use anyhow::{Context, bail};
use protocol::run_dir::RunDir;
use serde_json::json;

#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub source: PolicySource,
    /// Episodes to run.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Sample actions from the policy instead of taking its mean.
    #[arg(long)]
    pub stochastic: bool,
    #[command(flatten)]
    pub seed: crate::args::EpisodeSeed,
    #[command(flatten)]
    pub assets: actor::cli::Assets,
    /// Evaluate every policy the run kept along the way (config key policy_every: <run
    /// dir>/policies/), each on the same --seed, and write <run dir>/eval_curve.csv.
    #[arg(long, requires = "run", conflicts_with = "model")]
    pub curve: bool,
}

/// The header of `eval_curve.csv`: one row per kept policy, in iteration order.
pub const CURVE_HEADER: &str = "iteration,global_step,return_mean,return_std,length_mean";

/// The figures of an evaluation.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalResult {
    pub task: String,
    pub episodes: usize,
    pub return_mean: f64,
    pub return_std: f64,
    pub length_mean: f64,
    pub deterministic: bool,
}

/// A saved policy driving one task's environment: what `eval` and `render` share.
pub struct PolicyRunner {
    pub driver: PolicyDriver,
    /// What the model file says of its training (task, policy version, global step).
    pub info: policy::export::ModelInfo,
}

impl PolicyRunner {
    /// The policy `source` names (`model` instead of its model file, where given); a model of
    /// another task or of other sizes is refused.
    pub fn load(
        source: &PolicySource,
        model: Option<&Path>,
        seed: u64,
        stochastic: bool,
        assets: Option<&Path>,
        max_episode_len: Option<usize>,
    ) -> anyhow::Result<PolicyRunner> {
        let resolved = source.resolve(model)?;
        let (model, spec) = (&resolved.model, resolved.task()?);
        let (snapshot, _, info) = policy::export::load_model(model)?;
        check_trained_on(model, &info, spec, &resolved.params, assets)?;
        let options = EnvOptions {
            assets: assets.map(Path::to_path_buf),
            seed,
            max_episode_len: max_episode_len.or(resolved.max_episode_len),
            params: resolved.params.clone(),
            ..EnvOptions::default()
        };
        let env = Env::new(spec.clone(), &options)?;
        check_fits(model, &info, &snapshot.layout, &env, spec)?;
        Ok(PolicyRunner {
            driver: PolicyDriver::new(env, snapshot, seed ^ 0x5eed, stochastic),
            info,
        })
    }

    /// One episode from a reset; `after` sees the env after the reset and after every step.
    /// Returns the episode's return and length.
    pub fn episode(
        &mut self,
        after: impl FnMut(&mut Env) -> anyhow::Result<()>,
    ) -> anyhow::Result<(f64, usize)> {
        self.driver.episode(after)
    }

    pub fn env(&self) -> &Env {
        &self.driver.env
    }
}

/// Runs the evaluation; errors are usage errors (exit 2) when the inputs are wrong.
pub fn run(args: &EvalArgs) -> anyhow::Result<EvalResult> {
    if args.episodes == 0 {
        bail!("--episodes must be ≥ 1");
    }
    evaluate(args, None).map(|(r, _)| r)
}

/// The episodes of `model` (None: the source's model file), and what the model file says of its
/// training.
fn evaluate(
    args: &EvalArgs,
    model: Option<&Path>,
) -> anyhow::Result<(EvalResult, policy::export::ModelInfo)> {
    let mut runner = PolicyRunner::load(
        &args.source,
        model,
        args.seed.seed,
        args.stochastic,
        args.assets.dir.as_deref(),
        None,
    )?;
    let episodes = (0..args.episodes)
        .map(|_| runner.episode(|_| Ok(())))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let score = Score::of(&episodes);
    let result = EvalResult {
        task: runner.env().spec().gym_id(),
        episodes: score.episodes,
        return_mean: score.return_mean,
        return_std: score.return_std,
        length_mean: score.length_mean,
        deterministic: !args.stochastic,
    };
    Ok((result, runner.info))
}

/// `eval --run D --curve`: every kept policy of the run evaluated, one line each, and
/// eval_curve.csv written; returns its path and the number of policies.
pub fn run_curve(args: &EvalArgs) -> anyhow::Result<(PathBuf, usize)> {
    if args.episodes == 0 {
        bail!("--episodes must be ≥ 1");
    }
    let run = args
        .source
        .run
        .as_deref()
        .context("--curve needs --run DIR")?;
    let dir = RunDir::new(run).policies();
    let mut policies: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map(|entries| {
            entries
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
                .collect()
        })
        .unwrap_or_default();
    if policies.is_empty() {
        bail!(
            "no kept policies in {}: run with --set policy_every=N (e.g. 15, about every 30k \
             steps at rollout_len 2048) to keep them",
            dir.display()
        );
    }
    // iter-NNNNNN: the zero-padded names sort in iteration order.
    policies.sort();
    let mut text = format!("{CURVE_HEADER}\n");
    for path in &policies {
        let (r, info) = evaluate(args, Some(path))?;
        let (version, step) = (info.policy_version, info.global_step);
        stdio::print_stdout(&format!(
            "iteration {version} (step {step}): return {:.1} ± {:.1}, length {:.1}\n",
            r.return_mean, r.return_std, r.length_mean
        ));
        text.push_str(&format!(
            "{version},{step},{},{},{}\n",
            r.return_mean, r.return_std, r.length_mean
        ));
    }
    let out = RunDir::new(run).eval_curve();
    protocol::file::write_atomic(&out, text.as_bytes())
        .with_context(|| format!("writing {}", out.display()))?;
    Ok((out, policies.len()))
}

/// A model that records its task's hash must be run on that task (the same task file and model
/// files).
pub fn check_trained_on(
    model: &Path,
    info: &policy::export::ModelInfo,
    spec: &actor::task::TaskSpec,
    params: &actor::task::TaskParams,
    assets: Option<&Path>,
) -> anyhow::Result<()> {
    if info.task_hash.is_some() {
        let now = actor::task::bundle::collect(spec, params, assets)?;
        let hash = info.task_hash.as_deref();
        crate::run::task::check_hash(model, &info.task, hash, spec, now.hash())?;
    }
    Ok(())
}

/// A model trained on another task, or of other dimensions, is refused. A model that records
/// its task's hash was checked against it already; an older one by the task's name.
fn check_fits(
    model: &Path,
    info: &policy::export::ModelInfo,
    layout: &policy::PolicyLayout,
    env: &Env,
    spec: &actor::task::TaskSpec,
) -> anyhow::Result<()> {
    let trained_on = &info.task;
    let same_task = info.task_hash.is_some()
        || find_task(trained_on)
            .map(|t| t.gym_id() == spec.gym_id())
            .unwrap_or(false);
    let task = spec.gym_id();
    if !same_task || layout.obs_dim != env.obs_dim() || layout.act_dim != env.act_dim() {
        bail!(
            "{} was trained on {trained_on} (obs {}, act {}); {task} has obs {}, act {}",
            model.display(),
            layout.obs_dim,
            layout.act_dim,
            env.obs_dim(),
            env.act_dim()
        );
    }
    Ok(())
}

/// Prints a human line, then the JSON line.
pub fn print(r: &EvalResult) {
    let line = format!(
        "{}: {} {} episodes, return {:.1} ± {:.1}, length {:.1}",
        r.task,
        r.episodes,
        if r.deterministic {
            "deterministic"
        } else {
            "stochastic"
        },
        r.return_mean,
        r.return_std,
        r.length_mean
    );
    stdio::print_stdout(&format!("{line}\n{}\n", json!(r)));
}
