//! Reward scaling: divide each reward by the running std of the discounted return of its
//! environment stream (Gymnasium's NormalizeReward), clipped to ±10.

use std::collections::BTreeMap;

use policy::normalizer::{EPSILON, RunningMeanStd};

pub const REWARD_CLIP: f32 = 10.0;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardScaler {
    pub gamma: f64,
    /// Statistics of the discounted return over all streams.
    pub return_rms: RunningMeanStd,
    /// Each stream's running discounted return, carried across rollouts.
    pub returns: BTreeMap<u32, f64>,
}

impl RewardScaler {
    pub fn new(gamma: f64) -> RewardScaler {
        RewardScaler {
            gamma,
            return_rms: RunningMeanStd::new(1),
            returns: BTreeMap::new(),
        }
    }

    /// The scaled reward of the next step of `stream`; `done` ends its episode after this step.
    pub fn scale(&mut self, stream: u32, reward: f32, done: bool) -> f32 {
        let ret = self.returns.entry(stream).or_insert(0.0);
        *ret = *ret * self.gamma + reward as f64;
        let current = *ret;
        if done {
            *ret = 0.0;
        }
        self.return_rms.update_scalar(current);
        let scaled = reward as f64 / (self.return_rms.var[0] + EPSILON).sqrt();
        (scaled as f32).clamp(-REWARD_CLIP, REWARD_CLIP)
    }
}
