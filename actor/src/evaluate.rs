//! Deterministic evaluation: a policy driving an environment episode by episode ([`PolicyDriver`],
//! what `orchestrator eval` and `render` run too), and the evaluation process of a run
//! (`actor --run ID --evaluate`, spawned by the orchestrator when `eval_every > 0`).
//!
//! The process joins the run as its evaluator (a member with a lease of its own), and whenever
//! the learner has left a policy in `<run dir>/eval/` it scores the newest one over
//! `eval_episodes` deterministic episodes, on seeds of its own that are the same at every
//! evaluation, and reports the figures to the orchestrator. It never collects training data and
//! never writes into the run dir: choosing and writing best.* is the orchestrator's.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use policy::snapshot::{PolicySnapshot, Sampler};
use protocol::config::PpoConfig;
use protocol::run_dir::RunDir;
use protocol::wire::{EvalReport, Request, Response, Role, RunSpec};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use transport::{Beat, ClientPorts, Control, Side, Wake};

use crate::task::{Env, EnvOptions, TaskSpec, find_task_in};

/// A policy driving one environment: each step its mean action (or a sample), clipped to the
/// action bounds.
pub struct PolicyDriver {
    pub env: Env,
    snapshot: PolicySnapshot,
    sampler: Sampler,
    rng: Pcg64,
    stochastic: bool,
    low: Vec<f64>,
    high: Vec<f64>,
    action: Vec<f32>,
    clipped: Vec<f64>,
}

impl PolicyDriver {
    /// `sampling_seed` seeds the action noise with `stochastic`.
    pub fn new(
        env: Env,
        snapshot: PolicySnapshot,
        sampling_seed: u64,
        stochastic: bool,
    ) -> PolicyDriver {
        let (low, high) = env.action_bounds();
        let (low, high) = (low.to_vec(), high.to_vec());
        PolicyDriver {
            sampler: Sampler::new(&snapshot.layout),
            rng: Pcg64::seed_from_u64(sampling_seed),
            stochastic,
            action: vec![0.0; env.act_dim()],
            clipped: vec![0.0; env.act_dim()],
            low,
            high,
            snapshot,
            env,
        }
    }

    /// One episode from a reset; `after` sees the env after the reset and after every step.
    /// Returns the episode's return and length.
    pub fn episode(
        &mut self,
        mut after: impl FnMut(&mut Env) -> anyhow::Result<()>,
    ) -> anyhow::Result<(f64, usize)> {
        let mut obs = self.env.reset().to_vec();
        after(&mut self.env)?;
        let (mut ret, mut len) = (0.0, 0usize);
        loop {
            if self.stochastic {
                self.sampler
                    .sample(&self.snapshot, &obs, &mut self.rng, &mut self.action);
            } else {
                self.action
                    .copy_from_slice(self.sampler.mean(&self.snapshot, &obs));
            }
            for k in 0..self.action.len() {
                self.clipped[k] = (self.action[k] as f64).clamp(self.low[k], self.high[k]);
            }
            let step = self.env.step(&self.clipped)?;
            after(&mut self.env)?;
            ret += step.reward;
            len += 1;
            if step.terminated || step.truncated {
                return Ok((ret, len));
            }
            obs.copy_from_slice(self.env.obs());
        }
    }
}

/// Mean and population std of the returns, and the mean length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    pub episodes: usize,
    pub return_mean: f64,
    pub return_std: f64,
    pub length_mean: f64,
}

impl Score {
    pub fn of(episodes: &[(f64, usize)]) -> Score {
        let n = episodes.len().max(1) as f64;
        let mean = episodes.iter().map(|e| e.0).sum::<f64>() / n;
        let var = episodes.iter().map(|e| (e.0 - mean).powi(2)).sum::<f64>() / n;
        Score {
            episodes: episodes.len(),
            return_mean: mean,
            return_std: var.sqrt(),
            length_mean: episodes.iter().map(|e| e.1 as f64).sum::<f64>() / n,
        }
    }
}

/// The environment seed of a run's evaluations: its own, never an actor's.
pub fn eval_seed(run_seed: u64) -> u64 {
    protocol::wire::fnv1a(format!("evaluation/{run_seed}").as_bytes())
}

/// The evaluator's nice value: below the actors and the learner.
pub const NICE: i32 = 10;

/// Why an evaluation stopped before its last episode.
#[derive(Debug, thiserror::Error)]
enum Interrupted {
    #[error("termination requested")]
    Terminated,
    #[error("the evaluator was evicted: {0}")]
    Evicted(String),
    #[error("the run's orchestrator is unreachable: {0}")]
    Unreachable(String),
}

/// Joins run `run` as its evaluator and scores the learner's policies until the run ends, this
/// process is evicted, or a termination signal arrives.
pub fn run(run: &str, token_file: Option<&Path>) -> anyhow::Result<()> {
    let control = ClientPorts::open(run, Side::Actor)?;
    let token = protocol::token::find(token_file, run).map_err(anyhow::Error::msg)?;
    let instance = protocol::wire::instance_id("evaluator");
    let hello = Request::hello(token, Role::Evaluator, instance, None);
    let spec = match control.request(&hello, transport::CONTROL_TIMEOUT)? {
        Response::Welcome { spec, .. } => spec,
        Response::Refused { reason } => bail!("the orchestrator refused this evaluator: {reason}"),
        other => bail!("unexpected answer to hello: {other:?}"),
    };
    let config = PpoConfig::from_toml(&spec.config_toml).context("the run's configuration")?;
    let task = find_task_in(&config.task, Some(Path::new(&spec.run_dir)))?;
    // Training keeps its pace: on a busy host the evaluator gets the cores' spare time, and
    // scores the newest policy when it gets to it.
    // SAFETY: setpriority on this process only; no memory is involved.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, NICE) } != 0 {
        tracing::warn!("could not lower the evaluator's priority; it competes with training");
    }
    tracing::info!(run, episodes = config.eval_episodes, "evaluator joined");
    let mut evaluator = Evaluator {
        link: &control,
        instance,
        config,
        spec,
        task,
        last_beat: Instant::now(),
        stopping: false,
    };
    match evaluator.serve() {
        Err(e) => match e.downcast_ref::<Interrupted>() {
            Some(Interrupted::Evicted(_)) => Err(e),
            Some(why) => {
                tracing::info!("{why}; exiting");
                Ok(())
            }
            None => Err(e),
        },
        Ok(()) => Ok(()),
    }
}

