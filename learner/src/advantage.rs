//! Advantage estimation over one environment's contiguous steps.
//!
//! Each step t carries `next_values[t]`, the value of the state after it: 0 when the step
//! terminated (no bootstrap), V(final observation) when the time limit truncated it, V(obs[t+1])
//! inside an episode, V(next_obs) at the rollout's cut. `continues[t]` is false where the
//! recursion must not look past t: at terminations, truncations and the cut.

/// Generalized Advantage Estimation: δ_t = r_t + γ·next_value_t − V_t,
/// A_t = δ_t + γλ·continues_t·A_{t+1}.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    continues: &[bool],
    gamma: f64,
    lambda: f64,
) -> Vec<f32> {
    let n = rewards.len();
    let mut advantages = vec![0.0f32; n];
    let mut next_advantage = 0.0f64;
    for t in (0..n).rev() {
        let delta = rewards[t] as f64 + gamma * next_values[t] as f64 - values[t] as f64;
        let carry = if continues[t] {
            gamma * lambda * next_advantage
        } else {
            0.0
        };
        next_advantage = delta + carry;
        advantages[t] = next_advantage as f32;
    }
    advantages
}

/// Classic advantages: discounted rewards-to-go G_t = r_t + γ·(continues_t ? G_{t+1} :
/// next_value_t), minus V_t. Equal to GAE with λ = 1.
pub fn classic(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    continues: &[bool],
    gamma: f64,
) -> Vec<f32> {
    let n = rewards.len();
    let mut advantages = vec![0.0f32; n];
    let mut next_return = 0.0f64;
    for t in (0..n).rev() {
        let tail = if continues[t] {
            next_return
        } else {
            next_values[t] as f64
        };
        next_return = rewards[t] as f64 + gamma * tail;
        advantages[t] = (next_return - values[t] as f64) as f32;
    }
    advantages
}
