//! The indexed mixture and its clip sampler.
//!
//! Which clip fills slot `j` of global batch `g` is a pure function of `(seed, g, j)`: a
//! ChaCha8 stream keyed by their hash picks the dataset by normalised weight, the episode
//! uniformly, and the start uniformly over valid positions. A worker takes its own slots, so
//! the sample stream does not depend on the number of workers, and resuming at step `g`
//! needs nothing but `g`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sampo_config::{AugmentConfig, DataFormat, DatasetSpec, MixtureConfig, RldsSpec};
use serde::{Deserialize, Serialize};

use sampo_store::Store;

use crate::augment::{resize_rgb, Augmentation, Rect};
use crate::progress::Progress;
use crate::prompt::{motion_prompt, PromptSpec};
use crate::rlds::{parse_example, read_record, records, shard_split, step_features, Features, RecordError, RecordSpan, RldsLayout};
use crate::{DataError, Episode};

/// How a [`MixtureIndex`] is built and what its clips get.
#[derive(Debug, Clone, Default)]
pub struct IndexOptions {
    /// A JSON file keeping every episode's length between runs (the trainer uses
    /// `<run_dir>/data_index.json`); episodes whose size changed are read again.
    pub cache: Option<PathBuf>,
    /// Skip unreadable episodes with a warning and a count instead of failing.
    pub skip_corrupt: bool,
    /// Augmentation of training clips.
    pub augment: Option<AugmentConfig>,
    /// Motion prompts from each clip's observed frames.
    pub motion_prompt: Option<PromptSpec>,
    /// Frames per training clip: episodes shorter than one clip at their dataset's stride are
    /// skipped and counted, as the public converters skip them. `None` keeps every episode (the
    /// evaluator refuses a protocol longer than its episodes instead).
    pub clip_frames: Option<usize>,
    /// Share of each dataset's training episodes held out as its validation split where it has
    /// no `val_eps_*` files (0: none); at least one episode of a dataset with two or more.
    pub val_fraction: f64,
    /// Training clips pick their future frames at random from a window after the context;
    /// `None`: contiguous clips.
    pub random_train_frames: Option<RandomFrames>,
    /// The same for validation clips (a tokenizer trained on contiguous clips can be
    /// validated at every offset of the window it will be used at).
    pub random_val_frames: Option<RandomFrames>,
}

/// Random frame selection (the reference tokenizer's `--rand_select`): a clip's first
/// `context` frames are consecutive, its other frames are drawn without replacement from the
/// `window` clip steps after the last of them, and kept in time order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RandomFrames {
    /// Consecutive observed frames at the start.
    pub context: usize,
    /// Clip steps after the context the future frames come from.
    pub window: usize,
}

/// Redraws allowed for a slot whose episode turns out unreadable (with `skip_corrupt`).
const MAX_REDRAWS: u64 = 16;

/// `train`, `val` or `test` episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Split {
    /// `train_eps_*.npz`, less the episodes held out for validation.
    Train,
    /// `val_eps_*.npz`, or a share of the training episodes ([`IndexOptions::val_fraction`]):
    /// what training validates on.
    Val,
    /// `test_eps_*.npz`: seen by nothing before the final evaluation.
    Test,
}

impl Split {
    /// The file-name prefix of its episodes, and its name in messages.
    pub fn prefix(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// One episode file (or, in an RLDS dataset, one record of a shard) and its length.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEntry {
    /// File name inside the dataset folder (an RLDS shard: `<version>/<shard>`).
    pub file: String,
    /// Frames.
    pub len: usize,
    /// Where the episode's record sits in its shard (RLDS datasets): one ranged read fetches it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<RecordSpan>,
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
    /// Action width, the same for every episode of the dataset.
    pub action_dim: usize,
    /// Training episodes, by file name.
    pub train: Vec<EpisodeEntry>,
    /// Validation episodes: `val_eps_*` files, or training episodes held out.
    #[serde(default)]
    pub val: Vec<EpisodeEntry>,
    /// Test episodes, by file name.
    pub test: Vec<EpisodeEntry>,
}

/// Every dataset of a mixture, indexed, and the store its episodes are read from.
#[derive(Debug, Clone)]
pub struct MixtureIndex {
    /// The data root (a path or a `file://`, `s3://`, `gs://`, `az://` URL).
    pub store: Store,
    /// Datasets in mixture order.
    pub datasets: Vec<DatasetIndex>,
    /// Each dataset's record layout (RLDS datasets) or `None` (`.npz`).
    layouts: Vec<Option<RldsLayout>>,
    options: IndexOptions,
    skipped: Arc<AtomicU64>,
    short: usize,
}

/// Which frames of which episode make a clip, and how it is augmented.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipRef {
    /// Dataset index in the mixture.
    pub dataset: usize,
    /// Episode index within the split.
    pub episode: usize,
    /// Frame indices into the episode (the last frame repeats past the end).
    pub frames: Vec<usize>,
    /// Each frame's clip step, in strides from the first frame: `0..T` for a contiguous clip;
    /// with random frames the future frames' steps skip.
    pub steps: Vec<usize>,
    /// Crop and colour jitter (training clips of an augmenting index only).
    pub augment: Option<Augmentation>,
    /// Whether the clip carries a motion prompt (prompting index; training clips lose it
    /// with the configured dropout).
    pub prompt: bool,
}

