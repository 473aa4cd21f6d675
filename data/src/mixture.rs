//! The indexed mixture and its clip sampler.
//!
//! Which clip fills slot `j` of global batch `g` is a pure function of `(seed, g, j)`: a
//! ChaCha8 stream keyed by their hash picks the dataset by normalised weight, the episode
//! uniformly, and the start uniformly over valid positions. A worker takes its own slots, so
//! the sample stream does not depend on the number of workers, and resuming at step `g`
//! needs nothing but `g`.

use std::path::PathBuf;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sampo_config::MixtureConfig;
use serde::{Deserialize, Serialize};

use sampo_store::Store;

use crate::{DataError, Episode};

/// `train` or `test` episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Split {
    /// `train_eps_*.npz`.
    Train,
    /// `test_eps_*.npz` (validation).
    Test,
}

impl Split {
    fn prefix(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }
}

/// One episode file and its length.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEntry {
    /// File name inside the dataset folder.
    pub file: String,
    /// Frames.
    pub len: usize,
}

/// A dataset's episodes, listed once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetIndex {
    /// Folder name.
    pub name: String,
    /// Frame stride of a clip.
    pub step: f64,
    /// Normalised weight.
    pub weight: f64,
    /// Training episodes, by file name.
    pub train: Vec<EpisodeEntry>,
    /// Validation episodes, by file name.
    pub test: Vec<EpisodeEntry>,
}

/// Every dataset of a mixture, indexed, and the store its episodes are read from.
#[derive(Debug, Clone)]
pub struct MixtureIndex {
    /// The data root (a path or a `file://`, `s3://`, `gs://`, `az://` URL).
    pub store: Store,
    /// Datasets in mixture order.
    pub datasets: Vec<DatasetIndex>,
}

/// Which frames of which episode make a clip.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ClipRef {
    /// Dataset index in the mixture.
    pub dataset: usize,
    /// Episode index within the split.
    pub episode: usize,
    /// Frame indices into the episode (the last frame repeats past the end).
    pub frames: Vec<usize>,
}

/// A clip ready for a model.
#[derive(Debug, Clone, PartialEq)]
pub struct Clip {
    /// `[T, 3, H, W]` in `[-1, 1]`.
    pub frames: Vec<f32>,
    /// `[T, A]`, zero-padded (or truncated) to the model's action width.
    pub actions: Vec<f32>,
    /// `[T]`, when the dataset records rewards.
    pub rewards: Option<Vec<f32>>,
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of a sampling coordinate; distinct splits never share streams.
fn slot_key(seed: u64, split: Split, step: u64, slot: u64) -> u64 {
    let split_tag = match split {
        Split::Train => 0x7472_6169_6e00_0000,
        Split::Test => 0x7465_7374_0000_0000,
    };
    splitmix64(splitmix64(splitmix64(seed ^ split_tag) ^ step) ^ slot)
}

fn list_split(store: &Store, dataset: &str, split: Split) -> Result<Vec<EpisodeEntry>, DataError> {
    let prefix = format!("{}_eps_", split.prefix());
    let files: Vec<String> = store
        .list(dataset)?
        .into_iter()
        .filter_map(|key| key.rsplit('/').next().map(str::to_string))
        .filter(|n| n.starts_with(&prefix) && n.ends_with(".npz"))
        .collect();
    files
        .into_iter()
        .map(|file| {
            let key = format!("{dataset}/{file}");
            let len = Episode::from_npz(&store.get(&key)?, &episode_name(store, &key))?.len;
            Ok(EpisodeEntry { file, len })
        })
        .collect()
}

/// How an episode is named in errors: its full path or URL.
fn episode_name(store: &Store, key: &str) -> PathBuf {
    PathBuf::from(format!("{}/{key}", store.url()))
}

impl MixtureIndex {
    /// Lists every dataset of `mixture` under `root` (a path or URL); each needs train episodes.
    pub fn build(root: &str, mixture: &MixtureConfig) -> Result<Self, DataError> {
        let store = Store::open(root)?;
        let weights = mixture.normalised_weights();
        let datasets = mixture
            .datasets
            .iter()
            .zip(weights)
            .map(|(spec, weight)| {
                let train = list_split(&store, &spec.name, Split::Train)?;
                if train.is_empty() {
                    return Err(DataError::EmptyDataset { path: episode_name(&store, &spec.name), split: "train".into() });
                }
                let test = list_split(&store, &spec.name, Split::Test)?;
                Ok(DatasetIndex { name: spec.name.clone(), step: spec.step, weight, train, test })
            })
            .collect::<Result<_, _>>()?;
        Ok(MixtureIndex { store, datasets })
    }

