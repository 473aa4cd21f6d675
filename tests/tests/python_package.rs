//! The Python package (`python/sampo_torch`, installed by scripts/test.sh into
//! `.tools/torch-venv` with the PyPI torch wheel) against ours, on a tiny tokenizer and
//! transformer trained here: the same codes, reconstructions and logits within 1e-4, and the
//! same greedy rollout (tests/python/check_sampo_torch.py compares them).

use std::path::PathBuf;

use sampo_tests::{assert_ok, repo, run_args, short_run_args, synth_data};

/// The Python with torch and sampo_torch: `$SAMPO_TORCH_PYTHON`, else the venv
/// scripts/test.sh makes.
fn torch_python() -> PathBuf {
    let python = std::env::var_os("SAMPO_TORCH_PYTHON").map(PathBuf::from).unwrap_or_else(|| repo().join(".tools/torch-venv/bin/python"));
    assert!(python.exists(), "{} missing: scripts/test.sh installs torch and ./python into .tools/torch-venv", python.display());
    python
}

#[test]
fn python_package_computes_what_we_compute() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let (tok, tr) = (dir.path().join("tok"), dir.path().join("tr"));
    let short = ["train.batch_size=4", "train.eval_every=1000", "train.eval_batches=1", "optim.warmup_steps=2"];
    assert_ok(
        &run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &tok, &data, &[&short[..], &["train.steps=6"]].concat()), dir.path()),
        "tokenizer",
    );
    let over = format!("tokenizer_checkpoint={}", tok.display());
    assert_ok(
        &run_args("sampo-train", &short_run_args("tiny_transformer.toml", &tr, &data, &[&short[..], &["train.steps=6", &over]].concat()), dir.path()),
        "transformer",
    );

    // The tiny transformer trains on 2 + 2 frames: its positions reach no further.
    let reference = dir.path().join("reference.safetensors");
    let examples = sampo_tests::bin("sampo-train").parent().unwrap().join("examples");
    let mixture = repo().join("configs/mixtures/synthetic.toml");
    let out = std::process::Command::new(examples.join("reference_outputs"))
        .args(["--tokenizer", tok.to_str().unwrap(), "--transformer", tr.to_str().unwrap(), "--data", data.to_str().unwrap()])
        .args(["--mixture", mixture.to_str().unwrap(), "--clips", "3", "--horizon", "2", "--out", reference.to_str().unwrap()])
        .envs(sampo_tests::worker_env(None))
        .output()
        .expect("target/release/examples/reference_outputs (cargo test builds the examples)");
    assert_ok(&out, "reference_outputs");

    // On the reference's threads, so torch's reductions split their work alike.
    let out = std::process::Command::new(torch_python())
        .arg(repo().join("tests/python/check_sampo_torch.py"))
        .args(["--reference", reference.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--transformer", tr.to_str().unwrap()])
        .envs(sampo_tests::worker_env(None))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));

    // A tokenizer of the same config trained again (another seed) gives other codes: the
    // transformer's header names its tokenizer's weights, and both readers refuse the other.
    let retrained = dir.path().join("retrained");
    let again = [&short[..], &["train.steps=6", "seed=1"]].concat();
    assert_ok(&run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &retrained, &data, &again), dir.path()), "retrained tokenizer");
    let refusal = "not the tokenizer";
    let eval_out = dir.path().join("eval");
    let args = ["--checkpoint", tr.to_str().unwrap(), "--tokenizer", retrained.to_str().unwrap(), "--weights", "/none", "--out", eval_out.to_str().unwrap()];
    let out = sampo_tests::run("sampo-eval", &args, dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.code() == Some(2) && stderr.contains(refusal), "sampo-eval: {stderr}");
    let load = format!("import sampo_torch; sampo_torch.load({:?}, tokenizer={:?})", tr.display().to_string(), retrained.display().to_string());
    let out = std::process::Command::new(torch_python()).args(["-c", &load]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("SampoCheckpointError") && stderr.contains(refusal), "sampo_torch.load: {stderr}");
}

/// The package's own tests, which need no checkpoint: its operators against torch's, the
/// sampler's rules, the reward head and the motion-prompt slot on small random models.
#[test]
fn python_package_unit_tests_pass() {
    let out = std::process::Command::new(torch_python()).arg(repo().join("python/tests/test_sampo_torch.py")).output().unwrap();
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
}
