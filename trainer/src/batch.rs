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

/// Reads a step's clips on `threads` threads of a pool of the loader's own (not the tensor
/// backend's), in slot order: the same clips as [`read_step`].
fn read_step_parallel(pool: &rayon::ThreadPool, index: &MixtureIndex, spec: &StreamSpec, step: u64) -> Result<Vec<Clip>, DataError> {
    use rayon::prelude::*;
    pool.install(|| {
        let slots: Vec<u64> = spec.slots.clone().collect();
        slots
            .par_iter()
            .map(|&slot| index.load_slot(spec.split, spec.seed, step, slot, spec.seq_len, spec.image_size, spec.action_dim))
            .collect()
    })
}

/// Loader threads when the config says 0: half the cores (the other half feeds the
/// accelerator or computes), at least one.
pub fn default_loader_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| (n.get() / 2).max(1))
}

/// A background thread reading steps `start..end` ahead of the trainer (two batches deep),
/// each step's clips spread over `threads` loader threads.
pub struct Prefetcher {
    rx: Receiver<Result<Vec<Clip>, DataError>>,
}

impl Prefetcher {
    /// Starts reading.
    pub fn spawn(index: Arc<MixtureIndex>, spec: StreamSpec, steps: std::ops::Range<u64>, threads: usize) -> Self {
        let (tx, rx) = sync_channel(2);
        std::thread::spawn(move || {
            let pool = (threads > 1).then(|| rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("loader threads"));
            for step in steps {
                let batch = match &pool {
                    Some(pool) => read_step_parallel(pool, &index, &spec, step),
                    None => read_step(&index, &spec, step),
                };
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

#[cfg(test)]
mod tests {
    use super::*;
    use sampo_data::synth::{synth_episode, SynthSpec};

    /// Several loader threads read exactly the clips, in the order, one thread reads.
    #[test]
    fn parallel_loading_reads_the_same_clips_in_slot_order() {
        let dir = tempfile::tempdir().unwrap();
        for (i, name) in ["a", "b"].iter().enumerate() {
            std::fs::create_dir_all(dir.path().join(name)).unwrap();
            for e in 0..3u64 {
                let ep = synth_episode(10 * i as u64 + e, &SynthSpec { frames: 10, size: 32, action_dim: 2, blocks: 1 });
                std::fs::write(dir.path().join(format!("{name}/train_eps_{e:08}.npz")), ep.to_npz().unwrap()).unwrap();
            }
        }
        let mixture: sampo_config::MixtureConfig = toml::from_str("[[datasets]]\nname = \"a\"\nweight = 1\n[[datasets]]\nname = \"b\"\nweight = 2\n").unwrap();
        let index = MixtureIndex::build(dir.path().to_str().unwrap(), &mixture).unwrap();
        let spec = StreamSpec { split: Split::Train, seed: 3, slots: 2..9, seq_len: 4, image_size: 32, action_dim: 2 };
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        for step in 0..5 {
            assert_eq!(read_step_parallel(&pool, &index, &spec, step).unwrap(), read_step(&index, &spec, step).unwrap());
        }
    }
}
