//! Rollout collection: one environment stepped with a policy snapshot, recorded as a [`Rollout`].

use policy::rollout::Rollout;
use policy::snapshot::{PolicySnapshot, Sampler};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use crate::task::{Env, EnvError};

/// Seeds of actor `index` of a run seeded `run_seed`: (environment reset noise, action sampling).
/// SplitMix64 over distinct streams, so no two actors or RNGs share a sequence. `start` is the
/// (generation, iteration) the orchestrator welcomed this process with: (0, 0) for the actors a
/// run starts with; a restarted or resumed actor gets seeds of its own instead of replaying the
/// start's episodes.
pub fn actor_seeds(run_seed: u64, index: u32, start: (u32, u64)) -> (u64, u64) {
    let mix = |mut z: u64| {
        z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    };
    let mut base = mix(run_seed ^ mix(index as u64 + 1));
    let (generation, iteration) = start;
    if start != (0, 0) {
        base = mix(base ^ mix(iteration ^ mix(generation as u64 + 1)));
    }
    (mix(base ^ 1), mix(base ^ 2))
}

/// A collector between two steps: its episode, its sampling generator and what the episode has
/// gathered ([`Collector::save_state`]), to go on bit for bit in another process.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CollectorState {
    env: crate::task::EnvState,
    rng: Pcg64,
    obs: Vec<f64>,
    episode_return: f64,
    episode_len: u32,
}

/// Steps one environment with the current snapshot, episode after episode.
pub struct Collector {
    env: Env,
    actor: u32,
    rng: Pcg64,
    sampler: Option<Sampler>,
    obs: Vec<f64>,
    episode_return: f64,
    episode_len: u32,
    action: Vec<f32>,
    clipped: Vec<f64>,
    /// Time spent in the policy (forward pass and sampling) and in the physics since
    /// [`Collector::take_times`] was last called.
    times: CollectTimes,
}

/// Where a collector's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CollectTimes {
    pub inference: std::time::Duration,
    pub physics: std::time::Duration,
}

impl Collector {
    /// Takes a fresh environment (it is reset here) and the action-sampling seed.
    pub fn new(mut env: Env, actor: u32, sampling_seed: u64) -> Collector {
        let obs = env.reset().to_vec();
        let act_dim = env.act_dim();
        Collector {
            env,
            actor,
            rng: Pcg64::seed_from_u64(sampling_seed),
            sampler: None,
            obs,
            episode_return: 0.0,
            episode_len: 0,
            action: vec![0.0; act_dim],
            clipped: vec![0.0; act_dim],
            times: CollectTimes::default(),
        }
    }

    pub fn save_state(&self) -> CollectorState {
        CollectorState {
            env: self.env.save_state(),
            rng: self.rng.clone(),
            obs: self.obs.clone(),
            episode_return: self.episode_return,
            episode_len: self.episode_len,
        }
    }

    /// Continues where `state` was saved (by a collector of the same task).
    pub fn restore_state(&mut self, state: &CollectorState) -> Result<(), EnvError> {
        if state.obs.len() != self.obs.len() {
            return Err(EnvError::Param("a saved collector of another task".into()));
        }
        self.env.restore_state(&state.env)?;
        self.rng = state.rng.clone();
        self.obs.clone_from(&state.obs);
        self.episode_return = state.episode_return;
        self.episode_len = state.episode_len;
        Ok(())
    }

    /// The inference and physics time since the last call.
    pub fn take_times(&mut self) -> CollectTimes {
        std::mem::take(&mut self.times)
    }

    pub fn env(&self) -> &Env {
        &self.env
    }

    /// The next `steps` steps with `snapshot`'s policy. Sampled actions are clipped to the task's
    /// bounds before stepping; the log-probability is of the unclipped sample.
    pub fn collect(
        &mut self,
        snapshot: &PolicySnapshot,
        steps: usize,
    ) -> Result<Rollout, EnvError> {
        let (obs_dim, act_dim) = (self.env.obs_dim(), self.env.act_dim());
        let sampler = self
            .sampler
            .get_or_insert_with(|| Sampler::new(&snapshot.layout));
        let mut r = Rollout::new(self.actor, snapshot.version, obs_dim, act_dim);
        r.obs.reserve(steps * obs_dim);
        r.actions.reserve(steps * act_dim);
        let (low, high) = self.env.action_bounds();
        let (low, high) = (low.to_vec(), high.to_vec());
        for _ in 0..steps {
            r.obs.extend(self.obs.iter().map(|&o| o as f32));
            let start = std::time::Instant::now();
            let log_prob = sampler.sample(snapshot, &self.obs, &mut self.rng, &mut self.action);
            for k in 0..act_dim {
                self.clipped[k] = (self.action[k] as f64).clamp(low[k], high[k]);
            }
            let sampled = std::time::Instant::now();
            let step = self.env.step(&self.clipped)?;
            self.times.physics += sampled.elapsed();
            self.times.inference += sampled - start;
            r.actions.extend_from_slice(&self.action);
            r.log_probs.push(log_prob);
            r.rewards.push(step.reward as f32);
            r.terminated.push(step.terminated);
            r.truncated.push(step.truncated);
            self.episode_return += step.reward;
            self.episode_len += 1;
            if step.truncated {
                r.final_obs.extend(self.env.obs().iter().map(|&o| o as f32));
            }
            if step.terminated || step.truncated {
                r.episode_returns.push(self.episode_return);
                r.episode_lengths.push(self.episode_len);
                self.episode_return = 0.0;
                self.episode_len = 0;
                self.obs.copy_from_slice(self.env.reset());
            } else {
                self.obs.copy_from_slice(self.env.obs());
            }
        }
        r.next_obs.extend(self.obs.iter().map(|&o| o as f32));
        Ok(r)
    }
}

#[cfg(test)]
mod tests {
    use super::actor_seeds;

    #[test]
    fn a_fresh_start_keeps_its_seeds_and_restarts_and_resumes_get_their_own() {
        // A fresh start keeps the seeds runs had before restarts got their own (seed 1, index 0,
        // computed apart in Python from the SplitMix64 formula).
        assert_eq!(
            actor_seeds(1, 0, (0, 0)),
            (0x7095beebd76575e4, 0x449356e76b1ec655)
        );
        let fresh = [actor_seeds(1, 0, (0, 0)), actor_seeds(1, 1, (0, 0))];
        let later = [
            actor_seeds(1, 0, (1, 0)),
            actor_seeds(1, 0, (0, 7)),
            actor_seeds(1, 0, (1, 7)),
            actor_seeds(1, 0, (2, 7)),
        ];
        let mut all: Vec<u64> = fresh
            .iter()
            .chain(&later)
            .flat_map(|&(a, b)| [a, b])
            .collect();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), 12, "every start draws its own two streams");
    }
}
