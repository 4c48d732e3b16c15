//! Backpropagation through an MLP forward pass of [`policy::mlp`], as batched matrix products.

use nalgebra::DMatrix;
use policy::linalg::{Operand, gemm};
use policy::mlp::{ForwardCache, MlpShape};

/// Writes ∂loss/∂params into `grad` (same layout as the MLP's parameters), given
/// `d_out` = ∂loss/∂output (outputs × batch) of the forward pass left in `cache`.
pub fn backward(
    shape: &MlpShape,
    params: &[f32],
    cache: &ForwardCache,
    d_out: DMatrix<f32>,
    grad: &mut [f32],
) {
    let layers = shape.layers();
    let mut delta = d_out;
    for (i, layer) in layers.iter().enumerate().rev() {
        if i + 1 < layers.len() {
            // Through the activation: its derivative from the layer's own output.
            let out = &cache.acts[i + 1];
            let act = shape.activation;
            delta.zip_apply(out, |d, y| *d *= act.derivative_from_output(y));
        }
        let input = &cache.acts[i];
        let dw = &mut grad[layer.weight..layer.bias];
        gemm(1.0, Operand::of(&delta), Operand::of(input).t(), 0.0, dw);
        let db = &mut grad[layer.bias..layer.bias + layer.outputs];
        db.fill(0.0);
        for column in delta.as_slice().chunks_exact(layer.outputs) {
            for (b, d) in db.iter_mut().zip(column) {
                *b += d;
            }
        }
        if i > 0 {
            let mut prev = DMatrix::zeros(layer.inputs, delta.ncols());
            let w = Operand::new(
                &params[layer.weight..layer.bias],
                layer.outputs,
                layer.inputs,
            );
            gemm(1.0, w.t(), Operand::of(&delta), 0.0, prev.as_mut_slice());
            delta = prev;
        }
    }
}