/// One episode's entry in the cached index: its size tells whether the file changed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct CachedEpisode {
    size: u64,
    len: usize,
    /// 0 in caches written before widths were checked: such entries are read again.
    #[serde(default)]
    action_dim: usize,
}

/// One RLDS shard's entry in the cached index: its records' spans and step counts, and how
/// many records were unreadable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct CachedShard {
    size: u64,
    /// The camera the steps were counted by: another layout reads the shard again.
    camera: String,
    records: Vec<(RecordSpan, usize)>,
    bad: usize,
}

/// The on-disk index cache: episode lengths by store key, for one data root.
#[derive(Debug, Default, Serialize, Deserialize)]
struct IndexCache {
    root: String,
    episodes: BTreeMap<String, CachedEpisode>,
    #[serde(default)]
    shards: BTreeMap<String, CachedShard>,
}

impl IndexCache {
    /// The cache at `path` if it exists, is readable and describes `root`; else empty.
    fn load(path: &Path, root: &str) -> Self {
        let cache = std::fs::read(path).ok().and_then(|bytes| match serde_json::from_slice::<IndexCache>(&bytes) {
            Ok(c) => Some(c),
            Err(e) => {
                tracing::warn!("{}: unreadable index cache ({e}); rebuilding it", path.display());
                None
            }
        });
        match cache {
            Some(c) if c.root == root => c,
            _ => IndexCache { root: root.to_string(), ..IndexCache::default() },
        }
    }

    /// Writes through a temporary file, so a crash never leaves a torn cache.
    fn save(&self, path: &Path) -> Result<(), DataError> {
        let io = |source| DataError::Io { path: path.to_path_buf(), source };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        // Per-process temporary name: every rank of a run may refresh the cache at once.
        let tmp = path.with_extension(format!("json.tmp{}", std::process::id()));
        std::fs::write(&tmp, serde_json::to_vec(self).expect("index cache serialises")).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }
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
    /// The motion prompt `[3, H, W]` in `[-1, 1]`, when the clip has one.
    pub prompt: Option<Vec<f32>>,
    /// Each frame's clip step ([`ClipRef::steps`]).
    pub steps: Vec<usize>,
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
        Split::Val => 0x7661_6c00_0000_0000,
        Split::Test => 0x7465_7374_0000_0000,
    };
    splitmix64(splitmix64(splitmix64(seed ^ split_tag) ^ step) ^ slot)
}

/// What listing a dataset's split found: its readable episodes with their action widths,
/// and how many were read (not taken from the cache), skipped as unreadable, or skipped as
/// shorter than a clip.
#[derive(Default)]
struct Listing {
    entries: Vec<(EpisodeEntry, usize)>,
    read: usize,
    skipped: usize,
    short: usize,
}

/// The episodes of one split among a dataset's `files` (its one listing, keys with sizes);
/// `min_len`, when given, leaves out episodes shorter than one clip.
fn list_split(
    store: &Store,
    dataset: &str,
    files: &[(String, u64)],
    split: Split,
    min_len: Option<usize>,
    cache: &mut IndexCache,
    skip_corrupt: bool,
) -> Result<Listing, DataError> {
    let prefix = format!("{}_eps_", split.prefix());
    // (file, its key under the store's root, size)
    let episodes: Vec<(String, String, u64)> = files
        .iter()
        .filter_map(|(key, size)| {
            let file = key.rsplit('/').next().filter(|n| n.starts_with(&prefix) && n.ends_with(".npz"))?;
            Some((file.to_string(), format!("{dataset}/{file}"), *size))
        })
        .collect();
    // An episode the cache does not know is read whole, checked as training will read it: on
    // a fresh run that is the start-up, so the reads run in parallel (the folding below keeps
    // the listing's order, and with it every clip the run draws).
    let fatal = |(_, shape): &(bool, Result<(usize, usize), DataError>)| shape.as_ref().is_err_and(|e| stops_indexing(e, skip_corrupt));
    let progress = Progress::new(format!("{dataset} {} episodes", split.prefix()), episodes.len());
    let shapes = read_until_fatal(
        &episodes,
        |(_, key, size)| {
            let shape = match cache.episodes.get(key).filter(|c| c.size == *size && c.action_dim > 0) {
                Some(c) => (false, Ok((c.len, c.action_dim))),
                None => (true, read_shape(store, key)),
            };
            progress.tick();
            shape
        },
        fatal,
    );
    let mut listing = Listing::default();
    for ((file, key, size), shape) in episodes.into_iter().zip(shapes) {
        let (read, shape) = shape.expect("only episodes after a fatal error go unread, and the fold stops at it");
        listing.read += usize::from(read);
        match shape {
            Ok((len, action_dim)) => {
                cache.episodes.insert(key.clone(), CachedEpisode { size, len, action_dim });
                match min_len.filter(|&min| len < min) {
                    Some(min) => {
                        tracing::warn!("skipping {}: {len} frames, shorter than one clip ({min} frames)", episode_name(store, &key).display());
                        listing.short += 1;
                    }
                    None => listing.entries.push((EpisodeEntry { file, len, record: None }, action_dim)),
                }
            }
            Err(e) if !stops_indexing(&e, skip_corrupt) => {
                tracing::warn!("skipping unreadable episode: {e}");
                listing.skipped += 1;
            }
            Err(e) => return Err(e),
        }
    }
    Ok(listing)
}

