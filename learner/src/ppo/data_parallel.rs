//! The update's epochs on a crew of threads, data-parallel: every minibatch's columns are split
//! into one shard per thread, each thread computes both networks' loss and gradient over its
//! shard, and the leader adds the shards' gradients in shard order before it clips and takes
//! Adam's step. The KL pass after each epoch is split the same way. The sums' order depends on
//! the thread count, so a run is reproducible for a given count; with one thread this is
//! [`EpochPlan::one_thread`], bit for bit.

use std::sync::{Arc, Mutex, RwLock};

use policy::gaussian;
use policy::mlp::ForwardCache;

use super::{
    EpochGate, EpochPlan, EpochSums, Minibatch, Net, Targets, UpdateStats, ValueBatch,
    add_entropy_bonus, gather, policy_shard, value_shard,
};
use crate::crew::{Crew, share};

/// Fewest columns of a minibatch a thread takes: a thinner shard costs more in meeting than it
/// saves (the products' kernel works 4 columns at a time).
pub const MIN_SHARD: usize = 8;

/// What a crew member computes.
enum Task {
    /// Its shard of this minibatch: both networks' losses and gradients.
    Step(Minibatch),
    /// Its slice of the KL pass: the policy's log-probs of the whole batch.
    KlPass,
}

/// One member's result of the current task.
#[derive(Default)]
struct Share {
    /// Columns it took (0: none, its sums are not part of this step).
    cols: usize,
    policy_loss: f64,
    value_loss: f64,
    policy_grad: Vec<f32>,
    value_grad: Vec<f32>,
    log_probs: Vec<f32>,
}

/// Threads a minibatch of `batch_size` columns is shared among with `threads` asked for.
pub fn crew_size(threads: usize, batch_size: usize) -> usize {
    threads.min(batch_size / MIN_SHARD).max(1)
}

/// Slice `i` of `n` of the KL pass over `total` columns: cut at multiples of 64 columns, so that
/// the products tile the columns as one pass over the whole batch would.
fn kl_slice(total: usize, n: usize, i: usize) -> std::ops::Range<usize> {
    let cut = |j: usize| {
        if j == n {
            total
        } else {
            total * j / n / 64 * 64
        }
    };
    cut(i)..cut(i + 1)
}

