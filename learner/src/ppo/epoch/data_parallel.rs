//! The update's epochs on a crew of threads, data-parallel. Each minibatch step is three
//! meetings of the crew:
//! 1. every thread computes both networks' loss and gradient over its shard of the minibatch's
//!    columns;
//! 2. every thread adds the shards' gradients, in shard order, over its own range of the
//!    parameters, and the squared norm of that range;
//! 3. the leader, from the ranges' norms (added in range order), decides each network's
//!    clipping or skip, and every thread takes Adam's step over its range.
//!
//! The KL pass after each epoch is split the same way. The sums' order depends on the thread
//! count, so a run is reproducible for a given count; with one thread this is
//! [`super::one_thread::OneThread`], bit for bit.

use std::ops::Range;
use std::sync::{Arc, RwLock};

use policy::gaussian;
use policy::mlp::ForwardCache;

use protocol::wire::UpdateStats;

use super::plan::{
    EpochPlan, EpochStrategy, EpochSums, Net, POLICY, VALUE, checked_part, clip_scale, scale_grad,
};
use super::shared::Phased;
use crate::crew::{Crew, share};
use crate::ppo::batch::{Targets, gather, value_targets};
use crate::ppo::gate::EpochGate;
use crate::ppo::loss::{Minibatch, ValueBatch, add_entropy_bonus, policy_shard, value_shard};

/// Fewest columns of a minibatch a thread takes: a thinner shard costs more in meeting than it
/// saves (the products' kernel works 4 columns at a time).
pub const MIN_SHARD: usize = 8;

/// What a crew member does next.
enum Task {
    /// Its shard of this minibatch: both networks' losses and gradients.
    Step(Minibatch),
    /// The shards' gradients added over its ranges of the parameters.
    Reduce,
    /// Adam's step `k` over its ranges, per network: `None` skips it, else the gradient's
    /// clipping factor (`Some(None)`: not clipped).
    Adam(u64, [Option<Option<f32>>; 2]),
    /// Its slice of the KL pass: the policy's log-probs of the whole batch.
    KlPass,
}

/// One member's results, read by the others (the gradients, while they reduce) and the leader.
#[derive(Default)]
struct Share {
    /// Columns of the minibatch it took (0: none, its sums are not part of this step).
    cols: usize,
    /// Per network: the sum of its shard's loss terms and gradient.
    loss: [f64; 2],
    grad: [Vec<f32>; 2],
    /// Per network, after the reduction: its range's squared norm (`None`: not finite).
    part_sq: [Option<f64>; 2],
    log_probs: Vec<f32>,
}

