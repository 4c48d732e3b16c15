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

/// Per-step flags as they are stored: bools in a [`Rollout`], 0.0/1.0 in a chunk's payload.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Flags<'a> {
    Bools(&'a [bool]),
    Floats(&'a [f32]),
}

impl<'a> Flags<'a> {
    pub fn len(&self) -> usize {
        match self {
            Flags::Bools(b) => b.len(),
            Flags::Floats(f) => f.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn get(&self, t: usize) -> bool {
        match self {
            Flags::Bools(b) => b[t],
            Flags::Floats(f) => f[t] != 0.0,
        }
    }

    /// The first `len` flags.
    fn prefix(self, len: usize) -> Flags<'a> {
        match self {
            Flags::Bools(b) => Flags::Bools(&b[..len]),
            Flags::Floats(f) => Flags::Floats(&f[..len]),
        }
    }

    pub fn to_vec(&self) -> Vec<bool> {
        (0..self.len()).map(|t| self.get(t)).collect()
    }
}

/// A borrowed stretch of one environment's steps, wherever it lives: a [`Rollout`], or a
/// received chunk still in the shared-memory sample it arrived in. The fields mean what
/// [`Rollout`]'s do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Steps<'a> {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: &'a [f32],
    pub actions: &'a [f32],
    pub log_probs: &'a [f32],
    pub rewards: &'a [f32],
    pub terminated: Flags<'a>,
    pub truncated: Flags<'a>,
    pub final_obs: &'a [f32],
    pub next_obs: &'a [f32],
}

impl<'a> Steps<'a> {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Episode ends (terminations or truncations) among the first `len` steps.
    pub fn ends_before(&self, len: usize) -> usize {
        (0..len)
            .filter(|&t| self.terminated.get(t) || self.truncated.get(t))
            .count()
    }

    /// The first `len` steps (all when it has no more): the bootstrap of the new cut is the
    /// observation before step `len`, and only the final observations of the kept steps stay
    /// (their episodes are the first [`Steps::ends_before`]`(len)`).
    pub fn prefix(self, len: usize) -> Steps<'a> {
        if len >= self.len() {
            return self;
        }
        let (o, a) = (self.obs_dim, self.act_dim);
        let truncations = (0..len).filter(|&t| self.truncated.get(t)).count();
        Steps {
            obs: &self.obs[..len * o],
            actions: &self.actions[..len * a],
            log_probs: &self.log_probs[..len],
            rewards: &self.rewards[..len],
            terminated: self.terminated.prefix(len),
            truncated: self.truncated.prefix(len),
            final_obs: &self.final_obs[..truncations * o],
            next_obs: &self.obs[len * o..(len + 1) * o],
            ..self
        }
    }
}

/// One environment stream as the learner trains on it: consecutive stretches (each continuing
/// the one before), read in order as one. `actor` is its reward-scaling stream.
#[derive(Debug, Clone)]
pub struct Stream<'a> {
    pub actor: u32,
    pub parts: Vec<Steps<'a>>,
}

impl Stream<'_> {
    pub fn len(&self) -> usize {
        self.parts.iter().map(Steps::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The bootstrap observations in order: every part's final observations, then the last
    /// part's next_obs (the ones between parts are the next part's first observation).
    pub fn bootstraps(&self) -> impl Iterator<Item = &[f32]> + '_ {
        let last = self.parts.last().into_iter();
        self.parts
            .iter()
            .flat_map(|p| p.final_obs.chunks_exact(p.obs_dim))
            .chain(last.flat_map(|p| p.next_obs.chunks_exact(p.obs_dim)))
    }
}

/// What the learner can train on: anything that reads as one [`Stream`].
pub trait AsStream {
    fn stream(&self) -> Stream<'_>;
}

impl AsStream for Stream<'_> {
    fn stream(&self) -> Stream<'_> {
        self.clone()
    }
}

impl AsStream for Rollout {
    fn stream(&self) -> Stream<'_> {
        Stream {
            actor: self.actor,
            parts: vec![Steps {
                obs_dim: self.obs_dim,
                act_dim: self.act_dim,
                obs: &self.obs,
                actions: &self.actions,
                log_probs: &self.log_probs,
                rewards: &self.rewards,
                terminated: Flags::Bools(&self.terminated),
                truncated: Flags::Bools(&self.truncated),
                final_obs: &self.final_obs,
                next_obs: &self.next_obs,
            }],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{AsStream, Rollout};

    /// Steps 0..6 of one environment, obs = [t], with a truncation at 1 and a termination at 3.
    fn six_steps() -> Rollout {
        let mut r = Rollout::new(0, 1, 1, 1);
        for t in 0..6 {
            r.obs.push(t as f32);
            r.actions.push(-(t as f32));
            r.log_probs.push(0.5);
            r.rewards.push(1.0);
            r.terminated.push(t == 3);
            r.truncated.push(t == 1);
        }
        r.final_obs = vec![10.0];
        r.next_obs = vec![6.0];
        r.episode_returns = vec![2.0, 2.0];
        r.episode_lengths = vec![2, 2];
        r
    }

    #[test]
    fn a_prefix_keeps_what_belongs_to_the_kept_steps() {
        let r = six_steps();
        let whole = r.stream().parts[0];
        let s = whole.prefix(3);
        assert_eq!(s.obs, &[0.0, 1.0, 2.0]);
        assert_eq!(
            s.next_obs,
            &[3.0],
            "the cut bootstraps from the next step's obs"
        );
        assert_eq!(s.final_obs, &[10.0], "the truncation at step 1 is kept");
        assert_eq!(whole.ends_before(3), 1);
        let s = whole.prefix(1);
        assert!(s.final_obs.is_empty() && whole.ends_before(1) == 0);
        assert_eq!(whole.ends_before(4), 2);
        assert_eq!(whole.prefix(6), whole);
    }
}
