//! The fine-tuning recipe (scripts/finetune.sh) at the tests' size, on synthetic episodes at
//! 32 px: a transformer pre-trained on two datasets, then trained on the third, which it
//! never saw, from those weights and from scratch for the same steps, both scored the same
//! way; and a transformer over another tokenizer refused as a starting point.

use std::path::Path;

use sampo_tests::{assert_ok, metric, run, run_args, short_run_args, synth_data, val_lines};

/// The synthetic mixture's first two datasets, and its third alone, as `--set` values.
const PRETRAIN: &str = "data.mixture={datasets=[{name=\"synth_push\",weight=0.5,step=1},{name=\"synth_push_fast\",weight=0.3,step=2}]}";
const HELD_OUT: &str = "data.mixture={datasets=[{name=\"synth_push_wide\",weight=1.0,step=1.5}]}";

fn last_val_ce(run: &Path) -> f64 {
    metric(&val_lines(run).last().expect("a validation line").metrics, "ce")
}

#[test]
fn a_fine_tune_starts_ahead_of_scratch_and_refuses_a_transformer_over_another_tokenizer() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let tok = dir.path().join("tok");
    let tok_steps = ["train.steps=20", "train.batch_size=8", "train.eval_every=1000", "train.eval_batches=1", "optim.warmup_steps=5"];
    assert_ok(&run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &tok, &data, &tok_steps), dir.path()), "tokenizer");
    let over_tok = format!("tokenizer_checkpoint={}", tok.display());
    let transformer = |run: &Path, steps: &str, extra: &[&str]| {
        let set = [&[steps, "train.batch_size=4", "train.eval_every=1000", "train.eval_batches=2", "optim.warmup_steps=5", &over_tok][..], extra].concat();
        run_args("sampo-train", &short_run_args("tiny_transformer.toml", run, &data, &set), dir.path())
    };
    let pretrained = dir.path().join("pretrained");
    assert_ok(&transformer(&pretrained, "train.steps=40", &[PRETRAIN]), "pre-training");

    let (scratch, tuned) = (dir.path().join("scratch"), dir.path().join("tuned"));
    let init = format!("train.init_from={}", pretrained.display());
    assert_ok(&transformer(&scratch, "train.steps=6", &[HELD_OUT]), "scratch");
    assert_ok(&transformer(&tuned, "train.steps=6", &[HELD_OUT, &init]), "fine-tune");
    let (from_scratch, fine_tuned) = (last_val_ce(&scratch), last_val_ce(&tuned));
    assert!(fine_tuned < 0.9 * from_scratch, "validation CE after 6 steps on the held-out dataset: fine-tuned {fine_tuned:.3}, scratch {from_scratch:.3}");

    // Both scored alike on the held-out dataset's test episodes.
    let score = |trained: &Path| {
        let out = trained.with_extension("eval");
        let args = [
            "--checkpoint",
            trained.to_str().unwrap(),
            "--context",
            "2",
            "--horizon",
            "2",
            "--temperature",
            "0",
            "--samples",
            "1",
            "--weights",
            "/none",
            "--out",
        ];
        assert_ok(&run("sampo-eval", &[&args[..], &[out.to_str().unwrap()]].concat(), dir.path()), "eval");
        let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
        let datasets: Vec<String> = report["per_video"].as_array().unwrap().iter().map(|v| v["dataset"].as_str().unwrap().to_string()).collect();
        (report["protocol"].clone(), datasets)
    };
    let ((scratch_protocol, scratch_videos), (tuned_protocol, tuned_videos)) = (score(&scratch), score(&tuned));
    assert_eq!(scratch_protocol, tuned_protocol);
    assert!(!tuned_videos.is_empty() && tuned_videos.iter().all(|d| d == "synth_push_wide"), "{tuned_videos:?}");
    assert_eq!(scratch_videos, tuned_videos);

    // The pre-trained transformer's codes are the first tokenizer's: a run over another
    // tokenizer (here one with another commitment weight, every tensor the same shape) may
    // not start from it.
    let other_tok = dir.path().join("other_tok");
    let one_step = [&tok_steps[1..], &["train.steps=1", "tokenizer.beta=0.5"]].concat();
    assert_ok(&run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &other_tok, &data, &one_step), dir.path()), "other tokenizer");
    let over_other = format!("tokenizer_checkpoint={}", other_tok.display());
    let out = transformer(&dir.path().join("refused"), "train.steps=1", &[HELD_OUT, &init, "tokenizer.beta=0.5", &over_other]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("a transformer trained over another tokenizer config than this run's"), "{stderr}");
}
