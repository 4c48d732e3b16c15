//! What a distributed run reports: one metrics.csv row (and TensorBoard event) per iteration,
//! the progress bar, the videos `--video-every` asks for, the evaluations and best policy
//! `eval_every` asks for ([`BestKeeper`]), and summary.json with the run's totals, including the
//! counts of what the runtime survived.
//!
//! Owns those files of the run dir and the counters behind them. It never spawns, answers or
//! evicts anyone: the runtime tells it what happened.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use protocol::run_dir::RunDir;
use protocol::wire::{EvalReport, IterationReport};

use super::best::BestKeeper;
use super::metrics::{
    Columns, EpisodeWindow, MetricsRow, MetricsWriter, RECENT_WINDOW, RuntimeColumns, Summary,
    write_json_atomic,
};
use super::progress::Progress;
use super::table::Table;
use super::video::VideoRecorder;
use super::{RunPlan, StopReason};

/// summary.json of a distributed run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RuntimeSummary {
    pub run: String,
    /// The fields a serial run's summary has.
    #[serde(flatten)]
    pub base: Summary,
    pub chunks_per_actor: BTreeMap<u32, u64>,
    pub chunks_stale: u64,
    pub chunks_invalid: u64,
    pub actor_restarts: u64,
    pub learner_restarts: u64,
    pub actors_given_up: Vec<u32>,
    /// Per host, the actor indices that joined from it during the run.
    pub actors_per_host: BTreeMap<String, BTreeSet<u32>>,
    /// Members whose lease ran out (they were then killed and restarted if spawned here).
    pub evictions: u64,
    /// Hellos refused: wrong token or build, or a role someone live holds.
    pub hellos_refused: u64,
    /// `--listen`: what the listener refused from other hosts before it reached the run.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub network_refused: Option<transport::net::Refusals>,
    /// Errors the loop survived (a log file or child that could not be made, a metrics row that
    /// could not be written, an undecodable request), each logged.
    pub errors: u64,
    /// Iterations whose report arrived twice (redone after a learner restart) and were skipped.
    pub iterations_redone: u64,
    /// eval_every: evaluations received, evaluator restarts, the last evaluation, and the best
    /// (best.safetensors and best.onnx; kept across resumes).
    pub evaluations: u64,
    pub evaluator_restarts: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_evaluation: Option<EvalReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub best: Option<EvalReport>,
    pub completed: bool,
    pub stopped: Option<StopReason>,
}

/// The live actors as one metrics row shows them.
pub struct Placement {
    pub alive: u32,
    /// `host=count;…`, this host first.
    pub per_host: String,
}

pub struct Reporter {
    run_dir: RunDir,
    metrics: MetricsWriter,
    episodes: EpisodeWindow,
    started: Instant,
    /// Wall time of the run before a resume.
    wall_offset: f64,
    /// Iterations whose epochs the KL rule stopped early (each counted once).
    kl_stopped: BTreeSet<u64>,
    progress: Progress,
    video: VideoRecorder,
    /// The evaluation received since the last metrics row.
    unreported_eval: Option<EvalReport>,
    pub best: BestKeeper,
    pub summary: RuntimeSummary,
    /// Refused Hellos' log lines.
    refusals: stdio::Throttle,
    /// A file of the run dir could not be written for a reason no retry cures (a full or
    /// read-only disk, [`protocol::exit::is_incurable`]): what, for the run's stop reason.
    pub cannot_write: Option<String>,
    /// score_thresholds, whose crossings summary.json records.
    thresholds: Vec<f64>,
}

impl Reporter {
    /// Opens metrics.csv (continued on a resume) and the logs folder.
    pub fn new(plan: &RunPlan) -> anyhow::Result<Reporter> {
        let run_dir = RunDir::new(&plan.run_dir);
        let columns = Columns {
            runtime: true,
            eval: plan.config.eval_every > 0,
        };
        let (metrics, last_iteration, last_global_step, wall_offset) =
            if plan.resume && run_dir.metrics().exists() {
                let (it, step, wall) = last_row(&run_dir.metrics())?;
                (
                    MetricsWriter::append(&plan.run_dir, columns)?,
                    it,
                    step,
                    wall,
                )
            } else {
                (MetricsWriter::create(&plan.run_dir, columns)?, 0, 0, 0.0)
            };
        let episodes = if plan.resume {
            kept_episodes(&run_dir, last_iteration)
        } else {
            EpisodeWindow::default()
        };
        let best = BestKeeper::open(&plan.run_dir);
        std::fs::create_dir_all(run_dir.logs()).context("creating the logs dir")?;
        let config = &plan.config;
        Ok(Reporter {
            metrics,
            episodes,
            started: Instant::now(),
            wall_offset,
            kl_stopped: BTreeSet::new(),
            progress: Progress::new(config.iterations(), last_iteration),
            video: VideoRecorder::new(config.video_every, &plan.run_dir, config.seed),
            unreported_eval: None,
            thresholds: config.score_thresholds.clone(),
            summary: RuntimeSummary {
                run: plan.run.clone(),
                base: Summary {
                    task: task_name(plan),
                    seed: config.seed,
                    total_steps: last_global_step,
                    iterations: last_iteration,
                    wall_s: 0.0,
                    final_episode_return_mean: f64::NAN,
                    final_episode_length_mean: f64::NAN,
                    episodes: 0,
                    kl_early_stops: 0,
                    skipped_updates: 0,
                    thresholds: Vec::new(),
                },
                chunks_per_actor: BTreeMap::new(),
                chunks_stale: 0,
                chunks_invalid: 0,
                actor_restarts: 0,
                learner_restarts: 0,
                actors_given_up: Vec::new(),
                actors_per_host: BTreeMap::new(),
                evictions: 0,
                hellos_refused: 0,
                network_refused: None,
                errors: 0,
                iterations_redone: 0,
                evaluations: 0,
                evaluator_restarts: 0,
                last_evaluation: None,
                best: None,
                completed: false,
                stopped: None,
            },
            best,
            run_dir,
            refusals: stdio::Throttle::new(std::time::Duration::from_secs(1)),
            cannot_write: None,
        })
    }

