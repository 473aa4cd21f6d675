//! The SAMPO world model (paper §3): the asymmetric multi-scale tokenizer and the
//! scale-wise autoregressive transformer, built from `sampo-ops`.
//!
//! # Brief overview
//! - [`tokenizer::AsymmetricTokenizer`] (`tokenizer::tokenizer(&cfg, &device)`): frames →
//!   context codes over all scales and future codes over sparse scales, and back.
//! - [`transformer::SampoTransformer`] (`transformer::transformer(..)`): context `f_hat` prefix,
//!   one start token per future frame carrying the action, teacher-forcing inputs, block-causal
//!   attention, scale-weighted cross-entropy.
//! - [`params`]: parameter counts against the paper's tables A and B.
//! - [`pretrained`]: LPIPS (the tokenizer's perceptual loss, the evaluator's metric) and the
//!   loader of pretrained weight files.
#![deny(missing_docs)]

pub mod params;
pub mod pretrained;
pub mod rollout;
pub mod tokenizer;
pub mod transformer;