/// Whether an episode's read error ends indexing: any error, unless `skip_corrupt` and the
/// episode itself is bad (a storage failure always does).
fn stops_indexing(e: &DataError, skip_corrupt: bool) -> bool {
    !(skip_corrupt && e.is_bad_episode())
}

/// `read` of every item, in parallel and in the items' order, except that once an item's
/// result is `fatal`, items after it are left unread (`None`): a run that will stop at the
/// first fatal error does not read the rest of the listing first. Every item before the
/// first fatal one is read whatever the thread count, so which error comes first never
/// depends on scheduling.
fn read_until_fatal<T: Sync, R: Send>(items: &[T], read: impl Fn(&T) -> R + Sync, fatal: impl Fn(&R) -> bool + Sync) -> Vec<Option<R>> {
    use rayon::prelude::*;
    use std::sync::atomic::AtomicUsize;
    let first_fatal = AtomicUsize::new(usize::MAX);
    items
        .par_iter()
        .enumerate()
        .map(|(i, item)| {
            if i > first_fatal.load(Ordering::Relaxed) {
                return None;
            }
            let result = read(item);
            if fatal(&result) {
                first_fatal.fetch_min(i, Ordering::Relaxed);
            }
            Some(result)
        })
        .collect()
}

/// An `.npz` episode's length and action width, from reading it whole.
fn read_shape(store: &Store, key: &str) -> Result<(usize, usize), DataError> {
    let episode = Episode::from_npz(&store.get(key)?, &episode_name(store, key))?;
    Ok((episode.len, episode.action_dim))
}

/// An RLDS dataset's layout and the episodes of its two splits: every shard of
/// `<name>/<version>/` read once (or taken from the cache), record by record.
fn list_rlds(
    store: &Store,
    spec: &DatasetSpec,
    rlds: &RldsSpec,
    min_len: Option<usize>,
    cache: &mut IndexCache,
    skip_corrupt: bool,
) -> Result<(RldsLayout, [Listing; 2]), DataError> {
    let folder = format!("{}/{}", spec.name, rlds.version);
    let bad_layout = |message: String| DataError::BadLayout { path: episode_name(store, &folder), message };
    let json = match store.get(&format!("{folder}/features.json")) {
        Ok(json) => json,
        Err(sampo_store::StoreError::NotFound { .. }) => return Err(bad_layout("no features.json: not a TFDS dataset version folder".into())),
        Err(e) => return Err(e.into()),
    };
    let features = step_features(&String::from_utf8_lossy(&json)).map_err(bad_layout)?;
    let layout = RldsLayout::new(rlds, &features).map_err(|e| bad_layout(format!("features.json: {e}")))?;
    let mut listings = [Listing::default(), Listing::default()];
    let split_of = |key: &str| match shard_split(key.rsplit('/').next().unwrap_or_default()) {
        Some("train") => Some(0),
        Some(split) if split == rlds.test_split => Some(1),
        _ => None,
    };
    let shards: Vec<(String, u64, usize)> =
        store.list_sized(&folder)?.into_iter().filter_map(|(key, size)| Some((key.clone(), size, split_of(&key)?))).collect();
    let progress = Progress::new(format!("{folder} shards"), shards.len());
    for (key, size, split) in shards {
        let listing = &mut listings[split];
        // A shard cached with bad records is read again by a run that does not skip them,
        // so it meets the error the first run skipped.
        let reusable = |c: &&CachedShard| c.size == size && c.camera == layout.camera() && (c.bad == 0 || skip_corrupt);
        let shard = match cache.shards.get(&key).filter(reusable) {
            Some(cached) => cached.clone(),
            None => {
                let shard = index_shard(store, &key, size, &layout, skip_corrupt)?;
                listing.read += shard.records.len() + shard.bad;
                shard
            }
        };
        listing.skipped += shard.bad;
        let entry_file = key.strip_prefix(&format!("{}/", spec.name)).unwrap_or(&key).to_string();
        for &(span, len) in &shard.records {
            match min_len.filter(|&min| len < min) {
                Some(min) => {
                    tracing::warn!(
                        "skipping {} record {}: {len} steps, shorter than one clip ({min} frames)",
                        episode_name(store, &key).display(),
                        span.number
                    );
                    listing.short += 1;
                }
                None => listing.entries.push((EpisodeEntry { file: entry_file.clone(), len, record: Some(span) }, layout.action_dim())),
            }
        }
        cache.shards.insert(key, shard);
        progress.tick();
    }
    Ok((layout, listings))
}

