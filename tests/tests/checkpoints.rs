//! Checkpoints as a Python user and a crashed run see them.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use sampo_tests::checkpoint_at as step;
use sampo_tests::{assert_bitwise, command, repo, run_args, short_run_args, synth_data};

const CFG: &[&str] = &[
    "train.steps=8",
    "train.checkpoint_every=2",
    "train.batch_size=4",
    "train.micro_batch=2",
    "train.eval_every=1000",
    "train.eval_batches=1",
    "optim.warmup_steps=2",
];

fn ok(out: std::process::Output, what: &str) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{what} failed: {stderr}");
    stderr
}

/// The uninterrupted reference run of `CFG`, in `dir/straight`.
fn straight_run(dir: &Path, data: &Path) -> PathBuf {
    let straight = dir.join("straight");
    ok(run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &straight, data, CFG), dir), "straight");
    straight
}

/// Synthetic episodes and the straight run in `dir`, with the `--set` that starts another
/// run from its weights.
fn straight_source(dir: &Path) -> (PathBuf, PathBuf, String) {
    let data = synth_data(dir);
    let source = straight_run(dir, &data);
    let init = format!("train.init_from={}", source.display());
    (data, source, init)
}

/// Python's `safetensors` opens model.safetensors; bf16, PyTorch names and
/// layouts, equal to the f32 master weights rounded to bf16 — for both stages.
#[test]
fn python_reads_bf16_weights_equal_to_rounded_master() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let tok = dir.path().join("tok");
    ok(run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &tok, &data, &["train.steps=2", "train.eval_batches=1"]), dir.path()), "tokenizer");
    let tok_ckpt = format!("tokenizer_checkpoint={}", tok.display());
    let tr = dir.path().join("tr");
    ok(
        run_args("sampo-train", &short_run_args("tiny_transformer.toml", &tr, &data, &["train.steps=2", "train.eval_batches=1", &tok_ckpt]), dir.path()),
        "transformer",
    );
    for ckpt in [step(&tok, 2), step(&tr, 2)] {
        let out = std::process::Command::new("python3")
            .arg(repo().join("tests/python/check_model_safetensors.py"))
            .arg(&ckpt)
            .output()
            .expect("python3 with numpy and safetensors (scripts/test.sh installs them)");
        assert!(out.status.success(), "{}: {}", ckpt.display(), String::from_utf8_lossy(&out.stderr));
    }
}

/// One worker (two are in distributed.rs): train straight; separately kill -9
/// after a checkpoint, resume, finish: bitwise identical parameters, and every step logged
/// once. Then the used run dir refuses a fresh start.
#[test]
fn kill_and_resume_is_bitwise() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let straight = straight_run(dir.path(), &data);

    let crashed = dir.path().join("crashed");
    let args = short_run_args("tiny_tokenizer.toml", &crashed, &data, &[CFG, &["train.log_every=1"]].concat());
    let mut child = command("sampo-train").args(&args).current_dir(dir.path()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let start = Instant::now();
    // Kill after the step-2 checkpoint and before the end: once step 3 is logged, which
    // leaves five steps of margin however fast the machine (a fixed sleep did not).
    let logged_step_3 = || sampo_checkpoint::metrics::train_lines(&crashed).is_ok_and(|lines| lines.iter().any(|t| t.step >= 3));
    while !(step(&crashed, 2).join("manifest.json").exists() && logged_step_3()) {
        assert!(start.elapsed() < Duration::from_secs(120), "no checkpoint appeared");
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(!step(&crashed, 8).exists(), "the run should have been killed before its end");
    let mut resume = args.clone();
    resume.push("--resume".into());
    let stderr = ok(run_args("sampo-train", &resume, dir.path()), "resume");
    assert!(stderr.contains("resumed from"), "{stderr}");
    assert_bitwise(&step(&straight, 8), &step(&crashed, 8));
    let train: Vec<u64> = sampo_tests::train_lines(&crashed).iter().map(|t| t.step).collect();
    let val: Vec<u64> = sampo_tests::val_lines(&crashed).iter().map(|v| v.step).collect();
    assert_eq!((train, val), ((1..=8).collect(), vec![0, 8]), "each step once in the metrics log");
    let out =
        std::process::Command::new("python3").arg(repo().join("tests/python/check_tensorboard.py")).arg(&crashed).output().expect("python3 with tensorboard");
    assert!(out.status.success(), "TensorBoard's reader: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));

    let launch = [&["--workers".to_string(), "1".to_string()][..], &args].concat();
    for (binary, args) in [("sampo-train", &args), ("sampo-launch", &launch)] {
        let out = run_args(binary, args, dir.path());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{binary}: {stderr}");
        assert!(stderr.contains("holds an earlier run's checkpoints (newest") && stderr.contains("pass --resume to continue it"), "{binary}: {stderr}");
    }
}

/// A run under `train.time_limit_s` stops after the step that crosses it (here the first),
/// with a checkpoint off the regular cadence and a validation line; resumed without the
/// limit it ends bitwise where the uninterrupted run does.
#[test]
fn time_limit_stops_with_a_checkpoint_and_resume_finishes_bitwise() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let straight = straight_run(dir.path(), &data);

    let limited = dir.path().join("limited");
    let mut cfg = CFG.to_vec();
    cfg.push("train.time_limit_s=0");
    let stderr = ok(run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &limited, &data, &cfg), dir.path()), "limited");
    assert!(stderr.contains("time_limit_s reached after step 1 of 8"), "{stderr}");
    assert!(step(&limited, 1).join("manifest.json").exists(), "no checkpoint at the stop");
    assert!(!step(&limited, 2).exists(), "ran past the limit");
    let val: Vec<_> = sampo_tests::val_lines(&limited).iter().map(|v| v.step).collect();
    assert_eq!(val, [0, 1]);

    let mut resume = short_run_args("tiny_tokenizer.toml", &limited, &data, CFG);
    resume.push("--resume".into());
    ok(run_args("sampo-train", &resume, dir.path()), "resume");
    assert_bitwise(&step(&straight, 8), &step(&limited, 8));
    // The resumed run's one window holds steps 2 to 8: its rates are per those 7 steps.
    let windows: Vec<_> = sampo_tests::train_lines(&limited).iter().map(|t| (t.step, t.window_steps)).collect();
    assert_eq!(windows, [(1, 1), (8, 7)]);
}

