//! The mixture sampler: world-size independent, weight-faithful, and strict about bad data.

use std::path::Path;

use sampo_config::MixtureConfig;
use sampo_data::synth::{synth_episode, SynthSpec};
use sampo_data::{DataError, IndexOptions, MixtureIndex, Split};

fn mixture(text: &str) -> MixtureConfig {
    toml::from_str(text).unwrap()
}

const MIX: &str = r#"
[[datasets]]
name = "a"
weight = 0.5
step = 1
[[datasets]]
name = "b"
weight = 0.3
step = 2
[[datasets]]
name = "c"
weight = 0.2
step = 66.6
"#;

fn write_data(root: &Path) {
    for (i, name) in ["a", "b", "c"].iter().enumerate() {
        let dir = root.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let spec = SynthSpec { frames: 12 + 4 * i, size: 64, action_dim: 2 + i, blocks: 1 };
        for e in 0..3u64 {
            let bytes = synth_episode(100 * i as u64 + e, &spec).to_npz().unwrap();
            std::fs::write(dir.join(format!("train_eps_{e:08}.npz")), bytes).unwrap();
        }
    }
}

/// Over 100 global batches, the union of what W = 1, 2, 3 workers draw
/// is the W = 1 draw, clip for clip and byte for byte.
#[test]
fn union_over_workers_is_the_single_worker_draw() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    let index = MixtureIndex::build(dir.path().to_str().unwrap(), &mixture(MIX)).unwrap();
    let global = 6u64;
    for step in 0..100u64 {
        let single: Vec<_> = (0..global)
            .map(|slot| {
                let r = index.clip_ref(Split::Train, 9, step, slot, 4);
                (r.clone(), index.load_clip(Split::Train, &r, 64, 4).unwrap())
            })
            .collect();
        for world in [2u64, 3] {
            let per = global / world;
            let mut union = Vec::new();
            for rank in 0..world {
                for slot in rank * per..(rank + 1) * per {
                    let r = index.clip_ref(Split::Train, 9, step, slot, 4);
                    union.push((r.clone(), index.load_clip(Split::Train, &r, 64, 4).unwrap()));
                }
            }
            assert_eq!(union, single, "step {step}, {world} workers");
        }
    }
}

/// Over 100 000 draws, each dataset's frequency is within 4 standard
/// deviations of its normalised weight.
#[test]
fn dataset_frequencies_follow_the_weights() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    let cfg = mixture(MIX);
    let index = MixtureIndex::build(dir.path().to_str().unwrap(), &cfg).unwrap();
    let n = 100_000u64;
    let mut counts = [0u64; 3];
    for i in 0..n {
        counts[index.clip_ref(Split::Train, 1, i / 64, i % 64, 4).dataset] += 1;
    }
    for (d, p) in cfg.normalised_weights().into_iter().enumerate() {
        let sd = (n as f64 * p * (1.0 - p)).sqrt();
        let dev = (counts[d] as f64 - n as f64 * p).abs();
        assert!(dev <= 4.0 * sd, "dataset {d}: {} draws, expected {:.0} ± {sd:.0}", counts[d], n as f64 * p);
    }
}

#[test]
fn strides_and_padding() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    let index = MixtureIndex::build(dir.path().to_str().unwrap(), &mixture(MIX)).unwrap();
    for slot in 0..200 {
        let r = index.clip_ref(Split::Train, 3, 0, slot, 4);
        let len = [12, 16, 20][r.dataset];
        match r.dataset {
            // Stride 2 on 16 frames: start in 0..=9, frames start + 0, 2, 4, 6.
            1 => assert_eq!(r.frames.windows(2).map(|w| w[1] - w[0]).collect::<Vec<_>>(), vec![2, 2, 2]),
            // Stride 66.6 exceeds the 20 frames: start 0, the last frame repeats (padding).
            2 => assert_eq!(r.frames, vec![0, len - 1, len - 1, len - 1]),
            _ => assert!(r.frames.windows(2).all(|w| w[1] == w[0] + 1)),
        }
        assert!(r.frames.iter().all(|&f| f < len));
    }
}

