//! The PPO update, top to bottom: normalize observations with the snapshot the rollouts were
//! collected with, scale rewards, value the states, estimate advantages, then run
//! `n_updates_per_iteration` epochs of the clipped surrogate with Adam, asking an [`EpochGate`]
//! after each epoch whether to go on.
//!
//! Choices where implementations differ (all documented in docs/ARCHITECTURE.md):
//! - advantages are normalized per minibatch (mean 0, std 1: population std, or with
//!   advantage_std = "sample" PyTorch's Bessel-corrected one as SB3 takes it; with batchify = false the
//!   minibatch is the whole rollout) unless normalize_advantages is off; with recompute_advantages
//!   the states are valued anew before each later epoch and advantages, returns and the values
//!   value clipping refers to are estimated again from the same scaled rewards;
//! - with normalize_value the value network learns returns over the running std σ of the returns
//!   seen before the update (Tianshou's rew_norm; σ is fixed for the update's epochs and its
//!   statistics take the update's returns afterwards), and its outputs are multiplied by σ
//!   before advantages are estimated;
//! - value loss is ½·mean((V − return)²) weighted by vf_coef, clipped as CleanRL's when
//!   clip_vloss; the two networks share no parameters, so it only moves the value network;
//! - gradients are clipped by global L2 norm per network (policy incl. log_std, and value), as two
//!   separate optimizers would, or by one norm over both (grad_clip = "joint");
//! - approximate KL and clip fraction are measured over the whole rollout after each epoch with
//!   the (r − 1) − ln r estimator;
//! - a rollout is normalized with the statistics its actor used ([`Learner::update_with`] takes
//!   them per rollout; the distributed learner keeps those of each version it published), and the
//!   statistics are updated with the raw observations after the update;
//! - a stale rollout (max_policy_lag > 0) takes its ratios against the behaviour policy, or with
//!   lag_objective = "decoupled" against the policy at the start of the update, each sample
//!   weighted by π_that / π_behaviour (Hilton et al. 2021): clipped around a behaviour policy
//!   one update behind, PPO pulls the std back towards the behaviour's.

use std::sync::Arc;

use nalgebra::DMatrix;
use policy::gaussian;
use policy::layout::{PolicyLayout, WeightInit};
use policy::mlp::ForwardCache;
use policy::normalizer::{ObsStats, RunningMeanStd};
use policy::rollout::{AsStream, Stream};
use policy::snapshot::PolicySnapshot;
use protocol::config::{
    AdvantageCalc, AdvantageStd, GradClip, LagObjective, PpoConfig, RewardNormOrder,
    RewardNormReset,
};
/// One update's figures; a wire type, as the learner process reports it.
pub use protocol::wire::UpdateStats;
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;

use crate::adam::Adam;
use crate::advantage;
use crate::backward::backward;
use crate::reward_scale::RewardScaler;

mod data_parallel;

/// What the learner reports after each epoch; the gate answers whether to run another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochReport {
    /// 0-based iteration (the version of the policy that collected the rollout).
    pub iteration: u64,
    /// 1-based epoch just finished.
    pub epoch: usize,
    pub approx_kl: f64,
    pub clip_frac: f64,
}

/// Decides after each epoch whether the iteration's epochs go on. In one process this is a
/// [`KlLimit`]; in the distributed runtime the orchestrator answers.
pub trait EpochGate {
    fn keep_going(&mut self, report: &EpochReport) -> bool;
}

/// Stops once approx_kl exceeds the limit (`max_kl_divergence`).
#[derive(Debug, Clone, Copy)]
pub struct KlLimit(pub f64);

impl KlLimit {
    /// The KL rule: another epoch may run while the approximate KL is at most the limit.
    pub fn allows(&self, approx_kl: f64) -> bool {
        approx_kl <= self.0
    }
}

impl EpochGate for KlLimit {
    fn keep_going(&mut self, report: &EpochReport) -> bool {
        self.allows(report.approx_kl)
    }
}

