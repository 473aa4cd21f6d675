//! Dropout: torch's kernel on the LibTorch backend (feature `tch`; on a GPU one fused pass each
//! way, keeping a bool mask for the backward), burn's [`Dropout::forward`] on any other (a
//! Bernoulli draw and two multiplies forward, keeping the mask in the input's precision).
//! Active as burn's is: in a layer that trains, on an autodiff device.

use burn::nn::Dropout;
use burn::prelude::*;

/// `layer` applied to `x`.
///
/// # Shapes
/// `x: [..., any]` → the same
pub fn forward<const D: usize>(layer: &Dropout, x: Tensor<D>) -> Tensor<D> {
    #[cfg(feature = "tch")]
    if layer.prob > 0.0 && layer.training.is_enabled() && x.device().is_autodiff() {
        if let Some(y) = crate::torch::dropout(&x, layer.prob) {
            return y;
        }
    }
    layer.forward(x)
}
