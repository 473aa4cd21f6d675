//! The SAMPO world model (paper §3): the asymmetric multi-scale tokenizer and the
//! scale-wise autoregressive transformer, built from `sampo-ops`.
//!
//! # Brief overview
//! - [`tokenizer::AsymmetricTokenizer`] (`tokenizer::tokenizer(&cfg, &device)`): frames →
//!   context codes over all scales and future codes over sparse scales, and back.
//! - [`transformer::SampoTransformer`] (`transformer::transformer(..)`): context `f_hat` prefix,
//!   one start token per future frame carrying the action, teacher-forcing inputs, block-causal
//!   attention, scale-weighted cross-entropy.
//! - [`rollout`]: autoregressive prediction of future frames (KV cache or full recompute),
//!   scale by scale, with top-k / top-p sampling.
//! - [`params`]: parameter counts against the paper's tables A and B.
//! - [`pretrained`]: LPIPS (the tokenizer's perceptual loss, the evaluator's metric) and the
//!   loader of pretrained weight files.
#![deny(missing_docs)]

pub mod constants;
pub mod params;
pub mod pretrained;
pub mod rollout;
pub mod tokenizer;
pub mod transformer;

use burn::module::{Module, ModuleMapper, Param};
use burn::prelude::*;
use burn::tensor::FloatDType;

/// `module` with every float weight cast to `dtype`.
pub(crate) fn cast_weights<M: Module>(module: M, dtype: FloatDType) -> M {
    struct Cast(FloatDType);
    impl ModuleMapper for Cast {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let dtype = self.0;
            p.map(|t| t.cast(dtype))
        }
    }
    module.map(&mut Cast(dtype))
}