    fn episodes(&self, dataset: usize, split: Split) -> &[EpisodeEntry] {
        let d = &self.datasets[dataset];
        match split {
            Split::Train => &d.train,
            // A dataset without test episodes validates on its training episodes.
            Split::Test if d.test.is_empty() => &d.train,
            Split::Test => &d.test,
        }
    }

    /// The clip of slot `slot` of global batch `step`: a pure function of its arguments.
    pub fn clip_ref(&self, split: Split, seed: u64, step: u64, slot: u64, seq_len: usize) -> ClipRef {
        let mut rng = ChaCha8Rng::seed_from_u64(slot_key(seed, split, step, slot));
        let u: f64 = rng.random();
        let mut acc = 0.0;
        let mut dataset = self.datasets.len() - 1;
        for (i, d) in self.datasets.iter().enumerate() {
            acc += d.weight;
            if u < acc {
                dataset = i;
                break;
            }
        }
        let episodes = self.episodes(dataset, split);
        let episode = rng.random_range(0..episodes.len());
        let len = episodes[episode].len;
        let step_size = self.datasets[dataset].step;
        // Offsets round(i·step) so fractional strides (66.6) keep their average rate.
        let offsets: Vec<usize> = (0..seq_len).map(|i| (i as f64 * step_size).round() as usize).collect();
        let span = offsets.last().copied().unwrap_or(0) + 1;
        let start = if len > span { rng.random_range(0..=len - span) } else { 0 };
        let frames = offsets.iter().map(|o| (start + o).min(len - 1)).collect();
        ClipRef { dataset, episode, frames }
    }

    /// Store key of an episode file, `<dataset>/<file>`.
    pub fn episode_key(&self, dataset: usize, split: Split, episode: usize) -> String {
        format!("{}/{}", self.datasets[dataset].name, self.episodes(dataset, split)[episode].file)
    }

    /// Reads a clip: frames resized to `image_size`, actions padded to `action_dim`.
    pub fn load_clip(&self, split: Split, r: &ClipRef, image_size: usize, action_dim: usize) -> Result<Clip, DataError> {
        let key = self.episode_key(r.dataset, split, r.episode);
        let ep = Episode::from_npz(&self.store.get(&key)?, &episode_name(&self.store, &key))?;
        Ok(clip_from_episode(&ep, &r.frames, image_size, action_dim))
    }
}

/// Cuts `frames` out of an episode into model layout.
pub fn clip_from_episode(ep: &Episode, frames: &[usize], image_size: usize, action_dim: usize) -> Clip {
    let n = image_size * image_size;
    let mut out = Vec::with_capacity(frames.len() * 3 * n);
    let mut actions = Vec::with_capacity(frames.len() * action_dim);
    for &t in frames {
        let rgb = resize_rgb(ep.frame(t), ep.height, ep.width, image_size);
        for c in 0..3 {
            out.extend((0..n).map(|i| rgb[i * 3 + c] as f32 / 127.5 - 1.0));
        }
        let a = &ep.actions[t * ep.action_dim..(t + 1) * ep.action_dim];
        actions.extend((0..action_dim).map(|i| a.get(i).copied().unwrap_or(0.0)));
    }
    let rewards = ep.rewards.as_ref().map(|r| frames.iter().map(|&t| r[t]).collect());
    Clip { frames: out, actions, rewards }
}

/// Box-filter resize of an RGB frame to `size × size` (each output averages its source cell).
fn resize_rgb(src: &[u8], h: usize, w: usize, size: usize) -> Vec<u8> {
    if h == size && w == size {
        return src.to_vec();
    }
    let mut out = vec![0u8; size * size * 3];
    for y in 0..size {
        let (y0, y1) = (y * h / size, ((y + 1) * h).div_ceil(size).max(y * h / size + 1));
        for x in 0..size {
            let (x0, x1) = (x * w / size, ((x + 1) * w).div_ceil(size).max(x * w / size + 1));
            for c in 0..3 {
                let mut acc = 0u32;
                for sy in y0..y1 {
                    for sx in x0..x1 {
                        acc += src[(sy * w + sx) * 3 + c] as u32;
                    }
                }
                out[(y * size + x) * 3 + c] = (acc as f32 / ((y1 - y0) * (x1 - x0)) as f32).round() as u8;
            }
        }
    }
    out
}
