//! Who is in the run: one learner instance, at most one live actor per index and at most one
//! evaluator (`eval_every`), each holding a lease that any sign of life (a heartbeat, an epoch,
//! iteration or evaluation report) renews. A member whose lease runs out is evicted; a Hello for
//! a role someone live holds is refused, naming the holder. Liveness comes from leases alone,
//! never from process ids.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use protocol::wire::Member;

/// A role in the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Seat {
    Learner,
    Actor(u32),
    /// The evaluation process: it scores the learner's policies and never collects training data.
    Evaluator,
}

impl std::fmt::Display for Seat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Seat::Learner => write!(f, "the learner"),
            Seat::Actor(i) => write!(f, "actor {i}"),
            Seat::Evaluator => write!(f, "the evaluator"),
        }
    }
}

/// One member: the process start that holds a seat.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Holder {
    pub seat: Seat,
    pub instance: u64,
    pub pid: u32,
    pub last_seen: Instant,
}

#[derive(Debug)]
pub struct Membership {
    lease: Duration,
    learner: Option<Holder>,
    actors: BTreeMap<u32, Holder>,
    evaluator: Option<Holder>,
    /// The host of each actor seat last taken from another host.
    hosts: BTreeMap<u32, String>,
    /// Welcomes per seat, for the generation a restarted process seeds with.
    welcomes: BTreeMap<Seat, u32>,
}

impl Membership {
    pub fn new(lease: Duration) -> Membership {
        Membership {
            lease,
            learner: None,
            actors: BTreeMap::new(),
            evaluator: None,
            hosts: BTreeMap::new(),
            welcomes: BTreeMap::new(),
        }
    }

    pub fn lease(&self) -> Duration {
        self.lease
    }

    /// Seats `instance` (pid `pid`) in `seat`, or says who holds it. Call [`Membership::expire`]
    /// first, so a holder whose lease ran out no longer counts.
    pub fn join(
        &mut self,
        seat: Seat,
        instance: u64,
        pid: u32,
        now: Instant,
    ) -> Result<(), String> {
        let holder = Holder {
            seat,
            instance,
            pid,
            last_seen: now,
        };
        let current = self.holder(seat);
        if let Some(h) = current
            && h.instance != instance
        {
            return Err(format!(
                "{seat} is held by instance {:016x} (pid {}), seen {:.1} s ago; a run has one {}",
                h.instance,
                h.pid,
                now.saturating_duration_since(h.last_seen).as_secs_f64(),
                match seat {
                    Seat::Learner => "learner",
                    Seat::Actor(_) => "live actor per index",
                    Seat::Evaluator => "evaluator",
                }
            ));
        }
        match seat {
            Seat::Learner => self.learner = Some(holder),
            Seat::Actor(i) => {
                self.actors.insert(i, holder);
            }
            Seat::Evaluator => self.evaluator = Some(holder),
        }
        Ok(())
    }

    /// Renews `instance`'s lease; the member, or `None` when it is not one (evicted, or never
    /// joined).
    pub fn touch(&mut self, instance: u64, now: Instant) -> Option<Holder> {
        let h = self.all_mut().find(|h| h.instance == instance)?;
        h.last_seen = now;
        Some(*h)
    }

    /// Renews every lease: the silence was the orchestrator's own (it was stopped or starved),
    /// not the members'.
    pub fn renew_all(&mut self, now: Instant) {
        for h in self.all_mut() {
            h.last_seen = now;
        }
    }

    fn all_mut(&mut self) -> impl Iterator<Item = &mut Holder> {
        (self.learner.iter_mut())
            .chain(self.actors.values_mut())
            .chain(self.evaluator.iter_mut())
    }

    /// Removes and returns every member whose lease ran out.
    pub fn expire(&mut self, now: Instant) -> Vec<Holder> {
        let lease = self.lease;
        let expired = |h: &Holder| now.saturating_duration_since(h.last_seen) > lease;
        let mut out = Vec::new();
        if let Some(h) = self.learner.filter(expired) {
            out.push(h);
            self.learner = None;
        }
        let gone: Vec<u32> = self
            .actors
            .iter()
            .filter(|(_, h)| expired(h))
            .map(|(&i, _)| i)
            .collect();
        for i in gone {
            out.extend(self.actors.remove(&i));
        }
        if let Some(h) = self.evaluator.filter(expired) {
            out.push(h);
            self.evaluator = None;
        }
        out
    }

    /// Removes whoever holds `seat` with process `pid` (it exited).
    pub fn leave(&mut self, seat: Seat, pid: u32) {
        match seat {
            Seat::Learner => {
                if self.learner.is_some_and(|h| h.pid == pid) {
                    self.learner = None;
                }
            }
            Seat::Actor(i) => {
                if self.actors.get(&i).is_some_and(|h| h.pid == pid) {
                    self.actors.remove(&i);
                }
            }
            Seat::Evaluator => {
                if self.evaluator.is_some_and(|h| h.pid == pid) {
                    self.evaluator = None;
                }
            }
        }
    }

    pub fn holder(&self, seat: Seat) -> Option<Holder> {
        match seat {
            Seat::Learner => self.learner,
            Seat::Actor(i) => self.actors.get(&i).copied(),
            Seat::Evaluator => self.evaluator,
        }
    }

    /// The live actors, in index order.
    pub fn actors(&self) -> Vec<Member> {
        self.actors
            .values()
            .map(|h| Member {
                index: match h.seat {
                    Seat::Actor(i) => i,
                    Seat::Learner | Seat::Evaluator => unreachable!("actors hold actor seats"),
                },
                instance: h.instance,
            })
            .collect()
    }

    pub fn actor_count(&self) -> u32 {
        self.actors.len() as u32
    }

