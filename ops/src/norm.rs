//! Layer and group normalisation, and the SiLU that follows a group norm in the tokenizer:
//! torch's fused kernels on the LibTorch backend (feature `tch`), burn's modules on any other.

use burn::nn::{GroupNorm, LayerNorm};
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

/// `gn` applied to `x: [batch, channels, …]`: torch's fused kernel on a LibTorch GPU, burn's
/// [`GroupNorm::forward`] elsewhere. The CPU keeps burn's composed arithmetic, which the
/// Python package (`python/sampo_torch`) reproduces bit for bit.
pub fn group_norm<const D: usize>(gn: &GroupNorm, x: Tensor<D>) -> Tensor<D> {
    #[cfg(feature = "tch")]
    if let (Some(gamma), Some(beta), true) = (&gn.gamma, &gn.beta, crate::torch::on_gpu(&x)) {
        if let Some(y) = crate::torch::group_norm(&x, gn.num_groups, gamma.val(), beta.val(), gn.epsilon) {
            return y;
        }
    }
    gn.forward(x)
}

/// SiLU, `x·σ(x)`: torch's kernel on a LibTorch GPU, burn's elsewhere (as [`group_norm`]).
pub fn silu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    #[cfg(feature = "tch")]
    if crate::torch::on_gpu(&x) {
        if let Some(y) = crate::torch::silu(&x) {
            return y;
        }
    }
    burn::tensor::activation::silu(x)
}
