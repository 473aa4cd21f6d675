//! Motion prompts on or off: the tiny transformer trained twice on the synthetic mixture
//! for the same steps, from the same seed and tokenizer, and its validation CE (total and
//! per scale) compared in one run.
//!
//! `target/release/bench-prompt --help` gives the flags and their defaults (the demo leaves
//! the tokenizer and the data).

use std::path::Path;

use clap::Parser;
use sampo_checkpoint::metrics::Metric;
use sampo_config::RunConfig;
use sampo_trainer::SingleProcess;

#[derive(Parser)]
#[command(name = "bench-prompt", version, about = "Validation CE of the tiny transformer trained with and without motion prompts")]
struct Cli {
    /// The tokenizer both transformers train over (a run dir or checkpoint).
    #[arg(long, default_value = "runs/tiny_tokenizer")]
    tokenizer: String,
    /// Data root of the synthetic mixture.
    #[arg(long, default_value = "runs/data/synthetic")]
    data: String,
    /// Training steps of each run.
    #[arg(long, default_value_t = 200)]
    steps: usize,
    /// Where the two runs are written (replaced).
    #[arg(long, default_value = "runs/bench_prompt")]
    work: String,
}

fn main() -> anyhow::Result<()> {
    let Cli { tokenizer: tok, data, steps, work } = Cli::parse();
    let mut rows = Vec::new();
    for (name, extra) in [
        ("without prompts", vec![]),
        ("with prompts (dropout 0.5)", vec!["model.motion_prompt=true".to_string(), "data.motion_prompt={ dropout = 0.5 }".to_string()]),
    ] {
        let run_dir = Path::new(&work).join(if extra.is_empty() { "plain" } else { "prompt" });
        let _ = std::fs::remove_dir_all(&run_dir);
        let mut overrides = vec![
            format!("run_dir={}", run_dir.display()),
            format!("data.root={data}"),
            format!("tokenizer_checkpoint={tok}"),
            format!("train.steps={steps}"),
            format!("train.eval_every={steps}"),
            "train.eval_batches=4".to_string(),
        ];
        overrides.extend(extra);
        let cfg = RunConfig::load(Path::new("configs/runs/tiny_transformer.toml"), &overrides)?;
        let outcome = sampo_trainer::train(&cfg, &SingleProcess, &sampo_config::cli::Resume::Fresh)?;
        let ce = outcome.final_eval.get("ce").and_then(Metric::one).unwrap_or(f64::NAN);
        let scales: Vec<f64> = outcome.final_eval.get("ce_scale").and_then(Metric::each).map(|a| a.iter().flatten().copied().collect()).unwrap_or_default();
        rows.push((name, ce, scales));
    }
    let k = rows[0].2.len();
    println!("| run ({steps} steps, tiny) | validation CE | {} |", (1..=k).map(|s| format!("CE scale {s}")).collect::<Vec<_>>().join(" | "));
    println!("|---|---|{}", "---|".repeat(k));
    for (name, ce, scales) in &rows {
        println!("| {name} | {ce:.3} | {} |", scales.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>().join(" | "));
    }
    println!("ratio with / without: {:.3} (below 1 = prompts help)", rows[1].1 / rows[0].1);
    Ok(())
}
