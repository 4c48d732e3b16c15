//! The PPO update, top to bottom: normalize observations with the snapshot the rollouts were
//! collected with, scale rewards, value the states, estimate advantages, then run
//! `n_updates_per_iteration` epochs of the clipped surrogate with Adam, asking an [`EpochGate`]
//! after each epoch whether to go on.
//!
//! - [`loss`]: the clipped surrogate, the value loss and their gradients on a minibatch;
//! - [`batch`]: the rollouts' columns, their targets and the minibatches gathered from them;
//! - [`learner`]: the learner's state and the update, top to bottom;
//! - [`epoch`]: the epochs, behind one seam with a plan per way of using threads;
//! - [`gate`]: the KL early-stop's question after each epoch.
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

mod batch;
mod epoch;
mod gate;
mod learner;
mod loss;

pub use batch::Behaviour;
pub use epoch::threads::Threads;
pub use gate::{EpochGate, EpochReport, KlLimit};
pub use learner::Learner;
pub use loss::{Loss, LossSettings, Minibatch, Scratch, approx_kl, loss_and_grad};
pub use protocol::wire::UpdateStats;
