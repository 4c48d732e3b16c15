//! The clipped-surrogate loss of one minibatch and its gradient, the value loss, and the
//! forward passes and KL measure the update's epochs share.

use nalgebra::DMatrix;
use policy::gaussian;
use policy::layout::PolicyLayout;
use policy::mlp::ForwardCache;

use crate::backward::backward;

/// A minibatch, ready for [`loss_and_grad`]: normalized observations and actions as columns.
#[derive(Debug, Clone)]
pub struct Minibatch {
    pub obs: DMatrix<f32>,
    pub actions: DMatrix<f32>,
    /// What the ratio is taken against: the behaviour policy's log-probs, or with the decoupled
    /// objective a stale sample's log-prob under the policy at the start of the update.
    pub old_log_probs: Vec<f32>,
    /// Each sample's weight in the surrogate: π_old / π_behaviour (1 where they are one policy).
    pub weights: Vec<f32>,
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
    /// V of each sample when the rollout was valued (for value clipping).
    pub old_values: Vec<f32>,
}

/// The parts of the PPO loss of one minibatch.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Loss {
    pub policy: f64,
    pub value: f64,
    pub entropy: f64,
    /// policy + value − ent_coeff · entropy.
    pub total: f64,
}

/// The hyperparameters of the loss itself.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossSettings {
    pub clip: f64,
    pub ent_coeff: f64,
    /// Whether log_std gets a gradient.
    pub learn_std: bool,
    /// Weight of the value loss.
    pub vf_coef: f64,
    /// Value clipping (CleanRL's clip_vloss): V may move at most this far from the value it had
    /// when the rollout was valued; `None`: no clipping.
    pub vf_clip: Option<f64>,
}

/// Scratch space of the forward passes, kept between minibatches.
#[derive(Debug, Clone)]
pub struct Scratch {
    policy: ForwardCache,
    value: ForwardCache,
}

impl Scratch {
    pub fn new(layout: &PolicyLayout) -> Scratch {
        Scratch {
            policy: ForwardCache::new(layout.obs_dim, 0),
            value: ForwardCache::new(layout.obs_dim, 0),
        }
    }
}

/// The PPO loss of a minibatch and, when `grad` is given, its gradient w.r.t. every parameter
/// (log_std's gradient is zero unless `learn_std`): the policy part and the value part, which share
/// nothing (in [`Learner::update`] they run on two cores).
pub fn loss_and_grad(
    layout: &PolicyLayout,
    params: &[f32],
    mb: &Minibatch,
    settings: LossSettings,
    scratch: &mut Scratch,
    grad: Option<&mut [f32]>,
) -> Loss {
    let split = layout.value_range().start;
    let (policy_params, value_params) = params.split_at(split);
    let (policy_grad, value_grad) = match grad {
        Some(g) => {
            let (p, v) = g.split_at_mut(split);
            (Some(p), Some(v))
        }
        None => (None, None),
    };
    let (policy, entropy) = policy_loss_and_grad(
        layout,
        policy_params,
        mb,
        settings,
        &mut scratch.policy,
        policy_grad,
    );
    let value = value_loss_and_grad(
        layout,
        value_params,
        &ValueBatch {
            obs: &mb.obs,
            returns: &mb.returns,
            old_values: &mb.old_values,
        },
        settings,
        &mut scratch.value,
        value_grad,
    );
    Loss {
        policy,
        value,
        entropy,
        total: policy + settings.vf_coef * value - settings.ent_coeff * entropy,
    }
}

/// Clipped surrogate on r = π(a|s) / π_old(a|s), each sample's term times its weight; returns
/// (loss, entropy). `params` and `grad` are the `[policy MLP | log_std]` prefix of the flat
/// vector.
pub(super) fn policy_loss_and_grad(
    layout: &PolicyLayout,
    params: &[f32],
    mb: &Minibatch,
    settings: LossSettings,
    cache: &mut ForwardCache,
    mut grad: Option<&mut [f32]>,
) -> (f64, f64) {
    let batch = mb.obs.ncols();
    let sum = policy_shard(
        layout,
        params,
        mb,
        0..batch,
        settings,
        cache,
        grad.as_deref_mut(),
    );
    if let Some(grad) = grad {
        add_entropy_bonus(layout, settings, grad, 0);
    }
    (
        sum / batch as f64,
        gaussian::entropy(&params[layout.log_std_range()]) as f64,
    )
}

