//! `orchestrator eval`: episodes with a saved policy, deterministic (the mean action) by default.

use std::path::{Path, PathBuf};

use actor::task::{Env, EnvOptions, find_task};
use anyhow::{Context, bail};
use policy::snapshot::Sampler;
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde_json::json;

#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// A run directory: its model.safetensors, on its config's task.
    #[arg(
        long,
        value_name = "DIR",
        conflicts_with = "model",
        required_unless_present = "model"
    )]
    pub run: Option<PathBuf>,
    /// A model file (with --task).
    #[arg(long, value_name = "FILE", requires = "task")]
    pub model: Option<PathBuf>,
    /// The task to evaluate on [with --run: the run's].
    #[arg(long)]
    pub task: Option<String>,
    /// Episodes to run.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Sample actions from the policy instead of taking its mean.
    #[arg(long)]
    pub stochastic: bool,
    /// Seed of the environments' reset noise (and of the sampling with --stochastic).
    #[arg(long, default_value_t = 12345)]
    pub seed: u64,
    /// Folder with Gymnasium's model files [default: $PPO_ASSETS_DIR, else the one set up at build].
    #[arg(long, value_name = "DIR")]
    pub assets: Option<PathBuf>,
}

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

/// Runs the evaluation; errors are usage errors (exit 2) when the inputs are wrong.
pub fn run(args: &EvalArgs) -> anyhow::Result<EvalResult> {
    if args.episodes == 0 {
        bail!("--episodes must be ≥ 1");
    }
    let (model, config_task, max_len, params) = match &args.run {
        Some(dir) => {
            let config = protocol::config::PpoConfig::load(Some(&dir.join("config.toml")), &[])
                .with_context(|| format!("{} is not a run dir", dir.display()))?;
            (
                learner::checkpoint::model_path_in(dir),
                Some(config.task.clone()),
                config.max_episode_len,
                config.task_params,
            )
        }
        None => (
            args.model.clone().context("--model or --run")?,
            None,
            None,
            Default::default(),
        ),
    };
    let task_name = args.task.clone().or(config_task).context("--task")?;
    let spec = find_task(&task_name)?;
    let (snapshot, _, info) = policy::export::load_model(&model)?;
    let options = EnvOptions {
        assets: args.assets.clone(),
        seed: args.seed,
        max_episode_len: max_len,
        params,
        ..EnvOptions::default()
    };
    let mut env = Env::new(spec, &options)?;
    check_fits(&model, &info.task, &snapshot.layout, &env, spec.gym_id())?;
    let mut sampler = Sampler::new(&snapshot.layout);
    let mut rng = Pcg64::seed_from_u64(args.seed ^ 0x5eed);
    let (low, high) = env.action_bounds();
    let (low, high) = (low.to_vec(), high.to_vec());
    let mut action = vec![0.0f32; env.act_dim()];
    let mut clipped = vec![0.0f64; env.act_dim()];
    let (mut returns, mut lengths) = (Vec::new(), Vec::new());
    for _ in 0..args.episodes {
        let mut obs = env.reset().to_vec();
        let (mut ret, mut len) = (0.0, 0usize);
        loop {
            if args.stochastic {
                sampler.sample(&snapshot, &obs, &mut rng, &mut action);
            } else {
                action.copy_from_slice(sampler.mean(&snapshot, &obs));
            }
            for k in 0..action.len() {
                clipped[k] = (action[k] as f64).clamp(low[k], high[k]);
            }
            let step = env.step(&clipped)?;
            ret += step.reward;
            len += 1;
            if step.terminated || step.truncated {
                break;
            }
            obs.copy_from_slice(env.obs());
        }
        returns.push(ret);
        lengths.push(len as f64);
    }
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    Ok(EvalResult {
        task: spec.gym_id(),
        episodes: returns.len(),
        return_mean: mean,
        return_std: std,
        length_mean: lengths.iter().sum::<f64>() / n,
        deterministic: !args.stochastic,
    })
}

/// A model trained on another task, or of other dimensions, is refused.
fn check_fits(
    model: &Path,
    trained_on: &str,
    layout: &policy::PolicyLayout,
    env: &Env,
    task: String,
) -> anyhow::Result<()> {
    let same_task = find_task(trained_on)
        .map(|t| t.gym_id() == task)
        .unwrap_or(false);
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
    println!(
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
    println!("{}", json!(r));
}
