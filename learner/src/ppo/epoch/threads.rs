//! `learner_threads` as an epoch strategy.

use super::data_parallel::{self, DataParallel};
use super::one_thread::OneThread;
use super::plan::EpochStrategy;
use super::two_threads::TwoThreads;

/// How an update's epochs use threads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Threads {
    /// Both networks on one thread, minibatch by minibatch.
    One,
    /// The value network on a second thread ([`EpochPlan::two_threads`]): the numbers of
    /// [`Threads::One`], bit for bit.
    Split,
    /// Each minibatch's columns shared among this many threads (at most one per
    /// [`data_parallel::MIN_SHARD`] columns), both networks on each; reproducible for a given
    /// count, which sets the order of the gradients' sums. `Data(1)` is [`Threads::One`].
    Data(usize),
}

impl Threads {
    /// What `learner_threads = n` means: 1 one thread, 2 the policy/value split (the same
    /// numbers as one), more data-parallel; 0 the cores of this host.
    pub fn of(n: usize) -> Threads {
        let n = if n == 0 {
            std::thread::available_parallelism().map_or(1, |c| c.get())
        } else {
            n
        };
        match n {
            1 => Threads::One,
            2 => Threads::Split,
            n => Threads::Data(n),
        }
    }

    /// Threads an update of minibatches of `batch_size` columns runs on.
    pub fn count(self, batch_size: usize) -> usize {
        match self {
            Threads::One => 1,
            Threads::Split => 2,
            Threads::Data(n) => data_parallel::crew_size(n, batch_size),
        }
    }
}

impl Threads {
    /// The strategy that runs an update's epochs this way.
    pub(in crate::ppo) fn strategy(self) -> Box<dyn EpochStrategy> {
        match self {
            Threads::One => Box::new(OneThread),
            Threads::Split => Box::new(TwoThreads),
            Threads::Data(n) => Box::new(DataParallel(n)),
        }
    }
}