/// The entropy bonus −c·Σ log_std contributes −c to each log_std's gradient (0 without
/// learn_std), added once to the minibatch's gradient. `grad` holds the policy's entries from
/// `at` on (all of them from 0, or one thread's range of them).
pub(super) fn add_entropy_bonus(
    layout: &PolicyLayout,
    settings: LossSettings,
    grad: &mut [f32],
    at: usize,
) {
    if settings.learn_std {
        let c = settings.ent_coeff as f32;
        let log_std = layout.log_std_range();
        // The log_stds within grad's range of the policy's entries, at..at + grad.len().
        let (start, end) = (log_std.start.max(at), log_std.end.min(at + grad.len()));
        if start < end {
            grad[start - at..end - at].iter_mut().for_each(|g| *g -= c);
        }
    }
}

/// [`policy_loss_and_grad`]'s part over the minibatch's columns `cols`: the sum of their
/// surrogate terms, and into `grad` their gradient of the minibatch's mean (log_std's without
/// the entropy bonus; zero without learn_std). The parts of a minibatch add up to it.
pub(super) fn policy_shard(
    layout: &PolicyLayout,
    params: &[f32],
    mb: &Minibatch,
    cols: std::ops::Range<usize>,
    settings: LossSettings,
    cache: &mut ForwardCache,
    grad: Option<&mut [f32]>,
) -> f64 {
    let n = mb.obs.ncols() as f32;
    let (act_dim, clip) = (layout.act_dim, settings.clip as f32);
    let log_std = &params[layout.log_std_range()];
    let width = cols.len();
    cache
        .input_mut(width)
        .copy_from(&mb.obs.columns(cols.start, width));
    let shape = layout.policy_shape();
    shape.forward(&params[layout.policy_range()], cache);
    let mean = cache.output();
    let mut d_mean = DMatrix::<f32>::zeros(act_dim, width);
    let mut d_log_std = vec![0.0f32; act_dim];
    let inv_std: Vec<f32> = log_std.iter().map(|ls| (-ls).exp()).collect();
    let mut loss = 0.0f64;
    for (c, i) in cols.enumerate() {
        let (mu, a) = (mean.column(c), mb.actions.column(i));
        let log_prob = gaussian::log_prob(mu.as_slice(), log_std, a.as_slice());
        let ratio = (log_prob - mb.old_log_probs[i]).exp();
        let (adv, w) = (mb.advantages[i], mb.weights[i]);
        let unclipped = -adv * ratio;
        let clipped = -adv * ratio.clamp(1.0 - clip, 1.0 + clip);
        loss += (w * unclipped.max(clipped)) as f64;
        // d loss_i / d log_prob_i: the clipped branch is flat in r.
        let d_log_prob = if unclipped >= clipped {
            w * (-adv * ratio) / n
        } else {
            0.0
        };
        for j in 0..act_dim {
            let z = (a[j] - mu[j]) * inv_std[j];
            d_mean[(j, c)] = d_log_prob * z * inv_std[j];
            d_log_std[j] += d_log_prob * (z * z - 1.0);
        }
    }
    if let Some(grad) = grad {
        backward(
            &shape,
            &params[layout.policy_range()],
            cache,
            d_mean,
            &mut grad[layout.policy_range()],
        );
        for (g, d) in grad[layout.log_std_range()].iter_mut().zip(&d_log_std) {
            *g = if settings.learn_std { *d } else { 0.0 };
        }
    }
    loss
}

/// What the value loss of a minibatch needs.
pub(super) struct ValueBatch<'a> {
    pub(super) obs: &'a DMatrix<f32>,
    pub(super) returns: &'a [f32],
    pub(super) old_values: &'a [f32],
}

/// ½ · mean squared error of V(obs) to the returns, or with value clipping ½ · mean of the larger
/// of the unclipped and the clipped error (CleanRL); its gradient is scaled by vf_coef. `params`
/// and `grad` are the value MLP's part of the flat vector.
pub(super) fn value_loss_and_grad(
    layout: &PolicyLayout,
    params: &[f32],
    mb: &ValueBatch,
    settings: LossSettings,
    cache: &mut ForwardCache,
    grad: Option<&mut [f32]>,
) -> f64 {
    let batch = mb.obs.ncols();
    value_shard(layout, params, mb, 0..batch, settings, cache, grad) / batch as f64
}

