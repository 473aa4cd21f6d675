//! How fragile a tokenizer's future decoder is: the future-frame PSNR of a mixture's test
//! videos (2 + 10 frames) decoded from their true codes, and with 10, 30 or 60 % of the codes
//! of one scale (or of all) replaced by uniformly drawn codes. A diagnostic, not a benchmark.
//!
//!   cargo run --release --example code_sensitivity -- --tokenizer RUN --data ROOT --mixture MIXTURE.toml

use burn::prelude::*;
use clap::Parser;
use rand::{Rng, SeedableRng};
use sampo_checkpoint as ckpt;
use sampo_data::{MixtureIndex, Split};
use sampo_eval::image::psnr;
use sampo_model::tokenizer::tokenizer;
use sampo_ops::device::download;

#[derive(Parser)]
struct Cli {
    /// Tokenizer checkpoint (a run dir or checkpoint folder).
    #[arg(long)]
    tokenizer: String,
    /// Data root.
    #[arg(long)]
    data: String,
    /// Mixture file whose datasets' test episodes are decoded.
    #[arg(long)]
    mixture: std::path::PathBuf,
}

const CONTEXT: usize = 2;
const FRAMES: usize = 12;

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let device = sampo_ops::device::select("cpu".parse().map_err(anyhow::Error::msg)?, 0)?;
    let path = ckpt::resolve(&cli.tokenizer, &std::env::temp_dir().join("code_sensitivity"))?.model_file();
    let cfg = ckpt::ModelMeta::read(&path)?.tokenizer;
    let tok = ckpt::load_model(tokenizer(&cfg, &device), &path)?;
    let index = MixtureIndex::build(&cli.data, &sampo_config::load_toml(&cli.mixture)?)?;
    let s = cfg.image_size;
    let mut frames = Vec::new();
    for d in 0..index.datasets.len() {
        for e in 0..index.episode_count(d, Split::Test) {
            let clip = index.first_clip(d, Split::Test, e, FRAMES);
            frames.extend(index.load_clip(Split::Test, &clip, s, 1)?.frames);
        }
    }
    let n = frames.len() / (FRAMES * 3 * s * s);
    let x = Tensor::<5>::from_data(TensorData::new(frames, [n, FRAMES, 3, s, s]), &device);
    // Pixels in [0, 1], as the evaluator scores them.
    let unit = |t: Tensor<5>| download((t.clamp(-1.0, 1.0) + 1.0) / 2.0);
    let truth = unit(x.clone().slice([0..n, CONTEXT..FRAMES]));
    let frame_len = 3 * s * s;
    let mean_psnr = |decoded: Tensor<5>| {
        let pred = unit(decoded);
        let per_frame: Vec<f64> = pred.chunks(frame_len).zip(truth.chunks(frame_len)).map(|(p, t)| psnr(p, t)).collect();
        per_frame.iter().sum::<f64>() / per_frame.len() as f64
    };
    let codes = tok.forward(x.clone(), CONTEXT).future_indices;
    let (_, memory) = tok.encode_context(x.slice([0..n, 0..CONTEXT]));
    println!("true codes: {:.2} dB", mean_psnr(tok.decode_future(&codes, &memory)));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for rate in [0.1, 0.3, 0.6] {
        let mut line = format!("rate {rate}:");
        // Scale `si` alone, then (si = number of scales) every scale.
        for si in 0..=codes.len() {
            let corrupted: Vec<Tensor<2, Int>> = codes
                .iter()
                .enumerate()
                .map(|(j, c)| {
                    if si < codes.len() && j != si {
                        return c.clone();
                    }
                    let own: Vec<i64> = c.clone().into_data().convert::<i64>().try_into_vec::<i64>().expect("i64 codes");
                    let drawn: Vec<i64> =
                        own.into_iter().map(|x| if rng.random::<f64>() < rate { rng.random_range(0..cfg.codebook_size as i64) } else { x }).collect();
                    Tensor::from_data(TensorData::new(drawn, c.dims()), &device)
                })
                .collect();
            let label = if si < codes.len() { format!("s{}", si + 1) } else { "all".into() };
            line += &format!(" {label}={:.2}", mean_psnr(tok.decode_future(&corrupted, &memory)));
        }
        println!("{line}");
    }
    Ok(())
}
