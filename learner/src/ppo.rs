//! The PPO update, top to bottom: normalize observations with the snapshot the rollouts were
//! collected with, scale rewards, value the states, estimate advantages, then run
//! `n_updates_per_iteration` epochs of the clipped surrogate with Adam, asking an [`EpochGate`]
//! after each epoch whether to go on.
//!
//! Choices where implementations differ (all documented in README):
//! - advantages are normalized per minibatch (mean 0, population std 1; with batchify = false the
//!   minibatch is the whole rollout);
//! - value loss is ½·mean((V − return)²), no value clipping; the two networks share no parameters,
//!   so it only moves the value network;
//! - gradients are clipped by global L2 norm per network (policy incl. log_std, and value), as two
//!   separate optimizers would;
//! - approximate KL and clip fraction are measured over the whole rollout after each epoch with
//!   the (r − 1) − ln r estimator;
//! - a rollout is normalized with the statistics its actor used ([`Learner::update_with`] takes
//!   them per rollout; the distributed learner keeps those of each version it published), and the
//!   statistics are updated with the raw observations after the update.

use nalgebra::DMatrix;
use policy::layout::PolicyLayout;
use policy::mlp::ForwardCache;
use policy::normalizer::{ObsStats, RunningMeanStd};
use policy::rollout::Rollout;
use policy::snapshot::PolicySnapshot;
use policy::{Activation, gaussian};
use protocol::config::{AdvantageCalc, PpoConfig, RewardNormReset};
/// One update's figures; a wire type, as the learner process reports it.
pub use protocol::wire::UpdateStats;
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;

use crate::adam::Adam;
use crate::advantage;
use crate::backward::backward;
use crate::reward_scale::RewardScaler;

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

impl EpochGate for KlLimit {
    fn keep_going(&mut self, report: &EpochReport) -> bool {
        report.approx_kl <= self.0
    }
}

/// A minibatch, ready for [`loss_and_grad`]: normalized observations and actions as columns.
#[derive(Debug, Clone)]
pub struct Minibatch {
    pub obs: DMatrix<f32>,
    pub actions: DMatrix<f32>,
    pub old_log_probs: Vec<f32>,
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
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
        &mb.obs,
        &mb.returns,
        &mut scratch.value,
        value_grad,
    );
    Loss {
        policy,
        value,
        entropy,
        total: policy + value - settings.ent_coeff * entropy,
    }
}

/// Clipped surrogate on r = π(a|s) / π_old(a|s); returns (loss, entropy). `params` and `grad`
/// are the `[policy MLP | log_std]` prefix of the flat vector.
fn policy_loss_and_grad(
    layout: &PolicyLayout,
    params: &[f32],
    mb: &Minibatch,
    settings: LossSettings,
    cache: &mut ForwardCache,
    grad: Option<&mut [f32]>,
) -> (f64, f64) {
    let batch = mb.obs.ncols();
    let n = batch as f32;
    let LossSettings {
        clip,
        ent_coeff,
        learn_std,
    } = settings;
    let (act_dim, clip) = (layout.act_dim, clip as f32);
    let log_std = &params[layout.log_std_range()];
    cache.input_mut(batch).copy_from(&mb.obs);
    let shape = layout.policy_shape();
    shape.forward(&params[layout.policy_range()], cache);
    let mean = cache.output();
    let mut d_mean = DMatrix::<f32>::zeros(act_dim, batch);
    let mut d_log_std = vec![0.0f32; act_dim];
    let inv_std: Vec<f32> = log_std.iter().map(|ls| (-ls).exp()).collect();
    let mut loss = 0.0f64;
    for i in 0..batch {
        let (mu, a) = (mean.column(i), mb.actions.column(i));
        let log_prob = gaussian::log_prob(mu.as_slice(), log_std, a.as_slice());
        let ratio = (log_prob - mb.old_log_probs[i]).exp();
        let adv = mb.advantages[i];
        let unclipped = -adv * ratio;
        let clipped = -adv * ratio.clamp(1.0 - clip, 1.0 + clip);
        loss += unclipped.max(clipped) as f64;
        // d loss_i / d log_prob_i: the clipped branch is flat in r.
        let d_log_prob = if unclipped >= clipped {
            -adv * ratio / n
        } else {
            0.0
        };
        for j in 0..act_dim {
            let z = (a[j] - mu[j]) * inv_std[j];
            d_mean[(j, i)] = d_log_prob * z * inv_std[j];
            d_log_std[j] += d_log_prob * (z * z - 1.0);
        }
    }
    loss /= batch as f64;
    let entropy = gaussian::entropy(log_std) as f64;
    if let Some(grad) = grad {
        backward(
            &shape,
            &params[layout.policy_range()],
            cache,
            d_mean,
            &mut grad[layout.policy_range()],
        );
        for (g, d) in grad[layout.log_std_range()].iter_mut().zip(&d_log_std) {
            // The entropy bonus −c·Σ log_std contributes −c to each.
            *g = if learn_std { d - ent_coeff as f32 } else { 0.0 };
        }
    }
    (loss, entropy)
}