/// What one member owns of the update: its ranges of each network's parameters, their Adam
/// moments, and the reduced gradient over them.
struct Own<'a> {
    ranges: [Range<usize>; 2],
    m: [&'a mut [f32]; 2],
    v: [&'a mut [f32]; 2],
    reduced: [Vec<f32>; 2],
    /// The policy's and the value network's for the minibatches, and the KL pass's.
    caches: [ForwardCache; 3],
}

/// Threads a minibatch of `batch_size` columns is shared among with `threads` asked for.
pub fn crew_size(threads: usize, batch_size: usize) -> usize {
    threads.min(batch_size / MIN_SHARD).max(1)
}

/// Slice `i` of `n` of the KL pass over `total` columns: cut at multiples of 64 columns, so that
/// the products tile the columns as one pass over the whole batch would.
fn kl_slice(total: usize, n: usize, i: usize) -> Range<usize> {
    let cut = |j: usize| {
        if j == n {
            total
        } else {
            total * j / n / 64 * 64
        }
    };
    cut(i)..cut(i + 1)
}

/// `slice` cut into the `n` ranges of [`share`], in order.
fn cut_into(mut slice: &mut [f32], n: usize) -> std::vec::IntoIter<&mut [f32]> {
    let len = slice.len();
    let parts: Vec<_> = (0..n)
        .map(|i| {
            let (part, rest) = std::mem::take(&mut slice).split_at_mut(share(len, n, i).len());
            slice = rest;
            part
        })
        .collect();
    parts.into_iter()
}

/// Where the crew's threads meet.
struct Board<'a> {
    crew: Crew<Task>,
    shares: Vec<RwLock<Share>>,
    params: [Phased<'a>; 2],
}

/// [`EpochStrategy`] on a crew of this many threads (at most one per [`MIN_SHARD`] columns).
pub(in crate::ppo) struct DataParallel(pub usize);

impl EpochStrategy for DataParallel {
    /// The epochs on `threads` threads (see the module's documentation); returns the figures and
    /// the minibatch steps taken.
    fn run(
        &self,
        plan: &EpochPlan,
        policy: Net,
        value: Net,
        joint: bool,
        gate: &mut dyn EpochGate,
    ) -> (UpdateStats, u64) {
        let DataParallel(threads) = *self;
        let n = crew_size(threads, plan.batch_size);
        let lens = [policy.params.len(), value.params.len()];
        let (mut pm, mut pv) = (cut_into(policy.m, n), cut_into(policy.v, n));
        let (mut vm, mut vv) = (cut_into(value.m, n), cut_into(value.v, n));
        let obs_dim = plan.layout.obs_dim;
        let owns = (0..n).map(|i| Own {
            ranges: lens.map(|len| share(len, n, i)),
            m: [pm.next(), vm.next()].map(|m| m.expect("a part per member")),
            v: [pv.next(), vv.next()].map(|v| v.expect("a part per member")),
            reduced: [Vec::new(), Vec::new()],
            caches: [(); 3].map(|_| ForwardCache::new(obs_dim, 0)),
        });
        let board = Board {
            crew: Crew::default(),
            shares: (0..n).map(|_| RwLock::default()).collect(),
            params: [Phased::new(policy.params), Phased::new(value.params)],
        };
        let mut owns = owns.enumerate();
        let (_, mut leader) = owns.next().expect("a crew of one at least");
        std::thread::scope(|s| {
            for (i, mut own) in owns {
                let board = &board;
                s.spawn(move || {
                    let mut me = board.crew.join();
                    while let Some(task) = me.next_task() {
                        plan.do_share((i, n), &task, board, &mut own);
                        me.done();
                    }
                });
            }
            let _dismiss = board.crew.lead();
            plan.lead(&board, &mut leader, joint, gate)
        })
    }
}

impl EpochPlan<'_> {
    /// The leader's side of [`DataParallel`]: it gathers each minibatch, hands out
    /// each task and does share 0 of it, and decides each step. A member that panicked ends the
    /// epochs (its panic surfaces when the scope joins it).
    fn lead(
        &self,
        board: &Board,
        own: &mut Own,
        joint: bool,
        gate: &mut dyn EpochGate,
    ) -> (UpdateStats, u64) {
        let n = board.shares.len();
        let mut run = |task: Task| {
            let task = board.crew.hand_out(task);
            self.do_share((0, n), &task, board, own);
            board.crew.wait(n - 1).is_ok()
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
                // SAFETY: between epochs every member waits for a task: nobody writes.
                let value = unsafe { board.params[VALUE].read() };
                targets = Arc::new(self.reestimate(value));
            }
            let mut sums = EpochSums::default();
            for idx in ord.chunks(self.batch_size) {
                k += 1;
                let mb = gather_both(idx, self, &targets, normalize);
                if !run(Task::Step(mb)) || !run(Task::Reduce) {
                    return (stats, k);
                }
                let steps = self.decide(board, idx.len(), joint, &mut sums, &mut stats);
                if !run(Task::Adam(k, steps)) {
                    return (stats, k);
                }
            }
            stats.figures.value_loss = sums.value / sums.value_steps.max(1) as f64;
            if !run(Task::KlPass) {
                return (stats, k);
            }
            let log_probs: Vec<f32> = board
                .shares
                .iter()
                .flat_map(|s| read(s).log_probs.clone())
                .collect();
            if !self.end_epoch(e + 1, &sums, &log_probs, &mut stats, gate) {
                break;
            }
        }
        (stats, k)
    }

    /// After the reduction of a minibatch of `b` columns: the losses and norms from the shares,
    /// and what Adam's step does to each network (see [`Task::Adam`]).
    fn decide(
        &self,
        board: &Board,
        b: usize,
        joint: bool,
        sums: &mut EpochSums,
        stats: &mut UpdateStats,
    ) -> [Option<Option<f32>>; 2] {
        let shares: Vec<_> = board.shares.iter().map(read).collect();
        let took = || shares.iter().filter(|s| s.cols > 0);
        // In shard order, the first as it is (one shard: the one-thread sum, to the bit).
        let loss = |net: usize| {
            let mut terms = took().map(|s| s.loss[net]);
            let first = terms.next().unwrap_or(0.0);
            terms.fold(first, |sum, l| sum + l) / b as f64
        };
        // In range order, each range's norm from every member (ranges cover the parameters).
        let sq = |net: usize, loss: f64| {
            let mut parts = shares.iter().map(|s| s.part_sq[net]);
            let first = parts.next().flatten();
            let sq = parts.try_fold(first?, |sum, p| Some(sum + p?));
            sq.filter(|_| loss.is_finite())
        };
        let (policy_loss, value_loss) = (loss(POLICY), loss(VALUE));
        // SAFETY: after the reduction nobody writes the parameters until Adam's step.
        let policy = unsafe { board.params[POLICY].read() };
        let entropy = gaussian::entropy(&policy[self.layout.log_std_range()]) as f64;
        let checked = (sq(POLICY, policy_loss), sq(VALUE, value_loss));
        let losses = (policy_loss, entropy, value_loss);
        let (p, v) = self.steps_to_take(checked, losses, joint, sums, stats);
        [p, v].map(|sq| sq.map(|sq| clip_scale(self.max_grad, sq)))
    }

    /// Member `i` of `n`'s share of `task`.
    fn do_share(&self, (i, n): (usize, usize), task: &Task, board: &Board, own: &mut Own) {
        match task {
            Task::Step(mb) => {
                let mut out = write(&board.shares[i]);
                let cols = share(mb.obs.ncols(), n, i);
                out.cols = cols.len();
                if cols.is_empty() {
                    return;
                }
                // SAFETY: step 1 reads the parameters; they are written only in step 3.
                let params = unsafe { [board.params[POLICY].read(), board.params[VALUE].read()] };
                let (layout, settings) = (&self.layout, self.settings);
                let out = &mut *out;
                let [policy_cache, value_cache, _] = &mut own.caches;
                out.grad[POLICY].resize(params[POLICY].len(), 0.0);
                let grad = Some(&mut out.grad[POLICY][..]);
                out.loss[POLICY] = policy_shard(
                    layout,
                    params[POLICY],
                    mb,
                    cols.clone(),
                    settings,
                    policy_cache,
                    grad,
                );
                out.grad[VALUE].resize(params[VALUE].len(), 0.0);
                let grad = Some(&mut out.grad[VALUE][..]);
                let batch = ValueBatch {
                    obs: &mb.obs,
                    returns: &mb.returns,
                    old_values: &mb.old_values,
                };
                out.loss[VALUE] = value_shard(
                    layout,
                    params[VALUE],
                    &batch,
                    cols,
                    settings,
                    value_cache,
                    grad,
                );
            }
            Task::Reduce => {
                let part_sq = [POLICY, VALUE].map(|net| self.reduce(board, own, net));
                write(&board.shares[i]).part_sq = part_sq;
            }
            Task::Adam(k, steps) => {
                for net in [POLICY, VALUE] {
                    let Some(scale) = steps[net] else { continue };
                    let grad = &mut own.reduced[net];
                    scale_grad(grad, scale);
                    // SAFETY: step 3 writes each member's own range only; nobody reads.
                    let params = unsafe { board.params[net].range_mut(own.ranges[net].clone()) };
                    let (m, v) = (&mut *own.m[net], &mut *own.v[net]);
                    self.adam.step(*k, params, grad, m, v);
                }
            }
            Task::KlPass => {
                let cols = kl_slice(self.batch.len(), n, i);
                let log_probs = if cols.is_empty() {
                    Vec::new()
                } else {
                    // SAFETY: the KL pass reads the parameters; nobody writes them now.
                    let policy = unsafe { board.params[POLICY].read() };
                    self.log_probs(policy, cols, &mut own.caches[2])
                };
                write(&board.shares[i]).log_probs = log_probs;
            }
        }
    }

    /// Step 2 for network `net` over this member's range: the shards' gradients added in shard
    /// order (the entropy bonus on log_std's entries once), and the range's squared norm.
    fn reduce(&self, board: &Board, own: &mut Own, net: usize) -> Option<f64> {
        let range = own.ranges[net].clone();
        let reduced = &mut own.reduced[net];
        reduced.resize(range.len(), 0.0);
        let mut first = true;
        for s in &board.shares {
            let s = read(s);
            if s.cols == 0 {
                continue;
            }
            let part = &s.grad[net][range.clone()];
            if first {
                reduced.copy_from_slice(part);
                first = false;
            } else {
                reduced.iter_mut().zip(part).for_each(|(a, b)| *a += b);
            }
        }
        if net == POLICY {
            add_entropy_bonus(&self.layout, self.settings, reduced, range.start);
        }
        checked_part(reduced, self.max_grad.is_some())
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
    (mb.returns, mb.old_values) = value_targets(idx, targets);
    mb
}

// A lock held by a thread that panicked: the panic surfaces at the scope's join, and the leader
// stops at the failed meeting, so the poisoned data is not used.
fn read(l: &RwLock<Share>) -> std::sync::RwLockReadGuard<'_, Share> {
    l.read().unwrap_or_else(|e| e.into_inner())
}

fn write(l: &RwLock<Share>) -> std::sync::RwLockWriteGuard<'_, Share> {
    l.write().unwrap_or_else(|e| e.into_inner())
}
