//! The distributed runtime's orchestrator: creates the run's services, spawns the learner and
//! the actors (the real binaries), owns the run's membership (Hellos with the run token, one
//! learner, one live actor per index, leases), answers requests — including the KL early-stop
//! decision after every epoch — writes metrics.csv and summary.json, evicts and restarts what
//! stops showing signs of life or dies, and shuts the run down in order.
//!
//! One thread, one loop: it sleeps in an iceoryx2 WaitSet until a request arrives or 100 ms pass,
//! then answers requests, expires leases, reaps and restarts children, and every second removes
//! what dead iceoryx2 nodes left behind. Nothing a peer, a user or the filesystem does ends the
//! loop: such errors are logged, counted (`errors` in summary.json) and answered to whoever
//! caused them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use protocol::config::PpoConfig;
use protocol::wire::{IterationReport, Request, Response, Role, RunSpec};
use transport::{ControlServer, Incoming, OrchestratorPorts, Wake, check_peer};

use crate::membership::{Membership, Seat};
use crate::metrics::{
    EpisodeWindow, MetricsRow, MetricsWriter, RECENT_WINDOW, Summary, write_json_atomic,
};
use crate::progress::Progress;
use crate::supervise::{CRASH_WINDOW, MAX_RESTARTS, Slot};

/// A restart loop gives up after this many restarts within [`CRASH_WINDOW`].
/// After a stop begins, children get this long before SIGTERM (when told over the control line)
/// and again before SIGKILL.
const STOP_GRACE: Duration = Duration::from_secs(15);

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
    /// The run token every peer presents.
    pub token: String,
    /// Actors from other hosts (`join`) the run waits for before its learner starts, so the
    /// first round is split among them too (0: start at once; they may join at any time).
    pub remote_actors: u32,
    /// This host's name in `actors_per_host`.
    pub host: String,
}

/// Why a run stopped before completing.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// SIGINT/SIGTERM: resumable, exit 1.
    Signal,
    /// The run cannot go on (the learner crash-looped, every actor was given up): exit 3.
    Failed(String),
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
    pub chunks_invalid: u64,
    pub actor_restarts: u64,
    pub learner_restarts: u64,
    pub actors_given_up: Vec<u32>,
    /// Per host, the actor indices that joined from it during the run.
    pub actors_per_host: BTreeMap<String, std::collections::BTreeSet<u32>>,
    /// Members whose lease ran out (they were then killed and restarted if spawned here).
    pub evictions: u64,
    /// Hellos refused: wrong token or build, or a role someone live holds.
    pub hellos_refused: u64,
    /// Errors the loop survived (a log file or child that could not be made, a metrics row that
    /// could not be written, an undecodable request), each logged.
    pub errors: u64,
    /// Iterations whose report arrived twice (redone after a learner restart) and were skipped.
    pub iterations_redone: u64,
    pub completed: bool,
    pub stopped: Option<StopReason>,
}

/// The orchestrator's loop over any control transport `P`.
pub struct Runtime<P: ControlServer = OrchestratorPorts> {
    plan: RunPlan,
    ports: std::rc::Rc<P>,
    spec: RunSpec,
    bins: PathBuf,
    learner: Slot,
    actors: BTreeMap<u32, Slot>,
    members: Membership,
    learner_welcomed: bool,
    learner_started: bool,
    /// The host of each actor seat held from another host.
    remote_hosts: BTreeMap<u32, String>,
    /// Welcomes per seat (None: the learner), for the generation a restarted process seeds with.
    generations: BTreeMap<Option<u32>, u32>,
    next_index: u32,
    metrics: MetricsWriter,
    episodes: EpisodeWindow,
    last_iteration: u64,
    started: Instant,
    wall_offset: f64,
    finished: bool,
    stop: Option<StopReason>,
    stop_deadline: Option<Instant>,
    term_sent: bool,
    /// When the loop last looked at the leases.
    last_tick: Instant,
    summary: RuntimeSummary,
    epoch_stop_iterations: std::collections::BTreeSet<u64>,
    progress: Progress,
    video: crate::video::VideoRecorder,
}

