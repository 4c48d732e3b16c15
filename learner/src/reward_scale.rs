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

    /// The scaled rewards of several streams' steps taken in lockstep: step t of every stream
    /// together, their returns joining the statistics as one batch before any of them is scaled
    /// (VecNormalize stepping its environments). `streams[i]` = (stream, rewards, resets); a
    /// shorter stream drops out when its steps run out.
    pub fn scale_lockstep(&mut self, streams: &[(u32, &[f32], &[bool])]) -> Vec<Vec<f32>> {
        let longest = streams.iter().map(|(_, r, _)| r.len()).max().unwrap_or(0);
        let mut scaled: Vec<Vec<f32>> = streams
            .iter()
            .map(|(_, r, _)| Vec::with_capacity(r.len()))
            .collect();
        let mut batch = Vec::with_capacity(streams.len());
        for t in 0..longest {
            batch.clear();
            for &(stream, rewards, _) in streams.iter().filter(|(_, r, _)| t < r.len()) {
                let ret = self.returns.entry(stream).or_insert(0.0);
                *ret = *ret * self.gamma + rewards[t] as f64;
                batch.push(*ret);
            }
            self.return_rms.update_scalars(&batch);
            let std = (self.return_rms.var[0] + EPSILON).sqrt();
            for (&(stream, rewards, resets), out) in streams.iter().zip(&mut scaled) {
                if t >= rewards.len() {
                    continue;
                }
                out.push(((rewards[t] as f64 / std) as f32).clamp(-REWARD_CLIP, REWARD_CLIP));
                if resets[t] {
                    self.returns.insert(stream, 0.0);
                }
            }
        }
        scaled
    }

    /// `stream` starts a new episode of its own (a new actor process took it over, or the run
    /// was resumed): what it accumulated belongs to an episode that is gone.
    pub fn reset_stream(&mut self, stream: u32) {
        self.returns.remove(&stream);
    }

    /// Every stream starts over but those `goes_on` keeps (a resumed run's actors are new
    /// processes; those that continue their predecessors' episodes keep their streams).
    pub fn reset_streams_but(&mut self, goes_on: impl Fn(u32) -> bool) {
        self.returns.retain(|&stream, _| goes_on(stream));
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
    fn lockstep_merges_each_step_of_every_stream_before_scaling_it() {
        // γ = 0.5; stream 7: rewards 1, 2 (reset after the first); stream 9: reward 3.
        let mut s = RewardScaler::new(0.5);
        let scaled = s.scale_lockstep(&[(7, &[1.0, 2.0], &[true, false]), (9, &[3.0], &[false])]);
        // Step 0: returns 1 and 3 join as one batch (mean 2, var 1) the prior (mean 0, var 1,
        // count 1e-4): var = (1e-4 + 2 + 4·1e-4·2/2.0001) / 2.0001. Step 1: stream 7's return 2.
        let c: f64 = 1e-4;
        let var0 = (c + 2.0 * 1.0 + 4.0 * c * 2.0 / (c + 2.0)) / (c + 2.0);
        let mean0 = 2.0 * 2.0 / (c + 2.0);
        let var1 =
            (var0 * (c + 2.0) + (2.0 - mean0) * (2.0 - mean0) * (c + 2.0) / (c + 3.0)) / (c + 3.0);
        let want = [
            vec![1.0 / (var0 + 1e-8).sqrt(), 2.0 / (var1 + 1e-8).sqrt()],
            vec![3.0 / (var0 + 1e-8).sqrt()],
        ];
        for (got, want) in scaled.iter().zip(&want) {
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(want) {
                assert!((*g as f64 - w).abs() < 1e-6, "{g} vs {w}");
            }
        }
        assert_eq!((s.returns[&7], s.returns[&9]), (2.0, 3.0));
        assert!((s.return_rms.count - (c + 3.0)).abs() < 1e-12);
        // One stream in lockstep is the stream order.
        let mut a = RewardScaler::new(0.9);
        let mut b = a.clone();
        let (rewards, resets) = ([0.5, -1.0, 2.0], [false, true, false]);
        let one = a.scale_lockstep(&[(0, &rewards, &resets)]);
        let each: Vec<f32> = (0..3).map(|t| b.scale(0, rewards[t], resets[t])).collect();
        assert_eq!(one[0], each);
        assert_eq!(a, b);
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