#[test]
fn the_paper_mixture_has_43_datasets_and_normalises() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/mixtures/oxe_pretrain.toml");
    let cfg = mixture(&std::fs::read_to_string(path).unwrap());
    assert_eq!(cfg.datasets.len(), 43);
    let w = cfg.normalised_weights();
    assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    let aaa = cfg.datasets.iter().find(|d| d.name == "agent_aware_affordances").unwrap();
    assert_eq!(aaa.step, 66.6);
}

#[test]
fn bad_data_names_the_file_or_folder() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    // A dataset the mixture names but the root lacks.
    let err = MixtureIndex::build(dir.path().to_str().unwrap(), &mixture("[[datasets]]\nname = \"nope\"\nweight = 1\n")).unwrap_err();
    assert!(matches!(err, DataError::EmptyDataset { .. }) && err.to_string().ends_with("/nope: no train_eps_*.npz episodes"), "{err}");
    // A data root that does not exist.
    let err = MixtureIndex::build("/no/such/root", &mixture(MIX)).unwrap_err();
    assert_eq!(err.to_string(), "/no/such/root: no such folder");
    // An empty dataset folder.
    std::fs::create_dir_all(dir.path().join("empty")).unwrap();
    let err = MixtureIndex::build(dir.path().to_str().unwrap(), &mixture("[[datasets]]\nname = \"empty\"\nweight = 1\n")).unwrap_err();
    assert!(err.to_string().ends_with("empty: no train_eps_*.npz episodes"), "{err}");
    // A truncated episode.
    let victim = dir.path().join("a/train_eps_00000001.npz");
    let bytes = std::fs::read(&victim).unwrap();
    std::fs::write(&victim, &bytes[..bytes.len() / 3]).unwrap();
    let err = MixtureIndex::build(dir.path().to_str().unwrap(), &mixture(MIX)).unwrap_err();
    assert!(err.to_string().contains("a/train_eps_00000001.npz: not a readable .npz episode"), "{err}");
}

#[test]
fn wrong_dtype_and_shape_are_named() {
    let ep = synth_episode(1, &SynthSpec { frames: 4, size: 8, action_dim: 2, blocks: 1 });
    let bytes = npz_with_actions(&ep, 3); // [3, 2] actions for 4 frames
    let err = sampo_data::Episode::from_npz(&bytes, "x.npz".as_ref()).unwrap_err().to_string();
    assert_eq!(err, "x.npz: key `action`: expected float [4,A], found [3, 2]");
}

/// The episode's full image with only the first `rows` rows of its actions.
fn npz_with_actions(ep: &sampo_data::Episode, rows: usize) -> Vec<u8> {
    use npyz::WriterBuilder;
    let mut w = npyz::npz::NpzWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::FileOptions::default;
    let shape = [ep.len as u64, ep.height as u64, ep.width as u64, 3];
    let mut a = w.array::<u8>("image", opts()).unwrap().default_dtype().shape(&shape).begin_nd().unwrap();
    a.extend(ep.frames.iter().copied()).unwrap();
    a.finish().unwrap();
    let shape = [rows as u64, ep.action_dim as u64];
    let mut b = w.array::<f32>("action", opts()).unwrap().default_dtype().shape(&shape).begin_nd().unwrap();
    b.extend(ep.actions[..rows * ep.action_dim].iter().copied()).unwrap();
    b.finish().unwrap();
    w.zip_writer().finish().unwrap().into_inner()
}

fn build(root: &Path, options: IndexOptions) -> Result<MixtureIndex, DataError> {
    MixtureIndex::build_with(root.to_str().unwrap(), &mixture(MIX), options)
}

