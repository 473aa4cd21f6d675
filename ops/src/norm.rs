//! Layer normalisation: torch's fused kernel on the LibTorch backend (feature `tch`), burn's
//! [`LayerNorm::forward`] on any other.

use burn::nn::LayerNorm;
use burn::prelude::*;

/// `ln` applied to the last axis of `x`.
///
/// burn keeps a norm's epsilon private: the fused path uses [`burn::nn::LayerNormConfig`]'s default,
/// which is what every norm in SAMPO's models is built with.
pub fn layer_norm<const D: usize>(ln: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    #[cfg(feature = "tch")]
    if let Some(beta) = &ln.beta {
        let epsilon = burn::nn::LayerNormConfig::new(1).epsilon;
        if let Some(y) = crate::torch::layer_norm(&x, ln.gamma.val(), beta.val(), epsilon) {
            return y;
        }
    }
    ln.forward(x)
}
