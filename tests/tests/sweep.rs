//! `sampo-launch sweep` over three tiny depths on CPU.

use std::path::Path;
use std::time::{Duration, Instant};

use sampo_checkpoint::RunDir;
use sampo_tests::{command, repo, run_args, short_run_args, synth_data};

fn sweep_args(sweep_dir: &Path, data: &Path, tok: &Path) -> Vec<String> {
    let mut args = vec!["sweep".to_string()];
    args.extend(short_run_args(
        "tiny_transformer.toml",
        &sweep_dir.join("unused"),
        data,
        &[
            &format!("tokenizer_checkpoint={}", tok.display()),
            "train.batch_size=4",
            "train.eval_every=1000",
            "train.eval_batches=1",
            "optim.warmup_steps=2",
            "train.log_every=2",
        ],
    ));
    args.extend(["--sizes", "tiny-1,tiny-2,tiny-3", "--steps", "8", "--sweep-dir"].map(String::from));
    args.push(sweep_dir.display().to_string());
    args
}

/// Three sizes → sweep.csv with three rows, fit.json, a PNG; interrupting
/// and rerunning finishes only what was missing.
#[test]
fn sweep_over_three_tiny_depths_resumes_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let tok = dir.path().join("tok");
    let out = run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &tok, &data, &["train.steps=4", "train.eval_batches=1"]), dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let sweep = dir.path().join("sweep");
    let args = sweep_args(&sweep, &data, &tok);
    // Interrupt once the first size is done and the second has started.
    let mut child = command("sampo-launch").args(&args).current_dir(dir.path()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let start = Instant::now();
    while !RunDir::new(sweep.join("tiny-2")).heartbeat_file(0).exists() {
        assert!(start.elapsed() < Duration::from_secs(300), "the sweep never reached tiny-2");
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500)); // let the orphaned workers of tiny-2 die with mpirun
    let done_1 = std::fs::metadata(RunDir::new(sweep.join("tiny-1")).sweep_row_file()).unwrap().modified().unwrap();
    assert!(!RunDir::new(sweep.join("tiny-3")).sweep_row_file().exists());

    let out = run_args("sampo-launch", &args, dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("sweep: tiny-1 already done, not rerun"), "{stderr}");
    assert!(stderr.contains("sweep: training tiny-2") && stderr.contains("sweep: training tiny-3"), "{stderr}");
    assert_eq!(std::fs::metadata(RunDir::new(sweep.join("tiny-1")).sweep_row_file()).unwrap().modified().unwrap(), done_1, "tiny-1 was rerun");

    let csv = std::fs::read_to_string(sweep.join("sweep.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 4, "{csv}");
    assert!(lines[0].starts_with("size,parameters,tokens_seen,train_loss,val_ce,val_ce_scale_1"), "{csv}");
    let params: Vec<u64> = lines[1..].iter().map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect();
    assert!(params[0] < params[1] && params[1] < params[2], "{params:?}");
    let tokens: Vec<&str> = lines[1..].iter().map(|l| l.split(',').nth(2).unwrap()).collect();
    assert!(tokens.iter().all(|t| *t == tokens[0]), "same token budget: {tokens:?}");
    let png = std::fs::read(sweep.join("sweep.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let fit: serde_json::Value = serde_json::from_slice(&std::fs::read(sweep.join("fit.json")).unwrap()).unwrap();
    assert!(fit["alpha"].is_number() || fit["note"].is_string(), "{fit}");
    let _ = repo();
}
