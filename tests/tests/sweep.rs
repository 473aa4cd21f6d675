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

/// Three sizes → sweep.csv with three rows, fit.json, a PNG; interrupting (a kill mid-size,
/// or the sweep's own time limit) and rerunning finishes only what was missing, bitwise
/// where an uninterrupted sweep ends.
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
    for against in ["parameters", "compute"] {
        let law = &fit[against]["power_law"];
        let (alpha, [lo, hi]) = (law["alpha"].as_f64().unwrap(), [0, 1].map(|i| law["alpha_ci90"][i].as_f64().unwrap()));
        assert!(lo <= alpha && alpha <= hi, "{fit}");
    }
    let flops: Vec<f64> = lines[1..].iter().map(|l| l.split(',').next_back().unwrap().parse().unwrap()).collect();
    assert!(flops[0] < flops[1] && flops[1] < flops[2], "{flops:?}");

    // The same sweep, once uninterrupted and once stopped by its time limit (each size gets
    // what is left of it: here nothing, so one step) and rerun: every size ends bitwise alike.
    let straight = dir.path().join("straight");
    let out = run_args("sampo-launch", &sweep_args(&straight, &data, &tok), dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let sliced = dir.path().join("sliced");
    let first_slice = [sweep_args(&sliced, &data, &tok), vec!["--time-limit".into(), "0.001".into()]].concat();
    let out = run_args("sampo-launch", &first_slice, dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(75), "{stderr}");
    assert!(stderr.contains("sweep: tiny-1 stopped at step 1 of 8 (--time-limit): rerun the same command to continue"), "{stderr}");
    assert!(!sliced.join("sweep.csv").exists());
    let out = run_args("sampo-launch", &sweep_args(&sliced, &data, &tok), dir.path());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for size in ["tiny-1", "tiny-2", "tiny-3"] {
        let newest = |sweep: &Path| sampo_checkpoint::newest_valid(&sweep.join(size)).unwrap();
        for other in [&sweep, &sliced] {
            sampo_tests::assert_bitwise(&newest(&straight), &newest(other));
        }
    }
    let _ = repo();
}