/// [`value_loss_and_grad`]'s part over the minibatch's columns `cols`: the sum of their terms,
/// and into `grad` their gradient of the minibatch's mean. The parts add up to it.
pub(super) fn value_shard(
    layout: &PolicyLayout,
    params: &[f32],
    mb: &ValueBatch,
    cols: std::ops::Range<usize>,
    settings: LossSettings,
    cache: &mut ForwardCache,
    grad: Option<&mut [f32]>,
) -> f64 {
    let width = cols.len();
    cache
        .input_mut(width)
        .copy_from(&mb.obs.columns(cols.start, width));
    let shape = layout.value_shape();
    shape.forward(params, cache);
    let values = cache.output();
    let mut d_value = DMatrix::<f32>::zeros(1, width);
    let mut loss = 0.0f64;
    // d loss / dV of a squared error e: vf_coef · e / batch (with vf_coef = 1 exactly e / batch).
    let (coef, n) = (settings.vf_coef as f32, mb.obs.ncols() as f32);
    for (c, i) in cols.enumerate() {
        let v = values[(0, c)];
        let err = v - mb.returns[i];
        let Some(clip) = settings.vf_clip else {
            loss += 0.5 * (err * err) as f64;
            d_value[(0, c)] = err * coef / n;
            continue;
        };
        let old = mb.old_values[i];
        let clipped_v = old + (v - old).clamp(-clip as f32, clip as f32);
        let err_clipped = clipped_v - mb.returns[i];
        let (sq, sq_clipped) = (err * err, err_clipped * err_clipped);
        loss += 0.5 * sq.max(sq_clipped) as f64;
        // The clipped branch moves with V only inside the clip range.
        let inside = (v - old).abs() < clip as f32;
        d_value[(0, c)] = if sq >= sq_clipped {
            err * coef / n
        } else if inside {
            err_clipped * coef / n
        } else {
            0.0
        };
    }
    if let Some(grad) = grad {
        backward(&shape, params, cache, d_value, grad);
    }
    loss
}

/// V(s) under the value network's parameters `params` of every column of `obs`.
pub(super) fn values_of(layout: &PolicyLayout, params: &[f32], obs: &DMatrix<f32>) -> Vec<f32> {
    let mut cache = ForwardCache::new(layout.obs_dim, obs.ncols());
    cache.input_mut(obs.ncols()).copy_from(obs);
    layout.value_shape().forward(params, &mut cache);
    cache.output().as_slice().to_vec()
}

/// log π(a|s) under `params` (the `[policy MLP | log_std]` prefix) of the batch's columns
/// `cols`. Each column's value does not depend on which others share the pass (the gemm sums each
/// entry over k in one order), so two threads may each take part of the batch.
pub(super) fn log_probs_of(
    layout: &PolicyLayout,
    params: &[f32],
    (obs, actions): (&DMatrix<f32>, &DMatrix<f32>),
    cols: std::ops::Range<usize>,
    cache: &mut ForwardCache,
) -> Vec<f32> {
    let n = cols.len();
    cache.input_mut(n).copy_from(&obs.columns(cols.start, n));
    layout
        .policy_shape()
        .forward(&params[layout.policy_range()], cache);
    let mean = cache.output();
    let log_std = &params[layout.log_std_range()];
    (0..n)
        .map(|i| {
            gaussian::log_prob(
                mean.column(i).as_slice(),
                log_std,
                actions.column(cols.start + i).as_slice(),
            )
        })
        .collect()
}

/// Mean of (r − 1) − ln r with r = exp(new − old), and the fraction with |r − 1| > clip.
pub fn approx_kl(old_log_probs: &[f32], new_log_probs: &[f32], clip: f64) -> (f64, f64) {
    let (mut kl, mut clipped) = (0.0f64, 0usize);
    for (&old, &new) in old_log_probs.iter().zip(new_log_probs) {
        let log_ratio = (new - old) as f64;
        let ratio = log_ratio.exp();
        kl += (ratio - 1.0) - log_ratio;
        clipped += ((ratio - 1.0).abs() > clip) as usize;
    }
    let n = old_log_probs.len().max(1) as f64;
    (kl / n, clipped as f64 / n)
}
