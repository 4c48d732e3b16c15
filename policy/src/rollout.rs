//! A contiguous stretch of one environment's experience, as the actor hands it to the learner.

/// Steps t = 0..len() of one environment, all taken with the policy of `policy_version`.
/// Observations are raw (unnormalized); the learner normalizes them with that snapshot's stats.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Rollout {
    /// Which environment stream this continues (the actor index).
    pub actor: u32,
    pub policy_version: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Observation before each step, len × obs_dim.
    pub obs: Vec<f32>,
    /// The sampled (unclipped) action of each step, len × act_dim.
    pub actions: Vec<f32>,
    /// Behaviour log-probability of each action.
    pub log_probs: Vec<f32>,
    /// The environment's reward of each step (unscaled).
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// The final observation of each truncated step, in step order (for bootstrapping).
    pub final_obs: Vec<f32>,
    /// The observation after the last step (bootstrap of the cut).
    pub next_obs: Vec<f32>,
    /// Return and length of each episode that finished inside this stretch.
    pub episode_returns: Vec<f64>,
    pub episode_lengths: Vec<u32>,
}

impl Rollout {
    pub fn new(actor: u32, policy_version: u64, obs_dim: usize, act_dim: usize) -> Rollout {
        Rollout {
            actor,
            policy_version,
            obs_dim,
            act_dim,
            ..Rollout::default()
        }
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}
