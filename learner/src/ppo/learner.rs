//! The learner: its whole state (parameters, Adam, statistics, RNG) and one update, top to
//! bottom: normalize, scale rewards, value, estimate advantages, run the epochs, update the
//! statistics.

use std::sync::Arc;

use nalgebra::DMatrix;
use policy::layout::{PolicyLayout, WeightInit};
use policy::mlp::ForwardCache;
use policy::normalizer::{ObsStats, RunningMeanStd};
use policy::rollout::{AsStream, Stream};
use policy::snapshot::PolicySnapshot;
use protocol::config::{
    GradClip, LagObjective, LrSchedule, PpoConfig, RewardNormOrder, RewardNormReset,
};
use protocol::wire::UpdateStats;
use rand::SeedableRng;
use rand_pcg::Pcg64;

use super::batch::{Batch, Behaviour, ScaledStream, Targets, is_permutation, shuffle};
use super::epoch::plan::{AdamSettings, EpochPlan, Net};
use super::epoch::threads::Threads;
use super::gate::EpochGate;
use super::loss::{LossSettings, log_probs_of};
use crate::adam::Adam;
use crate::reward_scale::RewardScaler;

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
    /// The coming iteration's learning rate under lr_schedule = "adaptive" (it starts at lr);
    /// the linear schedule's comes from the iteration alone.
    pub adaptive_lr: f64,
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
            adaptive_lr: config.lr,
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

    /// The coming iteration's learning rate.
    pub fn lr(&self) -> f64 {
        match self.config.lr_schedule {
            LrSchedule::Linear => self.config.lr_at(self.iteration),
            LrSchedule::Adaptive => self.adaptive_lr,
        }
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
        if self.config.lr_schedule == LrSchedule::Adaptive {
            self.adaptive_lr = self
                .config
                .adapt_lr(self.adaptive_lr, stats.figures.approx_kl);
        }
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
        let lr = self.lr();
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
        let strategy = self.threads.strategy();
        let (mut stats, steps) = strategy.run(&plan, policy, value, joint, gate);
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
                self.obs_rms.cap_count(self.config.obs_norm_window);
            }
        }
        self.global_step += rollouts.iter().map(Stream::len).sum::<usize>() as u64;
        self.iteration += 1;
        self.set_scheduled_std();
    }
}
