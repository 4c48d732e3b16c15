//! Backpropagation through an MLP forward pass of [`policy::mlp`], as batched matrix products.

use nalgebra::DMatrix;
use policy::linalg::{Operand, gemm};
use policy::mlp::{ForwardCache, MlpShape};

/// Writes ∂loss/∂params into `grad` (same layout as the MLP's parameters), given
/// `d_out` = ∂loss/∂output (outputs × batch) of the forward pass left in `cache`. The deltas of
/// the hidden layers go into `cache.deltas`, reused from call to call (the gemm writes them
/// whole: with β = 0 it reads nothing of its output).
pub fn backward(
    shape: &MlpShape,
    params: &[f32],
    cache: &mut ForwardCache,
    mut d_out: DMatrix<f32>,
    grad: &mut [f32],
) {
    let layers = shape.layers();
    let batch = d_out.ncols();
    cache
        .deltas
        .resize_with(layers.len(), || DMatrix::zeros(0, 0));
    for (i, layer) in layers.iter().enumerate().rev() {
        // Layer i's delta (outputs × batch): d_out for the last, else what layer i + 1 left.
        let (lower, upper) = cache.deltas.split_at_mut(i + 1);
        let delta = if i + 1 == layers.len() {
            &mut d_out
        } else {
            &mut upper[0]
        };
        if i + 1 < layers.len() {
            // Through the activation: its derivative from the layer's own output.
            shape
                .activation
                .scale_by_derivative(delta.as_mut_slice(), cache.acts[i + 1].as_slice());
        }
        let input = &cache.acts[i];
        let dw = &mut grad[layer.weight..layer.bias];
        gemm(1.0, Operand::of(delta), Operand::of(input).t(), 0.0, dw);
        let db = &mut grad[layer.bias..layer.bias + layer.outputs];
        db.fill(0.0);
        for column in delta.as_slice().chunks_exact(layer.outputs) {
            for (b, d) in db.iter_mut().zip(column) {
                *b += d;
            }
        }
        if i > 0 {
            let prev = &mut lower[i];
            if prev.shape() != (layer.inputs, batch) {
                *prev = DMatrix::zeros(layer.inputs, batch);
            }
            let w = Operand::new(
                &params[layer.weight..layer.bias],
                layer.outputs,
                layer.inputs,
            );
            gemm(1.0, w.t(), Operand::of(delta), 0.0, prev.as_mut_slice());
        }
    }
}
