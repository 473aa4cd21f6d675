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
