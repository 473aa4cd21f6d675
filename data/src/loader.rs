//! From the sampler to the step: this rank's slots of every global batch, read ahead on a
//! thread pool of the loader's own, and clips stacked into the contiguous host arrays the
//! model's tensors are made from.

use std::ops::Range;
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

use crate::{Clip, DataError, MixtureIndex, Split};

/// The rows of a per-frame array (`width` values per frame) that lead into frames
/// `context..frames`. Episodes keep the BAIR convention: `action[t]` is applied after
/// `image[t]` and `reward[t]` answers it, so frame `k` is reached by the action recorded at
/// frame `k − 1`, and `reward[k − 1]` is the reward for reaching it.
fn leading(per_frame: &[f32], width: usize, context: usize, frames: usize) -> &[f32] {
    &per_frame[(context - 1) * width..(frames - 1) * width]
}

impl Clip {
    /// The actions leading into frames `context..frames`, `[frames − context, A]`.
    pub fn leading_actions(&self, context: usize, frames: usize, action_dim: usize) -> &[f32] {
        leading(&self.actions, action_dim, context, frames)
    }

    /// The rewards for reaching frames `context..frames`, when the clip has rewards.
    pub fn leading_rewards(&self, context: usize, frames: usize) -> Option<&[f32]> {
        self.rewards.as_deref().map(|r| leading(r, 1, context, frames))
    }
}

/// Clips stacked batch-major into contiguous arrays, in the model's layouts.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipBatch {
    /// Clips.
    pub batch: usize,
    /// Frames per clip.
    pub frames_per_clip: usize,
    /// Frame side length.
    pub size: usize,
    /// Action width.
    pub action_dim: usize,
    /// `[batch, T, 3, H, W]` in `[-1, 1]`.
    pub frames: Vec<f32>,
    /// `[batch, T, A]`.
    pub actions: Vec<f32>,
    /// `[batch, T]`, when every clip has rewards.
    pub rewards: Option<Vec<f32>>,
    /// Motion prompts `[batch, 3, H, W]` (zeros where withheld) and which clips have one;
    /// `None` when no clip of the batch has a prompt.
    pub prompts: Option<(Vec<f32>, Vec<bool>)>,
}

impl ClipBatch {
    /// Stacks clips of `t` frames of `size`² pixels and `a`-wide actions.
    pub fn collate(clips: &[Clip], t: usize, size: usize, a: usize) -> Self {
        let prompts = clips.iter().any(|c| c.prompt.is_some()).then(|| {
            let blank = vec![0.0; 3 * size * size];
            let images = clips.iter().flat_map(|c| c.prompt.as_deref().unwrap_or(&blank).iter().copied()).collect();
            (images, clips.iter().map(|c| c.prompt.is_some()).collect())
        });
        ClipBatch {
            batch: clips.len(),
            frames_per_clip: t,
            size,
            action_dim: a,
            frames: clips.iter().flat_map(|c| c.frames.iter().copied()).collect(),
            actions: clips.iter().flat_map(|c| c.actions.iter().copied()).collect(),
            rewards: clips.iter().map(|c| c.rewards.clone()).collect::<Option<Vec<_>>>().map(|r| r.concat()),
            prompts,
        }
    }

    /// Every clip's [`Clip::leading_actions`] into its frames from `context` on,
    /// `[batch, T − context, A]`.
    pub fn leading_actions(&self, context: usize) -> Vec<f32> {
        let (t, a) = (self.frames_per_clip, self.action_dim);
        self.actions.chunks(t * a).flat_map(|clip| leading(clip, a, context, t).iter().copied()).collect()
    }

