//! `sampo-train --config FILE [--set key=value ...]`: one training worker.

use std::path::PathBuf;

use clap::Parser;
use sampo_config::RunConfig;
use sampo_trainer::{train, SingleProcess};

#[derive(Parser)]
#[command(name = "sampo-train", about = "Train a SAMPO tokenizer or transformer")]
struct Cli {
    /// Run config (TOML), e.g. configs/runs/tiny_tokenizer.toml.
    #[arg(long)]
    config: PathBuf,
    /// Override a config key, e.g. `--set train.steps=50` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let cfg = match RunConfig::load(&cli.config, &cli.overrides) {
        Ok(cfg) => cfg,
        Err(err) => {
            eprintln!("error: {err}");
            std::process::exit(2);
        }
    };
    match train(&cfg, &SingleProcess) {
        Ok(out) => println!("{}", out.checkpoint.display()),
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::exit(1);
        }
    }
}
