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

    /// Appends `next`, which must continue this stretch (same environment, starting where this
    /// one's next_obs left off).
    pub fn append(&mut self, next: &Rollout) {
        self.obs.extend_from_slice(&next.obs);
        self.actions.extend_from_slice(&next.actions);
        self.log_probs.extend_from_slice(&next.log_probs);
        self.rewards.extend_from_slice(&next.rewards);
        self.terminated.extend_from_slice(&next.terminated);
        self.truncated.extend_from_slice(&next.truncated);
        self.final_obs.extend_from_slice(&next.final_obs);
        self.next_obs.clone_from(&next.next_obs);
        self.episode_returns
            .extend_from_slice(&next.episode_returns);
        self.episode_lengths
            .extend_from_slice(&next.episode_lengths);
        self.policy_version = self.policy_version.min(next.policy_version);
    }
}