/// ½ · mean squared error of V(obs) to `returns`. `params` and `grad` are the value MLP's part of
/// the flat vector.
fn value_loss_and_grad(
    layout: &PolicyLayout,
    params: &[f32],
    obs: &DMatrix<f32>,
    returns: &[f32],
    cache: &mut ForwardCache,
    grad: Option<&mut [f32]>,
) -> f64 {
    let batch = obs.ncols();
    cache.input_mut(batch).copy_from(obs);
    let shape = layout.value_shape();
    shape.forward(params, cache);
    let values = cache.output();
    let mut d_value = DMatrix::<f32>::zeros(1, batch);
    let mut loss = 0.0f64;
    for i in 0..batch {
        let err = values[(0, i)] - returns[i];
        loss += 0.5 * (err * err) as f64;
        d_value[(0, i)] = err / batch as f32;
    }
    if let Some(grad) = grad {
        backward(&shape, params, cache, d_value, grad);
    }
    loss / batch as f64
}

/// Scales `grad[range]` down to an L2 norm of at most `max_norm` (PyTorch's clip_grad_norm_).
fn clip_norm(grad: &mut [f32], max_norm: f64) {
    let norm = grad
        .iter()
        .map(|&g| (g as f64) * (g as f64))
        .sum::<f64>()
        .sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        grad.iter_mut().for_each(|g| *g *= coef as f32);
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
    pub rng: Pcg64,
    /// Updates done = version of the current policy.
    pub iteration: u64,
    /// Environment steps learned from.
    pub global_step: u64,
}

