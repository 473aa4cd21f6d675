//! The same data and checkpoints through `s3://` on a real S3-protocol server on loopback.

use std::path::Path;

use sampo_data::{MixtureIndex, Split};
use sampo_store::Store;
use sampo_tests::{master_weights, repo, run_args, short_run_args, synth_data, upload_dir, S3Server};

/// The object-store data path and the checkpoint mirror against one server.
#[test]
fn s3_data_and_checkpoints() {
    let server = S3Server::start("sampo");
    for (k, v) in server.env() {
        std::env::set_var(k, v);
    }
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());

    // Data: byte-identical clips from s3:// and from the local copy.
    let store = Store::open("s3://sampo/data").unwrap();
    upload_dir(&store, &data, "");
    let mixture: sampo_config::MixtureConfig = toml::from_str(&std::fs::read_to_string(repo().join("configs/mixtures/synthetic.toml")).unwrap()).unwrap();
    let local = MixtureIndex::build(data.to_str().unwrap(), &mixture).unwrap();
    let remote = MixtureIndex::build("s3://sampo/data", &mixture).unwrap();
    assert_eq!(local.datasets, remote.datasets);
    for slot in 0..40 {
        let r = local.clip_ref(Split::Train, 5, 3, slot, 4);
        assert_eq!(remote.clip_ref(Split::Train, 5, 3, slot, 4), r);
        assert_eq!(remote.load_clip(Split::Train, &r, 64, 4).unwrap(), local.load_clip(Split::Train, &r, 64, 4).unwrap());
    }

    // Checkpoints: uploaded to s3://, resumed from there after the local copy is lost.
    let cfg = ["train.steps=6", "train.checkpoint_every=2", "train.batch_size=2", "train.eval_every=1000", "train.eval_batches=1", "optim.warmup_steps=2"];
    let straight = dir.path().join("straight");
    let out = run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &straight, &data, &cfg), dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let run = dir.path().join("run");
    let url = "train.checkpoint_url=s3://sampo/runs/tok";
    let args = short_run_args("tiny_tokenizer.toml", &run, &data, &[&cfg[..], &[url]].concat());
    let out = run_args("sampo-train", &args, dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let ckpts = Store::open("s3://sampo/runs/tok").unwrap();
    assert_eq!(String::from_utf8(ckpts.get("latest").unwrap()).unwrap(), "step_00000006");
    // Lose the local checkpoints and the remote step 6 (as if the run died before it landed).
    std::fs::remove_dir_all(run.join("checkpoints")).unwrap();
    for key in ckpts.list("step_00000006").unwrap() {
        ckpts.delete(&key).unwrap();
    }
    let mut resume = args.clone();
    resume.push("--resume".into());
    let out = run_args("sampo-train", &resume, dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("s3://sampo/runs/tok/step_00000004 downloaded"), "{stderr}");
    assert!(stderr.contains("at step 4"), "{stderr}");
    let last = |d: &Path| d.join("checkpoints/step_00000006");
    let (a, b) = (master_weights(&last(&straight)), master_weights(&last(&run)));
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "resumed from s3 differs");
    assert!(ckpts.list("step_00000006").unwrap().contains(&"step_00000006/manifest.json".to_string()));
}