impl EpochPlan<'_> {
    /// The epochs on `threads` threads (see the module's documentation); returns the figures and
    /// the minibatch steps taken.
    pub(super) fn data_parallel(
        &self,
        policy: Net,
        value: Net,
        joint: bool,
        threads: usize,
        gate: &mut dyn EpochGate,
    ) -> (UpdateStats, u64) {
        let n = crew_size(threads, self.batch_size);
        let crew = Crew::<Task>::default();
        let shares: Vec<Mutex<Share>> = (0..n).map(|_| Mutex::default()).collect();
        let nets = (RwLock::new(policy), RwLock::new(value));
        let obs_dim = self.layout.obs_dim;
        let caches = || (ForwardCache::new(obs_dim, 0), ForwardCache::new(obs_dim, 0));
        std::thread::scope(|s| {
            for (i, out) in shares.iter().enumerate().skip(1) {
                let (crew, nets) = (&crew, &nets);
                s.spawn(move || {
                    let mut me = crew.join();
                    let mut caches = caches();
                    while let Some(task) = me.next_task() {
                        self.do_share((i, n), &task, nets, &mut caches, out);
                        me.done();
                    }
                });
            }
            let _dismiss = crew.lead();
            self.lead((&crew, &shares), &nets, joint, gate)
        })
    }

    /// The leader's side of [`EpochPlan::data_parallel`]: it gathers each minibatch, hands it
    /// out, does share 0 and reduces. A member that panicked ends the epochs (its panic
    /// surfaces when the scope joins it).
    fn lead(
        &self,
        (crew, shares): (&Crew<Task>, &[Mutex<Share>]),
        nets: &(RwLock<Net>, RwLock<Net>),
        joint: bool,
        gate: &mut dyn EpochGate,
    ) -> (UpdateStats, u64) {
        let n = shares.len();
        let mut caches = (
            ForwardCache::new(self.layout.obs_dim, 0),
            ForwardCache::new(self.layout.obs_dim, 0),
        );
        let run = |task: Task, caches: &mut (ForwardCache, ForwardCache)| {
            let task = crew.hand_out(task);
            self.do_share((0, n), &task, nets, caches, &shares[0]);
            crew.wait(n - 1).is_ok()
        };
        let normalize = self
            .config
            .normalize_advantages
            .then_some(self.config.advantage_std);
        let mut stats = UpdateStats::default();
        let mut k = 0u64;
        let mut targets = self.batch.targets.clone();
        for (e, ord) in self.orders.iter().enumerate() {
            if e > 0 && self.config.recompute_advantages {
                targets = Arc::new(self.reestimate(read(&nets.1).params));
            }
            let mut sums = EpochSums::default();
            for idx in ord.chunks(self.batch_size) {
                k += 1;
                let mb = gather_both(idx, self, &targets, normalize);
                if !run(Task::Step(mb), &mut caches) {
                    return (stats, k);
                }
                let (mut policy, mut value) = (write(&nets.0), write(&nets.1));
                let b = idx.len() as f64;
                let loss = reduce(
                    shares,
                    |s| (&s.policy_grad, s.policy_loss),
                    &mut policy.grad,
                );
                add_entropy_bonus(&self.layout, self.settings, &mut policy.grad);
                let log_std = &policy.params[self.layout.log_std_range()];
                let entropy = gaussian::entropy(log_std) as f64;
                let value_loss = reduce(shares, |s| (&s.value_grad, s.value_loss), &mut value.grad);
                let losses = (loss / b, entropy, value_loss / b);
                self.step_both(
                    (&mut policy, &mut value),
                    losses,
                    (k, joint),
                    &mut sums,
                    &mut stats,
                );
            }
            stats.figures.value_loss = sums.value / sums.value_steps.max(1) as f64;
            if !run(Task::KlPass, &mut caches) {
                return (stats, k);
            }
            let log_probs: Vec<f32> = shares
                .iter()
                .flat_map(|s| lock(s).log_probs.clone())
                .collect();
            if !self.end_epoch(e + 1, &sums, &log_probs, &mut stats, gate) {
                break;
            }
        }
        (stats, k)
    }

    /// Member `i` of `n`'s share of `task`, into `out`.
    fn do_share(
        &self,
        (i, n): (usize, usize),
        task: &Task,
        (policy, value): &(RwLock<Net>, RwLock<Net>),
        (policy_cache, value_cache): &mut (ForwardCache, ForwardCache),
        out: &Mutex<Share>,
    ) {
        let mut out = lock(out);
        let out = &mut *out;
        match task {
            Task::Step(mb) => {
                let cols = share(mb.obs.ncols(), n, i);
                out.cols = cols.len();
                if cols.is_empty() {
                    return;
                }
                let policy = read(policy);
                out.policy_grad.resize(policy.params.len(), 0.0);
                let grad = Some(&mut out.policy_grad[..]);
                let (layout, settings) = (&self.layout, self.settings);
                out.policy_loss = policy_shard(
                    layout,
                    policy.params,
                    mb,
                    cols.clone(),
                    settings,
                    policy_cache,
                    grad,
                );
                let value = read(value);
                out.value_grad.resize(value.params.len(), 0.0);
                let grad = Some(&mut out.value_grad[..]);
                let batch = ValueBatch {
                    obs: &mb.obs,
                    returns: &mb.returns,
                    old_values: &mb.old_values,
                };
                out.value_loss = value_shard(
                    layout,
                    value.params,
                    &batch,
                    cols,
                    settings,
                    value_cache,
                    grad,
                );
            }
            Task::KlPass => {
                let cols = kl_slice(self.batch.len(), n, i);
                out.log_probs = if cols.is_empty() {
                    Vec::new()
                } else {
                    self.log_probs(read(policy).params, cols, policy_cache)
                };
            }
        }
    }
}

/// The minibatch of columns `idx` with what both networks need.
fn gather_both(
    idx: &[usize],
    plan: &EpochPlan,
    targets: &Targets,
    normalize: Option<protocol::config::AdvantageStd>,
) -> Minibatch {
    let mut mb = gather(idx, plan.batch, targets, normalize);
    mb.returns = idx.iter().map(|&i| targets.returns[i]).collect();
    mb.old_values = idx.iter().map(|&i| targets.values[i]).collect();
    mb
}

/// The shards' gradients added in shard order into `grad`; returns their losses' sum, in the
/// same order.
fn reduce(
    shares: &[Mutex<Share>],
    pick: impl Fn(&Share) -> (&Vec<f32>, f64),
    grad: &mut [f32],
) -> f64 {
    let mut loss = None;
    for s in shares {
        let s = lock(s);
        if s.cols == 0 {
            continue;
        }
        let (g, l) = pick(&s);
        loss = Some(match loss {
            None => {
                grad.copy_from_slice(g);
                l
            }
            Some(sum) => {
                grad.iter_mut().zip(g).for_each(|(a, b)| *a += b);
                sum + l
            }
        });
    }
    loss.unwrap_or(0.0)
}

// A lock held by a thread that panicked: the panic surfaces at the scope's join; the data is
// not read again after it, so the poison carries nothing.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn read<'a, 'n>(l: &'a RwLock<Net<'n>>) -> std::sync::RwLockReadGuard<'a, Net<'n>> {
    l.read().unwrap_or_else(|e| e.into_inner())
}

fn write<'a, 'n>(l: &'a RwLock<Net<'n>>) -> std::sync::RwLockWriteGuard<'a, Net<'n>> {
    l.write().unwrap_or_else(|e| e.into_inner())
}