impl Learner {
    pub fn new(config: &PpoConfig, obs_dim: usize, act_dim: usize) -> Learner {
        let activation = if config.tanh_acts {
            Activation::Tanh
        } else {
            Activation::Relu
        };
        let layout = PolicyLayout {
            obs_dim,
            act_dim,
            activation,
        };
        // A stream of its own, apart from the environments' and actors' seeds.
        let mut rng = Pcg64::seed_from_u64(config.seed ^ 0x006c_6561_726e_6572);
        let params = layout.init(config.std_start, &mut rng);
        let mut learner = Learner {
            config: config.clone(),
            layout,
            adam: Adam::new(params.len()),
            params,
            obs_rms: RunningMeanStd::new(obs_dim),
            reward_scaler: RewardScaler::new(config.gamma),
            rng,
            iteration: 0,
            global_step: 0,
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
    pub fn update(&mut self, rollouts: &[Rollout], gate: &mut dyn EpochGate) -> UpdateStats {
        let current = vec![self.obs_stats(); rollouts.len()];
        self.update_with(rollouts, &current, gate)
    }

    /// [`Learner::update`] of rollouts each collected with its own snapshot's observation
    /// statistics (`obs_stats[i]` for `rollouts[i]`): with max_policy_lag > 0 a stale rollout is
    /// normalized as its actor normalized it.
    pub fn update_with(
        &mut self,
        rollouts: &[Rollout],
        obs_stats: &[ObsStats],
        gate: &mut dyn EpochGate,
    ) -> UpdateStats {
        assert_eq!(
            rollouts.len(),
            obs_stats.len(),
            "one set of statistics per rollout"
        );
        let cfg = self.config.clone();
        let layout = self.layout;
        let (obs_dim, act_dim) = (layout.obs_dim, layout.act_dim);
        let total: usize = rollouts.iter().map(Rollout::len).sum();
        let std = self.params[layout.log_std_range()]
            .iter()
            .map(|ls| ls.exp() as f64)
            .sum::<f64>()
            / act_dim as f64;

        // 1. Normalized observations of every step, and of every bootstrap state.
        let mut obs = DMatrix::<f32>::zeros(obs_dim, total);
        let mut actions = DMatrix::<f32>::zeros(act_dim, total);
        let mut old_log_probs = Vec::with_capacity(total);
        let n_boot: usize = rollouts
            .iter()
            .map(|r| (r.final_obs.len() + r.next_obs.len()) / obs_dim)
            .sum();
        let mut boot = DMatrix::<f32>::zeros(obs_dim, n_boot);
        let (mut offset, mut boot_offset) = (0, 0);
        for (r, stats) in rollouts.iter().zip(obs_stats) {
            let cols = offset * obs_dim..(offset + r.len()) * obs_dim;
            for (out, raw) in obs.as_mut_slice()[cols]
                .chunks_exact_mut(obs_dim)
                .zip(r.obs.chunks_exact(obs_dim))
            {
                stats.normalize(raw, out);
            }
            actions.as_mut_slice()[offset * act_dim..(offset + r.len()) * act_dim]
                .copy_from_slice(&r.actions);
            old_log_probs.extend_from_slice(&r.log_probs);
            let bootstraps = r
                .final_obs
                .chunks_exact(obs_dim)
                .chain(r.next_obs.chunks_exact(obs_dim));
            let n = (r.final_obs.len() + r.next_obs.len()) / obs_dim;
            let cols = boot_offset * obs_dim..(boot_offset + n) * obs_dim;
            for (out, raw) in boot.as_mut_slice()[cols]
                .chunks_exact_mut(obs_dim)
                .zip(bootstraps)
            {
                stats.normalize(raw, out);
            }
            offset += r.len();
            boot_offset += n;
        }

        // 2. Values of all states in two batched passes.
        let values = self.values(&obs);
        let boot_values = self.values(&boot);

        // 3. Rewards scaled per stream, then advantages per stream; returns = A + V.
        let mut advantages = Vec::with_capacity(total);
        let (mut offset, mut boot_offset) = (0, 0);
        for r in rollouts {
            let n = r.len();
            let rewards: Vec<f32> = (0..n)
                .map(|t| {
                    let reset = match cfg.reward_norm_reset {
                        RewardNormReset::Episode => r.terminated[t] || r.truncated[t],
                        RewardNormReset::Termination => r.terminated[t],
                    };
                    if cfg.normalize_reward {
                        self.reward_scaler.scale(r.actor, r.rewards[t], reset)
                    } else {
                        r.rewards[t]
                    }
                })
                .collect();
            let v = &values[offset..offset + n];
            let n_trunc = r.final_obs.len() / obs_dim;
            let (next_values, continues) = advantage::bootstrap(
                &r.terminated,
                &r.truncated,
                v,
                &boot_values[boot_offset..boot_offset + n_trunc],
                boot_values[boot_offset + n_trunc],
            );
            let adv = match cfg.advantage_calc {
                AdvantageCalc::Gae => advantage::gae(
                    &rewards,
                    v,
                    &next_values,
                    &continues,
                    cfg.gamma,
                    cfg.gae_lambda,
                ),
                AdvantageCalc::Classic => {
                    advantage::classic(&rewards, v, &next_values, &continues, cfg.gamma)
                }
            };
            advantages.extend(adv);
            offset += n;
            boot_offset += n_trunc + 1;
        }
        let returns: Vec<f32> = advantages.iter().zip(&values).map(|(a, v)| a + v).collect();

        // 4. Epochs of minibatch steps, the gate asked after each. The networks share no
        // parameters and their gradients are clipped apart, so the value network trains on a
        // second thread over the same minibatches, one epoch at a time behind the gate: the
        // result is what one thread would compute, in about half the time on two cores.
        let lr = cfg.lr_at(self.iteration);
        let batch_size = if cfg.batchify { cfg.batch_size } else { total };
        let epochs = cfg.n_updates_per_iteration;
        let mut order: Vec<usize> = (0..total).collect();
        let orders: Vec<Vec<usize>> = (0..epochs)
            .map(|_| {
                shuffle(&mut order, &mut self.rng);
                order.clone()
            })
            .collect();
        let settings = LossSettings {
            clip: cfg.clip,
            ent_coeff: cfg.ent_coeff,
            learn_std: cfg.learn_std,
        };
        let split = layout.value_range().start;
        let adam = AdamSettings {
            beta1: self.adam.beta1,
            beta2: self.adam.beta2,
            eps: self.adam.eps,
            t0: self.adam.t,
            lr,
        };
        let (policy_params, value_params) = self.params.split_at_mut(split);
        let (policy_m, value_m) = self.adam.m.split_at_mut(split);
        let (policy_v, value_v) = self.adam.v.split_at_mut(split);
        let gate_state = (
            std::sync::Mutex::new(EpochPermit {
                allowed: 1,
                stopped: false,
            }),
            std::sync::Condvar::new(),
        );
        let mut stats = UpdateStats::default();
        (stats.figures.lr, stats.figures.std) = (lr, std);
        let clip_grad = cfg.clip_grad.then_some(cfg.max_grad);
        let (steps, value_stats) = std::thread::scope(|s| {
            let (orders, obs, returns, gate_state) = (&orders, &obs, &returns, &gate_state);
            let value = s.spawn(move || {
                let mut cache = ForwardCache::new(obs_dim, 0);
                let mut grad = vec![0.0f32; value_params.len()];
                let (mut k, mut last_loss, mut skipped) = (0u64, 0.0, 0usize);
                for (e, ord) in orders.iter().enumerate() {
                    if !EpochPermit::wait(gate_state, e + 1) {
                        break;
                    }
                    let (mut sum, mut n) = (0.0, 0usize);
                    for idx in ord.chunks(batch_size) {
                        k += 1;
                        let (mb_obs, mb_returns) = gather_value(idx, obs, returns);
                        let loss = value_loss_and_grad(
                            &layout,
                            value_params,
                            &mb_obs,
                            &mb_returns,
                            &mut cache,
                            Some(&mut grad),
                        );
                        if !loss.is_finite() || !grad.iter().all(|g| g.is_finite()) {
                            skipped += 1;
                            continue;
                        }
                        if let Some(max) = clip_grad {
                            clip_norm(&mut grad, max);
                        }
                        adam.step(k, value_params, &grad, value_m, value_v);
                        sum += loss;
                        n += 1;
                    }
                    last_loss = sum / n.max(1) as f64;
                }
                (last_loss, skipped)
            });
            let mut cache = ForwardCache::new(obs_dim, 0);
            let mut grad = vec![0.0f32; policy_params.len()];
            let mut k = 0u64;
            for (e, ord) in orders.iter().enumerate() {
                let epoch = e + 1;
                let (mut sum_policy, mut sum_entropy, mut n) = (0.0, 0.0, 0usize);
                for idx in ord.chunks(batch_size) {
                    k += 1;
                    let mb = gather(idx, obs, &actions, &old_log_probs, &advantages);
                    let (loss, entropy) = policy_loss_and_grad(
                        &layout,
                        policy_params,
                        &mb,
                        settings,
                        &mut cache,
                        Some(&mut grad),
                    );
                    if !loss.is_finite() || !grad.iter().all(|g| g.is_finite()) {
                        stats.skipped_steps += 1;
                        continue;
                    }
                    if let Some(max) = clip_grad {
                        clip_norm(&mut grad, max);
                    }
                    adam.step(k, policy_params, &grad, policy_m, policy_v);
                    sum_policy += loss;
                    sum_entropy += entropy;
                    n += 1;
                }
                stats.figures.policy_loss = sum_policy / n.max(1) as f64;
                stats.figures.entropy = sum_entropy / n.max(1) as f64;
                stats.figures.epochs_run = epoch as u32;
                let (approx_kl, clip_frac) = kl_and_clip_frac(
                    &layout,
                    policy_params,
                    obs,
                    &actions,
                    &old_log_probs,
                    cfg.clip,
                    &mut cache,
                );
                stats.figures.approx_kl = approx_kl;
                stats.figures.clip_frac = clip_frac;
                let report = EpochReport {
                    iteration: self.iteration,
                    epoch,
                    approx_kl,
                    clip_frac,
                };
                let go = epoch < epochs && gate.keep_going(&report);
                if epoch < epochs && !go {
                    stats.kl_early_stop = true;
                }
                EpochPermit::decide(gate_state, go.then_some(epoch + 1));
                if !go {
                    break;
                }
            }
            (k, value.join().expect("the value network's thread"))
        });
        self.adam.t += steps;
        stats.figures.value_loss = value_stats.0;
        stats.skipped_steps += value_stats.1 as u32;

        // 5. Statistics for the next policy, and the next iteration's schedule.
        if cfg.normalize_obs {
            for r in rollouts {
                self.obs_rms.update(&r.obs);
            }
        }
        self.global_step += total as u64;
        self.iteration += 1;
        self.set_scheduled_std();
        stats
    }

    /// V(s) of every column of `obs`.
    pub fn values(&self, obs: &DMatrix<f32>) -> Vec<f32> {
        let mut cache = ForwardCache::new(self.layout.obs_dim, obs.ncols());
        cache.input_mut(obs.ncols()).copy_from(obs);
        self.layout
            .value_shape()
            .forward(&self.params[self.layout.value_range()], &mut cache);
        cache.output().as_slice().to_vec()
    }
}

/// Approximate KL(π_old ‖ π) by the (r − 1) − ln r estimator and the fraction of ratios outside
/// the clip range, over all samples; `params` is the `[policy MLP | log_std]` prefix.
fn kl_and_clip_frac(
    layout: &PolicyLayout,
    params: &[f32],
    obs: &DMatrix<f32>,
    actions: &DMatrix<f32>,
    old_log_probs: &[f32],
    clip: f64,
    cache: &mut ForwardCache,
) -> (f64, f64) {
    let n = obs.ncols();
    cache.input_mut(n).copy_from(obs);
    layout
        .policy_shape()
        .forward(&params[layout.policy_range()], cache);
    let mean = cache.output();
    let log_std = &params[layout.log_std_range()];
    let new: Vec<f32> = (0..n)
        .map(|i| {
            gaussian::log_prob(
                mean.column(i).as_slice(),
                log_std,
                actions.column(i).as_slice(),
            )
        })
        .collect();
    approx_kl(old_log_probs, &new, clip)
}

/// Which epochs the value network's thread may run: the policy side grants epoch e + 1 after
/// the gate passed epoch e.
struct EpochPermit {
    allowed: usize,
    stopped: bool,
}

impl EpochPermit {
    /// Blocks until `epoch` is allowed (true) or the epochs stopped (false).
    fn wait(state: &(std::sync::Mutex<EpochPermit>, std::sync::Condvar), epoch: usize) -> bool {
        let mut p = state.0.lock().unwrap_or_else(|e| e.into_inner());
        while p.allowed < epoch && !p.stopped {
            p = state.1.wait(p).unwrap_or_else(|e| e.into_inner());
        }
        p.allowed >= epoch
    }

    /// Grants `next` (or stops, with `None`).
    fn decide(state: &(std::sync::Mutex<EpochPermit>, std::sync::Condvar), next: Option<usize>) {
        let mut p = state.0.lock().unwrap_or_else(|e| e.into_inner());
        match next {
            Some(e) => p.allowed = e,
            None => p.stopped = true,
        }
        state.1.notify_all();
    }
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

fn shuffle(order: &mut [usize], rng: &mut Pcg64) {
    for i in (1..order.len()).rev() {
        let j = rng.random_range(0..=i);
        order.swap(i, j);
    }
}

/// The policy's minibatch of columns `idx`, advantages normalized within it (no returns).
fn gather(
    idx: &[usize],
    obs: &DMatrix<f32>,
    actions: &DMatrix<f32>,
    old_log_probs: &[f32],
    advantages: &[f32],
) -> Minibatch {
    let b = idx.len();
    let (obs_dim, act_dim) = (obs.nrows(), actions.nrows());
    let mut mb_obs = DMatrix::zeros(obs_dim, b);
    let mut mb_act = DMatrix::zeros(act_dim, b);
    for (k, &i) in idx.iter().enumerate() {
        mb_obs.column_mut(k).copy_from(&obs.column(i));
        mb_act.column_mut(k).copy_from(&actions.column(i));
    }
    let adv: Vec<f32> = idx.iter().map(|&i| advantages[i]).collect();
    let mean = adv.iter().map(|&a| a as f64).sum::<f64>() / b as f64;
    let var = adv.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / b as f64;
    let std = var.sqrt();
    Minibatch {
        obs: mb_obs,
        actions: mb_act,
        old_log_probs: idx.iter().map(|&i| old_log_probs[i]).collect(),
        advantages: adv
            .iter()
            .map(|&a| ((a as f64 - mean) / (std + 1e-8)) as f32)
            .collect(),
        returns: Vec::new(),
    }
}

/// The value network's minibatch: observations and returns of columns `idx`.
fn gather_value(idx: &[usize], obs: &DMatrix<f32>, returns: &[f32]) -> (DMatrix<f32>, Vec<f32>) {
    let mut mb_obs = DMatrix::zeros(obs.nrows(), idx.len());
    for (k, &i) in idx.iter().enumerate() {
        mb_obs.column_mut(k).copy_from(&obs.column(i));
    }
    (mb_obs, idx.iter().map(|&i| returns[i]).collect())
}
