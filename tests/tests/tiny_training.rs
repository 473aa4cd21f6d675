//! Single-worker CPU training on synthetic episodes: the tokenizer's validation PSNR rises
//! by >= 3 dB and then the transformer's validation CE falls by >= 30 % (issue 2, done-when 3,
//! on a shortened schedule; the README runs the full 200-step configs).

use sampo_tests::{metrics, repo, run_ok, synth_data};

fn f(m: &serde_json::Map<String, serde_json::Value>, key: &str) -> f64 {
    m[key].as_f64().unwrap_or_else(|| panic!("{key} in {m:?}"))
}

#[test]
fn tokenizer_then_transformer_learn() {
    let dir = tempfile::tempdir().unwrap();
    let root = synth_data(dir.path());
    let root_arg = format!("data.root={}", root.display());
    let tok_dir = dir.path().join("tok");
    let tok_cfg = repo().join("configs/runs/tiny_tokenizer.toml");
    let tok_run = format!("run_dir={}", tok_dir.display());
    run_ok(
        "sampo-train",
        &[
            "--config", tok_cfg.to_str().unwrap(), "--set", &tok_run, "--set", &root_arg,
            "--set", "train.steps=100", "--set", "train.batch_size=8", "--set", "train.eval_every=100",
            "--set", "train.eval_batches=1", "--set", "optim.warmup_steps=5",
        ],
        dir.path(),
    );
    let val = metrics(&tok_dir, "val");
    let (first, last) = (f(&val[0], "psnr"), f(val.last().unwrap(), "psnr"));
    assert!(last - first >= 3.0, "tokenizer PSNR {first:.2} → {last:.2} dB");
    assert!(tok_dir.join("checkpoints/step_00000100/model.safetensors").exists());

    let tr_dir = dir.path().join("tr");
    let tr_cfg = repo().join("configs/runs/tiny_transformer.toml");
    let tr_run = format!("run_dir={}", tr_dir.display());
    let tok_ckpt = format!("tokenizer_checkpoint={}", tok_dir.display());
    run_ok(
        "sampo-train",
        &[
            "--config", tr_cfg.to_str().unwrap(), "--set", &tr_run, "--set", &root_arg, "--set", &tok_ckpt,
            "--set", "train.steps=40", "--set", "train.batch_size=4", "--set", "train.eval_every=40",
            "--set", "train.eval_batches=1", "--set", "optim.warmup_steps=5",
        ],
        dir.path(),
    );
    let val = metrics(&tr_dir, "val");
    let (first, last) = (f(&val[0], "ce"), f(val.last().unwrap(), "ce"));
    assert!(last <= 0.7 * first, "transformer validation CE {first:.3} → {last:.3}");
    let train = metrics(&tr_dir, "train");
    assert!(train.iter().all(|m| f(m, "grad_norm").is_finite() && m["ce_scale"].as_array().unwrap().len() == 4));

    // A tokenizer config that differs from the checkpoint's is refused, naming the file.
    let out = sampo_tests::run(
        "sampo-train",
        &["--config", tr_cfg.to_str().unwrap(), "--set", &tr_run, "--set", &root_arg, "--set", &tok_ckpt, "--set", "tokenizer.codebook_size=256"],
        dir.path(),
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("trained with a different tokenizer config"));
}
