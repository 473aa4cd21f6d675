//! Which episodes each split holds (train, a held-out validation share, test), and the random
//! frame selection of tokenizer clips.

use std::collections::BTreeSet;
use std::path::Path;

use sampo_config::MixtureConfig;
use sampo_data::synth::{synth_episode, SynthSpec};
use sampo_data::{IndexOptions, MixtureIndex, RandomFrames, Split};

const MIX: &str = r#"
[[datasets]]
name = "a"
weight = 0.6
step = 1
[[datasets]]
name = "b"
weight = 0.4
step = 2
"#;

/// `train` episodes per dataset, and `test` of dataset `a` only; frames 40 long.
fn write_data(root: &Path, train: u64, test: u64, val: u64) {
    for (i, name) in ["a", "b"].iter().enumerate() {
        let dir = root.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let spec = SynthSpec { frames: 40, size: 16, action_dim: 2, blocks: 1 };
        let write = |prefix: &str, e: u64| {
            let bytes = synth_episode(1000 * i as u64 + e, &spec).to_npz().unwrap();
            std::fs::write(dir.join(format!("{prefix}_eps_{e:08}.npz")), bytes).unwrap();
        };
        (0..train).for_each(|e| write("train", e));
        (0..val).for_each(|e| write("val", 100 + e));
        if *name == "a" {
            (0..test).for_each(|e| write("test", 200 + e));
        }
    }
}

fn build(root: &Path, options: IndexOptions) -> MixtureIndex {
    MixtureIndex::build_with(root.to_str().unwrap(), &toml::from_str::<MixtureConfig>(MIX).unwrap(), options).unwrap()
}

fn files(index: &MixtureIndex, d: usize, split: Split) -> BTreeSet<String> {
    (0..index.episode_count(d, split)).map(|e| index.episode_key(d, split, e)).collect()
}

/// A share of the training episodes is held out per dataset (at least one, never all),
/// disjoint from what trains; the test episodes are untouched, and a dataset without any has
/// none (no fallback to its training episodes); validation draws only from held-out episodes.
#[test]
fn validation_holds_out_a_share_of_the_training_episodes() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path(), 8, 2, 0);
    let index = build(dir.path(), IndexOptions { val_fraction: 0.25, ..Default::default() });
    for d in 0..2 {
        let (train, val) = (files(&index, d, Split::Train), files(&index, d, Split::Val));
        assert!(train.len() + val.len() == 8 && !train.is_empty() && !val.is_empty(), "dataset {d}: {train:?} {val:?}");
        assert!(train.is_disjoint(&val) && val.iter().all(|f| f.contains("/train_eps_")), "{val:?}");
    }
    assert_eq!((index.episode_count(0, Split::Test), index.episode_count(1, Split::Test)), (2, 0));
    let val: BTreeSet<String> = (0..2).flat_map(|d| files(&index, d, Split::Val)).collect();
    for slot in 0..200 {
        let r = index.clip_ref(Split::Val, 1, 0, slot, 4);
        assert!(val.contains(&index.episode_key(r.dataset, Split::Val, r.episode)));
    }
    // The same choice when indexed again, and the same with a cache and a thread count apart.
    let again = build(dir.path(), IndexOptions { val_fraction: 0.25, cache: Some(dir.path().join("cache.json")), ..Default::default() });
    assert_eq!(again.datasets, index.datasets);
    // Without a fraction nothing is held out; a small dataset keeps at least one to train on.
    let none = build(dir.path(), IndexOptions::default());
    assert_eq!((none.episode_count(0, Split::Train), none.split_len(Split::Val)), (8, 0));
    let most = build(dir.path(), IndexOptions { val_fraction: 0.999_999, ..Default::default() });
    assert_eq!((most.episode_count(0, Split::Train), most.episode_count(0, Split::Val)), (1, 7));
}

/// `val_eps_*` files are the validation split where a dataset has them; its training episodes
/// then all train.
#[test]
fn val_files_are_the_validation_split() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path(), 4, 1, 3);
    let index = build(dir.path(), IndexOptions { val_fraction: 0.25, ..Default::default() });
    assert_eq!((index.episode_count(0, Split::Train), index.episode_count(0, Split::Val)), (4, 3));
    assert!(files(&index, 1, Split::Val).iter().all(|f| f.contains("/val_eps_")));
}

const RANDOM: RandomFrames = RandomFrames { context: 2, window: 14 };

/// Random selection: two consecutive context frames, then 6 future frames drawn from the 14
/// clip steps after them, distinct and in time order, at the dataset's stride from a start
/// where the whole window fits; every offset 1..=14 occurs.
#[test]
fn random_frames_follow_the_reference_selection() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path(), 4, 1, 0);
    let index = build(dir.path(), IndexOptions { random_train_frames: Some(RANDOM), ..Default::default() });
    let mut offsets_seen = BTreeSet::new();
    for slot in 0..400 {
        let r = index.clip_ref(Split::Train, 3, 7, slot, 8);
        assert_eq!(&r.steps[..2], &[0, 1]);
        let future = &r.steps[2..];
        assert_eq!(future.len(), 6);
        assert!(future.windows(2).all(|w| w[0] < w[1]) && future.iter().all(|&k| (2..16).contains(&k)), "{:?}", r.steps);
        let stride = if r.dataset == 0 { 1 } else { 2 };
        let start = r.frames[0];
        assert!(start + 15 * stride < 40, "the window fits the episode: {r:?}");
        assert!(r.frames.iter().zip(&r.steps).all(|(&f, &k)| f == start + k * stride), "{r:?}");
        offsets_seen.extend(future.iter().map(|&k| k - 1));
    }
    assert_eq!(offsets_seen, (1..=14).collect());
    // Contiguous clips are as before: steps 0..T.
    let plain = build(dir.path(), IndexOptions::default());
    assert_eq!(plain.clip_ref(Split::Train, 3, 7, 0, 8).steps, (0..8).collect::<Vec<_>>());
}

/// Random selection is a pure function of (seed, step, slot): the union of what 1, 2 or 4
/// workers draw over their slots is the single worker's draw, clip for clip and byte for
/// byte, and a rebuilt index draws the same.
#[test]
fn random_frames_are_world_size_independent_and_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path(), 4, 1, 0);
    let options = IndexOptions { random_train_frames: Some(RANDOM), ..Default::default() };
    let (index, rebuilt) = (build(dir.path(), options.clone()), build(dir.path(), options));
    let global = 8u64;
    for step in 0..20u64 {
        let draw = |index: &MixtureIndex, slot| {
            let r = index.clip_ref(Split::Train, 5, step, slot, 8);
            let clip = index.load_clip(Split::Train, &r, 16, 2).unwrap();
            (r, clip)
        };
        let single: Vec<_> = (0..global).map(|slot| draw(&index, slot)).collect();
        assert_eq!((0..global).map(|slot| draw(&rebuilt, slot)).collect::<Vec<_>>(), single);
        for world in [2u64, 4] {
            let per = global / world;
            let union: Vec<_> = (0..world).flat_map(|rank| (rank * per..(rank + 1) * per).map(|slot| draw(&index, slot)).collect::<Vec<_>>()).collect();
            assert_eq!(union, single, "step {step}, {world} workers");
        }
        assert!(single.iter().all(|(r, c)| c.steps == r.steps));
    }
}