    /// The last iteration recorded (on a resume, the last one before).
    pub fn last_iteration(&self) -> u64 {
        self.summary.base.iterations
    }

    /// A Hello refused: counted; logged at most once a second (a peer may send them without end).
    pub fn hello_refused(&mut self, reason: &str) {
        self.summary.hellos_refused += 1;
        if let Some(n) = self.refusals.admit() {
            tracing::warn!("refused: {reason}{}", stdio::left_out(n));
        }
    }

    /// A file of the run dir not written: a survived error, and if no retry can cure it, the
    /// reason the run stops ([`Reporter::cannot_write`]).
    fn write_failed(&mut self, what: String, e: &anyhow::Error) {
        let line = format!("{what}: {e:#}");
        if protocol::exit::is_incurable(e.as_ref()) && self.cannot_write.is_none() {
            self.cannot_write = Some(line.clone());
        }
        self.error(line);
    }

    /// A survived error: logged and counted.
    pub fn error(&mut self, what: impl std::fmt::Display) {
        self.summary.errors += 1;
        tracing::error!("{what}");
    }

    /// The KL rule stopped an epoch of `iteration`; counted once per iteration.
    pub fn kl_stop(&mut self, iteration: u64, epoch: u32, approx_kl: f64, max_kl: f64) {
        if self.kl_stopped.insert(iteration) {
            self.summary.base.kl_early_stops += 1;
            tracing::info!(iteration, epoch, approx_kl, max_kl, "KL early stop");
        }
    }

    /// One metrics row per iteration; an iteration reported again (redone after a learner
    /// restart) is skipped so global_step rises monotonically.
    pub fn record(&mut self, r: &IterationReport, actors: Placement) {
        for (&ret, &len) in r.episode_returns.iter().zip(&r.episode_lengths) {
            self.episodes.push(ret, len);
        }
        let last = self.last_iteration();
        if r.iteration <= last && last > 0 {
            self.summary.iterations_redone += 1;
            return;
        }
        let s = &mut self.summary;
        for &(actor, n) in &r.chunks_per_actor {
            *s.chunks_per_actor.entry(actor).or_default() += n;
        }
        s.chunks_stale += r.chunks_stale;
        s.chunks_invalid += r.chunks_invalid;
        s.base.skipped_updates += r.update.skipped_steps as u64;
        s.base.total_steps = r.global_step;
        s.base.iterations = r.iteration;
        self.video.on_iteration(r.iteration);
        let (ret, len) = self.episodes.means();
        let row = MetricsRow {
            iteration: r.iteration,
            global_step: r.global_step,
            wall_s: self.wall_s(),
            episode_return_mean: ret,
            episode_length_mean: len,
            recent_return_mean: self.episodes.recent_return(RECENT_WINDOW),
            episodes: self.episodes.total,
            update: r.update.figures,
            steps_per_s: r.steps_collected as f64 / r.iteration_s.max(1e-9),
            runtime: Some(RuntimeColumns {
                actors_alive: actors.alive,
                chunks_received: r.chunks_received,
                chunks_stale: r.chunks_stale,
                chunks_invalid: r.chunks_invalid,
                policy_lag: r.policy_lag,
                update_s: r.update_s,
                actor_physics_s: r.actor_time.physics_s,
                actor_inference_s: r.actor_time.inference_s,
                actor_publish_s: r.actor_time.publish_s,
                actor_wait_s: r.actor_time.wait_s,
                actors_per_host: actors.per_host,
            }),
            eval: self.unreported_eval.take(),
        };
        if let Err(e) = self.metrics.write(&row) {
            self.write_failed(format!("iteration {}", r.iteration), &e);
        }
        self.progress.update(&row, Some(actors.alive));
    }