/// The cached index is trusted for files whose size is unchanged (they are not opened: a
/// same-size overwrite goes unnoticed at indexing) and re-read for files whose size changed.
#[test]
fn cached_index_skips_unchanged_files_and_rereads_changed_ones() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    write_data(&data);
    let cache = dir.path().join("run/index_cache.json");
    let options = IndexOptions { cache: Some(cache.clone()), ..Default::default() };
    let first = build(&data, options.clone()).unwrap();
    assert!(cache.exists());
    let victim = data.join("b/train_eps_00000002.npz");
    let len = std::fs::metadata(&victim).unwrap().len() as usize;
    std::fs::write(&victim, vec![0u8; len]).unwrap();
    let second = build(&data, options.clone()).unwrap();
    assert_eq!(second.datasets, first.datasets, "same-size file served from the cache");
    std::fs::write(&victim, vec![0u8; len - 1]).unwrap();
    let err = build(&data, options.clone()).unwrap_err();
    assert!(err.to_string().contains("b/train_eps_00000002.npz: not a readable .npz episode"), "{err}");
    // A cache written for another root is ignored, not trusted.
    std::fs::write(&victim, vec![0u8; len]).unwrap();
    let text = std::fs::read_to_string(&cache).unwrap().replace(data.to_str().unwrap(), "/elsewhere");
    std::fs::write(&cache, text).unwrap();
    assert!(build(&data, options.clone()).is_err());
    // A torn cache is rebuilt (and the corrupt episode found).
    std::fs::write(&cache, "{").unwrap();
    assert!(build(&data, options).is_err());
}

/// With `skip_corrupt`, an unreadable episode is left out of the index with a count, and one
/// that goes bad after indexing is redrawn, deterministically.
#[test]
fn skip_corrupt_counts_and_redraws() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    let bad = dir.path().join("a/train_eps_00000001.npz");
    let bytes = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &bytes[..100]).unwrap();
    let skip = IndexOptions { skip_corrupt: true, ..Default::default() };
    let index = build(dir.path(), skip.clone()).unwrap();
    assert_eq!(index.skipped(), 1);
    assert_eq!(index.datasets[0].train.len(), 2);

    std::fs::write(&bad, &bytes).unwrap();
    let index = build(dir.path(), skip.clone()).unwrap();
    assert_eq!(index.skipped(), 0);
    // Now break it after indexing: slots that drew it are redrawn, the rest unchanged.
    std::fs::write(&bad, &bytes[..100]).unwrap();
    let key = |r: &sampo_data::ClipRef| index.episode_key(r.dataset, Split::Train, r.episode);
    let hit = (0..64).find(|&s| key(&index.clip_ref(Split::Train, 4, 0, s, 4)) == "a/train_eps_00000001.npz").unwrap();
    let clip = index.load_slot(Split::Train, 4, 0, hit, 4, 64, 4).unwrap();
    let redraws = index.skipped();
    assert!(redraws >= 1);
    assert_eq!(index.load_slot(Split::Train, 4, 0, hit, 4, 64, 4).unwrap(), clip, "the redraw is deterministic");
    assert_eq!(index.skipped(), 2 * redraws);
    let other = (0..64).find(|&s| s != hit && key(&index.clip_ref(Split::Train, 4, 0, s, 4)) != "a/train_eps_00000001.npz").unwrap();
    let r = index.clip_ref(Split::Train, 4, 0, other, 4);
    assert_eq!(index.load_slot(Split::Train, 4, 0, other, 4, 64, 4).unwrap(), index.load_clip(Split::Train, &r, 64, 4).unwrap());
    // Without the option the same slot is an error naming the file.
    let strict = build(dir.path(), IndexOptions::default());
    assert!(strict.unwrap_err().to_string().contains("a/train_eps_00000001.npz"));
}

/// Episodes are read in parallel at indexing; the index is the one a single thread builds,
/// and of two broken episodes the error names the first in the listing, on any thread count.
#[test]
fn parallel_indexing_is_the_single_thread_index() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    let on = |threads, options| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| build(dir.path(), options))
    };
    let one = on(1, IndexOptions::default()).unwrap();
    let many = on(8, IndexOptions::default()).unwrap();
    assert_eq!(many.datasets, one.datasets);

    for e in [1, 2] {
        let bad = dir.path().join(format!("b/train_eps_0000000{e}.npz"));
        let bytes = std::fs::read(&bad).unwrap();
        std::fs::write(&bad, &bytes[..100]).unwrap();
    }
    let skip = IndexOptions { skip_corrupt: true, ..Default::default() };
    let (one, many) = (on(1, skip.clone()).unwrap(), on(8, skip).unwrap());
    assert_eq!((many.skipped(), &many.datasets), (2, &one.datasets));
    for threads in [1, 8] {
        let err = on(threads, IndexOptions::default()).unwrap_err().to_string();
        assert!(err.contains("b/train_eps_00000001.npz"), "{threads} threads: {err}");
    }
}