/// The folder of a run's process logs.
pub fn logs_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("logs")
}

/// Claims run `plan.run` on this machine: its services, created by this orchestrator. Refused
/// (`RunExists`) when a live run has the name. Nothing is written to the run dir here.
pub fn claim(plan: &RunPlan) -> anyhow::Result<OrchestratorPorts> {
    let removed = transport::cleanup_stale().unwrap_or(0);
    if removed > 0 {
        tracing::info!("removed stale resources of {removed} dead iceoryx2 node(s)");
    }
    bins()?;
    let layout = transport::run_layout(&plan.config, plan.obs_dim, plan.act_dim)
        .map_err(anyhow::Error::msg)?;
    let limits = transport::Limits::of(&plan.config, &layout);
    let ports = OrchestratorPorts::create(&plan.run, &limits)?;
    tracing::info!(
        "shared memory per actor: {:.2} MB of chunk samples",
        limits.chunk_bytes_per_actor() as f64 / 1e6
    );
    Ok(ports)
}

/// The folder with the learner and actor binaries (this executable's).
pub(crate) fn bins() -> anyhow::Result<PathBuf> {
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
    Ok(bins)
}

impl<P: ControlServer> Runtime<P> {
    /// Takes the claimed services and opens the run's metrics file.
    pub fn new(plan: RunPlan, ports: P) -> anyhow::Result<Runtime<P>> {
        let spec = RunSpec {
            run: plan.run.clone(),
            run_dir: plan.run_dir.display().to_string(),
            config_toml: plan.config.to_toml(),
            obs_dim: plan.obs_dim as u32,
            act_dim: plan.act_dim as u32,
            assets: plan.assets.as_ref().map(|p| p.display().to_string()),
        };
        let metrics_path = plan.run_dir.join("metrics.csv");
        let (metrics, last_iteration, last_global_step, wall_offset) =
            if plan.resume && metrics_path.exists() {
                let (it, step, wall) = last_row(&metrics_path)?;
                (MetricsWriter::append(&plan.run_dir, true)?, it, step, wall)
            } else {
                (MetricsWriter::create(&plan.run_dir, true)?, 0, 0, 0.0)
            };
        std::fs::create_dir_all(logs_dir(&plan.run_dir)).context("creating the logs dir")?;
        let video = crate::video::VideoRecorder::new(
            plan.config.video_every,
            &plan.run_dir,
            plan.config.seed,
        );
        let progress = Progress::new(plan.config.iterations(), last_iteration);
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
            chunks_invalid: 0,
            actor_restarts: 0,
            learner_restarts: 0,
            actors_given_up: Vec::new(),
            actors_per_host: BTreeMap::new(),
            evictions: 0,
            hellos_refused: 0,
            errors: 0,
            iterations_redone: 0,
            completed: false,
            stopped: None,
        };
        Ok(Runtime {
            next_index: plan.actors,
            members: Membership::new(Duration::from_secs_f64(plan.config.lease_s)),
            plan,
            ports: std::rc::Rc::new(ports),
            spec,
            bins: bins()?,
            learner: Slot::new(),
            actors: BTreeMap::new(),
            learner_welcomed: false,
            learner_started: false,
            remote_hosts: BTreeMap::new(),
            generations: BTreeMap::new(),
            metrics,
            episodes: EpisodeWindow::default(),
            last_iteration,
            progress,
            video,
            started: Instant::now(),
            wall_offset,
            finished: false,
            stop: None,
            stop_deadline: None,
            term_sent: false,
            last_tick: Instant::now(),
            summary,
            epoch_stop_iterations: Default::default(),
        })
    }

    /// A survived error: logged and counted.
    fn error(&mut self, what: impl std::fmt::Display) {
        self.summary.errors += 1;
        tracing::error!("{what}");
    }

    /// The real binary `bin` with `args`, its output in logs/`log`.log.
    fn spawn(&self, bin: &str, args: &[&str], log: &str) -> anyhow::Result<Child> {
        let log = logs_dir(&self.plan.run_dir).join(format!("{log}.log"));
        crate::supervise::spawn_child(
            &self.bins.join(bin),
            &self.plan.run,
            args,
            &self.plan.token,
            &log,
        )
    }

    fn spawn_learner(&mut self, resume: bool) -> anyhow::Result<()> {
        let child = self.spawn(
            "learner",
            if resume { &["--resume"] } else { &[] },
            "learner",
        )?;
        self.learner.set(child);
        Ok(())
    }

    fn spawn_actor(&mut self, index: u32) -> anyhow::Result<()> {
        let child = self.spawn(
            "actor",
            &["--index", &index.to_string()],
            &format!("actor-{index}"),
        )?;
        self.actors.entry(index).or_default().set(child);
        Ok(())
    }

    fn actors_alive(&self) -> u32 {
        self.members.actor_count()
    }

    /// Runs the whole run; returns the summary (also written to summary.json).
    pub fn run(mut self) -> anyhow::Result<RuntimeSummary> {
        if self.plan.remote_actors > 0 {
            tracing::info!(
                "waiting for {} actor(s) from other hosts (`orchestrator join`) before starting the learner",
                self.plan.remote_actors
            );
        }
        let ports = self.ports.clone();
        let mut last_cleanup = Instant::now();
        loop {
            let wake = ports.wait(Duration::from_millis(100))?;
            if wake == Wake::Terminate && self.stop.is_none() {
                tracing::warn!("termination requested: stopping the run in order");
                self.begin_stop(StopReason::Signal);
            }
            self.answer_requests(&ports);
            self.start_learner_when_ready();
            self.expire_leases();
            self.supervise();
            self.check_actors_left();
            if last_cleanup.elapsed() > Duration::from_secs(1) {
                self.ports.cleanup_dead_peers();
                last_cleanup = Instant::now();
            }
            let learner_gone = !self.learner.alive() && self.learner.restart_at.is_none();
            if (self.finished || self.stop.is_some()) && learner_gone {
                break;
            }
            self.enforce_stop_deadline();
        }
        self.progress.finish();
        self.stop_actors();
        self.release_remote_members(&ports);
        self.video.finish();
        self.write_model_if_missing();
        // Finished also follows a stop request mid-run; only the last iteration completes a run.
        self.summary.completed = self.finished
            && self.stop.is_none()
            && self.last_iteration >= self.plan.config.iterations();
        self.summary.stopped = self.stop.clone();
        self.summary.base.wall_s = self.wall_offset + self.started.elapsed().as_secs_f64();
        let (ret, len) = self.episodes.means();
        self.summary.base.final_episode_return_mean = ret;
        self.summary.base.final_episode_length_mean = len;
        self.summary.base.episodes = self.episodes.total;
        write_json_atomic(&self.plan.run_dir.join("summary.json"), &self.summary)?;
        self.ports.cleanup_dead_peers();
        Ok(self.summary)
    }

    /// Starts the learner once the remote actors the run waits for are members.
    fn start_learner_when_ready(&mut self) {
        if self.learner_started
            || self.stop.is_some()
            || self.members.actor_count() < self.plan.remote_actors
        {
            return;
        }
        self.learner_started = true;
        if let Err(e) = self.spawn_learner(self.plan.resume) {
            self.error(format!("{e:#}"));
            self.begin_stop(StopReason::Failed(format!(
                "cannot start the learner: {e:#}"
            )));
        }
    }

    fn answer_requests(&mut self, ports: &P) {
        loop {
            let incoming = match ports.next_request() {
                Ok(Some(incoming)) => incoming,
                Ok(None) => return,
                Err(e) => {
                    self.error(format!("receiving a request: {e}"));
                    return;
                }
            };
            let (response, to_learner) = match incoming.request() {
                Some(req) => self.answer(req),
                None => {
                    self.error("an undecodable request (a peer of another build?)");
                    (
                        Response::Refused {
                            reason: "undecodable request (another build?)".into(),
                        },
                        None,
                    )
                }
            };
            if let Err(e) = incoming.respond(&response, to_learner) {
                self.error(format!("answering a request: {e}"));
            }
        }
    }

    /// Begins stopping: on a signal the children get SIGTERM now; otherwise the learner is told
    /// over the control line (its next heartbeat or report) and signalled only after
    /// [`STOP_GRACE`].
    fn begin_stop(&mut self, reason: StopReason) {
        if self.stop.is_some() {
            return;
        }
        if reason == StopReason::Signal {
            self.learner.signal(libc::SIGTERM);
            for slot in self.actors.values() {
                slot.signal(libc::SIGTERM);
            }
            self.term_sent = true;
        }
        if let StopReason::Failed(why) = &reason {
            tracing::error!("stopping the run: {why}");
        }
        self.stop = Some(reason);
        self.stop_deadline = Some(Instant::now() + STOP_GRACE);
    }

    fn enforce_stop_deadline(&mut self) {
        let Some(deadline) = self.stop_deadline else {
            return;
        };
        if Instant::now() < deadline {
            return;
        }
        let signal = if self.term_sent {
            tracing::warn!("children did not stop in time; killing them");
            libc::SIGKILL
        } else {
            tracing::warn!("the learner did not stop within {STOP_GRACE:?}; signalling it");
            libc::SIGTERM
        };
        self.learner.signal(signal);
        for slot in self.actors.values() {
            slot.signal(signal);
        }
        self.term_sent = true;
        self.stop_deadline = Some(Instant::now() + Duration::from_secs(5));
    }

    fn stop_actors(&mut self) {
        for slot in self.actors.values_mut() {
            slot.restart_at = None;
            slot.signal(libc::SIGTERM);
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
                slot.signal(libc::SIGKILL);
                if let Some(mut c) = slot.child.take() {
                    let _ = c.wait();
                }
            }
        }
    }

    /// Actors on other hosts learn that the run ended from their next heartbeat: answer them
    /// for up to a lease (they leave, or their lease runs out) before the bridge closes.
    fn release_remote_members(&mut self, ports: &P) {
        let deadline = Instant::now() + self.members.lease();
        loop {
            let remote = self
                .members
                .actors()
                .iter()
                .any(|m| self.remote_hosts.contains_key(&m.index));
            if !remote || Instant::now() >= deadline {
                return;
            }
            let _ = ports.wait(Duration::from_millis(50));
            self.answer_requests(ports);
            self.members.expire(Instant::now());
        }
    }

    /// The learner writes model.safetensors whenever it stops in order; when it could not (it
    /// was killed, or crash-looped), the model comes from the last checkpoint.
    fn write_model_if_missing(&mut self) {
        let dir = &self.plan.run_dir;
        let (ckpt, model) = (
            learner::checkpoint::path_in(dir),
            learner::checkpoint::model_path_in(dir),
        );
        let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
        let Some(ckpt_time) = modified(&ckpt) else {
            return;
        };
        if modified(&model).is_some_and(|m| m >= ckpt_time) {
            return;
        }
        let written = learner::checkpoint::load(&ckpt)
            .map_err(anyhow::Error::from)
            .and_then(|l| Ok(learner::checkpoint::save_model(&l, &model)?));
        match written {
            Ok(()) => tracing::info!("wrote {} from the last checkpoint", model.display()),
            Err(e) => self.error(format!(
                "writing {} from the checkpoint: {e:#}",
                model.display()
            )),
        }
    }

    /// Evicts every member whose lease ran out, and every spawned child that never said hello
    /// within a lease: spawned ones are killed (the reap restarts them).
    fn expire_leases(&mut self) {
        let now = Instant::now();
        let lease = self.members.lease();
        let gap = now.saturating_duration_since(self.last_tick);
        self.last_tick = now;
        if gap > lease / 2 {
            // This loop itself stood still (SIGSTOP, a starved machine): nobody's lease can be
            // judged on that silence.
            tracing::warn!(
                "the orchestrator's loop stood still for {:.1} s; renewing every lease",
                gap.as_secs_f64()
            );
            self.members.renew_all(now);
            return;
        }
        for h in self.members.expire(now) {
            self.summary.evictions += 1;
            tracing::warn!(
                "{} (instance {:016x}, pid {}) showed no sign of life for {:.1} s; evicting it",
                h.seat,
                h.instance,
                h.pid,
                lease.as_secs_f64()
            );
            let slot = match h.seat {
                Seat::Learner => Some(&mut self.learner),
                Seat::Actor(i) => self.actors.get_mut(&i),
            };
            if let Some(slot) = slot.filter(|s| s.alive() && s.pid == h.pid) {
                slot.evict();
            }
        }
        let mut silent = Vec::new();
        let slots = std::iter::once((Seat::Learner, &mut self.learner))
            .chain(self.actors.iter_mut().map(|(&i, s)| (Seat::Actor(i), s)));
        for (seat, slot) in slots {
            if slot.alive() && !slot.joined && !slot.evicted && now - slot.spawned_at > lease {
                slot.evict();
                silent.push(seat);
            }
        }
        for seat in silent {
            self.summary.evictions += 1;
            tracing::warn!("{seat} did not say hello within the lease; killing it");
        }
    }

    /// Reaps exited children and restarts them after their backoff.
    fn supervise(&mut self) {
        let ending = self.finished || self.stop.is_some();
        if let Some(status) = self.learner.reap() {
            self.members.leave(Seat::Learner, self.learner.pid);
            let why = if self.learner.evicted {
                "was evicted".to_string()
            } else {
                format!("exited ({status})")
            };
            if ending {
                tracing::info!("learner exited ({status})");
            } else if self.learner.schedule_restart() {
                self.summary.learner_restarts += 1;
                tracing::warn!("learner {why}; restarting from the last checkpoint");
                self.ports.cleanup_dead_peers();
            } else {
                self.begin_stop(StopReason::Failed(format!(
                    "the learner restarted {MAX_RESTARTS} times within {CRASH_WINDOW:?}; giving up (see {}/logs/learner.log)",
                    self.plan.run_dir.display()
                )));
            }
        }
        if self.learner.restart_at.is_some_and(|t| Instant::now() >= t) {
            self.learner.restart_at = None;
            if self.stop.is_none()
                && let Err(e) = self.spawn_learner(true)
            {
                self.error(format!("restarting the learner: {e:#}"));
                if !self.learner.schedule_restart() {
                    self.begin_stop(StopReason::Failed(format!(
                        "cannot restart the learner: {e:#}"
                    )));
                }
            }
        }
        let indices: Vec<u32> = self.actors.keys().copied().collect();
        for index in indices {
            self.supervise_actor(index);
        }
    }

    fn supervise_actor(&mut self, index: u32) {
        let ending = self.finished || self.stop.is_some();
        let slot = self.actors.get_mut(&index).expect("known actor");
        if let Some(status) = slot.reap() {
            self.members.leave(Seat::Actor(index), slot.pid);
            if ending {
                return;
            }
            self.ports.cleanup_dead_peers();
            let slot = self.actors.get_mut(&index).expect("known actor");
            let why = if slot.evicted {
                "was evicted".to_string()
            } else {
                format!("exited ({status})")
            };
            if slot.schedule_restart() {
                self.summary.actor_restarts += 1;
                tracing::warn!("actor {index} {why}; restarting it");
            } else {
                self.summary.actors_given_up.push(index);
                tracing::error!(
                    "actor {index} restarted {MAX_RESTARTS} times within {CRASH_WINDOW:?}; giving up on it (see {}/logs/actor-{index}.log)",
                    self.plan.run_dir.display()
                );
            }
        }
        let slot = self.actors.get_mut(&index).expect("known actor");
        if slot.restart_at.is_some_and(|t| Instant::now() >= t) {
            slot.restart_at = None;
            if !ending && let Err(e) = self.spawn_actor(index) {
                self.error(format!("restarting actor {index}: {e:#}"));
                let slot = self.actors.get_mut(&index).expect("known actor");
                if !slot.schedule_restart() {
                    self.summary.actors_given_up.push(index);
                }
            }
        }
    }

    /// A run whose every actor was given up and that has no other actor cannot progress: it stops
    /// (checkpoint and model written) instead of waiting forever.
    fn check_actors_left(&mut self) {
        if self.stop.is_some() || self.finished || self.actors.is_empty() {
            return;
        }
        if self.actors.values().all(|s| s.given_up) && self.members.actor_count() == 0 {
            self.begin_stop(StopReason::Failed(format!(
                "every actor was given up (actors {:?}); see {}/logs",
                self.summary.actors_given_up,
                self.plan.run_dir.display()
            )));
        }
    }

    fn refuse(&mut self, reason: String) -> Response {
        self.summary.hellos_refused += 1;
        tracing::warn!("refused: {reason}");
        Response::Refused { reason }
    }

    /// The answer to one request, and whom to wake for it (the learner, the actors, or both
    /// when the asker is unknown).
    fn answer(&mut self, req: Request) -> (Response, Option<bool>) {
        let now = Instant::now();
        match req {
            Request::Hello {
                protocol_version,
                build_id,
                token,
                role,
                instance,
                pid,
                host,
            } => {
                let to_learner = Some(role == Role::Learner);
                if let Err(why) = check_peer(protocol_version, build_id) {
                    return (
                        self.refuse(format!(
                            "a {role:?} (pid {pid}) of a mismatched build: {why}"
                        )),
                        to_learner,
                    );
                }
                if !protocol::token::matches(&token, &self.plan.token) {
                    return (
                        self.refuse(format!(
                            "a {role:?} (pid {pid}) with a wrong run token (is it for another run?)"
                        )),
                        to_learner,
                    );
                }
                if role == Role::Learner && host.is_some() {
                    return (
                        self.refuse(format!(
                            "a learner (pid {pid}) from another host: the run's learner is the orchestrator's own"
                        )),
                        to_learner,
                    );
                }
                self.members.expire(now);
                let response = match role {
                    Role::Learner => self.welcome_learner(instance, pid, now),
                    Role::Actor { index } => self.welcome_actor(index, instance, pid, host, now),
                    Role::Attacher => Response::Welcome {
                        spec: self.spec.clone(),
                        actor_index: None,
                        actors: 0,
                        generation: 0,
                        iteration: self.last_iteration,
                    },
                };
                (response, to_learner)
            }
            Request::Heartbeat { instance } => match self.members.touch(instance, now) {
                Some(h) => (
                    Response::Lease {
                        members: self.members.actors(),
                        stop: self.stop.is_some() || self.finished,
                    },
                    Some(h.seat == Seat::Learner),
                ),
                None => (self.not_a_member(instance), None),
            },
            Request::Epoch {
                instance,
                iteration,
                epoch,
                approx_kl,
                ..
            } => {
                if !self.is_learner(instance, now) {
                    return (self.not_a_member(instance), None);
                }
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
                (Response::Continue(go), Some(true))
            }
            Request::Iteration { instance, report } => {
                if !self.is_learner(instance, now) {
                    return (self.not_a_member(instance), None);
                }
                self.record(&report);
                (
                    Response::Ack {
                        actors: self.actors_alive().max(1),
                        stop: self.stop.is_some(),
                    },
                    Some(true),
                )
            }
            Request::Finished {
                instance,
                global_step,
            } => {
                if !self.is_learner(instance, now) {
                    return (self.not_a_member(instance), None);
                }
                self.progress.finish();
                tracing::info!(global_step, "learner finished: final checkpoint written");
                self.finished = true;
                (
                    Response::Ack {
                        actors: self.actors_alive(),
                        stop: true,
                    },
                    Some(true),
                )
            }
            Request::Leave { instance } => match self.members.touch(instance, now) {
                Some(h) if h.seat != Seat::Learner => {
                    self.members.leave(h.seat, h.pid);
                    tracing::info!("{} (instance {instance:016x}) left the run", h.seat);
                    (
                        Response::Ack {
                            actors: self.actors_alive(),
                            stop: self.stop.is_some() || self.finished,
                        },
                        Some(false),
                    )
                }
                _ => (self.not_a_member(instance), None),
            },
            Request::Attach { token, actors } => {
                if !protocol::token::matches(&token, &self.plan.token) {
                    return (
                        self.refuse("an attach with a wrong run token".into()),
                        Some(false),
                    );
                }
                (self.attach(actors), Some(false))
            }
        }
    }

    fn is_learner(&mut self, instance: u64, now: Instant) -> bool {
        self.members
            .touch(instance, now)
            .is_some_and(|h| h.seat == Seat::Learner)
    }

    fn not_a_member(&mut self, instance: u64) -> Response {
        tracing::warn!("a request from instance {instance:016x}, which is no member; evicted");
        Response::Evicted {
            reason: "this process is not a member of the run (its lease ran out, or another                      holds its role)"
                .into(),
        }
    }

    fn welcome_learner(&mut self, instance: u64, pid: u32, now: Instant) -> Response {
        if !self.learner.alive() || self.learner.pid != pid {
            return self.refuse(format!(
                "a learner (pid {pid}) started by hand: the run's learner is the orchestrator's                  own (pid {}); it restarts it itself",
                self.learner.pid
            ));
        }
        if let Err(why) = self.members.join(Seat::Learner, instance, pid, now) {
            return self.refuse(why);
        }
        self.learner.joined = true;
        let first = !self.learner_welcomed;
        self.learner_welcomed = true;
        let actors = if first {
            // Actors from other hosts the run waited for are members already.
            let remote = self.members.actor_count();
            for index in 0..self.plan.actors {
                if let Err(e) = self.spawn_actor(index) {
                    self.error(format!("starting actor {index}: {e:#}"));
                    let slot = self.actors.entry(index).or_default();
                    slot.schedule_restart();
                }
            }
            self.plan.actors + remote
        } else {
            self.actors_alive().max(1)
        };
        Response::Welcome {
            spec: self.spec.clone(),
            actor_index: None,
            actors,
            generation: self.next_generation(None),
            iteration: self.last_iteration,
        }
    }

    fn welcome_actor(
        &mut self,
        index: Option<u32>,
        instance: u64,
        pid: u32,
        host: Option<String>,
        now: Instant,
    ) -> Response {
        let index = match index {
            Some(i) => {
                if let Some(slot) = self.actors.get(&i)
                    && !slot.given_up
                    && !(slot.alive() && slot.pid == pid)
                {
                    return self.refuse(format!(
                        "actor {i} (pid {pid}): index {i} is supervised by the orchestrator                          (pid {}); start actors by hand without --index, or use `attach`",
                        slot.pid
                    ));
                }
                i
            }
            None => self.free_index(),
        };
        if self.actors_alive() as usize >= self.plan.config.max_actors {
            return self.refuse(format!(
                "the run holds at most {} actors (max_actors)",
                self.plan.config.max_actors
            ));
        }
        if let Err(why) = self.members.join(Seat::Actor(index), instance, pid, now) {
            return self.refuse(why);
        }
        match (self.actors.get_mut(&index), &host) {
            (Some(slot), None) => slot.joined = true,
            (_, Some(h)) => tracing::info!("actor {index} (pid {pid} on {h}) joined"),
            (None, None) => tracing::info!("actor {index} (pid {pid}, started by hand) joined"),
        }
        let label = host.clone().unwrap_or_else(|| self.plan.host.clone());
        self.summary
            .actors_per_host
            .entry(label)
            .or_default()
            .insert(index);
        match host {
            Some(h) => self.remote_hosts.insert(index, h),
            None => self.remote_hosts.remove(&index),
        };
        Response::Welcome {
            spec: self.spec.clone(),
            actor_index: Some(index),
            actors: 0,
            generation: self.next_generation(Some(index)),
            iteration: self.last_iteration,
        }
    }

    /// The lowest index from `next_index` on that no supervised slot and no member holds.
    fn free_index(&mut self) -> u32 {
        while self.actors.contains_key(&self.next_index)
            || self.members.holder(Seat::Actor(self.next_index)).is_some()
        {
            self.next_index += 1;
        }
        self.next_index
    }

    /// How often the seat (None: the learner) was welcomed before; counts this welcome.
    fn next_generation(&mut self, seat: Option<u32>) -> u32 {
        let n = self.generations.entry(seat).or_default();
        *n += 1;
        *n - 1
    }

    fn attach(&mut self, actors: u32) -> Response {
        if self.stop.is_some() || self.finished {
            return Response::Refused {
                reason: "the run is stopping".into(),
            };
        }
        let room = self
            .plan
            .config
            .max_actors
            .saturating_sub(self.actors_alive() as usize);
        if actors as usize > room {
            return Response::Refused {
                reason: format!(
                    "the run holds at most {} actors (max_actors); {room} more fit",
                    self.plan.config.max_actors
                ),
            };
        }
        let mut indices = Vec::new();
        for _ in 0..actors {
            let i = self.free_index();
            if let Err(e) = self.spawn_actor(i) {
                self.error(format!("attaching actor {i}: {e:#}"));
                return Response::Refused {
                    reason: format!(
                        "cannot start actor {i}: {e:#}{}",
                        if indices.is_empty() {
                            String::new()
                        } else {
                            format!(" (actors {indices:?} were attached)")
                        }
                    ),
                };
            }
            indices.push(i);
        }
        tracing::info!("attached actors {indices:?}");
        Response::Attached { indices }
    }

    /// One metrics row per iteration; an iteration reported again (redone after a learner
    /// restart) is skipped so global_step rises monotonically.
    fn record(&mut self, r: &IterationReport) {
        for (&ret, &len) in r.episode_returns.iter().zip(&r.episode_lengths) {
            self.episodes.push(ret, len);
        }
        if r.iteration <= self.last_iteration && self.last_iteration > 0 {
            self.summary.iterations_redone += 1;
            return;
        }
        for &(actor, n) in &r.chunks_per_actor {
            *self.summary.chunks_per_actor.entry(actor).or_default() += n;
        }
        self.summary.chunks_stale += r.chunks_stale;
        self.summary.chunks_invalid += r.chunks_invalid;
        self.summary.base.skipped_updates += r.update.skipped_steps as u64;
        self.summary.base.total_steps = r.global_step;
        self.summary.base.iterations = r.iteration;
        self.last_iteration = r.iteration;
        self.video.on_iteration(r.iteration);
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
                chunks_invalid: r.chunks_invalid,
                policy_lag: r.policy_lag,
                update_s: r.update_s,
                actor_physics_s: r.actor_time.physics_s,
                actor_inference_s: r.actor_time.inference_s,
                actor_publish_s: r.actor_time.publish_s,
                actor_wait_s: r.actor_time.wait_s,
                actors_per_host: self.actors_per_host(),
            }),
        };
        if let Err(e) = self.metrics.write(&row) {
            self.error(format!("iteration {}: {e:#}", r.iteration));
        }
        self.progress.update(&row, Some(self.actors_alive()));
    }
}

impl<P: ControlServer> Runtime<P> {
    /// Live actors per host, `host=count;…`, this host first.
    fn actors_per_host(&self) -> String {
        let mut counts: BTreeMap<&str, u32> = BTreeMap::new();
        for m in self.members.actors() {
            let host = self.remote_hosts.get(&m.index).map_or("", String::as_str);
            *counts.entry(host).or_default() += 1;
        }
        let local = counts.remove("").unwrap_or(0);
        std::iter::once(format!("{}={local}", self.plan.host))
            .chain(counts.iter().map(|(h, n)| format!("{h}={n}")))
            .collect::<Vec<_>>()
            .join(";")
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
