//! A crew of threads that share each step of an update: the leader hands out a task, every
//! member (the leader too) does its share of it, and the leader waits until all have. A
//! minibatch step is tens of microseconds at 2×64, shorter than waking a sleeping thread, so
//! members wait spinning a while, then yielding.

use std::sync::atomic::Ordering::{Acquire, Release};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize};
use std::sync::{Arc, Mutex};

/// Waits spin this many times before they yield: tens of microseconds, about a minibatch's
/// imbalance between threads; longer would take the core from actors that share it.
pub const SPINS: u32 = 2_000;

/// The task board of one crew: `None` on it tells the members to stop.
pub struct Crew<T> {
    /// The current task and its number (the generation it was handed out as).
    task: Mutex<(u64, Option<Arc<T>>)>,
    /// Tasks handed out so far, read without the lock while members wait.
    generation: AtomicU64,
    /// Members (not counting the leader) done with the current task.
    done: AtomicUsize,
    /// A member panicked: the leader stops waiting for it (the panic surfaces at the join).
    failed: AtomicBool,
}

impl<T> Default for Crew<T> {
    fn default() -> Self {
        Crew {
            task: Mutex::new((0, None)),
            generation: AtomicU64::new(0),
            done: AtomicUsize::new(0),
            failed: AtomicBool::new(false),
        }
    }
}

/// Held by the leader: dropping it (also when the leader unwinds) tells the members to stop.
pub struct Dismiss<'a, T>(&'a Crew<T>);

impl<T> Drop for Dismiss<'_, T> {
    fn drop(&mut self) {
        self.0.post(None);
    }
}

/// Held by a member: if it unwinds, the leader stops waiting.
pub struct Member<'a, T> {
    crew: &'a Crew<T>,
    seen: u64,
}

impl<T> Drop for Member<'_, T> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.crew.failed.store(true, Release);
        }
    }
}

/// A member stopped waiting: it panicked.
#[derive(Debug)]
pub struct MemberFailed;

impl<T> Crew<T> {
    /// The leader's guard: the members stop when it is dropped.
    pub fn lead(&self) -> Dismiss<'_, T> {
        Dismiss(self)
    }

    /// A member's place on the board, to call from the member's thread.
    pub fn join(&self) -> Member<'_, T> {
        Member {
            crew: self,
            seen: 0,
        }
    }

    fn post(&self, task: Option<Arc<T>>) {
        // A member that panicked holding the lock poisoned it; the task still goes up.
        let mut board = self.task.lock().unwrap_or_else(|e| e.into_inner());
        self.done.store(0, Release);
        let generation = self.generation.fetch_add(1, Release) + 1;
        *board = (generation, task);
    }

    /// Hands out the next task (returned for the leader's own share). Call only after
    /// [`Crew::wait`] returned for the one before.
    pub fn hand_out(&self, task: T) -> Arc<T> {
        let task = Arc::new(task);
        self.post(Some(task.clone()));
        task
    }

    /// Waits until `members` members are done with the current task.
    pub fn wait(&self, members: usize) -> Result<(), MemberFailed> {
        let mut spins = 0u32;
        while self.done.load(Acquire) < members {
            if self.failed.load(Acquire) {
                return Err(MemberFailed);
            }
            pause(&mut spins);
        }
        Ok(())
    }
}

impl<T> Member<'_, T> {
    /// The next task, or `None` when the leader dismissed the crew.
    pub fn next_task(&mut self) -> Option<Arc<T>> {
        let mut spins = 0u32;
        while self.crew.generation.load(Acquire) <= self.seen {
            pause(&mut spins);
        }
        // The board's own number: the task read is the one counted as seen.
        let board = self.crew.task.lock().unwrap_or_else(|e| e.into_inner());
        self.seen = board.0;
        board.1.clone()
    }

    /// This member's share of the current task is done.
    pub fn done(&self) {
        self.crew.done.fetch_add(1, Release);
    }
}

/// One turn of a wait: spin while `spins` is below [`SPINS`], then yield the core.
pub fn pause(spins: &mut u32) {
    if *spins < SPINS {
        std::hint::spin_loop();
        *spins += 1;
    } else {
        std::thread::yield_now();
    }
}

/// Part `i` of `0..len` split into `parts` contiguous ranges whose lengths differ by at most one
/// (the first `len % parts` one longer).
pub fn share(len: usize, parts: usize, i: usize) -> std::ops::Range<usize> {
    let (base, extra) = (len / parts, len % parts);
    let start = i * base + i.min(extra);
    start..start + base + usize::from(i < extra)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_cover_the_range_in_order() {
        for len in [0, 1, 7, 64, 65] {
            for parts in 1..6 {
                let ranges: Vec<_> = (0..parts).map(|i| share(len, parts, i)).collect();
                assert_eq!(ranges[0].start, 0);
                assert_eq!(ranges[parts - 1].end, len);
                assert!(ranges.windows(2).all(|w| w[0].end == w[1].start));
                assert!(ranges.iter().all(|r| r.len() <= len.div_ceil(parts)));
            }
        }
    }

    #[test]
    fn every_member_does_every_task_and_a_panic_stops_the_wait() {
        let crew = Crew::<usize>::default();
        let sums: Vec<AtomicUsize> = (0..3).map(|_| AtomicUsize::new(0)).collect();
        std::thread::scope(|s| {
            for sum in &sums {
                let crew = &crew;
                s.spawn(move || {
                    let mut me = crew.join();
                    while let Some(task) = me.next_task() {
                        sum.fetch_add(*task, Release);
                        me.done();
                    }
                });
            }
            let _dismiss = crew.lead();
            for task in 1..=100 {
                crew.hand_out(task);
                crew.wait(3).unwrap();
            }
        });
        assert!(sums.iter().all(|s| s.load(Acquire) == 5050));
        let crew = Crew::<usize>::default();
        let result = std::thread::scope(|s| {
            let member = s.spawn(|| {
                let mut me = crew.join();
                let _task = me.next_task();
                panic!("a member's failure");
            });
            let _dismiss = crew.lead();
            crew.hand_out(1);
            let waited = crew.wait(1);
            assert!(member.join().is_err());
            waited
        });
        assert!(
            result.is_err(),
            "the leader stops waiting for a member that panicked"
        );
    }
}