/// Reads a shard once: each record's span and step count, checked (checksums, the layout's
/// camera present); a bad record is an error naming it, or with `skip_corrupt` counted.
fn index_shard(store: &Store, key: &str, size: u64, layout: &RldsLayout, skip_corrupt: bool) -> Result<CachedShard, DataError> {
    let bytes = store.get(key)?;
    let mut shard = CachedShard { size, camera: layout.camera().to_string(), records: Vec::new(), bad: 0 };
    for (number, record) in records(&bytes).enumerate() {
        match record_steps(record, layout) {
            Ok(entry) => shard.records.push(entry),
            Err(message) => {
                let e = DataError::BadRecord { path: episode_name(store, key), record: number as u64, message };
                if !skip_corrupt {
                    return Err(e);
                }
                tracing::warn!("skipping unreadable episode: {e}");
                shard.bad += 1;
            }
        }
    }
    Ok(shard)
}

/// A framed record's span and its episode's step count.
fn record_steps(record: Result<(RecordSpan, &[u8]), RecordError>, layout: &RldsLayout) -> Result<(RecordSpan, usize), String> {
    let (span, data) = record.map_err(|e| e.to_string())?;
    let features = parse_example(data).map_err(|e| e.to_string())?;
    Ok((span, layout.steps(&features)?))
}

/// A dataset's action width: the one most of its episodes have (the first listed on a tie).
/// An episode of another width is an error naming it, or with `skip_corrupt` skipped and
/// counted in `skipped`.
fn settle_action_width(store: &Store, dataset: &str, splits: [&mut Listing; 3], skip_corrupt: bool, skipped: &mut usize) -> Result<usize, DataError> {
    // (width, episodes) in first-listed order: one pass, whatever the dataset's size.
    let mut counts: Vec<(usize, usize)> = Vec::new();
    for w in splits.iter().flat_map(|l| l.entries.iter().map(|(_, w)| *w)) {
        match counts.iter_mut().find(|(x, _)| *x == w) {
            Some((_, n)) => *n += 1,
            None => counts.push((w, 1)),
        }
    }
    let total: usize = counts.iter().map(|(_, n)| n).sum();
    let Some(&(want, most)) = counts.iter().fold(None, |best: Option<&(usize, usize)>, c| match best {
        Some(b) if b.1 >= c.1 => Some(b),
        _ => Some(c),
    }) else {
        return Ok(0);
    };
    for listing in splits {
        for (entry, width) in listing.entries.iter().filter(|(_, w)| *w != want) {
            let e = DataError::BadArray {
                path: episode_name(store, &format!("{dataset}/{}", entry.file)),
                key: "action".into(),
                expected: format!("width {want}, the width of {most} of the {total} episodes of {dataset}"),
                found: format!("width {width}"),
            };
            if !skip_corrupt {
                return Err(e);
            }
            tracing::warn!("skipping unreadable episode: {e}");
            *skipped += 1;
        }
        listing.entries.retain(|(_, w)| *w == want);
    }
    Ok(want)
}

/// Moves to `val` each of `train`'s episodes whose name hashes below `fraction` of the hash
/// range (so whether an episode is held out depends on it alone: neither on the listing's
/// order, nor on which other episodes a stage's clip length or a width check left out), at
/// least one and never all of them (the lowest or highest hash decides).
fn hold_out(train: &mut Listing, val: &mut Listing, fraction: f64) {
    let n = train.entries.len();
    if n < 2 {
        return;
    }
    let hash = |e: &EpisodeEntry| {
        let name = format!("{}#{}", e.file, e.record.map_or(0, |r| r.number));
        name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| splitmix64(h ^ b as u64))
    };
    let hashes: Vec<u64> = train.entries.iter().map(|(e, _)| hash(e)).collect();
    let threshold = (fraction * u64::MAX as f64) as u64;
    let mut held: Vec<bool> = hashes.iter().map(|&h| h < threshold).collect();
    if !held.contains(&true) {
        held[(0..n).min_by_key(|&i| hashes[i]).expect("n >= 2")] = true;
    }
    if !held.contains(&false) {
        held[(0..n).max_by_key(|&i| hashes[i]).expect("n >= 2")] = false;
    }
    let entries = std::mem::take(&mut train.entries);
    for (entry, held) in entries.into_iter().zip(held) {
        let split = if held { &mut val.entries } else { &mut train.entries };
        split.push(entry);
    }
}

/// A clip's first frame, uniform over the starts where its `span` source frames fit an
/// episode of `len` (0 when they do not: the last frame then repeats).
fn draw_start(rng: &mut ChaCha8Rng, len: usize, span: usize) -> usize {
    if len > span {
        rng.random_range(0..=len - span)
    } else {
        0
    }
}

