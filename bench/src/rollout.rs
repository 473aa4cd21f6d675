//! Seconds per video of action-conditioned rollouts with and without the KV cache, for the
//! tiny and the S config, in one run (random weights: the cost does not depend on them).
//!
//! `target/release/bench-rollout [--batch 16] [--horizon 10] [--s-batch 2] [--s-horizon 2]`
//! — S gets its own, smaller settings by default: on a 2-core CPU its recomputing rollout at
//! batch 16 over 10 frames would take hours.

use std::time::Instant;

use burn::prelude::*;
use burn::tensor::Distribution;
use rand::SeedableRng;
use sampo_config::{TokenizerConfig, TransformerConfig};
use sampo_model::rollout::{rollout, Attention};
use sampo_model::tokenizer::tokenizer;
use sampo_model::transformer::transformer;
use sampo_ops::sample::SamplingConfig;

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).map_or(default, |v| v.parse().expect("a number"))
}

fn load<T: serde::de::DeserializeOwned>(path: &str) -> anyhow::Result<T> {
    Ok(toml::from_str(&std::fs::read_to_string(path)?)?)
}

fn main() -> anyhow::Result<()> {
    let device = Device::flex();
    let runs = [
        ("tiny", "configs/model/tiny.toml", "configs/tokenizer/tiny.toml", arg("--batch", 16), arg("--horizon", 10)),
        ("S", "configs/model/S.toml", "configs/tokenizer/64px.toml", arg("--s-batch", 2), arg("--s-horizon", 2)),
    ];
    println!("| model | batch | context + predicted | s/video, KV cache | s/video, recomputed | speed-up |");
    println!("|---|---|---|---|---|---|");
    for (name, model_cfg, tok_cfg, batch, horizon) in runs {
        let m: TransformerConfig = load(model_cfg)?;
        let t: TokenizerConfig = load(tok_cfg)?;
        let (tok, model) = (tokenizer(&t, &device), transformer(&m, &t, &device));
        let context = Tensor::<5>::random([batch, 2, 3, t.image_size, t.image_size], Distribution::Uniform(-1.0, 1.0), &device);
        let actions = Tensor::<3>::random([batch, horizon, m.action_dim], Distribution::Normal(0.0, 1.0), &device);
        let time = |attention| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
            let start = Instant::now();
            let out = rollout(&tok, &model, context.clone(), actions.clone(), None, &SamplingConfig::default(), attention, &mut rng);
            let _ = out.frames.into_data(); // wait for the last frame
            start.elapsed().as_secs_f64() / batch as f64
        };
        let cached = time(Attention::Cached);
        let recomputed = time(Attention::Recompute);
        println!("| {name} | {batch} | 2 + {horizon} | {cached:.3} | {recomputed:.3} | {:.1}× |", recomputed / cached);
    }
    Ok(())
}
