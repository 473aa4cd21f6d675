//! The transformer block's feed-forward layer, `fc2(gelu(fc1(x)))`: on a LibTorch GPU, one node
//! of burn's graph that keeps `fc1(x)` and computes the GELU again in its backward (see
//! `torch::mlp`: its output is not kept, four times the width per token in every block);
//! elsewhere the two linear layers and burn's GELU composed, as the CPU path has always run.

use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::activation::gelu;

use crate::linear;

/// `fc2(gelu(fc1(x)))` over the last axis of `x`.
///
/// # Shapes
/// `x: [..., d_in]` → `[..., d_out]` (`fc1: d_in → d_hidden`, `fc2: d_hidden → d_out`)
pub fn forward<const D: usize>(fc1: &Linear, fc2: &Linear, x: Tensor<D>) -> Tensor<D> {
    #[cfg(feature = "tch")]
    if let (Some(b1), Some(b2), true) = (&fc1.bias, &fc2.bias, crate::torch::on_gpu(&x)) {
        if let Some(y) = crate::torch::mlp(&x, [&fc1.weight.val(), &fc2.weight.val()], [&b1.val(), &b2.val()]) {
            return y;
        }
    }
    composed(fc1, fc2, x)
}

/// The layer as its parts: two linear layers and burn's GELU.
pub(crate) fn composed<const D: usize>(fc1: &Linear, fc2: &Linear, x: Tensor<D>) -> Tensor<D> {
    linear::forward(fc2, gelu(linear::forward(fc1, x)))
}
