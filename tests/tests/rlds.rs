//! Training on a mixture of one RLDS dataset (TFDS shards as written by tensorflow-datasets)
//! and one `.npz` dataset, from a local folder and from an S3-protocol server.

use std::path::{Path, PathBuf};

use sampo_config::MixtureConfig;
use sampo_data::{Clip, MixtureIndex, Split};
use sampo_store::Store;
use sampo_tests::{assert_bitwise, assert_ok, repo, run_args, short_run_args, synth_data, upload_dir, S3Server};

const MIXTURE: &str = r#"
[[datasets]]
name = "synth_push"
weight = 1

[[datasets]]
name = "fixture_rt1"
weight = 1
format = "rlds"

[datasets.rlds]
version = "0.1.0"
image = "observation/image"
action = ["action/world_vector", "action/rotation_delta", "action/gripper_closedness_action"]
"#;

/// The synthetic `.npz` datasets with the RLDS fixture beside them, and the mixture file.
fn mixed_data(dir: &Path) -> (PathBuf, PathBuf) {
    let root = synth_data(dir);
    let shards = repo().join("data/tests/fixtures/rlds/fixture_rt1/0.1.0");
    let dest = root.join("fixture_rt1/0.1.0");
    std::fs::create_dir_all(&dest).unwrap();
    for file in std::fs::read_dir(&shards).unwrap() {
        let file = file.unwrap().path();
        std::fs::copy(&file, dest.join(file.file_name().unwrap())).unwrap();
    }
    let mixture = dir.join("mixture.toml");
    std::fs::write(&mixture, MIXTURE).unwrap();
    (root, mixture)
}

/// Global batch `step` as `world` workers load it, each its own slots, concatenated.
fn batch(index: &MixtureIndex, step: u64, global: u64, world: u64) -> Vec<Clip> {
    let per = global / world;
    (0..world).flat_map(|rank| (rank * per..(rank + 1) * per).map(move |slot| index.load_slot(Split::Train, 3, step, slot, 4, 64, 7).unwrap())).collect()
}

#[test]
fn an_rlds_and_npz_mixture_trains_locally_and_from_s3_alike() {
    let dir = tempfile::tempdir().unwrap();
    let (root, mixture_file) = mixed_data(dir.path());
    let server = S3Server::start("oxe");
    for (k, v) in server.env() {
        std::env::set_var(k, v);
    }
    upload_dir(&Store::open("s3://oxe/data").unwrap(), &root, "");

    // The same clip for (seed, g, j) whatever the store and the number of workers.
    let mixture: MixtureConfig = toml::from_str(MIXTURE).unwrap();
    let local = MixtureIndex::build(root.to_str().unwrap(), &mixture).unwrap();
    let remote = MixtureIndex::build("s3://oxe/data", &mixture).unwrap();
    assert_eq!(local.datasets, remote.datasets);
    let mut from_rlds = 0;
    for step in 0..8 {
        let single = batch(&local, step, 6, 1);
        for world in [2, 3] {
            assert!(batch(&local, step, 6, world) == single, "step {step}, {world} workers");
        }
        assert!(batch(&remote, step, 6, 3) == single, "step {step} from s3://");
        from_rlds += (0..6).filter(|&slot| local.clip_ref(Split::Train, 3, step, slot, 4).dataset == 1).count();
    }
    assert!(from_rlds >= 10, "{from_rlds} of 48 clips from the RLDS dataset");

    // Training: one worker on the local folder, three from s3://, bitwise the same weights
    // (micro-batches of 2 clips in both, so the gradient sums run in the same order).
    let cfg = ["train.steps=2", "train.batch_size=6", "train.micro_batch=2", "train.eval_every=1000", "train.eval_batches=1", "optim.warmup_steps=1"];
    let mix = format!("data.mixture={}", mixture_file.display());
    let run = |name: &str, data: &str, workers: &str| {
        let run_dir = dir.path().join(name);
        let mut args = short_run_args("tiny_tokenizer.toml", &run_dir, Path::new(data), &[&cfg[..], &[mix.as_str()]].concat());
        args.extend(["--workers", workers, "--threads-per-worker", sampo_tests::THREADS].map(String::from));
        assert_ok(&run_args("sampo-launch", &args, dir.path()), name);
        run_dir.join("checkpoints/step_00000002")
    };
    let one_local = run("local1", root.to_str().unwrap(), "1");
    let three_s3 = run("s3x3", "s3://oxe/data", "3");
    assert_bitwise(&one_local, &three_s3);
}
