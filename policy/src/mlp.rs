//! Multilayer perceptrons over a flat `f32` parameter slice, forward pass batched as matrix
//! products (one column per sample).
//!
//! Layout of one MLP's parameters, layer by layer from the input: the weight matrix W (out × in)
//! column-major — the same memory as PyTorch's row-major `[in, out]`, i.e. Wᵀ; export transposes —
//! then the bias (out). Hidden layers apply the activation; the output layer is linear.

use nalgebra::DMatrix;
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::linalg::{Operand, gemm};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Tanh,
    Relu,
}

impl Activation {
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::Tanh => fast_tanh(x),
            Activation::Relu => x.max(0.0),
        }
    }

    /// [`Activation::apply`] to every element, in a loop per activation (the match resolved
    /// outside it) so that it vectorizes, as wide as the CPU allows ([`crate::simd`]).
    pub fn apply_all(self, xs: &mut [f32]) {
        apply_all(self, xs)
    }

    /// Multiplies each `d` by [`Activation::derivative_from_output`] at the matching output `y`,
    /// in a loop per activation so that it vectorizes ([`crate::simd`]).
    pub fn scale_by_derivative(self, d: &mut [f32], y: &[f32]) {
        assert_eq!(d.len(), y.len(), "one output per gradient");
        scale_by_derivative(self, d, y)
    }

    /// The derivative expressed through the activation's output y (tanh: 1 − y², ReLU: y > 0).
    #[inline(always)]
    pub fn derivative_from_output(self, y: f32) -> f32 {
        match self {
            Activation::Tanh => 1.0 - y * y,
            Activation::Relu => {
                if y > 0.0 {
                    1.0
                } else {
                    0.0
                }
            }
        }
    }
}

crate::simd_or_baseline! {
    fn apply_all(act: Activation, xs: &mut [f32]) {
        #[inline(always)]
        fn each(act: Activation, xs: &mut [f32]) {
            xs.iter_mut().for_each(|x| *x = act.apply(*x));
        }
        match act {
            Activation::Tanh => each(Activation::Tanh, xs),
            Activation::Relu => each(Activation::Relu, xs),
        }
    }
}

crate::simd_or_baseline! {
    fn scale_by_derivative(act: Activation, d: &mut [f32], y: &[f32]) {
        #[inline(always)]
        fn each(act: Activation, d: &mut [f32], y: &[f32]) {
            d.iter_mut()
                .zip(y)
                .for_each(|(d, &y)| *d *= act.derivative_from_output(y));
        }
        match act {
            Activation::Tanh => each(Activation::Tanh, d, y),
            Activation::Relu => each(Activation::Relu, d, y),
        }
    }
}

/// tanh as a [13/6] rational approximation on [−7.9053, 7.9053] (beyond, tanh rounds to ±1 in
/// f32): the form Eigen and TensorFlow use, vectorizable, within a few ulp of libm's `tanhf` and
/// about 10× faster — tanh dominated the update's time otherwise.
#[inline(always)]
pub fn fast_tanh(x: f32) -> f32 {
    let c = x.clamp(-7.905_311, 7.905_311);
    let x2 = c * c;
    let mut p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    p = x2 * p + -8.604_672e-11;
    p = x2 * p + 5.122_297e-8;
    p = x2 * p + 1.485_722_4e-5;
    p = x2 * p + 6.372_619_3e-4;
    p = x2 * p + 4.893_524_6e-3;
    p *= c;
    let mut q = x2 * 1.198_258_4e-6 + 1.185_347e-4;
    q = x2 * q + 2.268_434_6e-3;
    q = x2 * q + 4.893_525e-3;
    if x.is_nan() { x } else { p / q }
}

/// Where one layer's parameters sit in the MLP's slice.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layer {
    pub inputs: usize,
    pub outputs: usize,
    /// Offset of W (outputs × inputs, column-major).
    pub weight: usize,
    /// Offset of the bias (outputs).
    pub bias: usize,
}

/// The sizes of an MLP: `sizes[0]` inputs, hidden layers, `sizes[last]` outputs.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct MlpShape {
    pub sizes: Vec<usize>,
    pub activation: Activation,
}

impl MlpShape {
    pub fn layers(&self) -> Vec<Layer> {
        let mut offset = 0;
        self.sizes
            .windows(2)
            .map(|w| {
                let (inputs, outputs) = (w[0], w[1]);
                let layer = Layer {
                    inputs,
                    outputs,
                    weight: offset,
                    bias: offset + inputs * outputs,
                };
                offset += inputs * outputs + outputs;
                layer
            })
            .collect()
    }

    pub fn param_count(&self) -> usize {
        self.layers()
            .iter()
            .map(|l| l.inputs * l.outputs + l.outputs)
            .sum()
    }

    pub fn inputs(&self) -> usize {
        self.sizes[0]
    }

