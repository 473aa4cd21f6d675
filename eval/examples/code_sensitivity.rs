//! How fragile a tokenizer's future decoder is: the future-frame PSNR of a mixture's test
//! videos (2 + 10 frames) decoded from their true codes, and with 10, 30 or 60 % of the codes
//! of one scale (or of all) replaced by uniformly drawn codes. A diagnostic, not a benchmark.
//!
//!   cargo run --release --example code_sensitivity -- TOKENIZER_RUN DATA_ROOT MIXTURE.toml
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use sampo_checkpoint as ckpt;
use sampo_data::{MixtureIndex, Split};
use sampo_model::tokenizer::tokenizer;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() == 4, "usage: code_sensitivity TOKENIZER_RUN DATA_ROOT MIXTURE.toml");
    let (tok_run, root, mixture) = (&args[1], &args[2], &args[3]);
    let device = sampo_ops::device::select("cpu".parse().map_err(anyhow::Error::msg)?, 0)?;
    let scratch = std::env::temp_dir().join("sens");
    let path = ckpt::resolve(tok_run, &scratch)?.model_file();
    let cfg = ckpt::ModelMeta::read(&path)?.tokenizer;
    let tok = ckpt::load_model(tokenizer(&cfg, &device), &path)?;
    let mixture: sampo_config::MixtureConfig = sampo_config::load_toml(std::path::Path::new(mixture))?;
    let index = MixtureIndex::build(root, &mixture)?;
    let (tc, t, s) = (2, 12, cfg.image_size);
    let mut frames = Vec::new();
    let mut n = 0;
    for d in 0..index.datasets.len() {
        for e in 0..index.episode_count(d, Split::Test) {
            let r = index.first_clip(d, Split::Test, e, t);
            frames.extend(index.load_clip(Split::Test, &r, s, 4)?.frames);
            n += 1;
        }
    }
    let x = Tensor::<5>::from_data(TensorData::new(frames, [n, t, 3, s, s]), &device);
    let truth = x.clone().slice([0..n, tc..t]);
    let out = tok.forward(x.clone(), tc);
    let (_, memory) = tok.encode_context(x.clone().slice([0..n, 0..tc]));
    let psnr = |y: Tensor<5>| {
        let mse: Vec<f32> =
            ((y.clamp(-1.0, 1.0) - truth.clone()) / 2.0).powi_scalar(2).mean_dims(&[2, 3, 4]).into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        mse.iter().map(|m| -10.0 * (*m as f64).log10()).sum::<f64>() / mse.len() as f64
    };
    let codes = out.future_indices.clone();
    println!("true codes: {:.2} dB", psnr(tok.decode_future(&codes, &memory)));
    let k = cfg.codebook_size as i64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for rate in [0.1, 0.3, 0.6] {
        let mut line = format!("rate {rate}:");
        for si in 0..=codes.len() {
            let corrupted: Vec<Tensor<2, Int>> = codes
                .iter()
                .enumerate()
                .map(|(j, c)| {
                    if si < codes.len() && j != si {
                        return c.clone();
                    }
                    let dims = c.dims();
                    let v: Vec<i64> = c.clone().into_data().convert::<i64>().try_into_vec::<i64>().unwrap();
                    let v: Vec<i64> = v.into_iter().map(|x| if rng.random::<f64>() < rate { rng.random_range(0..k) } else { x }).collect();
                    Tensor::from_data(TensorData::new(v, dims), &device)
                })
                .collect();
            let p = psnr(tok.decode_future(&corrupted, &memory));
            line += &format!(" {}={p:.2}", if si < codes.len() { format!("s{}", si + 1) } else { "all".into() });
        }
        println!("{line}");
    }
    Ok(())
}