/// Neither `train.profile` (a wait for the device at each phase's end) nor
/// `data.prepare_ahead` (batches prepared on a thread of their own) changes what is trained:
/// the weights are bitwise those of the plain run, for the tokenizer and for the transformer,
/// which tokenizes its batches. A profiled run's train lines split each step into phases.
#[test]
fn profiling_and_preparing_ahead_leave_the_weights_bitwise_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let straight = straight_run(dir.path(), &data);
    let profiled = dir.path().join("profiled");
    let mut cfg = CFG.to_vec();
    cfg.extend(["train.profile=true", "train.log_every=4", "data.prepare_ahead=true"]);
    ok(run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &profiled, &data, &cfg), dir.path()), "profiled");
    assert_bitwise(&step(&straight, 8), &step(&profiled, 8));
    let train = sampo_tests::train_lines(&profiled);
    assert_eq!(train.len(), 2);
    for line in &train {
        let p = line.phase_s.unwrap_or_else(|| panic!("no phases: {line:?}"));
        let phases = [p.forward, p.backward, p.reduce, p.update];
        assert!(phases.iter().all(|&s| s >= 0.0) && p.forward > 0.0 && p.backward > 0.0, "{line:?}");
        let step_s = line.step_s;
        assert!(phases.iter().sum::<f64>() <= step_s, "the phases add up to more than the step: {line:?}");
    }
    assert!(sampo_tests::train_lines(&straight).iter().all(|t| t.phase_s.is_none()), "phases are written only when profiled");
    // The profile's Chrome trace: every step's phases as spans, each micro-batch's forward.
    let trace: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(sampo_checkpoint::RunDir::new(&profiled).trace_file(0)).unwrap()).unwrap();
    let begun = |name: &str| trace.iter().filter(|e| e["name"] == name && e["ph"] == "B").count();
    assert_eq!((begun("step"), begun("forward"), begun("backward"), begun("update")), (8, 16, 16, 8), "spans of 8 steps of 2 micro-batches");
    assert!(!sampo_checkpoint::RunDir::new(&straight).trace_file(0).exists(), "a trace only when profiled");

    let tok = format!("tokenizer_checkpoint={}", straight.display());
    let transformer = |name: &str, ahead: &str| {
        let run = dir.path().join(name);
        let set = ["train.steps=3", "train.batch_size=4", "train.micro_batch=2", "train.eval_batches=1", &tok, ahead];
        ok(run_args("sampo-train", &short_run_args("tiny_transformer.toml", &run, &data, &set), dir.path()), name);
        step(&run, 3)
    };
    assert_bitwise(&transformer("on_demand", "data.prepare_ahead=false"), &transformer("ahead", "data.prepare_ahead=true"));
}

