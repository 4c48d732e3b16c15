//! The flat parameter vector of a run: `[policy MLP | log_std | value MLP]`.
//!
//! - policy MLP: obs_dim → 64 → 64 → act_dim (the action mean), layout as in [`crate::mlp`];
//! - log_std: act_dim entries, the state-independent log standard deviation. Learned when
//!   learn_std, else overwritten by the schedule each iteration; always present so the layout does
//!   not depend on the std mode;
//! - value MLP: obs_dim → 64 → 64 → 1.
//!
//! Initialization: orthogonal, gain √2 on hidden layers, 0.01 on the policy head, 1.0 on the value
//! head, zero biases; log_std = ln std_start.

use std::ops::Range;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::mlp::{Activation, MlpShape};

/// Width of both hidden layers of both networks (the PPO paper's 2 × 64).
pub const HIDDEN: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct PolicyLayout {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub activation: Activation,
}

impl PolicyLayout {
    pub fn policy_shape(&self) -> MlpShape {
        MlpShape {
            sizes: vec![self.obs_dim, HIDDEN, HIDDEN, self.act_dim],
            activation: self.activation,
        }
    }

    pub fn value_shape(&self) -> MlpShape {
        MlpShape {
            sizes: vec![self.obs_dim, HIDDEN, HIDDEN, 1],
            activation: self.activation,
        }
    }

    pub fn policy_range(&self) -> Range<usize> {
        0..self.policy_shape().param_count()
    }

    pub fn log_std_range(&self) -> Range<usize> {
        let start = self.policy_range().end;
        start..start + self.act_dim
    }

    pub fn value_range(&self) -> Range<usize> {
        let start = self.log_std_range().end;
        start..start + self.value_shape().param_count()
    }

    pub fn param_count(&self) -> usize {
        self.value_range().end
    }

    /// Fresh parameters (see the module doc for the scheme).
    pub fn init(&self, std_start: f64, rng: &mut impl Rng) -> Vec<f32> {
        let mut params = self.policy_shape().init(0.01, rng);
        params.extend(std::iter::repeat_n(std_start.ln() as f32, self.act_dim));
        params.extend(self.value_shape().init(1.0, rng));
        params
    }

    /// A fingerprint of the layout (dims, width, activation), stable across builds and platforms:
    /// two processes with different layouts refuse each other's weights.
    pub fn layout_hash(&self) -> u64 {
        let act = match self.activation {
            Activation::Tanh => 1u64,
            Activation::Relu => 2,
        };
        // FNV-1a over the numbers that define the layout.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for x in [self.obs_dim as u64, self.act_dim as u64, HIDDEN as u64, act] {
            for byte in x.to_le_bytes() {
                h ^= byte as u64;
                h = h.wrapping_mul(0x100_0000_01b3);
            }
        }
        h
    }
}
