//! The run's control service: the orchestrator's answer to each request of its learner, actors,
//! evaluator and clients (Hello with the run token, heartbeats, the KL early-stop decision after
//! each epoch, iteration and evaluation reports, attach and leave).
//!
//! Decides membership and the KL rule; spawning is the [`super::supervise::Supervisor`]'s and
//! reporting the [`super::reporter::Reporter`]'s, which it calls.

use std::time::Instant;

use protocol::wire::{IterationReport, Request, Response, Role};
use transport::{ControlServer, Incoming, Notify, check_peer};

use super::membership::Seat;
use super::reporter::Placement;
use super::runtime::Runtime;

/// One Hello, as the control service reads it.
struct Hello {
    role: Role,
    instance: u64,
    pid: u32,
    host: Option<String>,
}

/// The answers.
impl<P: ControlServer> Runtime<P> {
    pub(super) fn answer_requests(&mut self, ports: &P) {
        loop {
            let incoming = match ports.next_request() {
                Ok(Some(incoming)) => incoming,
                Ok(None) => return,
                Err(e) => {
                    self.report.error(format!("receiving a request: {e}"));
                    return;
                }
            };
            let (response, wake) = match incoming.request() {
                Some(req) => self.answer(req),
                None => {
                    self.report
                        .error("an undecodable request (a peer of another build?)");
                    let reason = "undecodable request (another build?)".into();
                    (Response::Refused { reason }, Notify::Both)
                }
            };
            if let Err(e) = incoming.respond(&response, wake) {
                self.report.error(format!("answering a request: {e}"));
            }
        }
    }

    /// The answer to one request, and whom it wakes.
    fn answer(&mut self, req: Request) -> (Response, Notify) {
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
                let wake = match role {
                    Role::Learner => Notify::Learner,
                    _ => Notify::Actors,
                };
                let peer = check_peer(protocol_version, build_id);
                let hello = Hello {
                    role,
                    instance,
                    pid,
                    host,
                };
                (self.hello(peer, &token, hello, now), wake)
            }
            Request::Heartbeat { instance } => match self.members.touch(instance, now) {
                Some(h) => {
                    let stop = self.life.ending();
                    // Only the learner checks chunks against the members; an actor (perhaps on
                    // another host) is never told who the others are.
                    let members = match h.seat {
                        Seat::Learner => self.members.actors(),
                        _ => Vec::new(),
                    };
                    (Response::Lease { members, stop }, notify_of(h.seat))
                }
                None => (self.not_a_member(instance), Notify::Both),
            },
            Request::Epoch {
                instance,
                iteration,
                epoch,
                approx_kl,
                ..
            } => self.learner_only(instance, now, |rt| {
                let max_kl = rt.plan.config.max_kl_divergence;
                let go = learner::KlLimit(max_kl).allows(approx_kl);
                if !go {
                    rt.report.kl_stop(iteration, epoch, approx_kl, max_kl);
                }
                Response::Continue(go)
            }),
            Request::Iteration { instance, report } => {
                self.learner_only(instance, now, |rt| rt.iteration(&report))
            }
            Request::Evaluation { instance, report } => match self.members.touch(instance, now) {
                Some(h) if h.seat == Seat::Evaluator => {
                    self.report.evaluation(&report);
                    let stop = self.life.ending();
                    (
                        Response::Lease {
                            members: Vec::new(),
                            stop,
                        },
                        Notify::Actors,
                    )
                }
                _ => (self.not_a_member(instance), Notify::Both),
            },
            Request::Finished {
                instance,
                global_step,
            } => self.learner_only(instance, now, |rt| {
                rt.report.finish_progress();
                tracing::info!(global_step, "learner finished: final checkpoint written");
                rt.life.finished = true;
                let actors = rt.members.actor_count();
                Response::Ack { actors, stop: true }
            }),
            Request::Leave { instance } => match self.members.touch(instance, now) {
                Some(h) if h.seat != Seat::Learner => {
                    self.members.leave(h.seat, h.pid);
                    tracing::info!("{} (instance {instance:016x}) left the run", h.seat);
                    let actors = self.members.actor_count();
                    let stop = self.life.ending();
                    (Response::Ack { actors, stop }, Notify::Actors)
                }
                _ => (self.not_a_member(instance), Notify::Both),
            },
            Request::Attach { token, actors } => {
                if !protocol::token::matches(&token, &self.plan.token) {
                    let refused = self.refuse("an attach with a wrong run token".into());
                    return (refused, Notify::Actors);
                }
                (self.attach(actors), Notify::Actors)
            }
        }
    }

    /// A request only the run's learner may make: answered by `answer` when it comes from it.
    fn learner_only(
        &mut self,
        instance: u64,
        now: Instant,
        answer: impl FnOnce(&mut Self) -> Response,
    ) -> (Response, Notify) {
        let learner = self
            .members
            .touch(instance, now)
            .is_some_and(|h| h.seat == Seat::Learner);
        if learner {
            (answer(self), Notify::Learner)
        } else {
            (self.not_a_member(instance), Notify::Both)
        }
    }

    /// A Hello: of the right build (`peer`) and token, welcomed in its role; else refused,
    /// naming why.
    fn hello(&mut self, peer: Result<(), String>, token: &str, h: Hello, now: Instant) -> Response {
        let (role, pid) = (h.role.clone(), h.pid);
        if let Err(why) = peer {
            return self.refuse(format!(
                "a {role:?} (pid {pid}) of a mismatched build: {why}"
            ));
        }
        if !protocol::token::matches(token, &self.plan.token) {
            return self.refuse(format!(
                "a {role:?} (pid {pid}) with a wrong run token (is it for another run?)"
            ));
        }
        if h.role == Role::Learner && h.host.is_some() {
            return self.refuse(format!(
                "a learner (pid {}) from another host: the run's learner is the orchestrator's own",
                h.pid
            ));
        }
        self.members.expire(now);
        match h.role {
            Role::Learner => self.welcome_learner(h.instance, h.pid, now),
            Role::Actor { index } => self.welcome_actor(index, h, now),
            Role::Evaluator => self.welcome_evaluator(h, now),
            Role::Attacher => Response::Welcome {
                spec: self.spec.clone(),
                actor_index: None,
                actors: 0,
                generation: 0,
                iteration: self.report.last_iteration(),
            },
        }
    }

    fn iteration(&mut self, report: &IterationReport) -> Response {
        let placement = Placement {
            alive: self.members.actor_count(),
            per_host: self.members.per_host(&self.plan.host),
        };
        self.report.record(report, placement);
        Response::Ack {
            actors: self.members.actor_count().max(1),
            stop: self.life.stop.is_some(),
        }
    }

    fn not_a_member(&mut self, instance: u64) -> Response {
        tracing::warn!("a request from instance {instance:016x}, which is no member; evicted");
        Response::Evicted {
            reason: "this process is not a member of the run (its lease ran out, or another \
                     holds its role)"
                .into(),
        }
    }

    fn refuse(&mut self, reason: String) -> Response {
        self.report.hello_refused(&reason);
        Response::Refused { reason }
    }
}