    /// Notes where actor `index`'s new holder runs: `host` when another host, else this one.
    pub fn set_host(&mut self, index: u32, host: Option<String>) {
        match host {
            Some(h) => self.hosts.insert(index, h),
            None => self.hosts.remove(&index),
        };
    }

    /// A live actor runs on another host.
    pub fn any_remote(&self) -> bool {
        self.actors.keys().any(|i| self.hosts.contains_key(i))
    }

    /// Live actors per host, `host=count;…`, this host (`local`) first.
    pub fn per_host(&self, local: &str) -> String {
        let mut counts: BTreeMap<&str, u32> = BTreeMap::new();
        for i in self.actors.keys() {
            let host = self.hosts.get(i).map_or("", String::as_str);
            *counts.entry(host).or_default() += 1;
        }
        let here = counts.remove("").unwrap_or(0);
        std::iter::once(format!("{local}={here}"))
            .chain(counts.iter().map(|(h, n)| format!("{h}={n}")))
            .collect::<Vec<_>>()
            .join(";")
    }

    /// How often `seat` was welcomed before; counts this welcome.
    pub fn next_generation(&mut self, seat: Seat) -> u32 {
        let n = self.welcomes.entry(seat).or_default();
        *n += 1;
        *n - 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LEASE: Duration = Duration::from_secs(2);

    #[test]
    fn one_holder_per_seat_and_the_refusal_names_it() {
        let t0 = Instant::now();
        let mut m = Membership::new(LEASE);
        m.join(Seat::Learner, 10, 100, t0).expect("first learner");
        let why = m
            .join(Seat::Learner, 11, 101, t0)
            .expect_err("second learner");
        assert!(
            why.contains("000000000000000a") && why.contains("pid 100"),
            "{why}"
        );
        m.join(Seat::Actor(0), 20, 200, t0).expect("actor 0");
        assert!(m.join(Seat::Actor(0), 21, 201, t0).is_err());
        m.join(Seat::Actor(1), 21, 201, t0).expect("actor 1");
        m.join(Seat::Actor(0), 20, 200, t0)
            .expect("the holder saying hello again keeps its seat");
        assert_eq!(
            m.actors(),
            vec![
                Member {
                    index: 0,
                    instance: 20
                },
                Member {
                    index: 1,
                    instance: 21
                }
            ]
        );
    }

    #[test]
    fn a_lease_expires_without_a_sign_of_life_and_frees_the_seat() {
        let t0 = Instant::now();
        let mut m = Membership::new(LEASE);
        m.join(Seat::Learner, 10, 100, t0).expect("learner");
        m.join(Seat::Actor(0), 20, 200, t0).expect("actor 0");
        m.join(Seat::Actor(1), 21, 201, t0).expect("actor 1");
        let t1 = t0 + Duration::from_millis(1500);
        assert!(m.touch(10, t1).is_some() && m.touch(20, t1).is_some());
        assert!(m.expire(t1).is_empty(), "within the lease");
        let t2 = t0 + Duration::from_millis(2500);
        let gone = m.expire(t2);
        assert_eq!(gone.len(), 1);
        assert_eq!((gone[0].seat, gone[0].instance), (Seat::Actor(1), 21));
        assert!(
            m.touch(21, t2).is_none(),
            "an evicted instance is no member"
        );
        m.join(Seat::Actor(1), 22, 202, t2)
            .expect("a newcomer takes the freed seat");
        let t3 = t1 + Duration::from_millis(2001);
        let gone: Vec<Seat> = m.expire(t3).iter().map(|h| h.seat).collect();
        assert_eq!(gone, vec![Seat::Learner, Seat::Actor(0)]);
        assert_eq!(m.actor_count(), 1);
    }

    #[test]
    fn renewing_every_lease_forgives_the_orchestrators_own_silence() {
        let t0 = Instant::now();
        let mut m = Membership::new(LEASE);
        m.join(Seat::Learner, 10, 100, t0).expect("learner");
        m.join(Seat::Actor(0), 20, 200, t0).expect("actor 0");
        let t1 = t0 + Duration::from_secs(10);
        m.renew_all(t1);
        assert!(m.expire(t1 + Duration::from_millis(1999)).is_empty());
        assert_eq!(m.expire(t1 + Duration::from_millis(2001)).len(), 2);
    }

    #[test]
    fn leaving_needs_the_holders_pid() {
        let t0 = Instant::now();
        let mut m = Membership::new(LEASE);
        m.join(Seat::Actor(3), 30, 300, t0).expect("actor 3");
        m.leave(Seat::Actor(3), 999);
        assert!(m.holder(Seat::Actor(3)).is_some(), "another pid's exit");
        m.leave(Seat::Actor(3), 300);
        assert!(m.holder(Seat::Actor(3)).is_none());
    }

    #[test]
    fn the_evaluator_holds_a_lease_of_its_own_and_is_no_actor() {
        let t0 = Instant::now();
        let mut m = Membership::new(LEASE);
        m.join(Seat::Actor(0), 20, 200, t0).expect("actor 0");
        m.join(Seat::Evaluator, 40, 400, t0).expect("evaluator");
        assert!(
            m.join(Seat::Evaluator, 41, 401, t0).is_err(),
            "one evaluator"
        );
        assert_eq!(m.actor_count(), 1);
        let t1 = t0 + Duration::from_millis(1500);
        m.touch(20, t1).expect("actor 0 renews");
        let gone: Vec<Seat> = m
            .expire(t0 + Duration::from_millis(2500))
            .iter()
            .map(|h| h.seat)
            .collect();
        assert_eq!(gone, vec![Seat::Evaluator]);
        m.join(Seat::Evaluator, 41, 401, t1)
            .expect("a new evaluator takes the freed seat");
    }
}
