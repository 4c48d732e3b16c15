//! What every epoch strategy shares: the plan of one update's epochs (its batch, orders, loss
//! and Adam settings), a network's parameters with their Adam moments ([`Net`]), the gradient
//! checks and clipping, and the steps common to every strategy; and the seam itself,
//! [`EpochStrategy`], which the one-thread, two-thread and data-parallel plans implement.

use policy::layout::PolicyLayout;
use policy::mlp::ForwardCache;
use protocol::config::PpoConfig;
use protocol::wire::UpdateStats;

use crate::ppo::batch::{Batch, Targets, gather, gather_value};
use crate::ppo::gate::{EpochGate, EpochReport};
use crate::ppo::loss::{
    LossSettings, ValueBatch, approx_kl, log_probs_of, policy_loss_and_grad, value_loss_and_grad,
};

/// How an update's epochs are run: one implementation per way of using threads, chosen by
/// [`super::threads::Threads`].
pub(in crate::ppo) trait EpochStrategy {
    /// The epochs of `plan` over both networks; with `joint` their gradients are clipped by one
    /// norm over both, else each by its own. Returns the figures and the minibatch steps taken.
    fn run(
        &self,
        plan: &EpochPlan,
        policy: Net,
        value: Net,
        joint: bool,
        gate: &mut dyn EpochGate,
    ) -> (UpdateStats, u64);
}

/// Which side of a [`Meeting`] a thread is.
pub(crate) const POLICY: usize = 0;
pub(crate) const VALUE: usize = 1;

/// What every epoch of one update shares.
pub(crate) struct EpochPlan<'a> {
    pub(crate) config: &'a PpoConfig,
    pub(crate) layout: PolicyLayout,
    pub(crate) batch: &'a Batch,
    pub(crate) orders: &'a [Vec<usize>],
    pub(crate) batch_size: usize,
    pub(crate) settings: LossSettings,
    pub(crate) adam: AdamSettings,
    pub(crate) max_grad: Option<f64>,
    pub(crate) iteration: u64,
}

/// Sums over one epoch's minibatch steps.
#[derive(Default)]
pub(crate) struct EpochSums {
    pub(crate) policy: f64,
    pub(crate) entropy: f64,
    pub(crate) value: f64,
    pub(crate) policy_steps: usize,
    pub(crate) value_steps: usize,
}

/// One network's parameters, Adam moments and gradient in an update.
pub(crate) struct Net<'a> {
    pub(crate) params: &'a mut [f32],
    pub(crate) m: &'a mut [f32],
    pub(crate) v: &'a mut [f32],
    pub(crate) grad: Vec<f32>,
}