/// What a rollout was collected with: the policy version and that snapshot's observation
/// statistics. With max_policy_lag > 0 a stale rollout is normalized as its actor normalized it,
/// and with lag_objective = "decoupled" its ratios are taken against the current policy.
#[derive(Debug, Clone)]
pub struct Behaviour {
    pub version: u64,
    pub obs: ObsStats,
}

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
fn policy_loss_and_grad(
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
fn add_entropy_bonus(layout: &PolicyLayout, settings: LossSettings, grad: &mut [f32], at: usize) {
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
fn policy_shard(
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
struct ValueBatch<'a> {
    obs: &'a DMatrix<f32>,
    returns: &'a [f32],
    old_values: &'a [f32],
}

/// ½ · mean squared error of V(obs) to the returns, or with value clipping ½ · mean of the larger
/// of the unclipped and the clipped error (CleanRL); its gradient is scaled by vf_coef. `params`
/// and `grad` are the value MLP's part of the flat vector.
fn value_loss_and_grad(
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
fn value_shard(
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

/// The learner's whole state: parameters, optimizer, statistics and RNG. Checkpoints hold all of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Learner {
    pub config: PpoConfig,
    pub layout: PolicyLayout,
    pub params: Vec<f32>,
    pub adam: Adam,
    pub obs_rms: RunningMeanStd,
    pub reward_scaler: RewardScaler,
    /// Statistics of the (unnormalized) returns the value network learns scaled by, with
    /// normalize_value.
    pub return_rms: RunningMeanStd,
    pub rng: Pcg64,
    /// Updates done = version of the current policy.
    pub iteration: u64,
    /// Environment steps learned from.
    pub global_step: u64,
    /// How the epochs use threads, from learner_threads. Not part of the state (a checkpoint
    /// resumed elsewhere takes that host's), but part of what makes a run's numbers.
    pub threads: Threads,
    /// The hash of the task's bundle (run dir's task/manifest.json), recorded in checkpoints and
    /// models; not part of the numbers.
    pub task_hash: Option<String>,
}

impl Learner {
    pub fn new(config: &PpoConfig, obs_dim: usize, act_dim: usize) -> Learner {
        // The widths were checked when the configuration was loaded.
        let layout = transport::run_layout(config, obs_dim, act_dim)
            .unwrap_or_else(|e| panic!("an unchecked configuration: {e}"));
        // A stream of its own, apart from the environments' and actors' seeds.
        let mut rng = Pcg64::seed_from_u64(config.seed ^ 0x006c_6561_726e_6572);
        let scheme = if config.ortho_init {
            WeightInit::Orthogonal
        } else {
            WeightInit::Torch
        };
        let params = layout.init_with(scheme, config.std_start, &mut rng);
        let mut learner = Learner {
            config: config.clone(),
            layout,
            adam: Adam::new(params.len()),
            params,
            obs_rms: RunningMeanStd::new(obs_dim),
            reward_scaler: RewardScaler::new(config.gamma),
            return_rms: RunningMeanStd::new(1),
            rng,
            iteration: 0,
            global_step: 0,
            threads: Threads::of(config.learner_threads),
            task_hash: None,
        };
        learner.set_scheduled_std();
        learner
    }

    /// The policy actors should act with now.
    pub fn snapshot(&self) -> PolicySnapshot {
        PolicySnapshot {
            version: self.iteration,
            layout: self.layout,
            params: self.params.clone(),
            obs: self.obs_stats(),
        }
    }

    fn obs_stats(&self) -> ObsStats {
        self.obs_rms.obs_stats(self.config.normalize_obs)
    }

    /// Re-plans the lr and std schedules over a new run length (a resumed run extended with a
    /// larger total_timesteps): iteration i of the new N gets the schedules' value at i/N.
    pub fn replan(&mut self, total_timesteps: u64) {
        self.config.total_timesteps = total_timesteps;
        self.set_scheduled_std();
    }

    /// With a fixed std, the schedule's value for the coming iteration.
    fn set_scheduled_std(&mut self) {
        if !self.config.learn_std {
            let log_std = self.config.std_at(self.iteration).ln() as f32;
            let range = self.layout.log_std_range();
            self.params[range].fill(log_std);
        }
    }

    /// One PPO update from rollouts collected with the current snapshot (one per environment
    /// stream, in a fixed order), then the statistics update; returns the update's figures.
    pub fn update(&mut self, rollouts: &[impl AsStream], gate: &mut dyn EpochGate) -> UpdateStats {
        let current = Behaviour {
            version: self.iteration,
            obs: self.obs_stats(),
        };
        self.update_with(rollouts, &vec![current; rollouts.len()], gate)
    }

    /// [`Learner::update`] of rollouts each collected with its own snapshot (`behaviour[i]` for
    /// `rollouts[i]`): with max_policy_lag > 0 some are stale.
    pub fn update_with(
        &mut self,
        rollouts: &[impl AsStream],
        behaviour: &[Behaviour],
        gate: &mut dyn EpochGate,
    ) -> UpdateStats {
        let streams: Vec<Stream> = rollouts.iter().map(AsStream::stream).collect();
        let total = streams.iter().map(Stream::len).sum();
        let orders = self.minibatch_orders(total);
        self.update_streams(&streams, behaviour, &orders, gate)
    }

    /// [`Learner::update_with`] with the minibatch order of each epoch given (a permutation of
    /// the batch's samples per epoch) instead of drawn from the learner's RNG: the reference test
    /// replays an independent implementation's orders.
    pub fn update_in_order(
        &mut self,
        rollouts: &[impl AsStream],
        behaviour: &[Behaviour],
        orders: &[Vec<usize>],
        gate: &mut dyn EpochGate,
    ) -> UpdateStats {
        let streams: Vec<Stream> = rollouts.iter().map(AsStream::stream).collect();
        self.update_streams(&streams, behaviour, orders, gate)
    }

    fn update_streams(
        &mut self,
        streams: &[Stream],
        behaviour: &[Behaviour],
        orders: &[Vec<usize>],
        gate: &mut dyn EpochGate,
    ) -> UpdateStats {
        assert_eq!(streams.len(), behaviour.len(), "one behaviour per rollout");
        let batch = self.prepare(streams, behaviour);
        let total = batch.len();
        assert!(
            orders.len() == self.config.n_updates_per_iteration
                && orders.iter().all(|o| is_permutation(o, total)),
            "one permutation of the {total} samples per epoch"
        );
        let stats = self.run_epochs(&batch, orders, gate);
        if self.config.normalize_value {
            self.return_rms.update(&batch.targets.raw_returns());
        }
        self.finish(streams);
        stats
    }

    /// Each epoch's minibatch order: the samples shuffled anew, from the learner's RNG.
    fn minibatch_orders(&mut self, total: usize) -> Vec<Vec<usize>> {
        let mut order: Vec<usize> = (0..total).collect();
        (0..self.config.n_updates_per_iteration)
            .map(|_| {
                shuffle(&mut order, &mut self.rng);
                order.clone()
            })
            .collect()
    }

    /// Steps 1–3: the rollouts as one batch of normalized observations, actions, the log-probs
    /// ratios refer to and the samples' weights, advantages, returns and the values they were
    /// estimated with.
    fn prepare(&mut self, rollouts: &[Stream], behaviour: &[Behaviour]) -> Batch {
        let cfg = self.config.clone();
        let layout = self.layout;
        let (obs_dim, act_dim) = (layout.obs_dim, layout.act_dim);
        let total: usize = rollouts.iter().map(Stream::len).sum();

        // 1. Normalized observations of every step, and of every bootstrap state, written
        // straight from where the steps are (a received chunk's shared memory, or a Rollout).
        let mut obs = DMatrix::<f32>::zeros(obs_dim, total);
        let mut actions = DMatrix::<f32>::zeros(act_dim, total);
        let mut old_log_probs = Vec::with_capacity(total);
        let n_boot: usize = rollouts.iter().map(|r| r.bootstraps().count()).sum();
        let mut boot = DMatrix::<f32>::zeros(obs_dim, n_boot);
        let mut obs_cols = obs.as_mut_slice().chunks_exact_mut(obs_dim);
        let mut action_cols = actions.as_mut_slice().chunks_exact_mut(act_dim);
        let mut boot_cols = boot.as_mut_slice().chunks_exact_mut(obs_dim);
        for (r, b) in rollouts.iter().zip(behaviour) {
            let stats = &b.obs;
            for part in &r.parts {
                // The part's iterator first: zip would drop a column of the shared one.
                for (raw, out) in part.obs.chunks_exact(obs_dim).zip(obs_cols.by_ref()) {
                    stats.normalize(raw, out);
                }
                for (a, out) in part.actions.chunks_exact(act_dim).zip(action_cols.by_ref()) {
                    out.copy_from_slice(a);
                }
                old_log_probs.extend_from_slice(part.log_probs);
            }
            for (raw, out) in r.bootstraps().zip(boot_cols.by_ref()) {
                stats.normalize(raw, out);
            }
        }

        let (old_log_probs, weights) =
            self.proximal(rollouts, behaviour, (&obs, &actions), old_log_probs);

        // 2. Rewards scaled (once: the scaler's state moves), stream by stream or in lockstep.
        let mut streams: Vec<ScaledStream> = rollouts
            .iter()
            .map(|r| {
                let steps = || {
                    r.parts
                        .iter()
                        .flat_map(|p| (0..p.len()).map(move |t| (p, t)))
                };
                ScaledStream {
                    rewards: steps().map(|(p, t)| p.rewards[t]).collect(),
                    terminated: steps().map(|(p, t)| p.terminated.get(t)).collect(),
                    truncated: steps().map(|(p, t)| p.truncated.get(t)).collect(),
                    n_trunc: r.parts.iter().map(|p| p.final_obs.len() / obs_dim).sum(),
                }
            })
            .collect();
        if cfg.normalize_reward {
            self.scale_rewards(rollouts, &mut streams);
        }

        // 3. Values of all states in two batched passes, then advantages per stream.
        let value_scale = self.value_scale();
        let value_params = &self.params[layout.value_range()];
        let targets = Targets::estimate(
            &cfg,
            &layout,
            value_params,
            (&obs, &boot, value_scale),
            &streams,
        );
        Batch {
            obs,
            actions,
            old_log_probs,
            weights,
            boot,
            streams,
            targets: Arc::new(targets),
        }
    }

    /// Step 2: each stream's raw rewards replaced by the scaled ones, in `reward_norm_order`.
    fn scale_rewards(&mut self, rollouts: &[Stream], streams: &mut [ScaledStream]) {
        let reset_at = self.config.reward_norm_reset;
        let resets: Vec<Vec<bool>> = streams
            .iter()
            .map(|s| {
                s.terminated
                    .iter()
                    .zip(&s.truncated)
                    .map(|(&terminated, &truncated)| match reset_at {
                        RewardNormReset::Episode => terminated || truncated,
                        RewardNormReset::Termination => terminated,
                    })
                    .collect()
            })
            .collect();
        let scaler = &mut self.reward_scaler;
        match self.config.reward_norm_order {
            RewardNormOrder::Stream => {
                for ((r, s), resets) in rollouts.iter().zip(streams.iter_mut()).zip(&resets) {
                    for (reward, &reset) in s.rewards.iter_mut().zip(resets) {
                        *reward = scaler.scale(r.actor, *reward, reset);
                    }
                }
            }
            RewardNormOrder::Lockstep => {
                let inputs: Vec<(u32, &[f32], &[bool])> = rollouts
                    .iter()
                    .zip(streams.iter())
                    .zip(&resets)
                    .map(|((r, s), resets)| (r.actor, s.rewards.as_slice(), resets.as_slice()))
                    .collect();
                let scaled = scaler.scale_lockstep(&inputs);
                for (s, scaled) in streams.iter_mut().zip(scaled) {
                    s.rewards = scaled;
                }
            }
        }
    }

    /// Step 1b, the decoupled objective: a stale rollout's samples take their ratios against the
    /// policy as it is now (its log-probs replace the behaviour's) and are weighted by
    /// π_now / π_behaviour. Samples of the current version keep the behaviour's log-probs and
    /// weight 1, so a run without lag is the same to the bit.
    fn proximal(
        &self,
        rollouts: &[Stream],
        behaviour: &[Behaviour],
        (obs, actions): (&DMatrix<f32>, &DMatrix<f32>),
        mut log_probs: Vec<f32>,
    ) -> (Vec<f32>, Vec<f32>) {
        let mut weights = vec![1.0f32; log_probs.len()];
        if self.config.lag_objective != LagObjective::Decoupled {
            return (log_probs, weights);
        }
        let mut cache = ForwardCache::new(self.layout.obs_dim, 0);
        let mut start = 0;
        for (r, b) in rollouts.iter().zip(behaviour) {
            let cols = start..start + r.len();
            start = cols.end;
            if b.version == self.iteration || cols.is_empty() {
                continue;
            }
            let now = log_probs_of(
                &self.layout,
                &self.params,
                (obs, actions),
                cols.clone(),
                &mut cache,
            );
            for (i, lp) in cols.zip(now) {
                weights[i] = (lp - log_probs[i]).exp();
                log_probs[i] = lp;
            }
        }
        (log_probs, weights)
    }

    /// What the value network's outputs are multiplied by to be in the rewards' units: the std
    /// of the returns seen before this update with normalize_value (fixed for all its epochs),
    /// else 1.
    fn value_scale(&self) -> f32 {
        if self.config.normalize_value {
            (self.return_rms.var[0] + policy::normalizer::EPSILON).sqrt() as f32
        } else {
            1.0
        }
    }

    /// Step 4: epochs of minibatch steps, the gate asked after each.
    fn run_epochs(
        &mut self,
        batch: &Batch,
        orders: &[Vec<usize>],
        gate: &mut dyn EpochGate,
    ) -> UpdateStats {
        let cfg = &self.config;
        let layout = self.layout;
        let total = batch.len();
        let lr = cfg.lr_at(self.iteration);
        let std = self.params[layout.log_std_range()]
            .iter()
            .map(|ls| ls.exp() as f64)
            .sum::<f64>()
            / layout.act_dim as f64;
        let batch_size = if cfg.batchify { cfg.batch_size } else { total };
        let plan = EpochPlan {
            config: cfg,
            layout,
            batch,
            orders,
            batch_size,
            settings: LossSettings {
                clip: cfg.clip_at(self.iteration),
                ent_coeff: cfg.ent_coeff,
                learn_std: cfg.learn_std,
                vf_coef: cfg.vf_coef,
                vf_clip: cfg.clip_vloss.then_some(cfg.vf_clip),
            },
            adam: AdamSettings {
                beta1: self.adam.beta1,
                beta2: self.adam.beta2,
                eps: self.adam.eps,
                t0: self.adam.t,
                lr,
            },
            max_grad: cfg.clip_grad.then_some(cfg.max_grad),
            iteration: self.iteration,
        };
        let joint = cfg.grad_clip == GradClip::Joint;
        let split = layout.value_range().start;
        let (policy_params, value_params) = self.params.split_at_mut(split);
        let (policy_m, value_m) = self.adam.m.split_at_mut(split);
        let (policy_v, value_v) = self.adam.v.split_at_mut(split);
        let policy = Net::new(policy_params, policy_m, policy_v);
        let value = Net::new(value_params, value_m, value_v);
        let (mut stats, steps) = match self.threads {
            Threads::One => plan.one_thread(policy, value, joint, gate),
            Threads::Split => plan.two_threads(policy, value, joint, gate),
            Threads::Data(n) => plan.data_parallel(policy, value, joint, n, gate),
        };
        (stats.figures.lr, stats.figures.std) = (lr, std);
        self.adam.t += steps;
        stats
    }

    /// Step 5: statistics for the next policy, and the next iteration's schedule.
    fn finish(&mut self, rollouts: &[Stream]) {
        if self.config.normalize_obs {
            for r in rollouts {
                let parts: Vec<&[f32]> = r.parts.iter().map(|p| p.obs).collect();
                self.obs_rms.update_parts(&parts);
            }
        }
        self.global_step += rollouts.iter().map(Stream::len).sum::<usize>() as u64;
        self.iteration += 1;
        self.set_scheduled_std();
    }
}

/// V(s) under the value network's parameters `params` of every column of `obs`.
fn values_of(layout: &PolicyLayout, params: &[f32], obs: &DMatrix<f32>) -> Vec<f32> {
    let mut cache = ForwardCache::new(layout.obs_dim, obs.ncols());
    cache.input_mut(obs.ncols()).copy_from(obs);
    layout.value_shape().forward(params, &mut cache);
    cache.output().as_slice().to_vec()
}

/// log π(a|s) under `params` (the `[policy MLP | log_std]` prefix) of the batch's columns
/// `cols`. Each column's value does not depend on which others share the pass (the gemm sums each
/// entry over k in one order), so two threads may each take part of the batch.
fn log_probs_of(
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

/// Where the policy thread's share of the KL pass ends: about half the batch, at a multiple of
/// 64 columns so that the gemm tiles the columns as one pass over the whole batch would.
fn kl_split(total: usize) -> usize {
    total / 2 / 64 * 64
}

/// One squared norm over both networks' gradients (policy's first): a step of either needs both
/// finite.
fn joint_norm(policy: Option<f64>, value: Option<f64>) -> Option<f64> {
    Some(policy? + value?)
}

/// Which side of a [`Meeting`] a thread is.
const POLICY: usize = 0;
const VALUE: usize = 1;

/// Where the two threads of a joint-clipped update swap each minibatch's squared gradient norm.
/// A minibatch is tens of microseconds at 2×64, shorter than waking a sleeping thread, so a
/// thread waits spinning, then yielding. Slots alternate by the step's parity: a thread can be
/// at most one step ahead of the other, so it never overwrites a value not yet read.
#[derive(Default)]
struct Meeting {
    /// [side][step parity]: the norm's bits (NaN: not finite).
    slots: [[std::sync::atomic::AtomicU64; 2]; 2],
    /// The last step each side published.
    steps: [std::sync::atomic::AtomicU64; 2],
    /// A side that left (ended or panicked): the other stops waiting for it.
    gone: [std::sync::atomic::AtomicBool; 2],
}

/// Marks its side of the meeting gone when dropped (also when its thread unwinds).
struct Leave<'a>(&'a Meeting, usize);

impl Drop for Leave<'_> {
    fn drop(&mut self) {
        self.0.gone[self.1].store(true, std::sync::atomic::Ordering::Release);
    }
}

impl Meeting {
    fn leave_on_drop(&self, side: usize) -> Leave<'_> {
        Leave(self, side)
    }

    /// Publishes `side`'s norm of step `k` (1-based) and returns the other side's of the same
    /// step; `Err` when the other side left first.
    fn swap(&self, side: usize, k: u64, sq: Option<f64>) -> Result<Option<f64>, ()> {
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
enum ToValue {
    /// Compute the new log-probs of the columns from [`kl_split`] on with these policy
    /// parameters (the KL pass, shared between the threads).
    KlPass(Arc<Vec<f32>>),
    /// The gate's answer: run the next epoch (true) or stop.
    Go(bool),
}

/// Adam's constants for one update; each thread steps its own slices with step k = t0 + k.
#[derive(Debug, Clone, Copy)]
struct AdamSettings {
    beta1: f64,
    beta2: f64,
    eps: f64,
    t0: u64,
    lr: f64,
}

impl AdamSettings {
    fn step(&self, k: u64, params: &mut [f32], grad: &[f32], m: &mut [f32], v: &mut [f32]) {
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

fn is_permutation(order: &[usize], n: usize) -> bool {
    let mut seen = vec![false; n];
    order.len() == n
        && order
            .iter()
            .all(|&i| i < n && !std::mem::replace(&mut seen[i], true))
}

fn shuffle(order: &mut [usize], rng: &mut Pcg64) {
    for i in (1..order.len()).rev() {
        let j = rng.random_range(0..=i);
        order.swap(i, j);
    }
}

/// The policy's minibatch of columns `idx`, advantages normalized within it when `normalize`
/// (no returns or values: the value network's half gathers those).
/// Minibatch `idx` of the batch, its advantages normalized with `normalize`'s std (SB3 leaves a
/// minibatch of one sample as it is, where the sample std is undefined).
fn gather(
    idx: &[usize],
    batch: &Batch,
    targets: &Targets,
    normalize: Option<AdvantageStd>,
) -> Minibatch {
    let (obs, actions) = (&batch.obs, &batch.actions);
    let b = idx.len();
    let (obs_dim, act_dim) = (obs.nrows(), actions.nrows());
    let mut mb_obs = DMatrix::zeros(obs_dim, b);
    let mut mb_act = DMatrix::zeros(act_dim, b);
    for (k, &i) in idx.iter().enumerate() {
        mb_obs.column_mut(k).copy_from(&obs.column(i));
        mb_act.column_mut(k).copy_from(&actions.column(i));
    }
    let mut adv: Vec<f32> = idx.iter().map(|&i| targets.advantages[i]).collect();
    let divisor = match normalize {
        Some(AdvantageStd::Population) => Some(b as f64),
        Some(AdvantageStd::Sample) if b > 1 => Some(b as f64 - 1.0),
        _ => None,
    };
    if let Some(divisor) = divisor {
        let mean = adv.iter().map(|&a| a as f64).sum::<f64>() / b as f64;
        let var = adv.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / divisor;
        let std = var.sqrt();
        adv.iter_mut()
            .for_each(|a| *a = ((*a as f64 - mean) / (std + 1e-8)) as f32);
    }
    Minibatch {
        obs: mb_obs,
        actions: mb_act,
        old_log_probs: idx.iter().map(|&i| batch.old_log_probs[i]).collect(),
        weights: idx.iter().map(|&i| batch.weights[i]).collect(),
        advantages: adv,
        returns: Vec::new(),
        old_values: Vec::new(),
    }
}

/// The value network's minibatch: observations, returns and old values of columns `idx`.
fn gather_value(
    idx: &[usize],
    batch: &Batch,
    targets: &Targets,
) -> (DMatrix<f32>, Vec<f32>, Vec<f32>) {
    let mut mb_obs = DMatrix::zeros(batch.obs.nrows(), idx.len());
    for (k, &i) in idx.iter().enumerate() {
        mb_obs.column_mut(k).copy_from(&batch.obs.column(i));
    }
    let (returns, old_values) = value_targets(idx, targets);
    (mb_obs, returns, old_values)
}

/// The returns and the values they were estimated with (value clipping's reference) of
/// columns `idx`.
fn value_targets(idx: &[usize], targets: &Targets) -> (Vec<f32>, Vec<f32>) {
    (
        idx.iter().map(|&i| targets.returns[i]).collect(),
        idx.iter().map(|&i| targets.values[i]).collect(),
    )
}

/// One update's batch (steps 1–3), every sample a column or an entry.
struct Batch {
    obs: DMatrix<f32>,
    actions: DMatrix<f32>,
    old_log_probs: Vec<f32>,
    weights: Vec<f32>,
    /// The bootstrap states of every stream: its truncated steps' final observations, then the
    /// observation after its last step.
    boot: DMatrix<f32>,
    /// What the advantages of each stream are estimated from, in the batch's order.
    streams: Vec<ScaledStream>,
    /// The advantages the epochs train on (shared with the value network's thread).
    targets: Arc<Targets>,
}

/// One stream's rewards, scaled, and its episode boundaries.
struct ScaledStream {
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    /// Its truncated steps: bootstrap states before the one after the cut.
    n_trunc: usize,
}

/// Advantages, returns = A + V, and the values V they were estimated with (value clipping's
/// reference), one per sample. With normalize_value, V is `scale` × the network's output:
/// `returns` and `values` are in the network's units (divided by `scale`), the advantages in the
/// rewards'.
struct Targets {
    advantages: Vec<f32>,
    returns: Vec<f32>,
    values: Vec<f32>,
    /// See [`Learner::value_scale`]: fixed for the update, so re-estimates reuse it.
    scale: f32,
}

impl Targets {
    /// Step 3: the value network (`value_params`) values every state (`obs`) and bootstrap state
    /// (`boot`) of the streams, then advantages are estimated stream by stream.
    fn estimate(
        cfg: &PpoConfig,
        layout: &PolicyLayout,
        value_params: &[f32],
        (obs, boot, scale): (&DMatrix<f32>, &DMatrix<f32>, f32),
        streams: &[ScaledStream],
    ) -> Targets {
        let net_values = values_of(layout, value_params, obs);
        let values: Vec<f32> = net_values.iter().map(|v| v * scale).collect();
        let boot_values: Vec<f32> = values_of(layout, value_params, boot)
            .iter()
            .map(|v| v * scale)
            .collect();
        let mut advantages = Vec::with_capacity(values.len());
        let (mut offset, mut boot_offset) = (0, 0);
        for s in streams {
            let n = s.rewards.len();
            let v = &values[offset..offset + n];
            let (next_values, continues) = advantage::bootstrap(
                &s.terminated,
                &s.truncated,
                v,
                &boot_values[boot_offset..boot_offset + s.n_trunc],
                boot_values[boot_offset + s.n_trunc],
            );
            advantages.extend(match cfg.advantage_calc {
                AdvantageCalc::Gae => advantage::gae(
                    &s.rewards,
                    v,
                    &next_values,
                    &continues,
                    cfg.gamma,
                    cfg.gae_lambda,
                ),
                AdvantageCalc::Classic => {
                    advantage::classic(&s.rewards, v, &next_values, &continues, cfg.gamma)
                }
            });
            offset += n;
            boot_offset += s.n_trunc + 1;
        }
        let returns = advantages
            .iter()
            .zip(&values)
            .map(|(a, v)| (a + v) / scale)
            .collect();
        Targets {
            advantages,
            returns,
            values: net_values,
            scale,
        }
    }

    /// The returns in the rewards' units.
    fn raw_returns(&self) -> Vec<f32> {
        let values = self.values.iter().map(|v| v * self.scale);
        self.advantages
            .iter()
            .zip(values)
            .map(|(a, v)| a + v)
            .collect()
    }
}

impl Batch {
    fn len(&self) -> usize {
        self.old_log_probs.len()
    }
}

/// One network's parameters, Adam moments and gradient in an update.
struct Net<'a> {
    params: &'a mut [f32],
    m: &'a mut [f32],
    v: &'a mut [f32],
    grad: Vec<f32>,
}

impl<'a> Net<'a> {
    fn new(params: &'a mut [f32], m: &'a mut [f32], v: &'a mut [f32]) -> Net<'a> {
        let grad = vec![0.0; params.len()];
        Net { params, m, v, grad }
    }

    /// The squared L2 norm of the gradient just computed (0 unless `norm`), or `None` when the
    /// loss or the gradient is not finite: that minibatch step is skipped.
    fn checked(&self, loss: f64, norm: bool) -> Option<f64> {
        if !loss.is_finite() {
            return None;
        }
        checked_part(&self.grad, norm)
    }

    /// Scales the gradient to an L2 norm of at most `max` given its squared norm (PyTorch's
    /// clip_grad_norm_), then takes Adam's step k.
    fn apply(&mut self, adam: &AdamSettings, k: u64, max: Option<f64>, sq_norm: f64) {
        scale_grad(&mut self.grad, clip_scale(max, sq_norm));
        adam.step(k, self.params, &self.grad, self.m, self.v);
    }
}

/// The squared L2 norm of a gradient (or a part of one), [`squared_norm`] (0 unless `norm`), or
/// `None` when an entry is not finite.
fn checked_part(grad: &[f32], norm: bool) -> Option<f64> {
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
const NORM_LANES: usize = 32;

policy::simd_or_baseline! {
    /// Σ g² in f64, entry i summed into lane i mod [`NORM_LANES`], the lanes then added in
    /// halves (lane j with lane j + half): a fixed order whatever the CPU, so the same bits, and
    /// no chain one entry long (a single chain was latency-bound: 9% of a 2×256 update). Its last
    /// bits differ from one chain's, but the clipping factor it gives is cast to f32, which
    /// all but always absorbs them (docs/PERFORMANCE.md, "The norm in lanes").
    fn squared_norm(grad: &[f32]) -> f64 {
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
fn clip_scale(max: Option<f64>, sq_norm: f64) -> Option<f32> {
    let coef = max? / (sq_norm.sqrt() + 1e-6);
    (coef < 1.0).then_some(coef as f32)
}

fn scale_grad(grad: &mut [f32], scale: Option<f32>) {
    if let Some(c) = scale {
        grad.iter_mut().for_each(|g| *g *= c);
    }
}

/// What every epoch of one update shares.
struct EpochPlan<'a> {
    config: &'a PpoConfig,
    layout: PolicyLayout,
    batch: &'a Batch,
    orders: &'a [Vec<usize>],
    batch_size: usize,
    settings: LossSettings,
    adam: AdamSettings,
    max_grad: Option<f64>,
    iteration: u64,
}

/// Sums over one epoch's minibatch steps.
#[derive(Default)]
struct EpochSums {
    policy: f64,
    entropy: f64,
    value: f64,
    policy_steps: usize,
    value_steps: usize,
}

impl EpochPlan<'_> {
    /// The policy's loss and gradient (into `net.grad`) on minibatch `idx`: (loss, entropy).
    fn policy_step(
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
    fn value_step(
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
    fn end_epoch(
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
    fn reestimate(&self, value_params: &[f32]) -> Targets {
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
    fn log_probs(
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
    fn step_both(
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
    fn steps_to_take(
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

    /// Both networks in one thread, minibatch by minibatch; with `joint` their gradients are
    /// clipped by one norm over both (CleanRL), else each by its own. Returns the figures and the
    /// minibatch steps taken.
    fn one_thread(
        &self,
        mut policy: Net,
        mut value: Net,
        joint: bool,
        gate: &mut dyn EpochGate,
    ) -> (UpdateStats, u64) {
        let obs_dim = self.layout.obs_dim;
        // The KL pass over the whole batch has a cache of its own: one cache alternating
        // between a minibatch's width and the batch's would be reallocated twice an epoch.
        let (mut policy_cache, mut value_cache, mut kl_cache) = (
            ForwardCache::new(obs_dim, 0),
            ForwardCache::new(obs_dim, 0),
            ForwardCache::new(obs_dim, 0),
        );
        let mut stats = UpdateStats::default();
        let mut k = 0u64;
        let mut targets = self.batch.targets.clone();
        for (e, ord) in self.orders.iter().enumerate() {
            if e > 0 && self.config.recompute_advantages {
                targets = Arc::new(self.reestimate(value.params));
            }
            let mut sums = EpochSums::default();
            for idx in ord.chunks(self.batch_size) {
                k += 1;
                let (loss, entropy) =
                    self.policy_step(&mut policy, idx, &targets, &mut policy_cache);
                let value_loss = self.value_step(&mut value, idx, &targets, &mut value_cache);
                let losses = (loss, entropy, value_loss);
                let step = (k, joint);
                self.step_both(
                    (&mut policy, &mut value),
                    losses,
                    step,
                    &mut sums,
                    &mut stats,
                );
            }
            stats.figures.value_loss = sums.value / sums.value_steps.max(1) as f64;
            let total = self.batch.len();
            let log_probs = self.log_probs(policy.params, 0..total, &mut kl_cache);
            let go = self.end_epoch(e + 1, &sums, &log_probs, &mut stats, gate);
            if !go {
                break;
            }
        }
        (stats, k)
    }

    /// Two cores: the networks share no parameters, so the value network trains on a second
    /// thread over the same minibatches, one epoch at a time behind the gate; after each epoch
    /// the two threads share the KL pass over the batch, which keeps them equally busy. Clipped
    /// apart, the threads meet only then; with `joint` clipping they also swap their gradients'
    /// squared norms at every minibatch ([`Meeting`]). The result is what
    /// [`EpochPlan::one_thread`] computes, bit for bit.
    fn two_threads(
        &self,
        mut policy: Net,
        mut value: Net,
        joint: bool,
        gate: &mut dyn EpochGate,
    ) -> (UpdateStats, u64) {
        let meeting = Meeting::default();
        let meeting = &meeting;
        let obs_dim = self.layout.obs_dim;
        let norm = self.max_grad.is_some();
        let total = self.batch.len();
        let split = kl_split(total);
        let recompute = self.config.recompute_advantages;
        let (to_value, value_inbox) = std::sync::mpsc::channel::<ToValue>();
        let (to_policy, policy_inbox) = std::sync::mpsc::channel::<Vec<f32>>();
        let (targets_out, targets_in) = std::sync::mpsc::channel::<Arc<Targets>>();
        std::thread::scope(|s| {
            let value_thread = s.spawn(move || {
                let (mut cache, mut kl_cache) =
                    (ForwardCache::new(obs_dim, 0), ForwardCache::new(obs_dim, 0));
                let (mut k, mut last_loss, mut skipped) = (0u64, 0.0, 0u32);
                let mut targets = self.batch.targets.clone();
                let _gone = meeting.leave_on_drop(VALUE);
                for ord in self.orders {
                    let mut sums = EpochSums::default();
                    for idx in ord.chunks(self.batch_size) {
                        k += 1;
                        let loss = self.value_step(&mut value, idx, &targets, &mut cache);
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
                        value.apply(&self.adam, k, self.max_grad, sq);
                        sums.value += loss;
                        sums.value_steps += 1;
                    }
                    last_loss = sums.value / sums.value_steps.max(1) as f64;
                    // The policy thread's message after the same epoch: our share of the KL pass,
                    // then whether to go on. A closed channel means it is gone: stop.
                    let Ok(ToValue::KlPass(params)) = value_inbox.recv() else {
                        break;
                    };
                    let _ = to_policy.send(self.log_probs(&params, split..total, &mut kl_cache));
                    if !matches!(value_inbox.recv(), Ok(ToValue::Go(true))) {
                        break;
                    }
                    // The value network is where the next epoch's estimate comes from.
                    if recompute {
                        targets = Arc::new(self.reestimate(value.params));
                        let _ = targets_out.send(targets.clone());
                    }
                }
                (last_loss, skipped)
            });
            let _gone = meeting.leave_on_drop(POLICY);
            let (mut cache, mut kl_cache) =
                (ForwardCache::new(obs_dim, 0), ForwardCache::new(obs_dim, 0));
            let mut stats = UpdateStats::default();
            let mut k = 0u64;
            let mut targets = self.batch.targets.clone();
            for (e, ord) in self.orders.iter().enumerate() {
                if e > 0 && recompute {
                    // A closed channel: the value thread is gone; its panic surfaces at the join.
                    let Ok(next) = targets_in.recv() else { break };
                    targets = next;
                }
                let mut sums = EpochSums::default();
                for idx in ord.chunks(self.batch_size) {
                    k += 1;
                    let (loss, entropy) = self.policy_step(&mut policy, idx, &targets, &mut cache);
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
                    policy.apply(&self.adam, k, self.max_grad, sq);
                    sums.policy += loss;
                    sums.entropy += entropy;
                    sums.policy_steps += 1;
                }
                let shared = Arc::new(policy.params.to_vec());
                let _ = to_value.send(ToValue::KlPass(shared));
                let mut log_probs = self.log_probs(policy.params, 0..split, &mut kl_cache);
                match policy_inbox.recv() {
                    Ok(rest) => log_probs.extend(rest),
                    // The value thread is gone (its panic surfaces at the join): do its share.
                    Err(_) => {
                        log_probs.extend(self.log_probs(policy.params, split..total, &mut kl_cache))
                    }
                }
                let go = self.end_epoch(e + 1, &sums, &log_probs, &mut stats, gate);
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
