//! An update's batch: the rollouts' columns with their scaled rewards, values, advantages and
//! returns ([`Targets`]), the minibatch orders, and one minibatch gathered from them.

use std::sync::Arc;

use nalgebra::DMatrix;
use policy::normalizer::ObsStats;
use rand::RngExt;
use rand_pcg::Pcg64;

use policy::layout::PolicyLayout;
use protocol::config::{AdvantageCalc, AdvantageStd, PpoConfig};

use super::loss::{Minibatch, values_of};
use crate::advantage;

/// What a rollout was collected with: the policy version and that snapshot's observation
/// statistics. With max_policy_lag > 0 a stale rollout is normalized as its actor normalized it,
/// and with lag_objective = "decoupled" its ratios are taken against the current policy.
#[derive(Debug, Clone)]
pub struct Behaviour {
    pub version: u64,
    pub obs: ObsStats,
}

pub(super) fn is_permutation(order: &[usize], n: usize) -> bool {
    let mut seen = vec![false; n];
    order.len() == n
        && order
            .iter()
            .all(|&i| i < n && !std::mem::replace(&mut seen[i], true))
}

pub(super) fn shuffle(order: &mut [usize], rng: &mut Pcg64) {
    for i in (1..order.len()).rev() {
        let j = rng.random_range(0..=i);
        order.swap(i, j);
    }
}

/// The policy's minibatch of columns `idx`, advantages normalized within it when `normalize`
/// (no returns or values: the value network's half gathers those).
/// Minibatch `idx` of the batch, its advantages normalized with `normalize`'s std (SB3 leaves a
/// minibatch of one sample as it is, where the sample std is undefined).
pub(super) fn gather(
    idx: &[usize],
    batch: &Batch,
    targets: &Targets,
    normalize: Option<AdvantageStd>,
) -> Minibatch {
    let (obs, actions) = (&batch.obs, &batch.actions);
    let b = idx.len();
    let (obs_dim, act_dim) = (obs.nrows(), actions.nrows());
    let mut mb_obs = DMatrix::zeros(obs_dim, b);
    let mut mb_act = DMatrix::zeros(act_dim, b);
    for (k, &i) in idx.iter().enumerate() {
        mb_obs.column_mut(k).copy_from(&obs.column(i));
        mb_act.column_mut(k).copy_from(&actions.column(i));
    }
    let mut adv: Vec<f32> = idx.iter().map(|&i| targets.advantages[i]).collect();
    let divisor = match normalize {
        Some(AdvantageStd::Population) => Some(b as f64),
        Some(AdvantageStd::Sample) if b > 1 => Some(b as f64 - 1.0),
        _ => None,
    };
    if let Some(divisor) = divisor {
        let mean = adv.iter().map(|&a| a as f64).sum::<f64>() / b as f64;
        let var = adv.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / divisor;
        let std = var.sqrt();
        adv.iter_mut()
            .for_each(|a| *a = ((*a as f64 - mean) / (std + 1e-8)) as f32);
    }
    Minibatch {
        obs: mb_obs,
        actions: mb_act,
        old_log_probs: idx.iter().map(|&i| batch.old_log_probs[i]).collect(),
        weights: idx.iter().map(|&i| batch.weights[i]).collect(),
        advantages: adv,
        returns: Vec::new(),
        old_values: Vec::new(),
    }
}

/// The value network's minibatch: observations, returns and old values of columns `idx`.
pub(super) fn gather_value(
    idx: &[usize],
    batch: &Batch,
    targets: &Targets,
) -> (DMatrix<f32>, Vec<f32>, Vec<f32>) {
    let mut mb_obs = DMatrix::zeros(batch.obs.nrows(), idx.len());
    for (k, &i) in idx.iter().enumerate() {
        mb_obs.column_mut(k).copy_from(&batch.obs.column(i));
    }
    let (returns, old_values) = value_targets(idx, targets);
    (mb_obs, returns, old_values)
}

