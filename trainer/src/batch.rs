//! Clips → tensors, and the prefetching thread that keeps the next batches ready.

use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

use burn::prelude::*;
use sampo_data::{Clip, DataError, MixtureIndex, Split};

/// A batch of clips as tensors.
#[derive(Debug, Clone)]
pub struct ClipBatch {
    /// `[batch, T, 3, H, W]` in `[-1, 1]`.
    pub frames: Tensor<5>,
    /// `[batch, T, A]`.
    pub actions: Tensor<3>,
    /// `[batch, T]`, when every clip has rewards.
    pub rewards: Option<Tensor<2>>,
    /// Motion prompts `[batch, 3, H, W]` (zeros where withheld) and which clips have one;
    /// `None` when no clip of the batch has a prompt.
    pub prompts: Option<(Tensor<4>, Vec<bool>)>,
}

/// Stacks clips of `t` frames of `size`² pixels and `a`-wide actions.
pub fn collate(clips: &[Clip], t: usize, size: usize, a: usize, device: &Device) -> ClipBatch {
    let b = clips.len();
    let frames: Vec<f32> = clips.iter().flat_map(|c| c.frames.iter().copied()).collect();
    let actions: Vec<f32> = clips.iter().flat_map(|c| c.actions.iter().copied()).collect();
    let rewards = clips
        .iter()
        .map(|c| c.rewards.clone())
        .collect::<Option<Vec<_>>>()
        .map(|r| Tensor::from_data(TensorData::new(r.concat(), [b, t]), device));
    let prompts = clips.iter().any(|c| c.prompt.is_some()).then(|| {
        let n = 3 * size * size;
        let images: Vec<f32> = clips.iter().flat_map(|c| c.prompt.clone().unwrap_or_else(|| vec![0.0; n])).collect();
        let keep = clips.iter().map(|c| c.prompt.is_some()).collect();
        (Tensor::from_data(TensorData::new(images, [b, 3, size, size]), device), keep)
    });
    ClipBatch {
        frames: Tensor::from_data(TensorData::new(frames, [b, t, 3, size, size]), device),
        actions: Tensor::from_data(TensorData::new(actions, [b, t, a]), device),
        rewards,
        prompts,
    }
}

/// What to read for each step.
#[derive(Debug, Clone)]
pub struct StreamSpec {
    /// Which episodes.
    pub split: Split,
    /// Sampler seed.
    pub seed: u64,
    /// This rank's slots of every global batch.
    pub slots: std::ops::Range<u64>,
    /// Frames per clip.
    pub seq_len: usize,
    /// Frame side length.
    pub image_size: usize,
    /// Action width.
    pub action_dim: usize,
}

/// Reads the clips of this rank's slots of global batch `step`.
pub fn read_step(index: &MixtureIndex, spec: &StreamSpec, step: u64) -> Result<Vec<Clip>, DataError> {
    spec.slots
        .clone()
        .map(|slot| index.load_slot(spec.split, spec.seed, step, slot, spec.seq_len, spec.image_size, spec.action_dim))
        .collect()
}

/// A background thread reading steps `start..end` ahead of the trainer (two batches deep).
pub struct Prefetcher {
    rx: Receiver<Result<Vec<Clip>, DataError>>,
}

impl Prefetcher {
    /// Starts reading.
    pub fn spawn(index: Arc<MixtureIndex>, spec: StreamSpec, steps: std::ops::Range<u64>) -> Self {
        let (tx, rx) = sync_channel(2);
        std::thread::spawn(move || {
            for step in steps {
                let batch = read_step(&index, &spec, step);
                let failed = batch.is_err();
                if tx.send(batch).is_err() || failed {
                    return;
                }
            }
        });
        Prefetcher { rx }
    }

    /// The next step's clips (blocks while the reader is behind).
    pub fn next(&self) -> Result<Vec<Clip>, DataError> {
        self.rx.recv().expect("prefetch thread ended early")
    }
}
