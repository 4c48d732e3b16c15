//! The flat parameter vector of a run: `[policy MLP | log_std | value MLP]`.
//!
//! - policy MLP: obs_dim → policy_hidden… → act_dim (the action mean; 64 → 64 by default, the
//!   report's), layout as in [`crate::mlp`];
//! - log_std: act_dim entries, the state-independent log standard deviation. Learned when
//!   learn_std, else overwritten by the schedule each iteration; always present so the layout does
//!   not depend on the std mode;
//! - value MLP: obs_dim → value_hidden… → 1.
//!
//! Initialization: orthogonal, gain √2 on hidden layers, 0.01 on the policy head, 1.0 on the value
//! head, zero biases; or PyTorch's nn.Linear default ([`WeightInit::Torch`]); log_std = ln
//! std_start.

use std::ops::Range;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::mlp::{Activation, MlpShape};

/// Width of both hidden layers of both networks by default (the PPO paper's 2 × 64).
pub const HIDDEN: usize = 64;
/// Most hidden layers a network may have.
pub const MAX_DEPTH: usize = 8;
/// Widest hidden layer.
pub const MAX_WIDTH: usize = 4096;

/// How fresh weights are drawn (config: `ortho_init`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightInit {
    /// Orthogonal, gains √2 / 0.01 / 1, zero biases (Baselines, CleanRL, SB3's ortho_init).
    Orthogonal,
    /// PyTorch's nn.Linear default (SB3 with ortho_init = False).
    Torch,
}

/// The hidden-layer widths of one network (1 to [`MAX_DEPTH`] layers), as a plain value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Widths {
    len: u8,
    widths: [u32; MAX_DEPTH],
}

impl Widths {
    /// The report's 64 → 64.
    pub const DEFAULT: Widths = Widths {
        len: 2,
        widths: [HIDDEN as u32, HIDDEN as u32, 0, 0, 0, 0, 0, 0],
    };

    /// Widths of 1 to [`MAX_DEPTH`] layers of 1 to [`MAX_WIDTH`] units, else what is wrong.
    pub fn new(widths: &[usize]) -> Result<Widths, String> {
        if widths.is_empty() || widths.len() > MAX_DEPTH {
            return Err(format!(
                "{} hidden layers; 1 to {MAX_DEPTH} are possible",
                widths.len()
            ));
        }
        if let Some(w) = widths.iter().find(|&&w| w == 0 || w > MAX_WIDTH) {
            return Err(format!(
                "a hidden layer of {w} units; 1 to {MAX_WIDTH} are possible"
            ));
        }
        let mut out = [0u32; MAX_DEPTH];
        for (o, &w) in out.iter_mut().zip(widths) {
            *o = w as u32;
        }
        Ok(Widths {
            len: widths.len() as u8,
            widths: out,
        })
    }

    pub fn to_vec(&self) -> Vec<usize> {
        self.widths[..self.len as usize]
            .iter()
            .map(|&w| w as usize)
            .collect()
    }
}

impl std::fmt::Display for Widths {
    /// "64,64": as the model file's metadata has it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let text: Vec<String> = self.to_vec().iter().map(usize::to_string).collect();
        write!(f, "{}", text.join(","))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct PolicyLayout {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub activation: Activation,
    pub policy_hidden: Widths,
    pub value_hidden: Widths,
}

impl PolicyLayout {
    /// Both networks 64 → 64.
    pub fn new(obs_dim: usize, act_dim: usize, activation: Activation) -> PolicyLayout {
        PolicyLayout {
            obs_dim,
            act_dim,
            activation,
            policy_hidden: Widths::DEFAULT,
            value_hidden: Widths::DEFAULT,
        }
    }

    fn shape(&self, hidden: &Widths, outputs: usize) -> MlpShape {
        let mut sizes = vec![self.obs_dim];
        sizes.extend(hidden.to_vec());
        sizes.push(outputs);
        MlpShape {
            sizes,
            activation: self.activation,
        }
    }

    pub fn policy_shape(&self) -> MlpShape {
        self.shape(&self.policy_hidden, self.act_dim)
    }

    pub fn value_shape(&self) -> MlpShape {
        self.shape(&self.value_hidden, 1)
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

    /// Fresh parameters, orthogonal (see the module doc for the scheme).
    pub fn init(&self, std_start: f64, rng: &mut impl Rng) -> Vec<f32> {
        self.init_with(WeightInit::Orthogonal, std_start, rng)
    }

    /// Fresh parameters by `scheme`; log_std = ln std_start either way.
    pub fn init_with(&self, scheme: WeightInit, std_start: f64, rng: &mut impl Rng) -> Vec<f32> {
        let init = |shape: MlpShape, output_gain: f64, rng: &mut dyn rand::Rng| match scheme {
            WeightInit::Orthogonal => shape.init(output_gain, rng),
            WeightInit::Torch => shape.init_torch(rng),
        };
        let mut params = init(self.policy_shape(), 0.01, rng);
        params.extend(std::iter::repeat_n(std_start.ln() as f32, self.act_dim));
        params.extend(init(self.value_shape(), 1.0, rng));
        params
    }

    /// A fingerprint of the layout (dims, widths, activation), stable across builds and
    /// platforms: two processes with different layouts refuse each other's weights. The default
    /// 2 × 64 networks keep the fingerprint they had before widths could be chosen.
    pub fn layout_hash(&self) -> u64 {
        let act = match self.activation {
            Activation::Tanh => 1u64,
            Activation::Relu => 2,
        };
        let mut numbers = vec![self.obs_dim as u64, self.act_dim as u64, HIDDEN as u64, act];
        if (self.policy_hidden, self.value_hidden) != (Widths::DEFAULT, Widths::DEFAULT) {
            for w in [self.policy_hidden, self.value_hidden] {
                numbers.push(w.len as u64);
                numbers.extend(w.to_vec().iter().map(|&x| x as u64));
            }
        }
        // FNV-1a over the numbers that define the layout.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for x in numbers {
            for byte in x.to_le_bytes() {
                h ^= byte as u64;
                h = h.wrapping_mul(0x100_0000_01b3);
            }
        }
        h
    }
}
