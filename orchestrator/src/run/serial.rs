//! The serial runner: environment stepping and learning in one process, with the components the
//! distributed runtime uses (the actor's Collector, the learner's Learner). The in-process
//! baseline every distributed result is compared with.

use std::path::{Path, PathBuf};
use std::time::Instant;

use actor::rollout::{Collector, actor_seeds};
use std::sync::Arc;

use actor::task::{Env, EnvOptions, TaskSpec};
use anyhow::Context;
use learner::{Behaviour, KlLimit, Learner};
use policy::snapshot::PolicySnapshot;
use protocol::config::PpoConfig;
use protocol::run_dir::RunDir;

use crate::run::metrics::{
    Columns, EpisodeWindow, MetricsRow, MetricsWriter, Summary, write_json_atomic,
};
use crate::run::progress::Progress;

/// What a finished serial run reports.
#[derive(Debug, Clone)]
pub struct SerialOutcome {
    pub run_dir: PathBuf,
    pub summary: Summary,
}

/// What the serial runner cannot do: a run that asks for it is refused before anything is made.
pub fn check(config: &PpoConfig) -> anyhow::Result<()> {
    if config.eval_every > 0 {
        anyhow::bail!(
            "eval_every = {} needs the evaluation process of the distributed runtime: drop \
             --serial, or set eval_every = 0 and score kept policies with `eval --curve`",
            config.eval_every
        );
    }
    Ok(())
}

/// Trains `config` on its task `spec` in one process, writing config.toml, metrics.csv and summary.json to `run_dir`
/// (which must not hold a run already).
pub fn run(
    config: &PpoConfig,
    spec: &Arc<TaskSpec>,
    run_dir: &Path,
    assets: Option<&Path>,
) -> anyhow::Result<SerialOutcome> {
    check(config)?;
    let mut config = config.clone();
    let task_hash = crate::run::task::install(&mut config, spec, run_dir, assets)?;
    let config = &config;
    let (env_seed, sampling_seed) = actor_seeds(config.seed, 0, (0, 0));
    let options = EnvOptions {
        assets: assets.map(Path::to_path_buf),
        seed: env_seed,
        zero_reset_noise: false,
        max_episode_len: config.max_episode_len,
        params: config.task_params.clone(),
    };
    let env = Env::new(spec.clone(), &options)?;
    let (obs_dim, act_dim) = (env.obs_dim(), env.act_dim());
    let mut collector = Collector::new(env, 0, sampling_seed);
    let mut learner = Learner::new(config, obs_dim, act_dim);
    learner.task_hash = Some(task_hash);

    let files = RunDir::new(run_dir);
    protocol::file::write_atomic(&files.config(), config.to_toml().as_bytes())
        .with_context(|| format!("writing {}", files.config().display()))?;
    let columns = Columns {
        runtime: false,
        eval: false,
    };
    let mut metrics = MetricsWriter::create(run_dir, columns)?;

    let iterations = config.iterations();
    let progress = Progress::new(iterations, 0);
    let mut video = crate::run::video::VideoRecorder::new(config.video_every, run_dir, config.seed);
    let mut state = Training {
        episodes: EpisodeWindow::default(),
        gate: KlLimit(config.max_kl_divergence),
        kl_early_stops: 0,
        skipped_updates: 0,
        start: Instant::now(),
        // Each rollout is collected with the newest policy, or pipelined with the one before it
        // (round k with version k − 1, rounds 0 and 1 with version 0): `next` holds that one.
        next: learner.snapshot(),
    };
    for iteration in 1..=iterations {
        let row = state.iteration(iteration, config, &mut collector, &mut learner)?;
        metrics.write(&row)?;
        progress.update(&row, None);
        learner::checkpoint::save_policies_if_due(&learner, run_dir);
        video.on_iteration(learner.iteration);
        if config.past_wall_budget(state.start.elapsed().as_secs_f64()) {
            tracing::info!(
                "the run reached its wall budget (max_wall_s = {} s)",
                config.max_wall_s
            );
            break;
        }
    }
    progress.finish();
    video.finish();
    let Training {
        episodes,
        kl_early_stops,
        skipped_updates,
        start,
        ..
    } = state;
    let (ret, len) = episodes.means();
    let summary = Summary {
        task: spec.gym_id(),
        seed: config.seed,
        total_steps: learner.global_step,
        iterations: learner.iteration,
        wall_s: start.elapsed().as_secs_f64(),
        final_episode_return_mean: ret,
        final_episode_length_mean: len,
        episodes: episodes.total,
        kl_early_stops,
        skipped_updates,
        thresholds: crate::run::reporter::crossings(run_dir, &config.score_thresholds),
    };
    learner::checkpoint::save_run_model(&learner, run_dir)?;
    write_json_atomic(&files.summary(), &summary)?;
    Ok(SerialOutcome {
        run_dir: run_dir.to_path_buf(),
        summary,
    })
}

/// What the serial loop carries from one iteration to the next.
struct Training {
    episodes: EpisodeWindow,
    gate: KlLimit,
    kl_early_stops: u64,
    skipped_updates: u64,
    start: Instant,
    next: PolicySnapshot,
}

impl Training {
    /// One rollout and one update; returns the iteration's metrics row.
    fn iteration(
        &mut self,
        iteration: u64,
        config: &PpoConfig,
        collector: &mut Collector,
        learner: &mut Learner,
    ) -> anyhow::Result<MetricsRow> {
        let iteration_start = Instant::now();
        let behaviour = if config.pipelined {
            std::mem::replace(&mut self.next, learner.snapshot())
        } else {
            learner.snapshot()
        };
        let rollout = collector.collect(&behaviour, config.rollout_len)?;
        for (&ret, &len) in rollout.episode_returns.iter().zip(&rollout.episode_lengths) {
            self.episodes.push(ret, len);
        }
        let collected_with = Behaviour {
            version: behaviour.version,
            obs: behaviour.obs.clone(),
        };
        let stats = learner.update_with(
            std::slice::from_ref(&rollout),
            std::slice::from_ref(&collected_with),
            &mut self.gate,
        );
        self.kl_early_stops += stats.kl_early_stop as u64;
        self.skipped_updates += stats.skipped_steps as u64;
        if stats.kl_early_stop {
            tracing::debug!(
                iteration,
                epoch = stats.figures.epochs_run,
                kl = stats.figures.approx_kl,
                "KL early stop"
            );
        }
        let (ret, len) = self.episodes.means();
        Ok(MetricsRow {
            iteration,
            global_step: learner.global_step,
            wall_s: self.start.elapsed().as_secs_f64(),
            episode_return_mean: ret,
            episode_length_mean: len,
            recent_return_mean: self
                .episodes
                .recent_return(crate::run::metrics::RECENT_WINDOW),
            episodes: self.episodes.total,
            update: stats.figures,
            steps_per_s: rollout.len() as f64 / iteration_start.elapsed().as_secs_f64(),
            runtime: None,
            eval: None,
        })
    }
}