/// Admission: who may take which seat, and actors added to the run.
impl<P: ControlServer> Runtime<P> {
    fn welcome_learner(&mut self, instance: u64, pid: u32, now: Instant) -> Response {
        let ours = self.children.get(Seat::Learner);
        if !ours.is_some_and(|s| s.runs(pid)) {
            return self.refuse(format!(
                "a learner (pid {pid}) started by hand: the run's learner is the orchestrator's \
                 own (pid {}); it restarts it itself",
                ours.map_or(0, |s| s.pid)
            ));
        }
        if let Err(why) = self.members.join(Seat::Learner, instance, pid, now) {
            return self.refuse(why);
        }
        if let Some(slot) = self.children.get_mut(Seat::Learner) {
            slot.joined = true;
        }
        let first = !self.life.learner_welcomed;
        self.life.learner_welcomed = true;
        let actors = if first {
            // Actors from other hosts the run waited for are members already.
            let remote = self.members.actor_count();
            for index in 0..self.plan.actors {
                if let Err(e) = self.start(Seat::Actor(index), self.plan.resume) {
                    self.report.error(format!("starting actor {index}: {e:#}"));
                    self.children.retry_later(Seat::Actor(index));
                }
            }
            if self.plan.config.eval_every > 0
                && let Err(e) = self.start(Seat::Evaluator, false)
            {
                self.report.error(format!("starting the evaluator: {e:#}"));
                self.children.retry_later(Seat::Evaluator);
            }
            self.plan.actors + remote
        } else {
            self.members.actor_count().max(1)
        };
        Response::Welcome {
            spec: self.spec.clone(),
            actor_index: None,
            actors,
            generation: self.members.next_generation(Seat::Learner),
            iteration: self.report.last_iteration(),
        }
    }

