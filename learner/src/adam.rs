//! Adam (Kingma & Ba), in PyTorch's formulation: θ ← θ − lr·m̂ / (√v̂ + ε).

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Adam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Steps taken (for bias correction).
    pub t: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl Adam {
    /// β = (0.9, 0.999), ε = 1e-5 (the PPO implementations' ε, not PyTorch's default 1e-8).
    pub fn new(n: usize) -> Adam {
        Adam {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
            t: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    pub fn step(&mut self, params: &mut [f32], grad: &[f32], lr: f64) {
        self.t += 1;
        step_slices(
            self.beta1,
            self.beta2,
            self.eps,
            self.t,
            lr,
            params,
            grad,
            &mut self.m,
            &mut self.v,
        );
    }
}

/// Adam step number `t` (1-based) on matching slices of parameters, gradient and moments.
#[allow(clippy::too_many_arguments)]
pub fn step_slices(
    beta1: f64,
    beta2: f64,
    eps: f64,
    t: u64,
    lr: f64,
    params: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) {
    let bias1 = 1.0 - beta1.powi(t as i32);
    let bias2 = 1.0 - beta2.powi(t as i32);
    let step = (lr / bias1) as f32;
    let bias2_sqrt = bias2.sqrt() as f32;
    assert!(
        grad.len() == params.len() && m.len() == params.len() && v.len() == params.len(),
        "Adam: slices of one length"
    );
    let constants = [beta1 as f32, beta2 as f32, step, bias2_sqrt, eps as f32];
    update(constants, params, grad, m, v);
}

policy::simd_or_baseline! {
    /// The element-wise step, as wide as the CPU allows (the same bits: [`policy::simd`]).
    fn update(constants: [f32; 5], params: &mut [f32], grad: &[f32], m: &mut [f32], v: &mut [f32]) {
        let [b1, b2, step, bias2_sqrt, eps] = constants;
        // Zipped, not indexed: no bounds checks, so the loop vectorizes (the same IEEE operations).
        for (((p, &g), m), v) in params.iter_mut().zip(grad).zip(m).zip(v) {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step * *m / (v.sqrt() / bias2_sqrt + eps);
        }
    }
}
