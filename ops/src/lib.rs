//! The tensor operators SAMPO is built from, each tested against an independent reference
//! (PyTorch fixtures made by `ops/fixtures/make_fixtures.py`, or hand-computed values).
//!
//! # Brief overview
//! - [`resize`]: area (adaptive average pooling) and bicubic (A = −0.75) resizes as separable
//!   matrix products, matching PyTorch's `F.interpolate`.
//! - [`quant`]: [`MultiScaleQuantizer`], VAR-style residual quantisation over scales with the
//!   shared Phi refiners, its straight-through output and VQ loss, and teacher-forcing inputs.
//! - [`attention`]: multi-head scaled dot-product attention with a block mask, and under a
//!   training sequence's mask by query chunks.
//! - [`mask`]: token levels, the block-causal attention mask and [`mask::SequenceMask`], its
//!   query chunks.
//! - [`norm`]: layer and group normalisation, and SiLU.
//! - [`conv`]: 2-D convolution.
//! - [`checkpoint`]: activation checkpointing (a block recomputed in the backward).
//! - [`linear`]: linear layers.
//! - [`mlp`]: the transformer block's feed-forward layer (its GELU recomputed in the backward
//!   on a GPU).
//! - [`dropout`]: the dropout layer.
//! - [`loss`]: scale weights `λ_l` and the scale-weighted cross-entropy.
//! - [`sample`]: top-k / top-p sampling, the full-row sampler and its top-k candidates.
//! - [`adamw`]: AdamW and gradient-norm clipping over flat buffers (torch's fused AdamW on
//!   LibTorch, `torch.optim.AdamW`'s loop on flex).
//! - [`graph`]: CUDA graphs (GPU work recorded once, replayed without the host's launches).
//! - [`trace`]: a Chrome trace of what torch runs (its profiler), to compare steps kernel by kernel.
//! - [`device`]: a [`device::DeviceSpec`] to a burn device (flex, or LibTorch with `tch`),
//!   and host data uploaded to it without draining a GPU's queue.
//! - [`kept`]: device tables made once from host values and kept by a key naming the device.
//! - [`kernels`]: where our own fused kernels (compiled by NVRTC on a GPU) stand.
//!
//! With the `tch` feature, attention, layer norm, linear layers and dropout run as torch's fused
//! kernels on the LibTorch backend, and group norm, SiLU and 2-D convolution on its GPU
//! (`torch`: each one node of burn's graph, differentiated by torch's engine); there the
//! feed-forward layer is one node too, with a backward of its own. The
//! cross-entropy runs as torch's log-softmax with a backward of its own, the AdamW update as
//! torch's fused optimiser kernel, and uploads to a GPU go through torch's pinned host memory.
//!
//! ```
//! use sampo_ops::loss::scale_weights;
//! assert_eq!(scale_weights(&sampo_config::Scales(vec![1, 1])), vec![1.0, 1.0]);
//! ```
#![deny(missing_docs)]

pub mod adamw;
pub mod attention;
pub mod checkpoint;
pub mod conv;
pub mod device;
pub mod dropout;
pub mod graph;
pub mod kept;
pub mod kernels;
pub mod linear;
pub mod loss;
pub mod mask;
pub mod mlp;
pub mod norm;
pub mod quant;
pub mod resize;
pub mod sample;
#[cfg(test)]
mod testing;
#[cfg(feature = "tch")]
mod torch;
pub mod trace;

pub use quant::{MultiScaleQuantizer, Quantized, QuantizerConfig};
pub use sample::SamplingConfig;