    /// Every clip's [`Clip::leading_rewards`], `[batch, T − context]`.
    pub fn leading_rewards(&self, context: usize) -> Option<Vec<f32>> {
        let t = self.frames_per_clip;
        self.rewards.as_ref().map(|r| r.chunks(t).flat_map(|clip| leading(clip, 1, context, t).iter().copied()).collect())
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
    pub slots: Range<u64>,
    /// Frames per clip.
    pub seq_len: usize,
    /// Frame side length.
    pub image_size: usize,
    /// Action width.
    pub action_dim: usize,
}

/// Rank `rank`'s slots of a global batch of `global_batch` clips over `world` ranks: a
/// contiguous share, so the slot order over ranks is the slot order of one rank alone.
pub fn rank_slots(global_batch: usize, rank: usize, world: usize) -> Range<u64> {
    let local = (global_batch / world) as u64;
    rank as u64 * local..(rank as u64 + 1) * local
}

/// Reads the clips of the spec's slots of global batch `step`.
pub fn read_step(index: &MixtureIndex, spec: &StreamSpec, step: u64) -> Result<Vec<Clip>, DataError> {
    spec.slots.clone().map(|slot| read_slot(index, spec, step, slot)).collect()
}

fn read_slot(index: &MixtureIndex, spec: &StreamSpec, step: u64, slot: u64) -> Result<Clip, DataError> {
    index.load_slot(spec.split, spec.seed, step, slot, spec.seq_len, spec.image_size, spec.action_dim)
}

/// [`read_step`] on the threads of `pool`, in slot order: the same clips.
fn read_step_parallel(pool: &rayon::ThreadPool, index: &MixtureIndex, spec: &StreamSpec, step: u64) -> Result<Vec<Clip>, DataError> {
    use rayon::prelude::*;
    pool.install(|| {
        let slots: Vec<u64> = spec.slots.clone().collect();
        slots.par_iter().map(|&slot| read_slot(index, spec, step, slot)).collect()
    })
}

/// Loader threads when the config says 0, of the `cores` a rank has: where the model computes
/// on those cores, half of them (the other half computes); where it runs on a GPU, all but two
/// (the training thread only launches kernels, and one to spare). At least one.
pub fn default_loader_threads(cores: usize, model_on_cpu: bool) -> usize {
    let threads = if model_on_cpu { cores / 2 } else { cores.saturating_sub(2) };
    threads.max(1)
}

/// A background thread reading steps `start..end` ahead of the trainer (two batches deep),
/// each step's clips spread over `threads` loader threads.
pub struct Prefetcher {
    rx: Receiver<Result<Vec<Clip>, DataError>>,
}

impl Prefetcher {
    /// Starts reading.
    pub fn spawn(index: Arc<MixtureIndex>, spec: StreamSpec, steps: Range<u64>, threads: usize) -> Self {
        let threads = threads.max(1);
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
    use crate::synth::{synth_episode, SynthSpec};

    /// Half the cores beside a CPU model, all but two beside a GPU one, never none.
    #[test]
    fn loader_threads_leave_the_model_its_cores() {
        assert_eq!(default_loader_threads(16, true), 8);
        assert_eq!(default_loader_threads(16, false), 14);
        assert_eq!(default_loader_threads(2, false), 1);
        assert_eq!(default_loader_threads(1, true), 1);
    }

    /// Several loader threads read exactly the clips, in the order, one thread reads; the
    /// ranks' slots tile the global batch in order.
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
        let tiles: Vec<u64> = (0..3).flat_map(|r| rank_slots(12, r, 3)).collect();
        assert_eq!(tiles, (0..12).collect::<Vec<_>>());
    }

    /// Frame k's action is the one recorded at k − 1, its reward likewise; collation stacks
    /// clip-major and blanks the prompt of a clip without one.
    #[test]
    fn leading_actions_and_collation_by_hand() {
        let clip = |base: f32, prompt| Clip {
            frames: vec![base; 3 * 3 * 2 * 2],
            actions: (0..6).map(|i| base + i as f32).collect(),
            rewards: Some(vec![base, base + 0.5, base + 0.75]),
            prompt,
            steps: vec![0, 1, 2],
        };
        let a = clip(10.0, Some(vec![1.0; 12]));
        assert_eq!(a.leading_actions(1, 3, 2), &[10.0, 11.0, 12.0, 13.0]);
        assert_eq!(a.leading_actions(2, 3, 2), &[12.0, 13.0]);
        assert_eq!(a.leading_rewards(2, 3), Some(&[10.5][..]));
        let b = ClipBatch::collate(&[a, clip(20.0, None)], 3, 2, 2);
        assert_eq!((b.batch, b.frames.len(), b.actions[6], b.rewards.as_ref().unwrap()[3]), (2, 72, 20.0, 20.0));
        assert_eq!(b.leading_actions(2), vec![12.0, 13.0, 22.0, 23.0]);
        assert_eq!(b.leading_rewards(2), Some(vec![10.5, 20.5]));
        let (prompts, keep) = b.prompts.unwrap();
        assert_eq!((prompts[11], prompts[12], keep), (1.0, 0.0, vec![true, false]));
    }
}