    /// The evaluator scored a policy: its figures go into the next metrics row (and TensorBoard at
    /// its own step), and it may become the best.
    pub fn evaluation(&mut self, r: &EvalReport) {
        self.summary.evaluations += 1;
        self.summary.last_evaluation = Some(*r);
        self.unreported_eval = Some(*r);
        if let Err(e) = self.metrics.evaluation(r) {
            self.write_failed(format!("evaluation of iteration {}", r.iteration), &e);
        }
        tracing::info!(
            "evaluation of iteration {} (step {}): return {:.1} ± {:.1} over {} episodes",
            r.iteration,
            r.global_step,
            r.return_mean,
            r.return_std,
            r.episodes
        );
        if let Err(e) = self.best.record(r) {
            self.write_failed("keeping the best policy".into(), &e);
        }
    }

    /// The learner finished: the progress bar ends.
    pub fn finish_progress(&self) {
        self.progress.finish();
    }

    /// The run's wall clock: this process's time and the time before a resume.
    pub fn wall_s(&self) -> f64 {
        self.wall_offset + self.started.elapsed().as_secs_f64()
    }

    /// Waits for the last video, then writes summary.json; returns the summary.
    pub fn finish(
        mut self,
        completed: bool,
        stopped: Option<StopReason>,
    ) -> anyhow::Result<RuntimeSummary> {
        self.video.finish();
        self.best.finish();
        self.summary.best = self.best.best;
        let wall_s = self.wall_s();
        let (ret, len) = self.episodes.means();
        let s = &mut self.summary;
        s.completed = completed;
        s.stopped = stopped;
        s.base.wall_s = wall_s;
        s.base.final_episode_return_mean = ret;
        s.base.final_episode_length_mean = len;
        s.base.episodes = self.episodes.total;
        s.base.thresholds = crossings(self.run_dir.path(), &self.thresholds);
        let kept = KeptEpisodes {
            iteration: self.summary.base.iterations,
            window: self.episodes,
        };
        // On a full disk the old files stay whole and the summary still reaches the screen,
        // with the reason the run stopped.
        let written = write_json_atomic(&self.run_dir.summary(), &self.summary)
            .and_then(|()| write_json_atomic(&self.run_dir.episodes(), &kept));
        if let Err(e) = written {
            self.summary.errors += 1;
            tracing::error!("{e:#}");
            if protocol::exit::is_incurable(e.as_ref()) && self.summary.stopped.is_none() {
                self.summary.completed = false;
                self.summary.stopped = Some(StopReason::Failed(format!("{e:#}")));
            }
        }
        Ok(self.summary)
    }
}

/// score_thresholds' crossings in metrics.csv as written so far; a file that cannot be read loses
/// only them (logged).
pub fn crossings(run_dir: &Path, values: &[f64]) -> Vec<super::metrics::Crossing> {
    crate::report::threshold::crossings(run_dir, values).unwrap_or_else(|e| {
        tracing::error!("summary.json's threshold crossings: {e:#}");
        Vec::new()
    })
}

/// The episode window as of a metrics row, which a resumed run's rows go on from.
#[derive(serde::Serialize, serde::Deserialize)]
struct KeptEpisodes {
    iteration: u64,
    window: EpisodeWindow,
}

/// A resumed run's window: the one kept with its last row, else (a run from before, or stopped
/// by SIGKILL) an empty one.
fn kept_episodes(run_dir: &RunDir, last_iteration: u64) -> EpisodeWindow {
    let kept = std::fs::read_to_string(run_dir.episodes())
        .ok()
        .and_then(|t| serde_json::from_str::<KeptEpisodes>(&t).ok());
    match kept {
        Some(k) if k.iteration == last_iteration => k.window,
        _ => {
            tracing::info!("no episode window kept with the last row; episode means start anew");
            EpisodeWindow::default()
        }
    }
}

/// The wall clock a run dir's metrics.csv has reached (0 without one): where a resumed run's
/// wall_s goes on from.
pub fn wall_so_far(run_dir: &Path) -> anyhow::Result<f64> {
    let path = RunDir::new(run_dir).metrics();
    if !path.exists() {
        return Ok(0.0);
    }
    Ok(last_row(&path)?.2)
}

/// (iteration, global_step, wall_s) of the last row of an existing metrics.csv.
fn last_row(path: &Path) -> anyhow::Result<(u64, u64, f64)> {
    #[derive(serde::Deserialize)]
    struct Last {
        iteration: u64,
        global_step: u64,
        wall_s: f64,
    }
    let last: Option<Last> = Table::read(path)?.last()?;
    Ok(last.map_or((0, 0, 0.0), |l| (l.iteration, l.global_step, l.wall_s)))
}

/// The task as summary.json names it: as the config does for a built-in, by its name for a task
/// file (whose config names its copy in the run dir).
fn task_name(plan: &RunPlan) -> String {
    if actor::task::is_task_file(&plan.config.task) {
        plan.task.name.clone()
    } else {
        plan.config.task.clone()
    }
}