impl<'a> Net<'a> {
    pub(crate) fn new(params: &'a mut [f32], m: &'a mut [f32], v: &'a mut [f32]) -> Net<'a> {
        let grad = vec![0.0; params.len()];
        Net { params, m, v, grad }
    }

    /// The squared L2 norm of the gradient just computed (0 unless `norm`), or `None` when the
    /// loss or the gradient is not finite: that minibatch step is skipped.
    pub(crate) fn checked(&self, loss: f64, norm: bool) -> Option<f64> {
        if !loss.is_finite() {
            return None;
        }
        checked_part(&self.grad, norm)
    }

    /// Scales the gradient to an L2 norm of at most `max` given its squared norm (PyTorch's
    /// clip_grad_norm_), then takes Adam's step k.
    pub(crate) fn apply(&mut self, adam: &AdamSettings, k: u64, max: Option<f64>, sq_norm: f64) {
        scale_grad(&mut self.grad, clip_scale(max, sq_norm));
        adam.step(k, self.params, &self.grad, self.m, self.v);
    }
}

/// Adam's constants for one update; each thread steps its own slices with step k = t0 + k.
#[derive(Debug, Clone, Copy)]
pub(crate) struct AdamSettings {
    pub(crate) beta1: f64,
    pub(crate) beta2: f64,
    pub(crate) eps: f64,
    pub(crate) t0: u64,
    pub(crate) lr: f64,
}

impl AdamSettings {
    pub(crate) fn step(
        &self,
        k: u64,
        params: &mut [f32],
        grad: &[f32],
        m: &mut [f32],
        v: &mut [f32],
    ) {
        crate::adam::step_slices(
            self.beta1,
            self.beta2,
            self.eps,
            self.t0 + k,
            self.lr,
            params,
            grad,
            m,
            v,
        );
    }
}

/// Where the policy thread's share of the KL pass ends: about half the batch, at a multiple of
/// 64 columns so that the gemm tiles the columns as one pass over the whole batch would.
pub(crate) fn kl_split(total: usize) -> usize {
    total / 2 / 64 * 64
}

/// One squared norm over both networks' gradients (policy's first): a step of either needs both
/// finite.
pub(crate) fn joint_norm(policy: Option<f64>, value: Option<f64>) -> Option<f64> {
    Some(policy? + value?)
}

/// The squared L2 norm of a gradient (or a part of one), [`squared_norm`] (0 unless `norm`), or
/// `None` when an entry is not finite.
pub(crate) fn checked_part(grad: &[f32], norm: bool) -> Option<f64> {
    if norm {
        // One pass: the squares of f32s summed in f64 cannot overflow, so the sum is finite
        // exactly when every entry is (an infinity or a NaN makes it ∞ or NaN).
        let sq = squared_norm(grad);
        return sq.is_finite().then_some(sq);
    }
    // Without short-circuiting, so the check vectorizes.
    let finite = grad.iter().fold(true, |all, g| all & g.is_finite());
    finite.then_some(0.0)
}

/// Lanes of [`squared_norm`]: independent f64 chains, as many as hide an addition's latency.
pub(crate) const NORM_LANES: usize = 32;

policy::simd_or_baseline! {
    /// Σ g² in f64, entry i summed into lane i mod [`NORM_LANES`], the lanes then added in
    /// halves (lane j with lane j + half): a fixed order whatever the CPU, so the same bits, and
    /// no chain one entry long (a single chain was latency-bound: 9% of a 2×256 update). Its last
    /// bits differ from one chain's, but the clipping factor it gives is cast to f32, which
    /// all but always absorbs them (docs/PERFORMANCE.md, "The norm in lanes").
    pub(crate) fn squared_norm(grad: &[f32]) -> f64 {
        let mut lanes = [0.0f64; NORM_LANES];
        let mut chunks = grad.chunks_exact(NORM_LANES);
        for chunk in &mut chunks {
            for (lane, &g) in lanes.iter_mut().zip(chunk) {
                *lane += (g as f64) * (g as f64);
            }
        }
        for (lane, &g) in lanes.iter_mut().zip(chunks.remainder()) {
            *lane += (g as f64) * (g as f64);
        }
        let mut half = NORM_LANES / 2;
        while half > 0 {
            for j in 0..half {
                lanes[j] += lanes[j + half];
            }
            half /= 2;
        }
        lanes[0]
    }
}

/// The factor PyTorch's clip_grad_norm_ scales a gradient of squared norm `sq_norm` by to an L2
/// norm of at most `max`; `None` where it stays as it is.
pub(crate) fn clip_scale(max: Option<f64>, sq_norm: f64) -> Option<f32> {
    let coef = max? / (sq_norm.sqrt() + 1e-6);
    (coef < 1.0).then_some(coef as f32)
}

pub(crate) fn scale_grad(grad: &mut [f32], scale: Option<f32>) {
    if let Some(c) = scale {
        grad.iter_mut().for_each(|g| *g *= c);
    }
}

impl EpochPlan<'_> {
    /// The policy's loss and gradient (into `net.grad`) on minibatch `idx`: (loss, entropy).
    pub(crate) fn policy_step(
        &self,
        net: &mut Net,
        idx: &[usize],
        targets: &Targets,
        cache: &mut ForwardCache,
    ) -> (f64, f64) {
        let normalize = self
            .config
            .normalize_advantages
            .then_some(self.config.advantage_std);
        let mb = gather(idx, self.batch, targets, normalize);
        policy_loss_and_grad(
            &self.layout,
            net.params,
            &mb,
            self.settings,
            cache,
            Some(&mut net.grad),
        )
    }

    /// The value network's loss and gradient (into `net.grad`) on minibatch `idx`.
    pub(crate) fn value_step(
        &self,
        net: &mut Net,
        idx: &[usize],
        targets: &Targets,
        cache: &mut ForwardCache,
    ) -> f64 {
        let (obs, returns, old_values) = gather_value(idx, self.batch, targets);
        let mb = ValueBatch {
            obs: &obs,
            returns: &returns,
            old_values: &old_values,
        };
        value_loss_and_grad(
            &self.layout,
            net.params,
            &mb,
            self.settings,
            cache,
            Some(&mut net.grad),
        )
    }

    /// After epoch `epoch`: its figures, the KL and clip fraction over the whole batch from the
    /// policy's `new_log_probs` of every sample, and the gate's answer (false also after the last
    /// epoch).
    pub(crate) fn end_epoch(
        &self,
        epoch: usize,
        sums: &EpochSums,
        new_log_probs: &[f32],
        stats: &mut UpdateStats,
        gate: &mut dyn EpochGate,
    ) -> bool {
        let n = sums.policy_steps.max(1) as f64;
        stats.figures.policy_loss = sums.policy / n;
        stats.figures.entropy = sums.entropy / n;
        stats.figures.epochs_run = epoch as u32;
        let (approx_kl, clip_frac) =
            approx_kl(&self.batch.old_log_probs, new_log_probs, self.settings.clip);
        stats.figures.approx_kl = approx_kl;
        stats.figures.clip_frac = clip_frac;
        let report = EpochReport {
            iteration: self.iteration,
            epoch,
            approx_kl,
            clip_frac,
        };
        let epochs = self.orders.len();
        let go = epoch < epochs && gate.keep_going(&report);
        if epoch < epochs && !go {
            stats.kl_early_stop = true;
        }
        go
    }

