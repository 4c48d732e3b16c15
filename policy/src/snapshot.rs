//! What the learner publishes after each update and actors act with: the parameters and the
//! observation statistics, tagged with a policy version.

use rand::Rng;

use crate::gaussian;
use crate::layout::PolicyLayout;
use crate::mlp::ForwardCache;
use crate::normalizer::ObsStats;

#[derive(Debug, Clone, PartialEq)]
pub struct PolicySnapshot {
    /// 0 for the initial policy, +1 per update.
    pub version: u64,
    pub layout: PolicyLayout,
    /// The whole flat vector (see [`crate::layout`]); actors read the policy part and log_std.
    pub params: Vec<f32>,
    pub obs: ObsStats,
}

impl PolicySnapshot {
    pub fn log_std(&self) -> &[f32] {
        &self.params[self.layout.log_std_range()]
    }
}

/// Runs a snapshot's policy on one observation at a time, without allocating per step.
#[derive(Debug, Clone)]
pub struct Sampler {
    cache: ForwardCache,
    raw: Vec<f32>,
}

impl Sampler {
    pub fn new(layout: &PolicyLayout) -> Sampler {
        Sampler {
            cache: ForwardCache::new(layout.obs_dim, 1),
            raw: vec![0.0; layout.obs_dim],
        }
    }

    /// The action mean for `obs`.
    pub fn mean(&mut self, snapshot: &PolicySnapshot, obs: &[f64]) -> &[f32] {
        for (r, &o) in self.raw.iter_mut().zip(obs) {
            *r = o as f32;
        }
        let input = self.cache.input_mut(1);
        snapshot.obs.normalize(&self.raw, input.as_mut_slice());
        let shape = snapshot.layout.policy_shape();
        shape.forward(
            &snapshot.params[snapshot.layout.policy_range()],
            &mut self.cache,
        );
        self.cache.output().as_slice()
    }

    /// Samples an action for `obs` into `action` (unclipped) and returns its log-probability.
    pub fn sample(
        &mut self,
        snapshot: &PolicySnapshot,
        obs: &[f64],
        rng: &mut (impl Rng + ?Sized),
        action: &mut [f32],
    ) -> f32 {
        self.mean(snapshot, obs);
        let mean = self.cache.output().as_slice();
        let log_std = snapshot.log_std();
        gaussian::sample(mean, log_std, rng, action);
        gaussian::log_prob(mean, log_std, action)
    }
}
