//! Clips/s of 16-frame 64×64 clips read from local `.npz` on one core, against the rate at
//! which the tiny model consumes them in training, measured in the same run.
//!
//! `target/release/bench-data [work_dir]` (writes a synthetic mixture and two short runs
//! there; needs `sampo-data` built beside it).

use std::path::Path;
use std::time::Instant;

use sampo_config::RunConfig;
use sampo_data::{IndexOptions, MixtureIndex, Split};
use sampo_trainer::collective::SingleProcess;

const FRAMES: usize = 16;
const SIZE: usize = 64;

fn main() -> anyhow::Result<()> {
    let work = std::env::args().nth(1).unwrap_or_else(|| "runs/bench_data".into());
    let work = Path::new(&work);
    let _ = std::fs::remove_dir_all(work);
    let data = work.join("data");
    let exe = std::env::current_exe()?.with_file_name("sampo-data");
    let status = std::process::Command::new(&exe)
        .args(["synth", "--out", data.to_str().unwrap(), "--mixture", "configs/mixtures/synthetic.toml"])
        .args(["--episodes", "16", "--test-episodes", "2", "--frames", "32", "--size", "64"])
        .status()?;
    anyhow::ensure!(status.success(), "{} synth failed", exe.display());

    let tok = RunConfig::load(Path::new("configs/runs/tiny_tokenizer.toml"), &overrides(work, "tok"))?;
    let reader = |augment| {
        let opts = IndexOptions { augment, ..Default::default() };
        MixtureIndex::build_with(data.to_str().unwrap(), &tok.data.mixture, opts)
    };
    let plain = clips_per_s(&reader(None)?)?;
    let augmented = clips_per_s(&reader(tok.data.augment.clone())?)?;
    println!("data, one core: {plain:.1} clips/s plain, {augmented:.1} clips/s with crop + jitter ({FRAMES} frames, {SIZE} px, from .npz)");

    // The tiny models on the same 16-frame clips, one worker: clips consumed per second.
    let tokenizer = consumption(&tok)?;
    let trans_overrides = [overrides(work, "trans"), vec![format!("tokenizer_checkpoint={}", work.join("tok").display())]].concat();
    let trans = RunConfig::load(Path::new("configs/runs/tiny_transformer.toml"), &trans_overrides)?;
    let transformer = consumption(&trans)?;
    println!("tiny tokenizer step: {tokenizer:.2} clips/s; tiny transformer step: {transformer:.2} clips/s");
    let fastest = tokenizer.max(transformer);
    println!("ratio data / fastest consumer: {:.1}x (target >= 10x)", augmented / fastest);
    Ok(())
}

fn overrides(work: &Path, run: &str) -> Vec<String> {
    vec![
        format!("run_dir={}", work.join(run).display()),
        format!("data.root={}", work.join("data").display()),
        format!("data.sequence_length={FRAMES}"),
        "train.steps=4".into(),
        "train.log_every=1".into(),
        "train.eval_every=1000".into(),
        "train.eval_batches=1".into(),
    ]
}

/// Single-thread clip reads for about three seconds.
fn clips_per_s(index: &MixtureIndex) -> anyhow::Result<f64> {
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < 3.0 {
        index.load_slot(Split::Train, 0, n / 64, n % 64, FRAMES, SIZE, 8)?;
        n += 1;
    }
    Ok(n as f64 / start.elapsed().as_secs_f64())
}

/// Clips per second of training, from the steady-state step time (steps after the first).
fn consumption(cfg: &RunConfig) -> anyhow::Result<f64> {
    sampo_trainer::train(cfg, &SingleProcess, false)?;
    let text = std::fs::read_to_string(cfg.run_dir.join("metrics.jsonl"))?;
    let steps: Vec<f64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["split"] == "train")
        .filter_map(|v| v["step_s"].as_f64())
        .skip(1)
        .collect();
    anyhow::ensure!(!steps.is_empty(), "{}: no train lines", cfg.run_dir.display());
    let step_s = steps.iter().sum::<f64>() / steps.len() as f64;
    Ok(cfg.train.batch_size as f64 / step_s)
}