/// A flipped byte is caught by the manifest and the previous checkpoint used;
/// a torn folder (no manifest) is ignored.
#[test]
fn corrupt_and_torn_checkpoints_are_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let straight = straight_run(dir.path(), &data);

    // Checkpoints 2, 4, 6, 8: flip a byte of step 6 and tear step 8 (files but no manifest).
    let part = dir.path().join("part");
    ok(run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &part, &data, CFG), dir.path()), "part");
    std::fs::remove_dir_all(step(&part, 8)).unwrap();
    let victim = step(&part, 6).join("train_state.safetensors");
    let mut bytes = std::fs::read(&victim).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&victim, bytes).unwrap();
    std::fs::create_dir_all(step(&part, 8)).unwrap();
    std::fs::write(step(&part, 8).join("model.safetensors"), b"half a file").unwrap();

    let mut resume = short_run_args("tiny_tokenizer.toml", &part, &data, CFG);
    resume.push("--resume".into());
    let stderr = ok(run_args("sampo-train", &resume, dir.path()), "resume");
    assert!(stderr.contains("step_00000006/train_state.safetensors: sha256 differs from manifest.json"), "{stderr}");
    assert!(stderr.contains("step_00000008: no valid manifest.json"), "{stderr}");
    assert!(stderr.contains("resumed from") && stderr.contains("step_00000004 at step 4"), "{stderr}");
    assert_bitwise(&step(&straight, 8), &step(&part, 8));
}

/// `kill -9` during a checkpoint write (the process SIGKILLs itself
/// after the first file of step 4 is written) leaves step 2 valid and the torn one ignored.
#[test]
fn kill_during_checkpoint_write_keeps_the_previous_one() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let straight = straight_run(dir.path(), &data);

    let run = dir.path().join("run");
    let args = short_run_args("tiny_tokenizer.toml", &run, &data, CFG);
    let out = command("sampo-train").args(&args).current_dir(dir.path()).env("SAMPO_FAULT_KILL_DURING_CHECKPOINT", "4").output().unwrap();
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(out.status.signal(), Some(9), "the run should die by SIGKILL mid-write");
    let torn = run.join("checkpoints/step_00000004.tmp");
    assert!(torn.join("model.safetensors").exists() && !torn.join("manifest.json").exists(), "a torn write is left behind");
    assert!(!step(&run, 4).exists(), "a torn checkpoint never appears under its final name");
    assert_eq!(std::fs::read_to_string(run.join("checkpoints/latest")).unwrap(), "step_00000002");

    let mut resume = args.clone();
    resume.push("--resume".into());
    let stderr = ok(run_args("sampo-train", &resume, dir.path()), "resume");
    assert!(stderr.contains("step_00000002 at step 2"), "{stderr}");
    assert_bitwise(&step(&straight, 8), &step(&run, 8));
}

/// Resuming 2 workers → 1 worker with the same global batch continues the same
/// sample stream and parameters; a different global batch is refused.
#[test]
fn resume_on_another_world_size() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let straight = straight_run(dir.path(), &data);

    let two = dir.path().join("two");
    let mut args = short_run_args("tiny_tokenizer.toml", &two, &data, CFG);
    args.extend(["--workers", "2", "--threads-per-worker", sampo_tests::THREADS].map(String::from));
    ok(run_args("sampo-launch", &args, dir.path()), "2 workers");
    for s in [6, 8] {
        std::fs::remove_dir_all(step(&two, s)).unwrap();
    }
    let mut resume = short_run_args("tiny_tokenizer.toml", &two, &data, CFG);
    resume.push("--resume".into());
    ok(run_args("sampo-train", &resume, dir.path()), "1 worker resume");
    assert_bitwise(&step(&straight, 8), &step(&two, 8));

    let mut other = short_run_args("tiny_tokenizer.toml", &two, &data, &[CFG, &["train.batch_size=2"]].concat());
    other.push("--resume".into());
    let out = run_args("sampo-train", &other, dir.path());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("saved with global batch 4, this run has train.batch_size 2"));
}

