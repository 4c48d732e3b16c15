//! The distributed runtime's orchestrator: creates the run's services, spawns the learner and
//! the actors (the real binaries), keeps the run's membership, answers requests ([`super::control`],
//! including the KL early-stop decision after every epoch), evicts and restarts what stops showing
//! signs of life or dies, and shuts the run down in order.
//!
//! One thread, one loop: it sleeps in an iceoryx2 WaitSet until a request arrives or 100 ms pass,
//! then answers requests, expires leases, reaps and restarts children, and every second removes
//! what dead iceoryx2 nodes left behind. Nothing a peer, a user or the filesystem does ends the
//! loop: such errors are logged, counted (`errors` in summary.json) and answered to whoever
//! caused them.
//!
//! Must not touch: the metrics and summary files (the [`Reporter`]'s), other hosts' links.

use std::path::Path;
use std::time::{Duration, Instant};

use protocol::run_dir::RunDir;
use protocol::wire::RunSpec;
use transport::{ControlServer, OrchestratorPorts, Wake};

use super::membership::{Membership, Seat};
use super::reporter::{Reporter, RuntimeSummary};
use super::supervise::{
    CRASH_WINDOW, Event, Exit, Launch, MAX_RESTARTS, Policy, Restart, STOP_GRACE, Supervisor,
};
use super::{RunPlan, StopReason};

/// Where the run is in its life.
#[derive(Default)]
pub(super) struct Lifecycle {
    pub learner_started: bool,
    pub learner_welcomed: bool,
    /// The learner reported its last iteration (or its stop) and wrote its final files.
    pub finished: bool,
    pub stop: Option<StopReason>,
    stop_deadline: Option<Instant>,
    term_sent: bool,
    /// Since when the end of the run waits for the evaluator's last score.
    evaluator_wait: Option<Instant>,
}

/// How long the end of a run waits for the evaluation of the last policy.
const EVAL_FINISH_WAIT: Duration = Duration::from_secs(60);

impl Lifecycle {
    pub fn ending(&self) -> bool {
        self.finished || self.stop.is_some()
    }
}

/// The orchestrator's loop over any control transport `P`.
pub struct Runtime<P: ControlServer = OrchestratorPorts> {
    pub(super) plan: RunPlan,
    pub(super) run_dir: RunDir,
    ports: std::rc::Rc<P>,
    pub(super) spec: RunSpec,
    pub(super) children: Supervisor<Seat>,
    pub(super) members: Membership,
    /// Where [`Runtime::free_index`] starts looking.
    pub(super) next_index: u32,
    pub(super) report: Reporter,
    pub(super) life: Lifecycle,
    /// When the loop last looked at the leases.
    last_tick: Instant,
    /// The bridge to other hosts (`up --listen`), watched by the loop.
    listener: Option<transport::net::Listener>,
    /// How the last actor given up ended, for the stop's reason.
    last_give_up: Option<String>,
    /// When and how the learner's latest streak of failures began: actors restarted while it is
    /// down find no run and fail for that, so a stop for their give-ups names it too.
    last_learner_failure: Option<(Instant, String)>,
}

/// How the run's children start: the learner (with `--resume` to continue from the checkpoint;
/// a resumed run's first actors continue their episodes with it too)
/// and actor `i` (with `--index i`), each logging to logs/.
fn launch(run_dir: &RunDir, seat: Seat, resume: bool) -> Launch {
    match seat {
        Seat::Learner => Launch {
            bin: "learner",
            args: if resume {
                vec!["--resume".into()]
            } else {
                vec![]
            },
            log: run_dir.log("learner"),
        },
        Seat::Actor(i) => Launch {
            bin: "actor",
            args: if resume {
                vec!["--index".into(), i.to_string(), "--resume".into()]
            } else {
                vec!["--index".into(), i.to_string()]
            },
            log: run_dir.log(&format!("actor-{i}")),
        },
        Seat::Evaluator => Launch {
            bin: "actor",
            args: vec!["--evaluate".into()],
            log: run_dir.log("evaluator"),
        },
    }
}

/// The run's side of the restart loop: an exit frees the seat; a restarted learner resumes.
struct RunPolicy<'a> {
    members: &'a mut Membership,
    run_dir: &'a RunDir,
    ending: bool,
}

