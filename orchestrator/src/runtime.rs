//! The distributed runtime's orchestrator: creates the run's services, spawns the learner and
//! the actors (the real binaries), answers their requests — including the KL early-stop decision
//! after every epoch — writes metrics.csv and summary.json, restarts what dies, and shuts the run
//! down in order.
//!
//! One thread, one loop: it sleeps in an iceoryx2 WaitSet until a request arrives or 100 ms pass,
//! then answers requests, reaps and restarts children, and every second removes what dead
//! iceoryx2 nodes left behind.

use std::collections::{BTreeMap, VecDeque};
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use protocol::config::PpoConfig;
use protocol::wire::{IterationReport, Request, Response, Role, RunSpec};
use transport::{OrchestratorPorts, Wake, check_hello};

use crate::metrics::{
    EpisodeWindow, MetricsRow, MetricsWriter, RECENT_WINDOW, Summary, write_json_atomic,
};

/// A restart loop gives up after this many restarts within [`CRASH_WINDOW`].
pub const MAX_RESTARTS: usize = 5;
pub const CRASH_WINDOW: Duration = Duration::from_secs(60);

/// What `up` starts with.
#[derive(Debug, Clone)]
pub struct RunPlan {
    pub run: String,
    pub run_dir: PathBuf,
    pub config: PpoConfig,
    pub actors: u32,
    pub assets: Option<PathBuf>,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Continue from the run dir's checkpoint.
    pub resume: bool,
}

/// summary.json of a distributed run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RuntimeSummary {
    pub run: String,
    /// The fields a serial run's summary has.
    #[serde(flatten)]
    pub base: Summary,
    pub chunks_per_actor: BTreeMap<u32, u64>,
    pub chunks_stale: u64,
    pub actor_restarts: u64,
    pub learner_restarts: u64,
    pub actors_given_up: Vec<u32>,
    /// Iterations whose report arrived twice (redone after a learner restart) and were skipped.
    pub iterations_redone: u64,
    pub completed: bool,
}

/// One supervised child process.
struct Slot {
    child: Option<Child>,
    restarts: VecDeque<Instant>,
    restart_at: Option<Instant>,
    given_up: bool,
}

impl Slot {
    fn new() -> Slot {
        Slot {
            child: None,
            restarts: VecDeque::new(),
            restart_at: None,
            given_up: false,
        }
    }

    fn alive(&self) -> bool {
        self.child.is_some()
    }

    /// Reaps an exited child; returns its exit status text.
    fn reap(&mut self) -> Option<String> {
        let child = self.child.as_mut()?;
        match child.try_wait() {
            Ok(Some(status)) => {
                self.child = None;
                Some(status.to_string())
            }
            _ => None,
        }
    }

    /// Schedules a restart with backoff; false when it restarted too often (crash loop).
    fn schedule_restart(&mut self) -> bool {
        let now = Instant::now();
        while self
            .restarts
            .front()
            .is_some_and(|t| now.duration_since(*t) > CRASH_WINDOW)
        {
            self.restarts.pop_front();
        }
        if self.restarts.len() >= MAX_RESTARTS {
            self.given_up = true;
            return false;
        }
        let backoff = Duration::from_millis(250 << self.restarts.len().min(4));
        self.restarts.push_back(now);
        self.restart_at = Some(now + backoff);
        true
    }

    fn stop(&mut self, signal: i32) {
        if let Some(child) = &self.child {
            // SAFETY: kill(2) on our own child's pid; no memory is involved.
            unsafe { libc_kill(child.id() as i32, signal) };
        }
    }
}

unsafe extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}
const SIGTERM: i32 = 15;
const SIGKILL: i32 = 9;