/// Clip frame offsets `round(i·step)`, so fractional strides (66.6) keep their average rate.
fn offsets(step: f64, seq_len: usize) -> Vec<usize> {
    (0..seq_len).map(|i| (i as f64 * step).round() as usize).collect()
}

/// Source frames a clip of `seq_len` frames spans at stride `step`.
fn span(step: f64, seq_len: usize) -> usize {
    offsets(step, seq_len).last().copied().unwrap_or(0) + 1
}

/// How an episode is named in errors: its full path or URL.
fn episode_name(store: &Store, key: &str) -> PathBuf {
    PathBuf::from(format!("{}/{key}", store.url()))
}

impl MixtureIndex {
    /// Lists every dataset of `mixture` under `root` (a path or URL); each needs train episodes.
    pub fn build(root: &str, mixture: &MixtureConfig) -> Result<Self, DataError> {
        Self::build_with(root, mixture, IndexOptions::default())
    }

    /// [`MixtureIndex::build`] with a cache, corrupt-episode skipping and augmentation.
    pub fn build_with(root: &str, mixture: &MixtureConfig, options: IndexOptions) -> Result<Self, DataError> {
        let started = std::time::Instant::now();
        let store = Store::open(root)?;
        let mut cache = match &options.cache {
            Some(path) => IndexCache::load(path, store.url()),
            None => IndexCache::default(),
        };
        let (mut read, mut skipped, mut short, mut total) = (0, 0, 0, 0);
        let mut datasets = Vec::with_capacity(mixture.datasets.len());
        let mut layouts = Vec::with_capacity(mixture.datasets.len());
        for (spec, weight) in mixture.datasets.iter().zip(mixture.normalised_weights()) {
            let min_len = options.clip_frames.map(|frames| span(spec.step, frames));
            let (layout, [mut train, mut val, mut test]) = match (spec.format, &spec.rlds) {
                (DataFormat::Rlds, Some(rlds)) => {
                    let (layout, [train, test]) = list_rlds(&store, spec, rlds, min_len, &mut cache, options.skip_corrupt)?;
                    (Some(layout), [train, Listing::default(), test])
                }
                (DataFormat::Rlds, None) => {
                    let message = "format = \"rlds\" needs an [datasets.rlds] table (version, image, action)".into();
                    return Err(DataError::BadLayout { path: episode_name(&store, &spec.name), message });
                }
                (DataFormat::Npz, _) => {
                    // One listing per dataset (a network round trip on an object store), both splits from it.
                    let files = store.list_sized(&spec.name)?;
                    let mut split = |s| list_split(&store, &spec.name, &files, s, min_len, &mut cache, options.skip_corrupt);
                    (None, [split(Split::Train)?, split(Split::Val)?, split(Split::Test)?])
                }
            };
            layouts.push(layout);
            let action_dim = settle_action_width(&store, &spec.name, [&mut train, &mut val, &mut test], options.skip_corrupt, &mut skipped)?;
            if val.entries.is_empty() && options.val_fraction > 0.0 {
                hold_out(&mut train, &mut val, options.val_fraction);
            }
            for l in [&train, &val, &test] {
                (read, skipped, short, total) = (read + l.read, skipped + l.skipped, short + l.short, total + l.entries.len());
            }
            if train.entries.is_empty() {
                let path = episode_name(&store, &spec.name);
                return Err(match (train.short, min_len) {
                    (n, Some(min)) if n > 0 => DataError::TooShort { path, episodes: n, frames: min },
                    _ => DataError::EmptyDataset { path, split: "train".into() },
                });
            }
            let entries = |l: Listing| l.entries.into_iter().map(|(e, _)| e).collect();
            datasets.push(DatasetIndex {
                name: spec.name.clone(),
                step: spec.step,
                weight,
                action_dim,
                train: entries(train),
                val: entries(val),
                test: entries(test),
            });
        }
        if let Some(path) = options.cache.as_ref().filter(|_| read > 0) {
            cache.save(path)?;
        }
        tracing::info!(
            "indexed {total} episodes of {} datasets in {:.1?} ({read} read, {} from the cache, {skipped} skipped as unreadable, {short} shorter than a clip)",
            datasets.len(),
            started.elapsed(),
            (total + skipped + short).saturating_sub(read),
        );
        Ok(MixtureIndex { store, datasets, layouts, options, skipped: Arc::new(AtomicU64::new(skipped as u64)), short })
    }

    /// Episodes left out at indexing as shorter than one clip at their dataset's stride.
    pub fn short_episodes(&self) -> usize {
        self.short
    }

    /// Unreadable episodes skipped so far (at indexing and when loading clips).
    pub fn skipped(&self) -> u64 {
        self.skipped.load(Ordering::Relaxed)
    }

    fn episodes(&self, dataset: usize, split: Split) -> &[EpisodeEntry] {
        let d = &self.datasets[dataset];
        match split {
            Split::Train => &d.train,
            Split::Val => &d.val,
            Split::Test => &d.test,
        }
    }

