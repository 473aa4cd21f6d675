//! `sampo-data synth`: writes the synthetic pushing mixture in the per-episode `.npz` layout.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use sampo_data::synth::{synth_episode, SynthSpec};

#[derive(Parser)]
#[command(name = "sampo-data", about = "SAMPO data tools")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate synthetic robot-pushing episodes for every dataset of a mixture.
    Synth {
        /// Output root; each dataset gets `<out>/<name>/{train,test}_eps_XXXXXXXX.npz`.
        #[arg(long)]
        out: PathBuf,
        /// Mixture whose dataset names to generate.
        #[arg(long, default_value = "configs/mixtures/synthetic.toml")]
        mixture: PathBuf,
        /// Training episodes per dataset.
        #[arg(long, default_value_t = 32)]
        episodes: usize,
        /// Test episodes per dataset.
        #[arg(long, default_value_t = 4)]
        test_episodes: usize,
        /// Frames per episode.
        #[arg(long, default_value_t = 32)]
        frames: usize,
        /// Frame side length in pixels.
        #[arg(long, default_value_t = 64)]
        size: usize,
        /// Seed; dataset i, split and episode are mixed into it.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn main() {
    tracing_subscriber::fmt().with_env_filter(tracing_subscriber::EnvFilter::from_default_env()).init();
    if let Err(err) = run(Cli::parse()) {
        eprintln!("error: {err:#}");
        std::process::exit(2);
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Synth { out, mixture, episodes, test_episodes, frames, size, seed } => {
            anyhow::ensure!(frames >= 1 && size >= 8, "--frames must be >= 1 and --size >= 8");
            let text = std::fs::read_to_string(&mixture).with_context(|| format!("reading {}", mixture.display()))?;
            let mix: sampo_config::MixtureConfig =
                toml::from_str(&text).with_context(|| format!("parsing {}", mixture.display()))?;
            for (i, d) in mix.datasets.iter().enumerate() {
                // Datasets differ in action width (2, 3, 4, ...) and block count.
                let spec = SynthSpec { frames, size, action_dim: 2 + i % 3, blocks: 1 + i % 3 };
                let dir = out.join(&d.name);
                std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
                for (split, count, tag) in [("train", episodes, 0u64), ("test", test_episodes, 1u64)] {
                    for e in 0..count {
                        let ep_seed = seed ^ ((i as u64) << 40) ^ (tag << 32) ^ e as u64;
                        let bytes = synth_episode(ep_seed, &spec).to_npz()?;
                        let path = dir.join(format!("{split}_eps_{e:08}.npz"));
                        // Write then rename, so an interrupted run leaves no torn episode.
                        let tmp = path.with_extension("npz.tmp");
                        std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
                        std::fs::rename(&tmp, &path)?;
                    }
                }
                println!("{}: {episodes} train + {test_episodes} test episodes ({frames} frames, {size} px, {} action dims)", dir.display(), spec.action_dim);
            }
            Ok(())
        }
    }
}