/// Whether process `pid` exists (an actor started by hand).
fn pid_alive(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

pub struct Runtime {
    plan: RunPlan,
    ports: std::rc::Rc<OrchestratorPorts>,
    spec: RunSpec,
    bins: PathBuf,
    learner: Slot,
    learner_said_hello: bool,
    actors: BTreeMap<u32, Slot>,
    hand_actors: BTreeMap<u32, u32>,
    next_index: u32,
    metrics: MetricsWriter,
    episodes: EpisodeWindow,
    last_iteration: u64,
    last_global_step: u64,
    started: Instant,
    wall_offset: f64,
    finished: bool,
    stopping: bool,
    summary: RuntimeSummary,
    epoch_stop_iterations: std::collections::BTreeSet<u64>,
}

impl Runtime {
    /// Creates the run's services (the run must not be live) and its metrics file.
    pub fn new(plan: RunPlan) -> anyhow::Result<Runtime> {
        let removed = transport::cleanup_stale().unwrap_or(0);
        if removed > 0 {
            tracing::info!("removed stale resources of {removed} dead iceoryx2 node(s)");
        }
        let layout = policy::layout::PolicyLayout {
            obs_dim: plan.obs_dim,
            act_dim: plan.act_dim,
            activation: if plan.config.tanh_acts {
                policy::Activation::Tanh
            } else {
                policy::Activation::Relu
            },
        };
        let limits = transport::Limits::of(&plan.config, &layout);
        let ports = std::rc::Rc::new(OrchestratorPorts::create(&plan.run, &limits)?);
        tracing::info!(
            "shared memory per actor: {:.2} MB of chunk samples",
            limits.chunk_bytes_per_actor() as f64 / 1e6
        );
        let spec = RunSpec {
            run: plan.run.clone(),
            run_dir: plan.run_dir.display().to_string(),
            config_toml: plan.config.to_toml(),
            obs_dim: plan.obs_dim as u32,
            act_dim: plan.act_dim as u32,
            assets: plan.assets.as_ref().map(|p| p.display().to_string()),
        };
        let bins = std::env::current_exe()
            .context("locating this executable")?
            .parent()
            .context("executable directory")?
            .to_path_buf();
        for bin in ["learner", "actor"] {
            if !bins.join(bin).is_file() {
                bail!(
                    "{} is missing next to the orchestrator; build all binaries (make build)",
                    bins.join(bin).display()
                );
            }
        }
        let metrics_path = plan.run_dir.join("metrics.csv");
        let (metrics, last_iteration, last_global_step, wall_offset) =
            if plan.resume && metrics_path.exists() {
                let (it, step, wall) = last_row(&metrics_path)?;
                (MetricsWriter::append(&plan.run_dir)?, it, step, wall)
            } else {
                (MetricsWriter::create(&plan.run_dir, true)?, 0, 0, 0.0)
            };
        std::fs::create_dir_all(plan.run_dir.join("logs")).context("creating the logs dir")?;
        let summary = RuntimeSummary {
            run: plan.run.clone(),
            base: Summary {
                task: plan.config.task.clone(),
                seed: plan.config.seed,
                total_steps: last_global_step,
                iterations: last_iteration,
                wall_s: 0.0,
                final_episode_return_mean: f64::NAN,
                final_episode_length_mean: f64::NAN,
                episodes: 0,
                kl_early_stops: 0,
                skipped_updates: 0,
            },
            chunks_per_actor: BTreeMap::new(),
            chunks_stale: 0,
            actor_restarts: 0,
            learner_restarts: 0,
            actors_given_up: Vec::new(),
            iterations_redone: 0,
            completed: false,
        };
        Ok(Runtime {
            next_index: plan.actors,
            plan,
            ports,
            spec,
            bins,
            learner: Slot::new(),
            learner_said_hello: false,
            actors: BTreeMap::new(),
            hand_actors: BTreeMap::new(),
            metrics,
            episodes: EpisodeWindow::default(),
            last_iteration,
            last_global_step,
            started: Instant::now(),
            wall_offset,
            finished: false,
            stopping: false,
            summary,
            epoch_stop_iterations: Default::default(),
        })
    }

    fn log_file(&self, name: &str) -> anyhow::Result<std::fs::File> {
        let path = self.plan.run_dir.join("logs").join(format!("{name}.log"));
        OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))
    }

    fn spawn_learner(&mut self, resume: bool) -> anyhow::Result<()> {
        let log = self.log_file("learner")?;
        let mut cmd = Command::new(self.bins.join("learner"));
        cmd.args(["--run", &self.plan.run]);
        if resume {
            cmd.arg("--resume");
        }
        let child = cmd
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .context("spawning the learner")?;
        self.learner.child = Some(child);
        self.learner_said_hello = false;
        Ok(())
    }

    fn spawn_actor(&mut self, index: u32) -> anyhow::Result<()> {
        let log = self.log_file(&format!("actor-{index}"))?;
        let child = Command::new(self.bins.join("actor"))
            .args(["--run", &self.plan.run, "--index", &index.to_string()])
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("spawning actor {index}"))?;
        self.actors.entry(index).or_insert_with(Slot::new).child = Some(child);
        Ok(())
    }

    fn actors_alive(&self) -> u32 {
        let supervised = self.actors.values().filter(|s| s.alive()).count();
        let by_hand = self
            .hand_actors
            .values()
            .filter(|&&pid| pid_alive(pid))
            .count();
        (supervised + by_hand) as u32
    }

    /// Runs the whole run; returns the summary (also written to summary.json).
    pub fn run(mut self) -> anyhow::Result<RuntimeSummary> {
        self.spawn_learner(self.plan.resume)?;
        let ports = self.ports.clone();
        let mut last_cleanup = Instant::now();
        let mut stop_deadline: Option<Instant> = None;
        loop {
            let wake = ports.wait(Duration::from_millis(100))?;
            if wake == Wake::Terminate && !self.stopping {
                tracing::warn!("termination requested: stopping the run in order");
                self.stopping = true;
                self.learner.stop(SIGTERM);
                for slot in self.actors.values_mut() {
                    slot.stop(SIGTERM);
                }
                stop_deadline = Some(Instant::now() + Duration::from_secs(15));
            }
            while let Some(incoming) = ports.next_request()? {
                let (response, to_learner) = match incoming.request() {
                    Some(req) => self.answer(req)?,
                    None => (
                        Response::Refused {
                            reason: "undecodable request (another build?)".into(),
                        },
                        false,
                    ),
                };
                incoming.respond(&response, to_learner)?;
            }
            self.supervise()?;
            if last_cleanup.elapsed() > Duration::from_secs(1) {
                self.ports.cleanup_dead_nodes();
                last_cleanup = Instant::now();
            }
            let learner_gone = !self.learner.alive() && self.learner.restart_at.is_none();
            if (self.finished || self.stopping) && learner_gone {
                break;
            }
            if let Some(deadline) = stop_deadline
                && Instant::now() > deadline
            {
                tracing::warn!("children did not stop within 15 s; killing them");
                self.learner.stop(SIGKILL);
                for slot in self.actors.values_mut() {
                    slot.stop(SIGKILL);
                }
                stop_deadline = Some(Instant::now() + Duration::from_secs(5));
            }
        }
        self.stop_actors();
        // Finished also follows a stop request mid-run; only the last iteration completes a run.
        self.summary.completed =
            self.finished && self.last_iteration >= self.plan.config.iterations();
        self.summary.base.wall_s = self.wall_offset + self.started.elapsed().as_secs_f64();
        let (ret, len) = self.episodes.means();
        self.summary.base.final_episode_return_mean = ret;
        self.summary.base.final_episode_length_mean = len;
        self.summary.base.episodes = self.episodes.total;
        write_json_atomic(&self.plan.run_dir.join("summary.json"), &self.summary)?;
        self.ports.cleanup_dead_nodes();
        Ok(self.summary)
    }

    fn stop_actors(&mut self) {
        for slot in self.actors.values_mut() {
            slot.restart_at = None;
            slot.stop(SIGTERM);
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        while self.actors.values().any(Slot::alive) && Instant::now() < deadline {
            for slot in self.actors.values_mut() {
                slot.reap();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        for slot in self.actors.values_mut() {
            if slot.alive() {
                slot.stop(SIGKILL);
                if let Some(mut c) = slot.child.take() {
                    let _ = c.wait();
                }
            }
        }
    }

    /// Reaps exited children and restarts them after their backoff.
    fn supervise(&mut self) -> anyhow::Result<()> {
        if let Some(status) = self.learner.reap() {
            if self.finished || self.stopping {
                tracing::info!("learner exited ({status})");
            } else if self.learner.schedule_restart() {
                self.summary.learner_restarts += 1;
                tracing::warn!("learner exited ({status}); restarting from the last checkpoint");
                self.ports.cleanup_dead_nodes();
            } else {
                self.stopping = true;
                tracing::error!(
                    "learner crashed {MAX_RESTARTS} times within {CRASH_WINDOW:?}; giving up (see {}/logs/learner.log)",
                    self.plan.run_dir.display()
                );
            }
        }
        if self.learner.restart_at.is_some_and(|t| Instant::now() >= t) {
            self.learner.restart_at = None;
            if !self.stopping {
                self.spawn_learner(true)?;
            }
        }
        let indices: Vec<u32> = self.actors.keys().copied().collect();
        for index in indices {
            let slot = self.actors.get_mut(&index).expect("known actor");
            if let Some(status) = slot.reap() {
                if self.finished || self.stopping {
                    continue;
                }
                self.ports.cleanup_dead_nodes();
                if slot.schedule_restart() {
                    self.summary.actor_restarts += 1;
                    tracing::warn!("actor {index} exited ({status}); restarting it");
                } else {
                    self.summary.actors_given_up.push(index);
                    tracing::error!(
                        "actor {index} crashed {MAX_RESTARTS} times within {CRASH_WINDOW:?}; giving up on it (see {}/logs/actor-{index}.log)",
                        self.plan.run_dir.display()
                    );
                }
            }
            let slot = self.actors.get_mut(&index).expect("known actor");
            if slot.restart_at.is_some_and(|t| Instant::now() >= t) {
                slot.restart_at = None;
                if !self.stopping && !self.finished {
                    self.spawn_actor(index)?;
                }
            }
        }
        Ok(())
    }

    /// The answer to one request, and whether it goes to the learner.
    fn answer(&mut self, req: Request) -> anyhow::Result<(Response, bool)> {
        Ok(match req {
            Request::Hello {
                protocol_version,
                build_id,
                role,
                pid,
            } => {
                if let Err(why) = check_hello(protocol_version, build_id) {
                    tracing::warn!("refused a {role:?} (pid {pid}): {why}");
                    let to_learner = role == Role::Learner;
                    return Ok((
                        Response::Refused {
                            reason: format!("mismatched build: {why}"),
                        },
                        to_learner,
                    ));
                }
                match role {
                    Role::Learner => {
                        let first = !self.learner_said_hello && self.actors.is_empty();
                        self.learner_said_hello = true;
                        let actors = if first {
                            self.plan.actors
                        } else {
                            self.actors_alive().max(1)
                        };
                        if first {
                            for index in 0..self.plan.actors {
                                self.spawn_actor(index)?;
                            }
                        }
                        (
                            Response::Welcome {
                                spec: self.spec.clone(),
                                actor_index: None,
                                actors,
                            },
                            true,
                        )
                    }
                    Role::Actor { index: Some(i) } => (
                        Response::Welcome {
                            spec: self.spec.clone(),
                            actor_index: Some(i),
                            actors: 0,
                        },
                        false,
                    ),
                    Role::Actor { index: None } => {
                        let i = self.next_index;
                        self.next_index += 1;
                        self.hand_actors.insert(i, pid);
                        tracing::info!("actor {i} (pid {pid}, started by hand) joined");
                        (
                            Response::Welcome {
                                spec: self.spec.clone(),
                                actor_index: Some(i),
                                actors: 0,
                            },
                            false,
                        )
                    }
                    Role::Attacher => (
                        Response::Welcome {
                            spec: self.spec.clone(),
                            actor_index: None,
                            actors: 0,
                        },
                        false,
                    ),
                }
            }
            Request::Epoch {
                iteration,
                epoch,
                approx_kl,
                ..
            } => {
                let go = approx_kl <= self.plan.config.max_kl_divergence;
                if !go && self.epoch_stop_iterations.insert(iteration) {
                    self.summary.base.kl_early_stops += 1;
                    tracing::info!(
                        iteration,
                        epoch,
                        approx_kl,
                        max_kl = self.plan.config.max_kl_divergence,
                        "KL early stop"
                    );
                }
                (Response::Continue(go), true)
            }
            Request::Iteration(report) => {
                self.record(&report)?;
                (
                    Response::Ack {
                        actors: self.actors_alive().max(1),
                        stop: self.stopping,
                    },
                    true,
                )
            }
            Request::Finished { global_step } => {
                tracing::info!(global_step, "learner finished: final checkpoint written");
                self.finished = true;
                (
                    Response::Ack {
                        actors: self.actors_alive(),
                        stop: true,
                    },
                    true,
                )
            }
            Request::Attach { actors } => {
                let mut indices = Vec::new();
                if self.stopping || self.finished {
                    return Ok((
                        Response::Refused {
                            reason: "the run is stopping".into(),
                        },
                        false,
                    ));
                }
                let room = self
                    .plan
                    .config
                    .max_actors
                    .saturating_sub(self.actors_alive() as usize);
                if actors as usize > room {
                    return Ok((
                        Response::Refused {
                            reason: format!(
                                "the run holds at most {} actors (max_actors); {room} more fit",
                                self.plan.config.max_actors
                            ),
                        },
                        false,
                    ));
                }
                for _ in 0..actors {
                    let i = self.next_index;
                    self.next_index += 1;
                    self.spawn_actor(i)?;
                    indices.push(i);
                }
                tracing::info!("attached actors {indices:?}");
                (Response::Attached { indices }, false)
            }
        })
    }

    /// One metrics row per iteration; an iteration reported again (redone after a learner
    /// restart) is skipped so global_step rises monotonically.
    fn record(&mut self, r: &IterationReport) -> anyhow::Result<()> {
        for (&ret, &len) in r.episode_returns.iter().zip(&r.episode_lengths) {
            self.episodes.push(ret, len);
        }
        if r.iteration <= self.last_iteration && self.last_iteration > 0 {
            self.summary.iterations_redone += 1;
            return Ok(());
        }
        for &(actor, n) in &r.chunks_per_actor {
            *self.summary.chunks_per_actor.entry(actor).or_default() += n;
        }
        self.summary.chunks_stale += r.chunks_stale;
        self.summary.base.skipped_updates += r.update.skipped_steps as u64;
        self.summary.base.total_steps = r.global_step;
        self.summary.base.iterations = r.iteration;
        self.last_iteration = r.iteration;
        self.last_global_step = r.global_step;
        let (ret, len) = self.episodes.means();
        let row = MetricsRow {
            iteration: r.iteration,
            global_step: r.global_step,
            wall_s: self.wall_offset + self.started.elapsed().as_secs_f64(),
            episode_return_mean: ret,
            episode_length_mean: len,
            recent_return_mean: self.episodes.recent_return(RECENT_WINDOW),
            episodes: self.episodes.total,
            update: r.update.figures,
            steps_per_s: r.steps_collected as f64 / r.iteration_s.max(1e-9),
            runtime: Some(crate::metrics::RuntimeColumns {
                actors_alive: self.actors_alive(),
                chunks_received: r.chunks_received,
                chunks_stale: r.chunks_stale,
                policy_lag: r.policy_lag,
                update_s: r.update_s,
            }),
        };
        self.metrics.write(&row)?;
        tracing::info!(
            "iteration {}/{} step {} return {:.1} kl {:.4} {:.0} steps/s actors {}",
            r.iteration,
            self.plan.config.iterations(),
            r.global_step,
            ret,
            r.update.figures.approx_kl,
            row.steps_per_s,
            self.actors_alive()
        );
        Ok(())
    }
}

/// (iteration, global_step, wall_s) of the last row of an existing metrics.csv.
fn last_row(path: &Path) -> anyhow::Result<(u64, u64, f64)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let Some(last) = text.lines().skip(1).filter(|l| !l.trim().is_empty()).last() else {
        return Ok((0, 0, 0.0));
    };
    let f: Vec<&str> = last.split(',').collect();
    let parse = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    Ok((parse(0) as u64, parse(1) as u64, parse(2)))
}