    /// The clip of slot `slot` of global batch `step`: a pure function of its arguments.
    pub fn clip_ref(&self, split: Split, seed: u64, step: u64, slot: u64, seq_len: usize) -> ClipRef {
        self.draw(split, slot_key(seed, split, step, slot), seq_len)
    }

    /// The `n`-th redraw of a slot whose clip could not be read (`n = 0` is the first draw).
    fn redraw(&self, split: Split, seed: u64, step: u64, slot: u64, seq_len: usize, n: u64) -> ClipRef {
        let key = slot_key(seed, split, step, slot);
        self.draw(split, if n == 0 { key } else { splitmix64(key ^ n) }, seq_len)
    }

    /// Datasets that have episodes in `split` with their weights (the others' 0); `None` when
    /// none has any.
    fn split_weights(&self, split: Split) -> Option<Vec<f64>> {
        let weights: Vec<f64> = (0..self.datasets.len()).map(|d| if self.episodes(d, split).is_empty() { 0.0 } else { self.datasets[d].weight }).collect();
        weights.iter().any(|&w| w > 0.0).then_some(weights)
    }

    fn draw(&self, split: Split, key: u64, seq_len: usize) -> ClipRef {
        let mut rng = ChaCha8Rng::seed_from_u64(key);
        let weights = self.split_weights(split).unwrap_or_else(|| panic!("no dataset has {} episodes", split.prefix()));
        let u: f64 = rng.random();
        // Weights are normalised over the mixture; a split that some datasets lack draws
        // among the others, in proportion.
        let u = if weights.iter().all(|&w| w > 0.0) { u } else { u * weights.iter().sum::<f64>() };
        let mut acc = 0.0;
        let mut dataset = weights.iter().rposition(|&w| w > 0.0).expect("a weighted dataset");
        for (i, &w) in weights.iter().enumerate().filter(|&(_, &w)| w > 0.0) {
            acc += w;
            if u < acc {
                dataset = i;
                break;
            }
        }
        let episodes = self.episodes(dataset, split);
        let episode = rng.random_range(0..episodes.len());
        let len = episodes[episode].len;
        let random = match split {
            Split::Train => self.options.random_train_frames,
            Split::Val => self.options.random_val_frames,
            Split::Test => None,
        };
        let (frames, steps) = match random {
            Some(random) => self.random_frames(dataset, len, random, seq_len, &mut rng),
            None => {
                let start = draw_start(&mut rng, len, self.clip_span(dataset, seq_len));
                (self.clip_frames(dataset, len, start, seq_len), (0..seq_len).collect())
            }
        };
        let augment = match (&self.options.augment, split) {
            (Some(cfg), Split::Train) => Some(Augmentation::draw(cfg, &mut rng)),
            _ => None,
        };
        let prompt = match (&self.options.motion_prompt, split) {
            (Some(spec), Split::Train) => rng.random::<f64>() >= spec.config.dropout,
            (Some(_), Split::Val | Split::Test) => true,
            (None, _) => false,
        };
        ClipRef { dataset, episode, frames, steps, augment, prompt }
    }

    /// The frames and clip steps of a randomly selected clip of `seq_len` frames: a start
    /// uniform over the positions where context and window fit, the context's steps
    /// `0..c`, then `seq_len − c` steps drawn without replacement from `c..c + window`, sorted.
    fn random_frames(&self, dataset: usize, len: usize, random: RandomFrames, seq_len: usize, rng: &mut ChaCha8Rng) -> (Vec<usize>, Vec<usize>) {
        let RandomFrames { context, window } = random;
        assert!(context < seq_len && seq_len - context <= window, "{seq_len} frames after {context} context frames do not fit a window of {window}");
        let start = draw_start(rng, len, self.clip_span(dataset, context + window));
        // A partial Fisher–Yates shuffle of the window's steps: the first `seq_len − c` drawn.
        let mut window_steps: Vec<usize> = (context..context + window).collect();
        for i in 0..seq_len - context {
            let j = rng.random_range(i..window);
            window_steps.swap(i, j);
        }
        let mut future = window_steps[..seq_len - context].to_vec();
        future.sort_unstable();
        let steps: Vec<usize> = (0..context).chain(future).collect();
        let offsets = self.offsets(dataset, context + window);
        (steps.iter().map(|&k| (start + offsets[k]).min(len - 1)).collect(), steps)
    }

    /// Source frames a clip of `seq_len` frames spans in `dataset` (its stride applied).
    pub fn clip_span(&self, dataset: usize, seq_len: usize) -> usize {
        span(self.datasets[dataset].step, seq_len)
    }

    fn offsets(&self, dataset: usize, seq_len: usize) -> Vec<usize> {
        offsets(self.datasets[dataset].step, seq_len)
    }

    /// The frames of a clip from `start` of an episode of `len` frames; past the end the
    /// last frame repeats.
    fn clip_frames(&self, dataset: usize, len: usize, start: usize, seq_len: usize) -> Vec<usize> {
        self.offsets(dataset, seq_len).iter().map(|o| (start + o).min(len - 1)).collect()
    }

