//! Reward scaling: divide each reward by the running std of the discounted return of its
//! environment stream, clipped to ±10. The accumulator starts over where the caller says: at every
//! episode end (SB3's VecNormalize) or at terminations only (Gymnasium's NormalizeReward); see
//! `reward_norm_reset`.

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

    /// The scaled reward of the next step of `stream`; `reset`: its accumulator starts over
    /// after this step.
    pub fn scale(&mut self, stream: u32, reward: f32, reset: bool) -> f32 {
        let ret = self.returns.entry(stream).or_insert(0.0);
        *ret = *ret * self.gamma + reward as f64;
        let current = *ret;
        if reset {
            *ret = 0.0;
        }
        self.return_rms.update_scalar(current);
        let scaled = reward as f64 / (self.return_rms.var[0] + EPSILON).sqrt();
        (scaled as f32).clamp(-REWARD_CLIP, REWARD_CLIP)
    }

    /// `stream` starts a new episode of its own (a new actor process took it over, or the run
    /// was resumed): what it accumulated belongs to an episode that is gone.
    pub fn reset_stream(&mut self, stream: u32) {
        self.returns.remove(&stream);
    }

    /// Every stream starts over (a resumed run's actors are new processes).
    pub fn reset_streams(&mut self) {
        self.returns.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::RewardScaler;

    /// The accumulator after each step of rewards 1, 1, 1, 1 with γ = 0.5 and `resets`.
    fn accumulated(resets: [bool; 4]) -> Vec<f64> {
        let mut s = RewardScaler::new(0.5);
        resets
            .iter()
            .map(|&reset| {
                s.scale(0, 1.0, reset);
                s.returns[&0]
            })
            .collect()
    }

    #[test]
    fn the_accumulator_starts_over_where_the_caller_says() {
        // A truncation at step 1: "episode" resets there, "termination" runs on.
        assert_eq!(
            accumulated([false, true, false, false]),
            vec![1.0, 0.0, 1.0, 1.5]
        );
        assert_eq!(accumulated([false; 4]), vec![1.0, 1.5, 1.75, 1.875]);
        let mut s = RewardScaler::new(0.5);
        s.scale(3, 1.0, false);
        s.scale(4, 1.0, false);
        s.reset_stream(3);
        s.scale(3, 1.0, false);
        s.scale(4, 1.0, false);
        assert_eq!((s.returns[&3], s.returns[&4]), (1.0, 1.5));
    }
}
