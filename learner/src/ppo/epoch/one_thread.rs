//! Both networks on one thread, minibatch by minibatch: the reference the other strategies
//! match (the two-thread plan bit for bit, the data-parallel one with one thread).

use std::sync::Arc;

use policy::mlp::ForwardCache;
use protocol::wire::UpdateStats;

use super::plan::{EpochPlan, EpochStrategy, EpochSums, Net};
use crate::ppo::gate::EpochGate;

/// [`EpochStrategy`] on one thread.
pub(in crate::ppo) struct OneThread;

impl EpochStrategy for OneThread {
    /// Both networks in one thread, minibatch by minibatch; with `joint` their gradients are
    /// clipped by one norm over both (CleanRL), else each by its own. Returns the figures and the
    /// minibatch steps taken.
    fn run(
        &self,
        plan: &EpochPlan,
        mut policy: Net,
        mut value: Net,
        joint: bool,
        gate: &mut dyn EpochGate,
    ) -> (UpdateStats, u64) {
        let obs_dim = plan.layout.obs_dim;
        // The KL pass over the whole batch has a cache of its own: one cache alternating
        // between a minibatch's width and the batch's would be reallocated twice an epoch.
        let (mut policy_cache, mut value_cache, mut kl_cache) = (
            ForwardCache::new(obs_dim, 0),
            ForwardCache::new(obs_dim, 0),
            ForwardCache::new(obs_dim, 0),
        );
        let mut stats = UpdateStats::default();
        let mut k = 0u64;
        let mut targets = plan.batch.targets.clone();
        for (e, ord) in plan.orders.iter().enumerate() {
            if e > 0 && plan.config.recompute_advantages {
                targets = Arc::new(plan.reestimate(value.params));
            }
            let mut sums = EpochSums::default();
            for idx in ord.chunks(plan.batch_size) {
                k += 1;
                let (loss, entropy) =
                    plan.policy_step(&mut policy, idx, &targets, &mut policy_cache);
                let value_loss = plan.value_step(&mut value, idx, &targets, &mut value_cache);
                let losses = (loss, entropy, value_loss);
                let step = (k, joint);
                plan.step_both(
                    (&mut policy, &mut value),
                    losses,
                    step,
                    &mut sums,
                    &mut stats,
                );
            }
            stats.figures.value_loss = sums.value / sums.value_steps.max(1) as f64;
            let total = plan.batch.len();
            let log_probs = plan.log_probs(policy.params, 0..total, &mut kl_cache);
            let go = plan.end_epoch(e + 1, &sums, &log_probs, &mut stats, gate);
            if !go {
                break;
            }
        }
        (stats, k)
    }
}
