//! The loader's host batches as tensors on the training device, uploaded without waiting for
//! the kernels already queued there (see [`upload`]), so the next batch can be prepared while
//! the GPU still runs the current step.

use burn::prelude::*;
use sampo_data::loader::ClipBatch;
use sampo_ops::device::upload;

/// A [`ClipBatch`] as tensors.
#[derive(Debug, Clone)]
pub struct ClipTensors {
    /// `[batch, T, 3, H, W]` in `[-1, 1]`.
    pub frames: Tensor<5>,
    /// Motion prompts `[batch, 3, H, W]` and which clips keep theirs.
    pub prompts: Option<(Tensor<4>, Vec<bool>)>,
}

impl ClipTensors {
    /// Uploads a batch's frames and prompts.
    pub fn of(b: &ClipBatch, device: &Device) -> Self {
        let (n, t, s) = (b.batch, b.frames_per_clip, b.size);
        ClipTensors {
            frames: upload(&b.frames, [n, t, 3, s, s], device),
            prompts: b.prompts.as_ref().map(|(images, keep)| (upload(images, [n, 3, s, s], device), keep.clone())),
        }
    }
}

/// The actions leading into each future frame, `[batch, T − context, A]`.
pub fn leading_actions(b: &ClipBatch, context: usize, device: &Device) -> Tensor<3> {
    upload(&b.leading_actions(context), [b.batch, b.frames_per_clip - context, b.action_dim], device)
}

/// The rewards for reaching each future frame, `[batch, T − context]`.
pub fn leading_rewards(b: &ClipBatch, context: usize, device: &Device) -> Option<Tensor<2>> {
    b.leading_rewards(context).map(|r| upload(&r, [b.batch, b.frames_per_clip - context], device))
}