    /// The evaluator is the orchestrator's own child, on its host.
    fn welcome_evaluator(&mut self, h: Hello, now: Instant) -> Response {
        let ours = self.children.get(Seat::Evaluator);
        if h.host.is_some() || !ours.is_some_and(|s| s.runs(h.pid)) {
            return self.refuse(format!(
                "an evaluator (pid {}) the orchestrator did not start: it starts the run's own \
                 when eval_every > 0",
                h.pid
            ));
        }
        if let Err(why) = self.members.join(Seat::Evaluator, h.instance, h.pid, now) {
            return self.refuse(why);
        }
        if let Some(slot) = self.children.get_mut(Seat::Evaluator) {
            slot.joined = true;
        }
        Response::Welcome {
            spec: self.spec.clone(),
            actor_index: None,
            actors: 0,
            generation: self.members.next_generation(Seat::Evaluator),
            iteration: self.report.last_iteration(),
        }
    }

    fn welcome_actor(&mut self, index: Option<u32>, h: Hello, now: Instant) -> Response {
        let pid = h.pid;
        let index = match index {
            Some(i) => {
                if let Some(slot) = self.children.get(Seat::Actor(i))
                    && !slot.given_up
                    && !slot.runs(pid)
                {
                    return self.refuse(format!(
                        "actor {i} (pid {pid}): index {i} is supervised by the orchestrator \
                         (pid {}); start actors by hand without --index, or use `attach`",
                        slot.pid
                    ));
                }
                i
            }
            None => self.free_index(),
        };
        if self.members.actor_count() as usize >= self.plan.config.max_actors {
            return self.refuse(format!(
                "the run holds at most {} actors (max_actors)",
                self.plan.config.max_actors
            ));
        }
        if let Err(why) = self.members.join(Seat::Actor(index), h.instance, pid, now) {
            return self.refuse(why);
        }
        match (self.children.get_mut(Seat::Actor(index)), &h.host) {
            (Some(slot), None) => slot.joined = true,
            (_, Some(host)) => tracing::info!("actor {index} (pid {pid} on {host}) joined"),
            (None, None) => tracing::info!("actor {index} (pid {pid}, started by hand) joined"),
        }
        let label = h.host.clone().unwrap_or_else(|| self.plan.host.clone());
        let hosts = &mut self.report.summary.actors_per_host;
        hosts.entry(label).or_default().insert(index);
        self.members.set_host(index, h.host);
        Response::Welcome {
            spec: self.spec.clone(),
            actor_index: Some(index),
            actors: 0,
            generation: self.members.next_generation(Seat::Actor(index)),
            iteration: self.report.last_iteration(),
        }
    }

    /// The lowest index from `next_index` on that no supervised slot and no member holds.
    fn free_index(&mut self) -> u32 {
        while self.children.contains(Seat::Actor(self.next_index))
            || self.members.holder(Seat::Actor(self.next_index)).is_some()
        {
            self.next_index += 1;
        }
        self.next_index
    }

    fn attach(&mut self, actors: u32) -> Response {
        if self.life.ending() {
            return Response::Refused {
                reason: "the run is stopping".into(),
            };
        }
        let max = self.plan.config.max_actors;
        let room = max.saturating_sub(self.members.actor_count() as usize);
        if actors as usize > room {
            return Response::Refused {
                reason: format!("the run holds at most {max} actors (max_actors); {room} more fit"),
            };
        }
        let mut indices = Vec::new();
        for _ in 0..actors {
            let i = self.free_index();
            if let Err(e) = self.start(Seat::Actor(i), false) {
                self.report.error(format!("attaching actor {i}: {e:#}"));
                let attached = if indices.is_empty() {
                    String::new()
                } else {
                    format!(" (actors {indices:?} were attached)")
                };
                return Response::Refused {
                    reason: format!("cannot start actor {i}: {e:#}{attached}"),
                };
            }
            indices.push(i);
        }
        tracing::info!("attached actors {indices:?}");
        Response::Attached { indices }
    }
}

fn notify_of(seat: Seat) -> Notify {
    match seat {
        Seat::Learner => Notify::Learner,
        Seat::Actor(_) | Seat::Evaluator => Notify::Actors,
    }
}
