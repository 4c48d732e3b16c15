//! The diagonal Gaussian policy: state-dependent mean, state-independent log-std.

use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

/// ln √(2π).
pub const LOG_SQRT_2PI: f32 = 0.918_938_5;

/// log N(action; mean, exp(log_std)²), summed over dimensions.
pub fn log_prob(mean: &[f32], log_std: &[f32], action: &[f32]) -> f32 {
    let mut total = 0.0;
    for ((&m, &ls), &a) in mean.iter().zip(log_std).zip(action) {
        let z = (a - m) * (-ls).exp();
        total += -0.5 * z * z - ls - LOG_SQRT_2PI;
    }
    total
}

/// Closed-form entropy Σ (½ + ln √(2π) + log_std).
pub fn entropy(log_std: &[f32]) -> f32 {
    log_std.iter().map(|ls| 0.5 + LOG_SQRT_2PI + ls).sum()
}

/// Writes mean + std · ε, ε ~ N(0, I), into `action`.
pub fn sample(mean: &[f32], log_std: &[f32], rng: &mut (impl Rng + ?Sized), action: &mut [f32]) {
    for ((a, &m), &ls) in action.iter_mut().zip(mean).zip(log_std) {
        let eps: f32 = rng.sample(StandardNormal);
        *a = m + ls.exp() * eps;
    }
}

/// KL(p ‖ q) of two diagonal Gaussians, closed form.
pub fn kl(mean_p: &[f32], log_std_p: &[f32], mean_q: &[f32], log_std_q: &[f32]) -> f64 {
    let mut total = 0.0f64;
    for i in 0..mean_p.len() {
        let (mp, lp, mq, lq) = (
            mean_p[i] as f64,
            log_std_p[i] as f64,
            mean_q[i] as f64,
            log_std_q[i] as f64,
        );
        let (vp, vq) = ((2.0 * lp).exp(), (2.0 * lq).exp());
        total += lq - lp + (vp + (mp - mq).powi(2)) / (2.0 * vq) - 0.5;
    }
    total
}
