//! Two cores: the policy on one thread, the value network on another, meeting after each epoch
//! (and, with joint clipping, at each minibatch); the numbers of [`super::one_thread`], bit for
//! bit.

use std::sync::Arc;

use policy::mlp::ForwardCache;
use protocol::wire::UpdateStats;

use super::plan::{EpochPlan, EpochStrategy, EpochSums, Net, POLICY, VALUE, joint_norm, kl_split};
use crate::ppo::batch::Targets;
use crate::ppo::gate::EpochGate;

/// Where the two threads of a joint-clipped update swap each minibatch's squared gradient norm.
/// A minibatch is tens of microseconds at 2×64, shorter than waking a sleeping thread, so a
/// thread waits spinning, then yielding. Slots alternate by the step's parity: a thread can be
/// at most one step ahead of the other, so it never overwrites a value not yet read.
#[derive(Default)]
pub(crate) struct Meeting {
    /// [side][step parity]: the norm's bits (NaN: not finite).
    slots: [[std::sync::atomic::AtomicU64; 2]; 2],
    /// The last step each side published.
    steps: [std::sync::atomic::AtomicU64; 2],
    /// A side that left (ended or panicked): the other stops waiting for it.
    gone: [std::sync::atomic::AtomicBool; 2],
}

/// Marks its side of the meeting gone when dropped (also when its thread unwinds).
pub(crate) struct Leave<'a>(&'a Meeting, usize);

impl Drop for Leave<'_> {
    fn drop(&mut self) {
        self.0.gone[self.1].store(true, std::sync::atomic::Ordering::Release);
    }
}

impl Meeting {
    pub(crate) fn leave_on_drop(&self, side: usize) -> Leave<'_> {
        Leave(self, side)
    }

    /// Publishes `side`'s norm of step `k` (1-based) and returns the other side's of the same
    /// step; `Err` when the other side left first.
    pub(crate) fn swap(&self, side: usize, k: u64, sq: Option<f64>) -> Result<Option<f64>, ()> {
        use std::sync::atomic::Ordering::{Acquire, Release};
        let parity = (k % 2) as usize;
        let bits = sq.unwrap_or(f64::NAN).to_bits();
        self.slots[side][parity].store(bits, Release);
        self.steps[side].store(k, Release);
        let other = 1 - side;
        let mut spins = 0u32;
        while self.steps[other].load(Acquire) < k {
            if self.gone[other].load(Acquire) {
                return Err(());
            }
            crate::crew::pause(&mut spins);
        }
        let theirs = f64::from_bits(self.slots[other][parity].load(Acquire));
        Ok((!theirs.is_nan()).then_some(theirs))
    }
}

/// What the policy thread tells the value thread after each epoch.
pub(crate) enum ToValue {
    /// Compute the new log-probs of the columns from [`kl_split`] on with these policy
    /// parameters (the KL pass, shared between the threads).
    KlPass(Arc<Vec<f32>>),
    /// The gate's answer: run the next epoch (true) or stop.
    Go(bool),
}

/// [`EpochStrategy`] on two threads.
pub(in crate::ppo) struct TwoThreads;