/// Augmented training clips are the crop of the episode's frames, resized, with the drawn
/// colour factors — the same crop on every frame; validation clips are not augmented.
#[test]
fn augmentation_crops_every_frame_alike_and_spares_validation() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    let cfg = sampo_config::AugmentConfig { crop_scale: [0.5, 0.9], crop_ratio: [0.8, 1.25], brightness: 0.2, contrast: 0.2, saturation: 0.2 };
    // One episode of each dataset held out to validate on.
    let plain = build(dir.path(), IndexOptions { val_fraction: 0.34, ..Default::default() }).unwrap();
    let aug = build(dir.path(), IndexOptions { augment: Some(cfg), val_fraction: 0.34, ..Default::default() }).unwrap();
    let mut rects = std::collections::HashSet::new();
    for slot in 0..20 {
        let r = aug.clip_ref(Split::Train, 2, 7, slot, 4);
        let p = plain.clip_ref(Split::Train, 2, 7, slot, 4);
        assert_eq!((r.dataset, r.episode, &r.frames), (p.dataset, p.episode, &p.frames), "same clip, only augmented");
        let a = r.augment.unwrap();
        let rect = a.crop_rect(64, 64);
        rects.insert((rect.x0, rect.y0, rect.w, rect.h));
        let area = (rect.w * rect.h) as f64 / 4096.0;
        assert!((0.45..=0.95).contains(&area), "crop area {area}");

        let ep = sampo_data::read_episode(&dir.path().join(aug.episode_key(r.dataset, Split::Train, r.episode))).unwrap();
        let clip = aug.load_clip(Split::Train, &r, 32, 4).unwrap();
        for (i, &t) in r.frames.iter().enumerate() {
            // Independent reference: crop by hand, 2×-or-so box resize, then jitter.
            let mut want = sampo_data::augment::resize_rgb(ep.frame(t), 64, rect, 32);
            a.jitter(&mut want);
            let got = &clip.frames[i * 3 * 1024..(i + 1) * 3 * 1024];
            for c in 0..3 {
                for px in 0..1024 {
                    assert_eq!(got[c * 1024 + px], want[px * 3 + c] / 127.5 - 1.0);
                }
            }
        }
        assert!(aug.clip_ref(Split::Val, 2, 7, slot, 4).augment.is_none());
    }
    assert!(rects.len() > 10, "crops vary from clip to clip");
}

fn prompting(dropout: f64) -> IndexOptions {
    let config = sampo_config::MotionPromptConfig { dropout, ..Default::default() };
    let motion_prompt = Some(sampo_data::prompt::PromptSpec { config, context_frames: 2 });
    IndexOptions { motion_prompt, val_fraction: 0.34, ..Default::default() }
}

/// Prompt dropout is drawn per slot: 1.0 withholds every training prompt, 0.0 none;
/// validation clips always have theirs; dropout never changes which clip a slot gets.
#[test]
fn prompt_dropout_per_slot_and_never_on_validation() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    let (all, none, half) =
        (build(dir.path(), prompting(0.0)).unwrap(), build(dir.path(), prompting(1.0)).unwrap(), build(dir.path(), prompting(0.5)).unwrap());
    let mut kept = 0;
    for slot in 0..40 {
        let c = |i: &MixtureIndex| i.load_slot(Split::Train, 1, 2, slot, 4, 64, 4).unwrap();
        let (a, n, h) = (c(&all), c(&none), c(&half));
        assert!(a.prompt.is_some() && n.prompt.is_none());
        assert_eq!((a.frames.clone(), a.actions.clone()), (n.frames, n.actions), "same clip either way");
        kept += h.prompt.is_some() as usize;
        assert!(none.load_slot(Split::Val, 1, 2, slot, 4, 64, 4).unwrap().prompt.is_some());
    }
    assert!((10..=30).contains(&kept), "about half of 40 kept: {kept}");
}

