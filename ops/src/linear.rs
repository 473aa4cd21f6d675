//! Linear layers: torch's `linear` on the LibTorch backend (feature `tch`: the bias rides in
//! the matmul's epilogue), burn's [`Linear::forward`] on any other.

use burn::nn::Linear;
use burn::prelude::*;

/// `layer` applied to the last axis of `x`.
pub fn forward<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    #[cfg(feature = "tch")]
    if let Some(y) = crate::torch::linear(&x, &layer.weight.val(), layer.bias.as_ref().map(|b| b.val()).as_ref()) {
        return y;
    }
    layer.forward(x)
}

/// [`forward`] on a LibTorch GPU, burn's [`Linear::forward`] elsewhere (the bias added in a
/// pass of its own): for layers whose CPU arithmetic the Python package (`python/sampo_torch`)
/// reproduces bit for bit, the tokenizer's attention projections.
pub fn forward_fused_on_gpu<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    #[cfg(feature = "tch")]
    if crate::torch::on_gpu(&x) {
        return forward(layer, x);
    }
    layer.forward(x)
}
