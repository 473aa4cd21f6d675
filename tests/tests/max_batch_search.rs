//! `bench/python/max_batch.py`, the largest-batch search `bench/gpu.sh max-batch` runs on the
//! GPU, against a stand-in training step whose limit is known: batch 100 runs, 101 does not.
//! Given `peaks`, the stand-in reports a peak of 1 GB plus 0.01 GB a sample, as `bench-gpu`
//! reports its own, so a capacity of 2 GB predicts the limit exactly.

use sampo_tests::repo;
use serde_json::Value;

/// The stand-in step at batch `argv[1]`: the peak line if `argv[2]` is `peaks`, then for a batch
/// over 100 a panic as our binaries print torch's errors (the message, then torch's C++
/// backtrace, then Rust's note).
const STEP: &str = "import sys; b = int(sys.argv[1]); sys.argv[2] == 'peaks' and print('{\"peak_mem_gb\": %.2f}' % (1 + 0.01 * b)); \
                    b > 100 and sys.exit('thread main panicked at src/gpu.rs:1:1:\\ntorch backward: CUDA out of memory at batch %d Exception raised from malloc (most recent call first):\\nframe #0: c10::Error\\nnote: run with RUST_BACKTRACE' % b)";

/// The search's JSON line, run with `flags`, the stand-in reporting its peaks or not.
fn search(flags: &[&str], peaks: bool) -> Value {
    let script = repo().join("bench/python/max_batch.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .args(flags)
        .args(["--capacity-gb", "2.0", "--label", "stand-in", "--", "python3", "-c", STEP, "{batch}"])
        .arg(if peaks { "peaks" } else { "none" })
        .output()
        .expect("python3 runs");
    assert!(out.status.success(), "max_batch.py {flags:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("one JSON line")
}

fn tried(line: &Value) -> Vec<u64> {
    line["tries"].as_array().unwrap().iter().map(|t| t["batch"].as_u64().unwrap()).collect()
}

fn bracket(line: &Value) -> (u64, Option<u64>, bool) {
    (line["largest_batch"].as_u64().unwrap(), line["first_failing"].as_u64(), line["complete"].as_bool().unwrap())
}

#[test]
fn the_search_finds_the_exact_limit_and_says_why_the_next_batch_failed() {
    let line = search(&[], true);
    assert_eq!(bracket(&line), (100, Some(101), true));
    assert_eq!(line["predicted"], 100, "the peaks at 8 and 16 predict the limit");
    assert_eq!(tried(&line)[..3], [8, 16, 100], "the prediction is tried first");
    let failed = line["tries"].as_array().unwrap().iter().find(|t| t["batch"] == 101).unwrap();
    assert_eq!(failed["ok"], false);
    assert_eq!(failed["error"], "torch backward: CUDA out of memory at batch 101", "the panic's message, no backtrace");

    // Without peaks there is no prediction: doubling, then bisection, to the same limit.
    let doubling = search(&[], false);
    assert_eq!(bracket(&doubling), (100, Some(101), true));
    assert_eq!(tried(&doubling)[..5], [8, 16, 32, 64, 128]);

    // A limit below the step's: the limit itself is the last try, and nothing failed.
    let capped = search(&["--limit", "60"], false);
    assert_eq!(bracket(&capped), (60, None, true));
    assert_eq!(tried(&capped), [8, 16, 32, 60]);
}

#[test]
fn a_search_cut_short_resumes_from_its_bracket() {
    let cut = search(&["--time-limit", "0"], false);
    assert_eq!(bracket(&cut), (0, None, false), "no try starts after the time limit");

    let held = search(&["--bracket", "64", "128", "--time-limit", "0"], true);
    assert_eq!(bracket(&held), (64, Some(128), false), "a resumed search cut short keeps the bracket it was given");

    let resumed = search(&["--bracket", "64", "128"], true);
    assert_eq!(bracket(&resumed), (100, Some(101), true));
    assert!(tried(&resumed).iter().all(|b| (65..128).contains(b)), "only batches inside the bracket: {:?}", tried(&resumed));

    let coarse = search(&["--bracket", "64", "128", "--resolution", "0.05"], true);
    let (good, bad, _) = bracket(&coarse);
    assert!(good <= 100 && bad.unwrap() > 100 && bad.unwrap() - good <= 5, "within 5 % of {good}: {coarse}");
}

#[test]
fn a_bracket_upside_down_is_refused() {
    let script = repo().join("bench/python/max_batch.py");
    let out = std::process::Command::new("python3").arg(script).args(["--bracket", "128", "64", "--", "true", "{batch}"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--bracket 128 64"), "{}", String::from_utf8_lossy(&out.stderr));
}