/// Tracks stored with an episode are drawn instead of the built-in tracker's: a stored point
/// moving right along row 10 shows up as a line on the last observed frame.
#[test]
fn stored_tracks_are_used_when_present() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("tracked");
    std::fs::create_dir_all(&ds).unwrap();
    let mut ep = synth_episode(3, &SynthSpec { frames: 8, size: 64, action_dim: 2, blocks: 1 });
    // Point 0 moves 6 px per frame along row 10; point 1 stays put.
    let points: Vec<f32> = (0..8).flat_map(|t| [4.0 + 6.0 * t as f32, 10.0, 50.0, 50.0]).collect();
    ep.tracks = Some(sampo_data::StoredTracks { n: 2, points, conf: vec![1.0; 16] });
    std::fs::write(ds.join("train_eps_00000000.npz"), ep.to_npz().unwrap()).unwrap();
    let mix = mixture("[[datasets]]\nname = \"tracked\"\nweight = 1\n");
    let index = MixtureIndex::build_with(dir.path().to_str().unwrap(), &mix, prompting(0.0)).unwrap();
    assert_eq!(sampo_data::read_episode(&ds.join("train_eps_00000000.npz")).unwrap().tracks, ep.tracks, "tracks round-trip");
    let r = index.first_clip(0, Split::Train, 0, 4);
    let clip = index.load_clip(Split::Train, &r, 64, 2).unwrap();
    let prompt = clip.prompt.unwrap();
    let last = &clip.frames[3 * 4096..2 * 3 * 4096]; // observed frame 1
    let differs = |i: usize| (0..3).any(|c| prompt[c * 4096 + i] != last[c * 4096 + i]);
    // Frames 0 → 1 of the clip: x from 4 to 10 on row 10 is drawn; the static point is not.
    assert!((4..=10).all(|x| differs(10 * 64 + x)), "the moving track is drawn");
    assert!(!differs(50 * 64 + 50), "the static track is filtered out");
    assert_eq!((0..4096).filter(|&i| differs(i)).count(), 7);
}

/// Episodes shorter than one clip at their dataset's stride are left out and counted, from
/// the files and from the cache alike; without a clip length every episode stays.
#[test]
fn episodes_shorter_than_a_clip_are_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    let short = synth_episode(7, &SynthSpec { frames: 3, size: 64, action_dim: 2, blocks: 1 });
    std::fs::write(dir.path().join("a/train_eps_00000009.npz"), short.to_npz().unwrap()).unwrap();
    let two = "[[datasets]]\nname = \"a\"\nweight = 1\n[[datasets]]\nname = \"b\"\nweight = 1\nstep = 2\n";
    let root = dir.path().to_str().unwrap();
    let cache = dir.path().join("index.json");
    for pass in ["files", "cache"] {
        let options = IndexOptions { clip_frames: Some(4), cache: Some(cache.clone()), ..Default::default() };
        let index = MixtureIndex::build_with(root, &mixture(two), options).unwrap();
        assert_eq!((index.episode_count(0, Split::Train), index.short_episodes()), (3, 1), "{pass}");
        // Dataset b (16 frames, stride 2: a clip spans 7) keeps all three.
        assert_eq!(index.episode_count(1, Split::Train), 3, "{pass}");
    }
    assert_eq!(MixtureIndex::build(root, &mixture(two)).unwrap().episode_count(0, Split::Train), 4);
}

#[test]
fn skip_corrupt_counts_a_non_finite_episode() {
    let dir = tempfile::tempdir().unwrap();
    write_data(dir.path());
    let mut ep = synth_episode(8, &SynthSpec { frames: 12, size: 64, action_dim: 2, blocks: 1 });
    ep.actions[5] = f32::NAN;
    std::fs::write(dir.path().join("a/train_eps_00000001.npz"), ep.to_npz().unwrap()).unwrap();
    let one = mixture("[[datasets]]\nname = \"a\"\nweight = 1\n");
    let err = MixtureIndex::build(dir.path().to_str().unwrap(), &one).unwrap_err();
    assert_eq!(err.to_string().rsplit_once("a/").unwrap().1, "train_eps_00000001.npz: key `action`: expected finite values, found NaN at [2, 1]");
    let options = IndexOptions { skip_corrupt: true, ..Default::default() };
    let index = MixtureIndex::build_with(dir.path().to_str().unwrap(), &one, options).unwrap();
    assert_eq!((index.episode_count(0, Split::Train), index.skipped()), (2, 1));
}