/// The returns and the values they were estimated with (value clipping's reference) of
/// columns `idx`.
pub(super) fn value_targets(idx: &[usize], targets: &Targets) -> (Vec<f32>, Vec<f32>) {
    (
        idx.iter().map(|&i| targets.returns[i]).collect(),
        idx.iter().map(|&i| targets.values[i]).collect(),
    )
}

/// One update's batch (steps 1–3), every sample a column or an entry.
pub(super) struct Batch {
    pub(super) obs: DMatrix<f32>,
    pub(super) actions: DMatrix<f32>,
    pub(super) old_log_probs: Vec<f32>,
    pub(super) weights: Vec<f32>,
    /// The bootstrap states of every stream: its truncated steps' final observations, then the
    /// observation after its last step.
    pub(super) boot: DMatrix<f32>,
    /// What the advantages of each stream are estimated from, in the batch's order.
    pub(super) streams: Vec<ScaledStream>,
    /// The advantages the epochs train on (shared with the value network's thread).
    pub(super) targets: Arc<Targets>,
}

/// One stream's rewards, scaled, and its episode boundaries.
pub(super) struct ScaledStream {
    pub(super) rewards: Vec<f32>,
    pub(super) terminated: Vec<bool>,
    pub(super) truncated: Vec<bool>,
    /// Its truncated steps: bootstrap states before the one after the cut.
    pub(super) n_trunc: usize,
}

/// Advantages, returns = A + V, and the values V they were estimated with (value clipping's
/// reference), one per sample. With normalize_value, V is `scale` × the network's output:
/// `returns` and `values` are in the network's units (divided by `scale`), the advantages in the
/// rewards'.
pub(super) struct Targets {
    pub(super) advantages: Vec<f32>,
    pub(super) returns: Vec<f32>,
    pub(super) values: Vec<f32>,
    /// See [`Learner::value_scale`]: fixed for the update, so re-estimates reuse it.
    pub(super) scale: f32,
}

impl Targets {
    /// Step 3: the value network (`value_params`) values every state (`obs`) and bootstrap state
    /// (`boot`) of the streams, then advantages are estimated stream by stream.
    pub(super) fn estimate(
        cfg: &PpoConfig,
        layout: &PolicyLayout,
        value_params: &[f32],
        (obs, boot, scale): (&DMatrix<f32>, &DMatrix<f32>, f32),
        streams: &[ScaledStream],
    ) -> Targets {
        let net_values = values_of(layout, value_params, obs);
        let values: Vec<f32> = net_values.iter().map(|v| v * scale).collect();
        let boot_values: Vec<f32> = values_of(layout, value_params, boot)
            .iter()
            .map(|v| v * scale)
            .collect();
        let mut advantages = Vec::with_capacity(values.len());
        let (mut offset, mut boot_offset) = (0, 0);
        for s in streams {
            let n = s.rewards.len();
            let v = &values[offset..offset + n];
            let (next_values, continues) = advantage::bootstrap(
                &s.terminated,
                &s.truncated,
                v,
                &boot_values[boot_offset..boot_offset + s.n_trunc],
                boot_values[boot_offset + s.n_trunc],
            );
            advantages.extend(match cfg.advantage_calc {
                AdvantageCalc::Gae => advantage::gae(
                    &s.rewards,
                    v,
                    &next_values,
                    &continues,
                    cfg.gamma,
                    cfg.gae_lambda,
                ),
                AdvantageCalc::Classic => {
                    advantage::classic(&s.rewards, v, &next_values, &continues, cfg.gamma)
                }
            });
            offset += n;
            boot_offset += s.n_trunc + 1;
        }
        let returns = advantages
            .iter()
            .zip(&values)
            .map(|(a, v)| (a + v) / scale)
            .collect();
        Targets {
            advantages,
            returns,
            values: net_values,
            scale,
        }
    }

    /// The returns in the rewards' units.
    pub(super) fn raw_returns(&self) -> Vec<f32> {
        let values = self.values.iter().map(|v| v * self.scale);
        self.advantages
            .iter()
            .zip(values)
            .map(|(a, v)| a + v)
            .collect()
    }
}

impl Batch {
    pub(super) fn len(&self) -> usize {
        self.old_log_probs.len()
    }
}