    /// Frames of an episode.
    pub fn episode_len(&self, dataset: usize, split: Split, episode: usize) -> usize {
        self.episodes(dataset, split)[episode].len
    }

    /// Episodes of a split over every dataset.
    pub fn split_len(&self, split: Split) -> usize {
        (0..self.datasets.len()).map(|d| self.episode_count(d, split)).sum()
    }

    /// Episodes of a split of `dataset`.
    pub fn episode_count(&self, dataset: usize, split: Split) -> usize {
        self.episodes(dataset, split).len()
    }

    /// The evaluation clip of an episode: from its first frame, at the dataset's stride,
    /// never augmented.
    pub fn first_clip(&self, dataset: usize, split: Split, episode: usize, seq_len: usize) -> ClipRef {
        let len = self.episodes(dataset, split)[episode].len;
        let frames = self.clip_frames(dataset, len, 0, seq_len);
        ClipRef { dataset, episode, frames, steps: (0..seq_len).collect(), augment: None, prompt: self.options.motion_prompt.is_some() }
    }

    /// Draws and reads the clip of a slot. With `skip_corrupt`, an unreadable episode is
    /// counted and the slot redrawn, deterministically, so every worker still agrees.
    pub fn load_slot(&self, split: Split, seed: u64, step: u64, slot: u64, seq_len: usize, image_size: usize, action_dim: usize) -> Result<Clip, DataError> {
        let mut n = 0;
        loop {
            let r = self.redraw(split, seed, step, slot, seq_len, n);
            match self.load_clip(split, &r, image_size, action_dim) {
                Err(e) if self.options.skip_corrupt && e.is_bad_episode() && n < MAX_REDRAWS => {
                    tracing::warn!("skipping unreadable episode: {e}");
                    self.skipped.fetch_add(1, Ordering::Relaxed);
                    n += 1;
                }
                result => return result,
            }
        }
    }

    /// Store key of an episode file, `<dataset>/<file>`.
    pub fn episode_key(&self, dataset: usize, split: Split, episode: usize) -> String {
        format!("{}/{}", self.datasets[dataset].name, self.episodes(dataset, split)[episode].file)
    }

    /// Reads a whole episode: its `.npz` file, or its record of an RLDS shard by one ranged
    /// read (checksums checked, every step's image decoded).
    pub fn load_episode(&self, dataset: usize, split: Split, episode: usize) -> Result<Episode, DataError> {
        self.load_episode_prefix(dataset, split, episode, usize::MAX)
    }

    /// [`Self::load_episode`] where only its first `max_len` frames are needed: the episode
    /// is decoded that far (an `.npz` image inflated, an RLDS record's JPEGs) and cut there.
    fn load_episode_prefix(&self, dataset: usize, split: Split, episode: usize, max_len: usize) -> Result<Episode, DataError> {
        match self.rlds_record(dataset, split, episode)? {
            Some(record) => record.layout.episode(&record.features, max_len).map_err(|m| record.bad(m)),
            None => {
                let key = self.episode_key(dataset, split, episode);
                Episode::from_npz_prefix(&self.store.get(&key)?, &episode_name(&self.store, &key), max_len)
            }
        }
    }

    /// An RLDS episode's record, by one ranged read, its checksums checked and its features
    /// parsed; `None` for an `.npz` episode.
    fn rlds_record(&self, dataset: usize, split: Split, episode: usize) -> Result<Option<Record<'_>>, DataError> {
        let (Some(layout), Some(span)) = (&self.layouts[dataset], self.episodes(dataset, split)[episode].record) else {
            return Ok(None);
        };
        let key = self.episode_key(dataset, split, episode);
        let bytes = self.store.get_range(&key, span.offset, span.len)?;
        let mut record = Record { layout, features: Features::new(), path: episode_name(&self.store, &key), number: span.number };
        let (data, _) = read_record(&bytes, span.offset).map_err(|e| record.bad(e.to_string()))?;
        record.features = parse_example(data).map_err(|e| record.bad(e.to_string()))?;
        Ok(Some(record))
    }

    /// Reads a clip: frames resized to `image_size`, actions padded to `action_dim`. An
    /// `.npz` image is inflated up to the clip's last frame (a deflate stream cannot skip);
    /// of an RLDS record only the clip's own frames are decoded.
    pub fn load_clip(&self, split: Split, r: &ClipRef, image_size: usize, action_dim: usize) -> Result<Clip, DataError> {
        let prompt = self.options.motion_prompt.as_ref().filter(|_| r.prompt);
        if let Some(record) = self.rlds_record(r.dataset, split, r.episode)? {
            let ep = record.layout.episode_of_steps(&record.features, &r.frames).map_err(|m| record.bad(m))?;
            let own_frames = ClipRef { frames: (0..r.frames.len()).collect(), ..r.clone() };
            return Ok(clip_from_episode(&ep, &own_frames, image_size, action_dim, prompt));
        }
        let last = r.frames.iter().max().map_or(0, |&t| t + 1);
        let ep = self.load_episode_prefix(r.dataset, split, r.episode, last)?;
        Ok(clip_from_episode(&ep, r, image_size, action_dim, prompt))
    }
}

