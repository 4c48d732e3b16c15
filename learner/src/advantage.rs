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

/// `next_values` and `continues` of one stream's steps (see the module doc). `values[t]` is V of
/// the state before step t, `final_values` V of the final observation of each truncated step in
/// order, `cut_value` V of the observation after the last step.
pub fn bootstrap(
    terminated: &[bool],
    truncated: &[bool],
    values: &[f32],
    final_values: &[f32],
    cut_value: f32,
) -> (Vec<f32>, Vec<bool>) {
    let n = values.len();
    let mut next_values = vec![0.0f32; n];
    let mut continues = vec![false; n];
    let mut truncations = final_values.iter();
    for t in 0..n {
        if truncated[t] {
            let final_value = *truncations
                .next()
                .expect("a final observation per truncated step");
            // A step that both terminated and hit the time limit is terminal: no bootstrap.
            next_values[t] = if terminated[t] { 0.0 } else { final_value };
        } else if terminated[t] {
            next_values[t] = 0.0;
        } else if t + 1 < n {
            next_values[t] = values[t + 1];
            continues[t] = true;
        } else {
            next_values[t] = cut_value;
        }
    }
    (next_values, continues)
}