impl Policy<Seat> for RunPolicy<'_> {
    fn exited(&mut self, seat: Seat, exit: &Exit) -> Restart {
        self.members.leave(seat, exit.pid);
        if self.ending {
            Restart::Never
        } else {
            Restart::Backoff
        }
    }

    /// A restarted learner resumes from the checkpoint; a restarted actor starts new episodes.
    fn relaunch(&self, seat: Seat) -> Launch {
        launch(self.run_dir, seat, seat == Seat::Learner)
    }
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
        Ok(Runtime {
            next_index: plan.actors,
            members: Membership::new(plan.config.lease()),
            children: Supervisor::new(super::supervise::bins()?, &plan.run, &plan.token),
            report: Reporter::new(&plan)?,
            run_dir: RunDir::new(&plan.run_dir),
            plan,
            ports: std::rc::Rc::new(ports),
            spec,
            life: Lifecycle::default(),
            last_tick: Instant::now(),
            listener: None,
            last_give_up: None,
            last_learner_failure: None,
        })
    }

    /// Starts `seat` now; `resume`: the learner continues from the checkpoint.
    pub(super) fn start(&mut self, seat: Seat, resume: bool) -> anyhow::Result<()> {
        self.children
            .start(seat, &launch(&self.run_dir, seat, resume))
    }

    /// Hands the run the bridge to other hosts, so that its threads are watched while it runs
    /// and it stops only after the run.
    pub fn with_listener(mut self, listener: Option<transport::net::Listener>) -> Self {
        self.listener = listener;
        self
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
            // The sticky flag too: under Slurm the children get the same SIGTERM, and their
            // exits must not be taken for crashes and restarted.
            let signalled = wake == Wake::Terminate || transport::stop::requested();
            if signalled && self.life.stop.is_none() {
                tracing::warn!("termination requested: stopping the run in order");
                self.begin_stop(StopReason::Signal);
            }
            self.answer_requests(&ports);
            self.check_wall_budget();
            if let Some(why) = self.report.cannot_write.take() {
                self.begin_stop(StopReason::Failed(format!(
                    "the orchestrator cannot write the run dir, and a restart would not help: {why}; \
                     what it holds is whole: free space, then `orchestrator up --resume`"
                )));
            }
            self.start_learner_when_ready();
            self.expire_leases();
            self.supervise();
            self.check_actors_left();
            if last_cleanup.elapsed() > Duration::from_secs(1) {
                self.ports.cleanup_dead_peers();
                self.revive_listener();
                self.children.bound_logs(super::supervise::LOG_CAP_BYTES);
                last_cleanup = Instant::now();
            }
            let learner_gone = self
                .children
                .get(Seat::Learner)
                .is_none_or(|s| !s.alive() && s.restart_at.is_none());
            if self.life.ending() && learner_gone && self.evaluator_done() {
                break;
            }
            self.enforce_stop_deadline();
        }
        self.report.finish_progress();
        self.children.stop_all(STOP_GRACE);
        self.release_remote_members(&ports);
        self.write_model_if_missing();
        // Finished also follows a stop request mid-run; only the last iteration completes a run.
        let completed = self.life.finished
            && self.life.stop.is_none()
            && self.report.last_iteration() >= self.plan.config.iterations();
        let summary = self.report.finish(completed, self.life.stop.clone())?;
        self.ports.cleanup_dead_peers();
        Ok(summary)
    }

    /// At the run's end, the evaluator scores the last policy the learner left (when it is alive
    /// and the run was not interrupted), for at most [`EVAL_FINISH_WAIT`].
    fn evaluator_done(&mut self) -> bool {
        let alive = self
            .children
            .get(Seat::Evaluator)
            .is_some_and(|s| s.alive());
        if !alive || self.life.stop == Some(StopReason::Signal) || !self.report.best.pending() {
            return true;
        }
        let since = *self.life.evaluator_wait.get_or_insert_with(Instant::now);
        if since.elapsed() > EVAL_FINISH_WAIT {
            tracing::warn!(
                "the evaluator did not score the last policy within {EVAL_FINISH_WAIT:?}; stopping it"
            );
            return true;
        }
        false
    }

    /// Starts the learner once the remote actors the run waits for are members.
    fn start_learner_when_ready(&mut self) {
        if self.life.learner_started
            || self.life.stop.is_some()
            || self.members.actor_count() < self.plan.remote_actors
        {
            return;
        }
        self.life.learner_started = true;
        if let Err(e) = self.start(Seat::Learner, self.plan.resume) {
            self.report.error(format!("{e:#}"));
            self.begin_stop(StopReason::Failed(format!(
                "cannot start the learner: {e:#}"
            )));
        }
    }

    /// A listener thread that died is started again and counted (`errors`); one that keeps
    /// dying stops the run: other hosts' actors would be cut off without a word.
    fn revive_listener(&mut self) {
        let Some(listener) = &mut self.listener else {
            return;
        };
        self.report.summary.network_refused = Some(listener.refusals());
        match listener.revive() {
            Ok(revived) => {
                for thread in revived {
                    self.report
                        .error(format!("a listener thread died, started again: {thread}"));
                }
            }
            Err(e) => {
                self.listener = None;
                self.report.error(format!("the listener failed: {e}"));
                self.begin_stop(StopReason::Failed(format!(
                    "the listener for other hosts failed: {e}"
                )));
            }
        }
    }

    /// max_wall_s: once the run's wall clock passes it, the learner is told to stop after its
    /// iteration, as at the end.
    fn check_wall_budget(&mut self) {
        let config = &self.plan.config;
        if !self.life.ending() && config.past_wall_budget(self.report.wall_s()) {
            let budget = config.max_wall_s;
            tracing::info!("the run reached its wall budget (max_wall_s = {budget} s): stopping");
            self.begin_stop(StopReason::WallBudget);
        }
    }

    /// Begins stopping: on a signal the children get SIGTERM now; otherwise the learner is told
    /// over the control line (its next heartbeat or report) and signalled only after
    /// [`STOP_GRACE`].
    pub(super) fn begin_stop(&mut self, reason: StopReason) {
        if self.life.stop.is_some() {
            return;
        }
        if reason == StopReason::Signal {
            self.children.signal_all(libc::SIGTERM);
            self.life.term_sent = true;
        }
        if let StopReason::Failed(why) = &reason {
            tracing::error!("stopping the run: {why}");
        }
        self.life.stop = Some(reason);
        self.life.stop_deadline = Some(Instant::now() + STOP_GRACE);
    }

    fn enforce_stop_deadline(&mut self) {
        let Some(deadline) = self.life.stop_deadline else {
            return;
        };
        if Instant::now() < deadline {
            return;
        }
        let signal = if self.life.term_sent {
            tracing::warn!("children did not stop in time; killing them");
            libc::SIGKILL
        } else {
            tracing::warn!("the learner did not stop within {STOP_GRACE:?}; signalling it");
            libc::SIGTERM
        };
        self.children.signal_all(signal);
        self.life.term_sent = true;
        self.life.stop_deadline = Some(Instant::now() + Duration::from_secs(5));
    }

    /// Actors on other hosts learn that the run ended from their next heartbeat: answer them
    /// for up to a lease (they leave, or their lease runs out) before the bridge closes.
    fn release_remote_members(&mut self, ports: &P) {
        let deadline = Instant::now() + self.members.lease();
        while self.members.any_remote() && Instant::now() < deadline {
            let _ = ports.wait(Duration::from_millis(50));
            self.answer_requests(ports);
            self.members.expire(Instant::now());
        }
    }

    /// The learner writes model.safetensors (and model.onnx) whenever it stops in order; when it
    /// could not (it was killed, or crash-looped), the model comes from the last checkpoint.
    fn write_model_if_missing(&mut self) {
        let (ckpt, model) = (self.run_dir.checkpoint(), self.run_dir.model());
        let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
        let Some(ckpt_time) = modified(&ckpt) else {
            return;
        };
        if modified(&model).is_some_and(|m| m >= ckpt_time) {
            return;
        }
        let written = learner::checkpoint::load(&ckpt)
            .map_err(anyhow::Error::from)
            .and_then(|l| {
                Ok(learner::checkpoint::save_run_model(
                    &l,
                    self.run_dir.path(),
                )?)
            });
        match written {
            Ok(()) => tracing::info!("wrote {} from the last checkpoint", model.display()),
            Err(e) => self.report.error(format!(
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
            self.report.summary.evictions += 1;
            tracing::warn!(
                "{} (instance {:016x}, pid {}) showed no sign of life for {:.1} s; evicting it",
                h.seat,
                h.instance,
                h.pid,
                lease.as_secs_f64()
            );
            if let Some(slot) = self.children.get_mut(h.seat).filter(|s| s.runs(h.pid)) {
                slot.evict();
            }
        }
        for (seat, slot) in self.children.slots_mut() {
            if slot.alive() && !slot.joined && !slot.evicted && now - slot.spawned_at > lease {
                slot.evict();
                self.report.summary.evictions += 1;
                tracing::warn!("{seat} did not say hello within the lease; killing it");
            }
        }
    }

    /// One pass of the restart loop over the learner and the actors.
    fn supervise(&mut self) {
        let mut policy = RunPolicy {
            members: &mut self.members,
            run_dir: &self.run_dir,
            ending: self.life.ending(),
        };
        for event in self.children.tick(self.life.ending(), &mut policy) {
            self.on_child_event(event);
        }
    }

    /// How the learner's current streak of failures began: its first failure within the last
    /// [`CRASH_WINDOW`], if any.
    fn learner_streak_began(&self) -> Option<&str> {
        match &self.last_learner_failure {
            Some((at, why)) if at.elapsed() <= CRASH_WINDOW => Some(why),
            _ => None,
        }
    }

    fn on_child_event(&mut self, event: Event<Seat>) {
        match event {
            Event::Restarting {
                key: Seat::Learner,
                why,
            } => {
                self.report.summary.learner_restarts += 1;
                tracing::warn!("learner {why}; restarting from the last checkpoint");
                // The first failure of a streak is the cause; the ones after it, restarts that
                // found what the first left (a full /dev/shm: no node can be made).
                if self.learner_streak_began().is_none() {
                    self.last_learner_failure = Some((Instant::now(), why.to_string()));
                }
                self.ports.cleanup_dead_peers();
            }
            Event::Restarting {
                key: Seat::Evaluator,
                why,
            } => {
                self.report.summary.evaluator_restarts += 1;
                tracing::warn!("the evaluator {why}; restarting it");
            }
            Event::Restarting { key, why } => {
                self.report.summary.actor_restarts += 1;
                tracing::warn!("{key} {why}; restarting it");
                self.ports.cleanup_dead_peers();
            }
            Event::Stopped { key, why } => tracing::info!("{key} {why}"),
            Event::Waiting { .. } => {}
            Event::GaveUp {
                key: Seat::Learner,
                why,
                said,
            } => {
                self.begin_stop(StopReason::Failed(format!(
                    "the learner {why} and restarted {MAX_RESTARTS} times within {CRASH_WINDOW:?}; giving up (see {}){}",
                    self.run_dir.log("learner").display(),
                    last_words(&said)
                )));
            }
            Event::GaveUp {
                key: Seat::Evaluator,
                why,
                ..
            } => {
                self.report.error(format!(
                    "the evaluator {why} and restarted {MAX_RESTARTS} times within {CRASH_WINDOW:?}; \
                     the run goes on without evaluations (see {})",
                    self.run_dir.log("evaluator").display()
                ));
            }
            Event::GaveUp {
                key: Seat::Actor(i),
                why,
                said,
            } => {
                self.report.summary.actors_given_up.push(i);
                self.last_give_up = Some(format!("actor {i} {why}{}", last_words(&said)));
                self.ports.cleanup_dead_peers();
                tracing::error!(
                    "actor {i} {why} and restarted {MAX_RESTARTS} times within {CRASH_WINDOW:?}; giving up on it (see {})",
                    self.run_dir.log(&format!("actor-{i}")).display()
                );
            }
            Event::CannotGoOn {
                key: Seat::Learner,
                why,
            } => {
                self.begin_stop(StopReason::Failed(format!(
                    "the learner cannot go on, and a restart would not help: {why}"
                )));
            }
            Event::CannotGoOn {
                key: Seat::Evaluator,
                why,
            } => {
                self.report.error(format!(
                    "the evaluator cannot go on: {why}; the run goes on without evaluations"
                ));
            }
            Event::CannotGoOn {
                key: Seat::Actor(i),
                why,
            } => {
                self.report.summary.actors_given_up.push(i);
                self.last_give_up = Some(format!("actor {i} cannot go on: {why}"));
                self.ports.cleanup_dead_peers();
                tracing::error!("actor {i} cannot go on, and a restart would not help: {why}");
            }
            Event::SpawnFailed { key, error } => {
                self.report.error(format!("restarting {key}: {error:#}"));
            }
        }
    }

    /// A run whose every actor was given up and that has no other actor cannot progress: it stops
    /// (checkpoint and model written) instead of waiting forever.
    fn check_actors_left(&mut self) {
        let actors: Vec<bool> = (self.children.slots())
            .filter(|(seat, _)| matches!(seat, Seat::Actor(_)))
            .map(|(_, s)| s.given_up)
            .collect();
        let any = !actors.is_empty();
        let all_given_up = actors.iter().all(|&g| g);
        if self.life.ending() || !any {
            return;
        }
        if all_given_up && self.members.actor_count() == 0 {
            let learner = match self.learner_streak_began() {
                Some(why) => format!("; the learner failed meanwhile, first: it {why}"),
                None => String::new(),
            };
            self.begin_stop(StopReason::Failed(format!(
                "every actor was given up (actors {:?}; last, {}){learner}; see {}",
                self.report.summary.actors_given_up,
                self.last_give_up.as_deref().unwrap_or("?"),
                self.run_dir.logs().display()
            )));
        }
    }
}

/// A given-up child's last log line, appended to the stop line: its own error, on the screen.
fn last_words(said: &str) -> String {
    if said.is_empty() {
        String::new()
    } else {
        format!("; its log ends: {said}")
    }
}