/// An RLDS episode's parsed record and what names it in errors.
struct Record<'a> {
    layout: &'a RldsLayout,
    features: Features,
    path: PathBuf,
    number: u64,
}

impl Record<'_> {
    fn bad(&self, message: String) -> DataError {
        DataError::BadRecord { path: self.path.clone(), record: self.number, message }
    }
}

/// Cuts a clip's frames out of an episode into model layout, cropped and jittered by its
/// augmentation, with its motion prompt when `prompt` is given.
pub fn clip_from_episode(ep: &Episode, r: &ClipRef, image_size: usize, action_dim: usize, prompt: Option<&PromptSpec>) -> Clip {
    let (frames, augment) = (&r.frames, r.augment.as_ref());
    let n = image_size * image_size;
    let rect = augment.map_or(Rect::full(ep.height, ep.width), |a| a.crop_rect(ep.height, ep.width));
    let mut out = Vec::with_capacity(frames.len() * 3 * n);
    let mut actions = Vec::with_capacity(frames.len() * action_dim);
    for &t in frames {
        let mut rgb = resize_rgb(ep.frame(t), ep.width, rect, image_size);
        if let Some(a) = augment {
            a.jitter(&mut rgb);
        }
        // Interleaved RGB in [0, 255] to channel planes in [-1, 1].
        let start = out.len();
        out.resize(start + 3 * n, 0.0);
        let (red, rest) = out[start..].split_at_mut(n);
        let (green, blue) = rest.split_at_mut(n);
        for (i, p) in rgb.chunks_exact(3).enumerate() {
            (red[i], green[i], blue[i]) = (p[0] / 127.5 - 1.0, p[1] / 127.5 - 1.0, p[2] / 127.5 - 1.0);
        }
        let a = &ep.actions[t * ep.action_dim..(t + 1) * ep.action_dim];
        actions.extend((0..action_dim).map(|i| a.get(i).copied().unwrap_or(0.0)));
    }
    let prompt = prompt.and_then(|spec| motion_prompt(ep, frames, rect, &out[..spec.context_frames * 3 * n], image_size, spec));
    let rewards = ep.rewards.as_ref().map(|r| frames.iter().map(|&t| r[t]).collect());
    Clip { frames: out, actions, rewards, prompt, steps: r.steps.clone() }
}

#[cfg(test)]
mod tests {
    use super::{hold_out, read_until_fatal, EpisodeEntry, Listing};
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn listing(files: impl Iterator<Item = usize>) -> Listing {
        let entries = files.map(|i| (EpisodeEntry { file: format!("train_eps_{i:08}.npz"), len: 32, record: None }, 4)).collect();
        Listing { entries, ..Listing::default() }
    }

    fn held(train: Listing, fraction: f64) -> Vec<String> {
        let (mut train, mut val) = (train, Listing::default());
        hold_out(&mut train, &mut val, fraction);
        val.entries.into_iter().map(|(e, _)| e.file).collect()
    }

    /// About `fraction` of 2000 episodes are held out (within 4 standard deviations), each by
    /// its own name: dropping other episodes (a stage's longer clips, a width check) changes
    /// nothing for those left; at least one is held out and one trains.
    #[test]
    fn hold_out_decides_each_episode_by_its_name() {
        let all = held(listing(0..2000), 0.05);
        let sd = (2000.0 * 0.05 * 0.95f64).sqrt();
        assert!((all.len() as f64 - 100.0).abs() < 4.0 * sd, "{} of 2000", all.len());
        let odd = held(listing((0..2000).filter(|i| i % 2 == 1)), 0.05);
        assert_eq!(odd, all.iter().filter(|f| f[10..18].parse::<usize>().unwrap() % 2 == 1).cloned().collect::<Vec<_>>());
        assert_eq!(held(listing(0..2), 1e-9).len(), 1);
        assert_eq!(held(listing(0..5), 0.999_999).len(), 4);
        assert!(held(listing(0..1), 0.5).is_empty(), "a lone episode trains");
    }

    /// Items up to the first fatal one are all read, on any thread count; on one thread,
    /// nothing after it is.
    #[test]
    fn reading_stops_after_the_first_fatal_item() {
        let items: Vec<usize> = (0..200).collect();
        for threads in [1, 2, 8] {
            let reads = AtomicUsize::new(0);
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let got = pool.install(|| {
                read_until_fatal(
                    &items,
                    |&i| {
                        reads.fetch_add(1, Ordering::Relaxed);
                        i
                    },
                    |&i| i == 37 || i == 150,
                )
            });
            assert_eq!(got.len(), 200);
            assert!(got[..=37].iter().enumerate().all(|(i, r)| *r == Some(i)), "{threads} threads: {got:?}");
            let read = reads.load(Ordering::Relaxed);
            assert_eq!(read, got.iter().flatten().count());
            if threads == 1 {
                assert_eq!(read, 38, "one thread reads nothing past the fatal item");
            }
        }
    }
}