/// `--resume-from` an older checkpoint of a finished run, through the launcher: the newer
/// checkpoints move to `checkpoints/superseded/`, the run ends bitwise where it ended
/// before, and every step is logged once. A folder of another run, or a step the run never
/// reached, is refused (exit 2).
#[test]
fn resume_from_an_older_checkpoint_is_the_run_that_stopped_there() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth_data(dir.path());
    let straight = straight_run(dir.path(), &data);
    let rewound = dir.path().join("rewound");
    let cfg = [CFG, &["train.log_every=1"]].concat();
    ok(run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &rewound, &data, &cfg), dir.path()), "first run");

    let launch = |extra: &[&str]| {
        let mut args: Vec<String> = ["--workers", "1", "--threads-per-worker", sampo_tests::THREADS, "--max-restarts", "0"].map(String::from).to_vec();
        args.extend(short_run_args("tiny_tokenizer.toml", &rewound, &data, &cfg));
        args.extend(extra.iter().map(|s| s.to_string()));
        run_args("sampo-launch", &args, dir.path())
    };
    let stderr = ok(launch(&["--resume-from", "step_00000002"]), "resume from step 2");
    assert!(stderr.contains("resumed from") && stderr.contains("at step 2; 3 newer checkpoint(s) moved to"), "{stderr}");
    let aside: Vec<String> =
        std::fs::read_dir(rewound.join("checkpoints/superseded")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(aside.len(), 3, "{aside:?}");
    assert_bitwise(&step(&straight, 8), &step(&rewound, 8));
    assert_bitwise(&step(&straight, 8), &rewound.join("checkpoints/superseded/step_00000008"));
    let train: Vec<u64> = sampo_tests::train_lines(&rewound).iter().map(|t| t.step).collect();
    let val: Vec<u64> = sampo_tests::val_lines(&rewound).iter().map(|v| v.step).collect();
    assert_eq!((train, val), ((1..=8).collect(), vec![0, 8]), "each step once in the metrics log");

    for chosen in [step(&straight, 4).display().to_string(), "step_00000099".to_string()] {
        let out = launch(&["--resume-from", &chosen]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{chosen}: {stderr}");
        assert!(stderr.contains(&format!("--resume-from {chosen}: ")), "{chosen}: {stderr}");
    }
}

/// The bf16 bytes of every tensor in a checkpoint's `model.safetensors`, by name.
fn model_tensors(checkpoint: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(checkpoint.join(sampo_checkpoint::MODEL_FILE)).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: Vec<(String, Vec<u8>)> = file.tensors().into_iter().map(|(name, view)| (name, view.data().to_vec())).collect();
    tensors.sort();
    tensors
}

/// `train.decoders_only` from a tokenizer checkpoint: both encoders and both codebooks keep
/// its weights bit for bit, so every code stays what it was, while both decoders train.
#[test]
fn decoders_only_keeps_the_codes_and_trains_the_decoders() {
    let dir = tempfile::tempdir().unwrap();
    let (data, source, init) = straight_source(dir.path());
    let tuned = dir.path().join("decoders");
    let set = [CFG, &["train.steps=2", "train.decoders_only=true", &init]].concat();
    ok(run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &tuned, &data, &set), dir.path()), "decoders only");
    let (before, after) = (model_tensors(&step(&source, 8)), model_tensors(&step(&tuned, 2)));
    assert_eq!(before.iter().map(|t| &t.0).collect::<Vec<_>>(), after.iter().map(|t| &t.0).collect::<Vec<_>>());
    for part in ["context.encoder.", "context.quantize.", "future.encoder.", "future.quantize.", "context.decoder.", "future.decoder."] {
        let (tensors, moved) = before
            .iter()
            .zip(&after)
            .filter(|((name, _), _)| name.starts_with(part))
            .fold((0, 0), |(n, moved), ((_, a), (_, b))| (n + 1, moved + usize::from(a != b)));
        assert!(tensors > 0, "no tensor under {part}");
        if part.ends_with("decoder.") {
            assert!(2 * moved > tensors, "{part}: {moved} of {tensors} tensors trained");
        } else {
            assert_eq!(moved, 0, "{part}: {moved} of {tensors} tensors moved");
        }
    }
}

/// `train.init_from` a tokenizer checkpoint: the new run starts where that one ended (its
/// step-0 validation is the source's last, up to the bf16 weights), at step 0 of its own
/// schedule; a model of another shape is refused, exit 2, naming a tensor.
#[test]
fn init_from_starts_a_new_run_from_the_weights() {
    let dir = tempfile::tempdir().unwrap();
    let (data, source, init) = straight_source(dir.path());
    let tuned = dir.path().join("tuned");
    let stderr =
        ok(run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &tuned, &data, &[CFG, &["train.steps=2", &init]].concat()), dir.path()), "init");
    assert!(stderr.contains("train.init_from; optimiser and schedule start at step 0"), "{stderr}");
    let first_val = |run: &Path| sampo_tests::metric(&sampo_tests::val_lines(run)[0].metrics, "psnr");
    let last_val = |run: &Path| sampo_tests::metric(&sampo_tests::val_lines(run).last().unwrap().metrics, "psnr");
    let fresh = dir.path().join("fresh");
    ok(run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &fresh, &data, &[CFG, &["train.steps=1"]].concat()), dir.path()), "fresh");
    let (started, ended, untrained) = (first_val(&tuned), last_val(&source), first_val(&fresh));
    assert!(
        (started - ended).abs() < 0.1 && (started - untrained).abs() > 1.0,
        "step-0 PSNR {started} dB: the source ended at {ended}, a fresh model starts at {untrained}"
    );

    let narrower = dir.path().join("narrower");
    let out = run_args("sampo-train", &short_run_args("tiny_tokenizer.toml", &narrower, &data, &[CFG, &[&init, "tokenizer.embed_dim=4"]].concat()), dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("tensors of another shape than this model's") && stderr.contains("encoder.conv_out.weight 4×"), "{stderr}");
}