    pub fn outputs(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// Orthogonal weights with gain √2 for hidden layers and `output_gain` for the output layer,
    /// zero biases (the initialization of the PPO implementations in Baselines and CleanRL).
    pub fn init(&self, output_gain: f64, rng: &mut (impl Rng + ?Sized)) -> Vec<f32> {
        let mut params = vec![0.0; self.param_count()];
        let layers = self.layers();
        for (i, layer) in layers.iter().enumerate() {
            let gain = if i + 1 == layers.len() {
                output_gain
            } else {
                2f64.sqrt()
            };
            let w = orthogonal(layer.outputs, layer.inputs, gain, rng);
            params[layer.weight..layer.weight + w.len()].copy_from_slice(&w);
        }
        params
    }

    /// PyTorch's default for `nn.Linear` (SB3 with `ortho_init = False`): weights by
    /// kaiming_uniform_(a = √5) and biases alike, both U(−1/√fan_in, 1/√fan_in); weights, then
    /// the bias, layer by layer.
    pub fn init_torch(&self, rng: &mut (impl Rng + ?Sized)) -> Vec<f32> {
        let mut params = vec![0.0; self.param_count()];
        for layer in self.layers() {
            let bound = 1.0 / (layer.inputs as f64).sqrt();
            let count = layer.inputs * layer.outputs + layer.outputs;
            for p in &mut params[layer.weight..layer.weight + count] {
                *p = rng.random_range(-bound..bound) as f32;
            }
        }
        params
    }

    /// Runs the MLP on `cache.acts[0]` (inputs × batch), leaving every layer's output in the cache.
    pub fn forward(&self, params: &[f32], cache: &mut ForwardCache) {
        let layers = self.layers();
        let batch = cache.acts[0].ncols();
        cache
            .acts
            .resize_with(layers.len() + 1, || DMatrix::zeros(0, 0));
        for (i, layer) in layers.iter().enumerate() {
            let (before, after) = cache.acts.split_at_mut(i + 1);
            let input = &before[i];
            let out = &mut after[0];
            if out.shape() != (layer.outputs, batch) {
                *out = DMatrix::zeros(layer.outputs, batch);
            }
            let bias = &params[layer.bias..layer.bias + layer.outputs];
            for column in out.as_mut_slice().chunks_exact_mut(layer.outputs) {
                column.copy_from_slice(bias);
            }
            let w = &params[layer.weight..layer.bias];
            if batch == 1 {
                // One sample (an actor's step): out += W · x as column axpys, which vectorize;
                // a gemm's packing would cost more than the product.
                let out = out.as_mut_slice();
                for (column, &x) in w.chunks_exact(layer.outputs).zip(input.as_slice()) {
                    for (o, &wi) in out.iter_mut().zip(column) {
                        *o += wi * x;
                    }
                }
            } else {
                let w = Operand::new(w, layer.outputs, layer.inputs);
                gemm(1.0, w, Operand::of(input), 1.0, out.as_mut_slice());
            }
            if i + 1 < layers.len() {
                self.activation.apply_all(out.as_mut_slice());
            }
        }
    }
}

/// Every layer's output of one forward pass: `acts[0]` is the input, `acts[last]` the output.
/// `deltas[j]` is backpropagation's space for ∂loss/∂acts[j] (hidden layers), kept
/// here so that repeated passes allocate nothing.
#[derive(Debug, Clone)]
pub struct ForwardCache {
    pub acts: Vec<DMatrix<f32>>,
    pub deltas: Vec<DMatrix<f32>>,
}

impl ForwardCache {
    pub fn new(inputs: usize, batch: usize) -> ForwardCache {
        ForwardCache {
            acts: vec![DMatrix::zeros(inputs, batch)],
            deltas: Vec::new(),
        }
    }

    /// The input matrix, resized to `batch` columns; fill it before `forward`.
    pub fn input_mut(&mut self, batch: usize) -> &mut DMatrix<f32> {
        let inputs = self.acts[0].nrows();
        if self.acts[0].ncols() != batch {
            self.acts[0] = DMatrix::zeros(inputs, batch);
        }
        &mut self.acts[0]
    }

    pub fn output(&self) -> &DMatrix<f32> {
        self.acts.last().expect("forward has run")
    }
}

/// A `rows × cols` orthogonal matrix times `gain`, column-major, as PyTorch's `orthogonal_` draws
/// it: QR of a Gaussian matrix, Q's columns signed by diag(R).
fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut (impl Rng + ?Sized)) -> Vec<f32> {
    let (tall, short) = (rows.max(cols), rows.min(cols));
    let g = nalgebra::DMatrix::<f64>::from_fn(tall, short, |_, _| rng.sample(StandardNormal));
    let qr = g.qr();
    let (mut q, r) = (qr.q(), qr.r());
    for j in 0..short {
        if r[(j, j)] < 0.0 {
            q.column_mut(j).neg_mut();
        }
    }
    let w = if rows >= cols { q } else { q.transpose() };
    w.iter().map(|&x| (x * gain) as f32).collect()
}