struct Evaluator<'a, L: Control> {
    link: &'a L,
    instance: u64,
    config: PpoConfig,
    spec: RunSpec,
    task: std::sync::Arc<TaskSpec>,
    last_beat: Instant,
    /// The run is ending: score what is waiting, then exit.
    stopping: bool,
}

impl<L: Control> Evaluator<'_, L> {
    /// Scores the newest waiting policy, again and again; sleeps on the actors' wake-ups (new
    /// weights follow every iteration) in between.
    fn serve(&mut self) -> anyhow::Result<()> {
        let mut last: Option<u64> = None;
        loop {
            self.beat_if_due()?;
            match newest_candidate(&self.spec, last) {
                Some((iteration, path)) => {
                    last = Some(iteration);
                    match self.evaluate(iteration, &path) {
                        Ok(report) => self.send(report)?,
                        Err(e) if e.downcast_ref::<Interrupted>().is_some() => return Err(e),
                        // A policy that cannot be scored is skipped, not retried forever.
                        Err(e) => tracing::warn!("not scoring iteration {iteration}: {e:#}"),
                    }
                }
                None if self.stopping => return Ok(()),
                None => {
                    let nap = self
                        .config
                        .heartbeat_every()
                        .min(Duration::from_millis(500));
                    if self.link.wait(nap)? == Wake::Terminate {
                        bail!(Interrupted::Terminated);
                    }
                }
            }
        }
    }

    fn beat_if_due(&mut self) -> anyhow::Result<()> {
        if self.link.termination_requested() {
            bail!(Interrupted::Terminated);
        }
        if self.last_beat.elapsed() < self.config.heartbeat_every() {
            return Ok(());
        }
        self.last_beat = Instant::now();
        let lease = self.config.lease();
        match self.link.heartbeat(self.instance, lease) {
            Ok(Beat::Lease { stop, .. }) => {
                self.stopping |= stop;
                Ok(())
            }
            Ok(Beat::Evicted(reason)) => bail!(Interrupted::Evicted(reason)),
            Err(e) => bail!(Interrupted::Unreachable(e.to_string())),
        }
    }

    /// `eval_episodes` deterministic episodes of the policy in `path`, on the evaluation seeds.
    fn evaluate(&mut self, iteration: u64, path: &Path) -> anyhow::Result<EvalReport> {
        let (snapshot, _, info) = policy::export::load_model(path)?;
        let options = EnvOptions {
            assets: self.spec.assets.as_ref().map(PathBuf::from),
            seed: eval_seed(self.config.seed),
            zero_reset_noise: false,
            max_episode_len: self.config.max_episode_len,
            params: self.config.task_params.clone(),
        };
        let env = Env::new(self.task.clone(), &options)?;
        if (env.obs_dim(), env.act_dim()) != (snapshot.layout.obs_dim, snapshot.layout.act_dim) {
            bail!(
                "{} does not fit the run's task (obs {}, act {})",
                path.display(),
                env.obs_dim(),
                env.act_dim()
            );
        }
        let mut driver = PolicyDriver::new(env, snapshot, 0, false);
        let mut episodes = Vec::with_capacity(self.config.eval_episodes);
        for _ in 0..self.config.eval_episodes {
            let mut steps = 0u32;
            let episode = driver.episode(|_| {
                steps += 1;
                if steps.is_multiple_of(256) {
                    self.beat_if_due()?;
                }
                Ok(())
            })?;
            episodes.push(episode);
            self.beat_if_due()?;
        }
        let s = Score::of(&episodes);
        tracing::info!(
            iteration,
            global_step = info.global_step,
            "evaluation: return {:.1} ± {:.1}, length {:.1}",
            s.return_mean,
            s.return_std,
            s.length_mean
        );
        Ok(EvalReport {
            iteration,
            global_step: info.global_step,
            episodes: s.episodes as u32,
            return_mean: s.return_mean,
            return_std: s.return_std,
            length_mean: s.length_mean,
        })
    }

    fn send(&mut self, report: EvalReport) -> anyhow::Result<()> {
        let req = Request::Evaluation {
            instance: self.instance,
            report,
        };
        let lease = self.config.lease();
        match self.link.request(&req, lease) {
            Ok(Response::Lease { stop, .. }) => {
                self.stopping |= stop;
                self.last_beat = Instant::now();
                Ok(())
            }
            Ok(Response::Evicted { reason }) => bail!(Interrupted::Evicted(reason)),
            Ok(other) => bail!("unexpected answer to an evaluation: {other:?}"),
            Err(e) => bail!(Interrupted::Unreachable(e.to_string())),
        }
    }
}

/// The newest policy waiting in the run's eval/ folder, newer than `after`.
fn newest_candidate(spec: &RunSpec, after: Option<u64>) -> Option<(u64, PathBuf)> {
    let dir = RunDir::new(&spec.run_dir).eval_candidates();
    RunDir::iteration_files(&dir)
        .pop()
        .filter(|(i, _)| after.is_none_or(|a| *i > a))
}
