//! Running mean and variance (parallel-merge form, as Gymnasium's `RunningMeanStd`), and the
//! observation statistics a policy snapshot carries.

use serde::{Deserialize, Serialize};

/// Observations are clipped to ±this after normalization.
pub const OBS_CLIP: f32 = 10.0;
/// Added to the variance before the square root.
pub const EPSILON: f64 = 1e-8;

/// Mean and (population) variance over everything seen, with its count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl RunningMeanStd {
    /// Starts at mean 0, variance 1, with a tiny count (1e-4) so the first batch dominates.
    pub fn new(dim: usize) -> RunningMeanStd {
        RunningMeanStd {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
        }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Merges a batch of rows (`values.len()` a multiple of dim).
    pub fn update(&mut self, values: &[f32]) {
        self.update_parts(&[values]);
    }

    /// Merges the rows of `parts`, read in order as one batch (the same figures as
    /// [`RunningMeanStd::update`] of their concatenation, without concatenating).
    pub fn update_parts(&mut self, parts: &[&[f32]]) {
        let dim = self.dim();
        let n: usize = parts.iter().map(|p| p.len() / dim).sum();
        if n == 0 {
            return;
        }
        let rows = || parts.iter().flat_map(|p| p.chunks_exact(dim));
        let mut batch_mean = vec![0.0f64; dim];
        for row in rows() {
            for (m, &x) in batch_mean.iter_mut().zip(row) {
                *m += x as f64;
            }
        }
        batch_mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut batch_var = vec![0.0f64; dim];
        for row in rows() {
            for ((v, &x), m) in batch_var.iter_mut().zip(row).zip(&batch_mean) {
                *v += (x as f64 - m).powi(2);
            }
        }
        batch_var.iter_mut().for_each(|v| *v /= n as f64);
        self.merge(&batch_mean, &batch_var, n as f64);
    }

    /// Caps the count at `window` steps, so that later batches weigh as if only the last
    /// `window` steps had been seen (an exponential average); inf leaves it as it is.
    pub fn cap_count(&mut self, window: f64) {
        self.count = self.count.min(window);
    }

    /// Merges one scalar stream value (dim 1).
    pub fn update_scalar(&mut self, x: f64) {
        self.merge(&[x], &[0.0], 1.0);
    }

    /// Merges scalar values (dim 1) as one batch, in f64 (VecNormalize's update with every
    /// environment's return of a step).
    pub fn update_scalars(&mut self, xs: &[f64]) {
        if xs.is_empty() {
            return;
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        self.merge(&[mean], &[var], n);
    }

    fn merge(&mut self, batch_mean: &[f64], batch_var: &[f64], batch_count: f64) {
        let total = self.count + batch_count;
        for i in 0..self.dim() {
            let delta = batch_mean[i] - self.mean[i];
            let m2 = self.var[i] * self.count
                + batch_var[i] * batch_count
                + delta * delta * self.count * batch_count / total;
            self.mean[i] += delta * batch_count / total;
            self.var[i] = m2 / total;
        }
        self.count = total;
    }

    /// The statistics a snapshot carries.
    pub fn obs_stats(&self, enabled: bool) -> ObsStats {
        ObsStats {
            enabled,
            mean: self.mean.iter().map(|&m| m as f32).collect(),
            inv_std: self
                .var
                .iter()
                .map(|&v| (1.0 / (v + EPSILON).sqrt()) as f32)
                .collect(),
        }
    }
}

/// How a policy snapshot normalizes observations; actor and learner apply exactly this.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsStats {
    pub enabled: bool,
    pub mean: Vec<f32>,
    /// 1 / √(var + 1e-8).
    pub inv_std: Vec<f32>,
}

impl ObsStats {
    /// `clip((raw − mean) · inv_std, ±10)` when enabled, else `raw` as it is.
    pub fn normalize(&self, raw: &[f32], out: &mut [f32]) {
        if !self.enabled {
            out.copy_from_slice(raw);
            return;
        }
        for (((o, &x), &m), &s) in out.iter_mut().zip(raw).zip(&self.mean).zip(&self.inv_std) {
            *o = ((x - m) * s).clamp(-OBS_CLIP, OBS_CLIP);
        }
    }
}