    /// The batch's advantages estimated anew with the value network's parameters `value_params`.
    pub(crate) fn reestimate(&self, value_params: &[f32]) -> Targets {
        let b = self.batch;
        Targets::estimate(
            self.config,
            &self.layout,
            value_params,
            (&b.obs, &b.boot, b.targets.scale),
            &b.streams,
        )
    }

    /// The policy's log-probs of the batch's columns `cols`.
    pub(crate) fn log_probs(
        &self,
        params: &[f32],
        cols: std::ops::Range<usize>,
        cache: &mut ForwardCache,
    ) -> Vec<f32> {
        let batch = (&self.batch.obs, &self.batch.actions);
        log_probs_of(&self.layout, params, batch, cols, cache)
    }

    /// Minibatch step `k` of both networks from their gradients just computed and their
    /// `(policy loss, entropy, value loss)`: each gradient clipped (with `joint` by one norm over
    /// both), Adam's step taken, or the step skipped where a loss or gradient is not finite.
    pub(crate) fn step_both(
        &self,
        (policy, value): (&mut Net, &mut Net),
        (loss, entropy, value_loss): (f64, f64, f64),
        (k, joint): (u64, bool),
        sums: &mut EpochSums,
        stats: &mut UpdateStats,
    ) {
        let norm = self.max_grad.is_some();
        let checked = (policy.checked(loss, norm), value.checked(value_loss, norm));
        let losses = (loss, entropy, value_loss);
        let (p, v) = self.steps_to_take(checked, losses, joint, sums, stats);
        if let Some(sq) = p {
            policy.apply(&self.adam, k, self.max_grad, sq);
        }
        if let Some(sq) = v {
            value.apply(&self.adam, k, self.max_grad, sq);
        }
    }

    /// Which of the two networks take minibatch step k, given their gradients' squared norms
    /// (`None`: a loss or gradient not finite): with `joint` clipping both take one norm over
    /// both. Returns the norms each is clipped by (`None`: skipped, counted in `stats`) and adds
    /// the losses of the steps taken to `sums`.
    pub(crate) fn steps_to_take(
        &self,
        (p, v): (Option<f64>, Option<f64>),
        (loss, entropy, value_loss): (f64, f64, f64),
        joint: bool,
        sums: &mut EpochSums,
        stats: &mut UpdateStats,
    ) -> (Option<f64>, Option<f64>) {
        let (p, v) = if joint {
            (joint_norm(p, v), joint_norm(p, v))
        } else {
            (p, v)
        };
        match p {
            Some(_) => {
                sums.policy += loss;
                sums.entropy += entropy;
                sums.policy_steps += 1;
            }
            None => stats.skipped_steps += 1,
        }
        match v {
            Some(_) => {
                sums.value += value_loss;
                sums.value_steps += 1;
            }
            None => stats.skipped_steps += 1,
        }
        (p, v)
    }
}

#[cfg(test)]
mod tests {
    use super::{checked_part, squared_norm};

    #[test]
    fn the_squared_norm_in_lanes_is_the_sum_of_squares() {
        // Multiples of 1/8: every square and partial sum is exact in f64, in any order.
        for n in [0, 1, 7, 31, 32, 33, 64, 1000, 70_001] {
            let g: Vec<f32> = (0..n).map(|i| ((i % 97) as f32 - 48.0) / 8.0).collect();
            let exact: f64 = g.iter().map(|&x| (x as f64) * (x as f64)).sum();
            assert_eq!(squared_norm(&g), exact, "{n} entries");
        }
        // Any values: within f64 rounding of the sum in order.
        let g: Vec<f32> = (0..10_000)
            .map(|i| ((i as f32) * 0.618).sin() * 1e-3)
            .collect();
        let in_order: f64 = g.iter().map(|&x| (x as f64) * (x as f64)).sum();
        assert!((squared_norm(&g) - in_order).abs() <= 1e-12 * in_order);
    }

    #[test]
    fn a_gradient_is_checked_finite_with_or_without_its_norm() {
        let g = [3.0f32, -4.0, 0.5];
        assert_eq!(checked_part(&g, true), Some(9.0 + 16.0 + 0.25));
        assert_eq!(checked_part(&g, false), Some(0.0));
        // The largest f32s square and sum in f64 without overflowing: still finite.
        let big = vec![f32::MAX; 1000];
        let sq = checked_part(&big, true).expect("finite");
        assert!(sq.is_finite() && sq > 1e79);
        for bad in [f32::INFINITY, f32::NEG_INFINITY, f32::NAN] {
            for at in 0..g.len() {
                let mut h = g;
                h[at] = bad;
                assert_eq!(checked_part(&h, true), None, "{bad} at {at}, with the norm");
                assert_eq!(checked_part(&h, false), None, "{bad} at {at}, without");
            }
        }
    }
}
