//! A bad config gets one line naming the key, exit code 2, and nothing written; a device the
//! machine lacks, exit code 1 and nothing written.

use sampo_tests::{repo, run};

fn bad_run(overrides: &[&str]) -> (i32, String, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let config = repo().join("configs/runs/tiny_tokenizer.toml");
    let run_dir = format!("run_dir={}", dir.path().join("run").display());
    let mut args = vec!["--config", config.to_str().unwrap(), "--set", run_dir.as_str()];
    for o in overrides {
        args.extend(["--set", o]);
    }
    let out = run("sampo-train", &args, dir.path());
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned(), dir)
}

fn assert_refused(overrides: &[&str], needle: &str) {
    let (code, stderr, dir) = bad_run(overrides);
    assert_eq!(code, 2, "{stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "one line: {stderr}");
    assert!(stderr.contains(needle), "{stderr}");
    assert!(!dir.path().join("run").exists(), "nothing may be written for a bad config");
}

#[test]
fn unknown_key() {
    assert_refused(&["optim.learning_rate=1e-3"], "optim.learning_rate: unknown field `learning_rate`");
}

#[test]
fn wrong_type() {
    assert_refused(&["train.steps=\"many\""], "train.steps: invalid type: string");
}

#[test]
fn scale_larger_than_latent() {
    assert_refused(&["tokenizer.context_scales=[1,2,4,8,16,32]"], "context_scales[5]: scale 32 is larger than the latent");
}

#[test]
fn future_scales_not_starting_at_one() {
    assert_refused(&["tokenizer.future_scales=[2,3,4]"], "future_scales: must start at 1");
}

#[test]
fn context_not_shorter_than_sequence() {
    assert_refused(&["data.context_frames=5"], "data.context_frames: must be in [1, sequence_length = 4)");
}

/// A run that validated nothing would log metric-less validation lines and hand a sweep no
/// validation CE.
#[test]
fn no_held_out_batches() {
    assert_refused(&["train.eval_batches=0"], "train.eval_batches: must be >= 1");
}

#[test]
fn missing_config_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = run("sampo-train", &["--config", "nope.toml"], dir.path());
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.toml: cannot read"));
}

/// A GPU the machine lacks stops the run before anything is written, with an error that says
/// how many GPUs LibTorch sees, not a panic inside the backend at the first tensor.
#[test]
fn missing_gpu() {
    let (code, stderr, dir) = bad_run(&["device=\"cuda:64\""]);
    assert_eq!(code, 1, "{stderr}");
    assert!(stderr.contains("device `cuda:64`: GPU 64 is asked for and LibTorch sees"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!dir.path().join("run").exists(), "nothing may be written without a device");
}
