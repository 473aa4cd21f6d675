//! Small device tensors a forward builds from host values at fixed shapes: the sine-cosine
//! time embeddings, the level ids, the training sequence's attention mask. A model keeps each
//! once made ([`Constants`]), so its forward uploads nothing per call: no staging copy or fill
//! for the host to issue while the GPU waits, and nothing that a captured CUDA graph would
//! replay from host memory since reused.

use std::sync::{Arc, Mutex};

use burn::prelude::*;
use sampo_ops::kept::{kept, On, Shelf};
use sampo_ops::mask::SequenceMask;

/// The constants a model has made so far, on each device it ran on (a device and its
/// autodiff version apart: [`On`]); shared by its clones.
#[derive(Clone, Default)]
pub struct Constants(Arc<Mutex<Kept>>);

#[derive(Default)]
struct Kept {
    /// By the frames' indices, the width and the device.
    times: Shelf<(Vec<usize>, usize, On), Tensor<2>>,
    /// By the id row's name and the device.
    ids: Shelf<(IdRow, On), Tensor<2, Int>>,
    /// By the prefix length, the future frames, whether every prompt is withheld and the
    /// device.
    masks: Shelf<(usize, usize, bool, On), SequenceMask>,
}

/// Which row of level ids.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IdRow {
    /// Every position of a future frame, `[1, N]`.
    FutureFrame,
    /// One position of future scale `s`, `[1, 1]`.
    Scale(usize),
}

impl Constants {
    /// [`sincos_time_embedding`] of `frames`, made once per device.
    pub fn time(&self, frames: &[usize], width: usize, device: &Device) -> Tensor<2> {
        kept(&mut self.lock().times, (frames.to_vec(), width, On::of(device)), || sincos_time_embedding(frames, width, device))
    }

    /// The level ids `row`, `make` run the first time on `device`.
    pub fn ids(&self, row: IdRow, device: &Device, make: impl FnOnce() -> Tensor<2, Int>) -> Tensor<2, Int> {
        kept(&mut self.lock().ids, (row, On::of(device)), make)
    }

    /// The training sequence's mask for a `prefix` and `future_frames` (with `withheld`, the
    /// one hiding the prompt slot from every sample, which serves a batch of any size), `make`
    /// run the first time on `device`.
    pub fn mask(&self, prefix: usize, future_frames: usize, withheld: bool, device: &Device, make: impl FnOnce() -> SequenceMask) -> SequenceMask {
        kept(&mut self.lock().masks, (prefix, future_frames, withheld, On::of(device)), make)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Kept> {
        self.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// How many constants are kept (tests).
    #[cfg(test)]
    fn count(&self) -> usize {
        let kept = self.lock();
        kept.times.len() + kept.ids.len() + kept.masks.len()
    }
}

impl std::fmt::Debug for Constants {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Constants")
    }
}

/// Fixed 1-D sine-cosine embedding of frame indices `frames`, `[len, width]`.
pub fn sincos_time_embedding(frames: &[usize], width: usize, device: &Device) -> Tensor<2> {
    let half = width / 2;
    let mut data = vec![0f32; frames.len() * width];
    for (r, &t) in frames.iter().enumerate() {
        for i in 0..half {
            let freq = 1.0 / 10000f64.powf(i as f64 / half as f64);
            data[r * width + i] = (t as f64 * freq).sin() as f32;
            data[r * width + half + i] = (t as f64 * freq).cos() as f32;
        }
    }
    sampo_ops::device::upload(&data, [frames.len(), width], device)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A constant is made once per key and device, and comes back with the values it was made
    /// with.
    #[test]
    fn each_constant_is_made_once() {
        let device = Device::flex();
        let constants = Constants::default();
        let first = constants.time(&[0, 1], 4, &device);
        let again = constants.clone().time(&[0, 1], 4, &device);
        assert_eq!(first.to_data(), again.to_data());
        assert_eq!(constants.count(), 1, "a clone shares what is kept");
        constants.time(&[1], 4, &device);
        let mut made = 0;
        for _ in 0..2 {
            constants.ids(IdRow::Scale(2), &device, || {
                made += 1;
                Tensor::full([1, 1], 3, &device)
            });
        }
        assert_eq!((made, constants.count()), (1, 3));
        let on_autodiff = constants.time(&[0, 1], 4, &device.clone().autodiff());
        assert_eq!(on_autodiff.to_data(), first.to_data());
        assert_eq!(constants.count(), 4, "another device, another constant");
    }
}