impl EpochStrategy for TwoThreads {
    /// Two cores: the networks share no parameters, so the value network trains on a second
    /// thread over the same minibatches, one epoch at a time behind the gate; after each epoch
    /// the two threads share the KL pass over the batch, which keeps them equally busy. Clipped
    /// apart, the threads meet only then; with `joint` clipping they also swap their gradients'
    /// squared norms at every minibatch ([`Meeting`]). The result is what
    /// [`EpochPlan::one_thread`] computes, bit for bit.
    fn run(
        &self,
        plan: &EpochPlan,
        mut policy: Net,
        value: Net,
        joint: bool,
        gate: &mut dyn EpochGate,
    ) -> (UpdateStats, u64) {
        let meeting = Meeting::default();
        let meeting = &meeting;
        let obs_dim = plan.layout.obs_dim;
        let norm = plan.max_grad.is_some();
        let total = plan.batch.len();
        let split = kl_split(total);
        let recompute = plan.config.recompute_advantages;
        let (to_value, value_inbox) = std::sync::mpsc::channel::<ToValue>();
        let (to_policy, policy_inbox) = std::sync::mpsc::channel::<Vec<f32>>();
        let (targets_out, targets_in) = std::sync::mpsc::channel::<Arc<Targets>>();
        std::thread::scope(|s| {
            let ends = ValueEnds {
                inbox: value_inbox,
                to_policy,
                targets_out,
            };
            let value_thread = s.spawn(move || value_side(plan, value, meeting, joint, ends));
            let _gone = meeting.leave_on_drop(POLICY);
            let (mut cache, mut kl_cache) =
                (ForwardCache::new(obs_dim, 0), ForwardCache::new(obs_dim, 0));
            let mut stats = UpdateStats::default();
            let mut k = 0u64;
            let mut targets = plan.batch.targets.clone();
            for (e, ord) in plan.orders.iter().enumerate() {
                if e > 0 && recompute {
                    // A closed channel: the value thread is gone; its panic surfaces at the join.
                    let Ok(next) = targets_in.recv() else { break };
                    targets = next;
                }
                let mut sums = EpochSums::default();
                for idx in ord.chunks(plan.batch_size) {
                    k += 1;
                    let (loss, entropy) = plan.policy_step(&mut policy, idx, &targets, &mut cache);
                    let mut sq = policy.checked(loss, norm);
                    if joint {
                        // The value thread is gone: its panic surfaces at the join.
                        let Ok(value_sq) = meeting.swap(POLICY, k, sq) else {
                            break;
                        };
                        sq = joint_norm(sq, value_sq);
                    }
                    let Some(sq) = sq else {
                        stats.skipped_steps += 1;
                        continue;
                    };
                    policy.apply(&plan.adam, k, plan.max_grad, sq);
                    sums.policy += loss;
                    sums.entropy += entropy;
                    sums.policy_steps += 1;
                }
                let shared = Arc::new(policy.params.to_vec());
                let _ = to_value.send(ToValue::KlPass(shared));
                let mut log_probs = plan.log_probs(policy.params, 0..split, &mut kl_cache);
                match policy_inbox.recv() {
                    Ok(rest) => log_probs.extend(rest),
                    // The value thread is gone (its panic surfaces at the join): do its share.
                    Err(_) => {
                        log_probs.extend(plan.log_probs(policy.params, split..total, &mut kl_cache))
                    }
                }
                let go = plan.end_epoch(e + 1, &sums, &log_probs, &mut stats, gate);
                let _ = to_value.send(ToValue::Go(go));
                if !go {
                    break;
                }
            }
            let (value_loss, skipped) = value_thread.join().expect("the value network's thread");
            stats.figures.value_loss = value_loss;
            stats.skipped_steps += skipped;
            (stats, k)
        })
    }
}

/// The value thread's ends of the channels to the policy thread.
struct ValueEnds {
    inbox: std::sync::mpsc::Receiver<ToValue>,
    to_policy: std::sync::mpsc::Sender<Vec<f32>>,
    targets_out: std::sync::mpsc::Sender<Arc<Targets>>,
}

/// The value network's epochs on its own thread: its minibatch steps, its share of each epoch's
/// KL pass, and the advantages re-estimated for the next epoch. Returns the last epoch's value
/// loss and the steps skipped.
fn value_side(
    plan: &EpochPlan,
    mut value: Net,
    meeting: &Meeting,
    joint: bool,
    ends: ValueEnds,
) -> (f64, u32) {
    let ValueEnds {
        inbox: value_inbox,
        to_policy,
        targets_out,
    } = ends;
    let obs_dim = plan.layout.obs_dim;
    let norm = plan.max_grad.is_some();
    let total = plan.batch.len();
    let split = kl_split(total);
    let recompute = plan.config.recompute_advantages;
    let (mut cache, mut kl_cache) = (ForwardCache::new(obs_dim, 0), ForwardCache::new(obs_dim, 0));
    let (mut k, mut last_loss, mut skipped) = (0u64, 0.0, 0u32);
    let mut targets = plan.batch.targets.clone();
    let _gone = meeting.leave_on_drop(VALUE);
    for ord in plan.orders {
        let mut sums = EpochSums::default();
        for idx in ord.chunks(plan.batch_size) {
            k += 1;
            let loss = plan.value_step(&mut value, idx, &targets, &mut cache);
            let mut sq = value.checked(loss, norm);
            if joint {
                let Ok(policy_sq) = meeting.swap(VALUE, k, sq) else {
                    return (last_loss, skipped);
                };
                sq = joint_norm(policy_sq, sq);
            }
            let Some(sq) = sq else {
                skipped += 1;
                continue;
            };
            value.apply(&plan.adam, k, plan.max_grad, sq);
            sums.value += loss;
            sums.value_steps += 1;
        }
        last_loss = sums.value / sums.value_steps.max(1) as f64;
        // The policy thread's message after the same epoch: our share of the KL pass,
        // then whether to go on. A closed channel means it is gone: stop.
        let Ok(ToValue::KlPass(params)) = value_inbox.recv() else {
            break;
        };
        let _ = to_policy.send(plan.log_probs(&params, split..total, &mut kl_cache));
        if !matches!(value_inbox.recv(), Ok(ToValue::Go(true))) {
            break;
        }
        // The value network is where the next epoch's estimate comes from.
        if recompute {
            targets = Arc::new(plan.reestimate(value.params));
            let _ = targets_out.send(targets.clone());
        }
    }
    (last_loss, skipped)
}
