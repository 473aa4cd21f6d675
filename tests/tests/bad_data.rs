//! Broken episodes are refused at indexing, before anything is written: exit code 2 and one
//! error line naming the file and the key.

use std::path::{Path, PathBuf};

use sampo_data::synth::{synth_episode, SynthSpec};
use sampo_tests::{run_args, short_run_args};

const DATASETS: [&str; 3] = ["synth_push", "synth_push_fast", "synth_push_wide"];

/// The synthetic mixture's three datasets, three 16-frame episodes each.
fn data(dir: &Path) -> PathBuf {
    let root = dir.join("data");
    for (d, name) in DATASETS.iter().enumerate() {
        std::fs::create_dir_all(root.join(name)).unwrap();
        for e in 0..3 {
            write(&root, name, e, |spec| spec, (10 * d + e) as u64);
        }
    }
    root
}

/// Writes episode `e` of `dataset` from a spec the caller may change.
fn write(root: &Path, dataset: &str, e: usize, spec: impl Fn(SynthSpec) -> SynthSpec, seed: u64) -> sampo_data::Episode {
    let ep = synth_episode(seed, &spec(SynthSpec { frames: 16, size: 64, action_dim: 4, blocks: 1 }));
    std::fs::write(root.join(dataset).join(format!("train_eps_{e:08}.npz")), ep.to_npz().unwrap()).unwrap();
    ep
}

/// Runs the tiny tokenizer config on `root` and checks the refusal.
fn assert_refused(dir: &Path, root: &Path, needles: &[&str]) {
    let run_dir = dir.join("run");
    let out = run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &run_dir, root, &["train.steps=1"]), dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    let last = stderr.trim_end().lines().last().unwrap_or_default();
    assert!(last.starts_with("error: "), "the error is one line: {stderr}");
    for needle in needles {
        assert!(last.contains(needle), "{needle:?} in {last:?}");
    }
    assert!(!run_dir.exists(), "nothing may be written for bad data");
}

#[test]
fn non_finite_action_is_refused_naming_file_key_and_position() {
    let dir = tempfile::tempdir().unwrap();
    let root = data(dir.path());
    let mut ep = write(&root, "synth_push", 1, |s| s, 1);
    ep.actions[3 * 4 + 1] = f32::NAN;
    std::fs::write(root.join("synth_push/train_eps_00000001.npz"), ep.to_npz().unwrap()).unwrap();
    assert_refused(dir.path(), &root, &["synth_push/train_eps_00000001.npz", "key `action`", "finite", "NaN at [3, 1]"]);
}

#[test]
fn non_finite_reward_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = data(dir.path());
    let mut ep = write(&root, "synth_push_wide", 2, |s| s, 2);
    ep.rewards = Some((0..16).map(|t| if t == 5 { f32::INFINITY } else { 0.0 }).collect());
    std::fs::write(root.join("synth_push_wide/train_eps_00000002.npz"), ep.to_npz().unwrap()).unwrap();
    assert_refused(dir.path(), &root, &["synth_push_wide/train_eps_00000002.npz", "key `reward`", "inf at [5, 0]"]);
}

#[test]
fn action_width_differing_within_a_dataset_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = data(dir.path());
    write(&root, "synth_push_fast", 2, |s| SynthSpec { action_dim: 7, ..s }, 3);
    assert_refused(dir.path(), &root, &["synth_push_fast/train_eps_00000002.npz", "key `action`", "width 4", "found width 7"]);
}

#[test]
fn a_dataset_of_episodes_shorter_than_a_clip_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = data(dir.path());
    // Stride 2: a 4-frame clip spans 7 source frames.
    for e in 0..3 {
        write(&root, "synth_push_fast", e, |s| SynthSpec { frames: 6, ..s }, 4);
    }
    assert_refused(dir.path(), &root, &["synth_push_fast", "all 3 train episodes are shorter than one clip (7 frames"]);
}

/// `data.skip_corrupt` turns the refusal into a warning and a count, and the run trains.
#[test]
fn skip_corrupt_trains_past_a_bad_episode() {
    let dir = tempfile::tempdir().unwrap();
    let root = data(dir.path());
    write(&root, "synth_push", 0, |s| SynthSpec { action_dim: 7, ..s }, 5);
    let run_dir = dir.path().join("run");
    let args =
        short_run_args("tiny_tokenizer.toml", &run_dir, &root, &["train.steps=1", "train.batch_size=2", "train.eval_batches=1", "data.skip_corrupt=true"]);
    let out = run_args("sampo-train", &args, dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("skipping unreadable episode") && stderr.contains("1 skipped as unreadable"), "{stderr}");
}
