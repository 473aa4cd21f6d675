//! What our tokenizer and transformer compute on a few test clips, written as one safetensors
//! file for another implementation to be checked against (the Python package's equivalence
//! test): the inputs it used (frames, the actions leading into each future frame) and, in
//! f32 on the CPU, every code of both branches, both reconstructions, the teacher-forced
//! logits and a greedy rollout's codes and frames.
//!
//!   cargo run --release --example reference_outputs -- --tokenizer RUN --transformer RUN \
//!       --data ROOT --mixture MIXTURE.toml --out reference.safetensors

use std::collections::HashMap;
use std::path::PathBuf;

use burn::prelude::*;
use clap::Parser;
use rand::SeedableRng;
use safetensors::tensor::{Dtype, TensorView};
use sampo_checkpoint as ckpt;
use sampo_data::{MixtureIndex, Split};
use sampo_model::rollout::{rollout, Attention};
use sampo_model::tokenizer::tokenizer;
use sampo_model::transformer::{transformer, TransformerBatch};
use sampo_ops::device::download;
use sampo_ops::sample::SamplingConfig;

#[derive(Parser)]
struct Cli {
    /// Tokenizer checkpoint (a run dir or checkpoint folder).
    #[arg(long)]
    tokenizer: String,
    /// Transformer checkpoint trained over that tokenizer.
    #[arg(long)]
    transformer: String,
    /// Data root.
    #[arg(long)]
    data: String,
    /// Mixture file; the first clip of each of its first `--clips` test episodes is used.
    #[arg(long)]
    mixture: PathBuf,
    /// Clips.
    #[arg(long, default_value_t = 2)]
    clips: usize,
    /// Observed frames per clip.
    #[arg(long, default_value_t = 2)]
    context: usize,
    /// Predicted frames per clip.
    #[arg(long, default_value_t = 3)]
    horizon: usize,
    /// Output file.
    #[arg(long)]
    out: PathBuf,
}

/// Named tensors as safetensors wants them: little-endian bytes, a dtype and a shape.
#[derive(Default)]
struct Outputs(Vec<(String, Dtype, Vec<usize>, Vec<u8>)>);

impl Outputs {
    fn float<const D: usize>(&mut self, name: &str, t: Tensor<D>) {
        let shape = t.dims().to_vec();
        self.0.push((name.into(), Dtype::F32, shape, download(t).iter().flat_map(|v| v.to_le_bytes()).collect()));
    }

    fn int<const D: usize>(&mut self, name: &str, t: Tensor<D, Int>) {
        let shape = t.dims().to_vec();
        let values: Vec<i64> = t.into_data().convert::<i64>().try_into_vec().expect("i64 codes");
        self.0.push((name.into(), Dtype::I64, shape, values.iter().flat_map(|v| v.to_le_bytes()).collect()));
    }

    fn write(&self, path: &std::path::Path, metadata: HashMap<String, String>) -> anyhow::Result<()> {
        let views: Vec<(String, TensorView)> = self
            .0
            .iter()
            .map(|(name, dtype, shape, bytes)| Ok((name.clone(), TensorView::new(*dtype, shape.clone(), bytes)?)))
            .collect::<anyhow::Result<_>>()?;
        std::fs::write(path, safetensors::serialize(views, &Some(metadata))?)?;
        Ok(())
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let device = sampo_ops::device::select("cpu".parse().map_err(anyhow::Error::msg)?, 0)?;
    let scratch = std::env::temp_dir().join("reference_outputs");
    let tok_path = ckpt::resolve(&cli.tokenizer, &scratch)?.model_file();
    let model_path = ckpt::resolve(&cli.transformer, &scratch)?.model_file();
    let meta = ckpt::ModelMeta::read(&model_path)?;
    let (tok_cfg, model_cfg) = (meta.tokenizer.clone(), meta.transformer(&model_path)?.clone());
    anyhow::ensure!(ckpt::ModelMeta::read(&tok_path)?.tokenizer == tok_cfg, "the transformer was trained over another tokenizer");
    let tok = ckpt::load_model(tokenizer(&tok_cfg, &device), &tok_path)?;
    let model = ckpt::load_model(transformer(&model_cfg, &tok_cfg, &device), &model_path)?;

    let index = MixtureIndex::build(&cli.data, &sampo_config::load_toml(&cli.mixture)?)?;
    let (s, a, t, tc) = (tok_cfg.image_size, model_cfg.action_dim, cli.context + cli.horizon, cli.context);
    let (mut frames, mut actions) = (Vec::new(), Vec::new());
    let episodes = (0..index.datasets.len()).flat_map(|d| (0..index.episode_count(d, Split::Test)).map(move |e| (d, e)));
    for (d, e) in episodes.take(cli.clips) {
        let clip = index.load_clip(Split::Test, &index.first_clip(d, Split::Test, e, t), s, a)?;
        frames.extend_from_slice(&clip.frames);
        actions.extend_from_slice(clip.leading_actions(tc, t, a));
    }
    let b = frames.len() / (t * 3 * s * s);
    anyhow::ensure!(b == cli.clips, "{b} test episodes, not {}", cli.clips);
    let frames = Tensor::<5>::from_data(TensorData::new(frames, [b, t, 3, s, s]), &device);
    let actions = Tensor::<3>::from_data(TensorData::new(actions, [b, cli.horizon, a]), &device);

    let mut out = Outputs::default();
    out.float("frames", frames.clone());
    out.float("actions", actions.clone());
    let coded = tok.forward(frames.clone(), tc);
    out.float("recon_context", coded.recon_context);
    out.float("recon_future", coded.recon_future);
    for (si, codes) in coded.context_indices.into_iter().enumerate() {
        out.int(&format!("context_codes.{si}"), codes);
    }
    for (si, codes) in coded.future_indices.into_iter().enumerate() {
        out.int(&format!("future_codes.{si}"), codes);
    }

    let clip = tok.encode_clip(frames.clone(), tc);
    let batch = TransformerBatch {
        context_f_hat: clip.context_f_hat,
        teacher_forcing: clip.teacher_forcing,
        actions: actions.clone(),
        targets: clip.targets,
        rewards: None,
        prompt: None,
    };
    out.float("logits", model.forward(&batch).0);

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let context = frames.slice([0..b, 0..tc]);
    let rolled = rollout(&tok, &model, context, actions, None, &SamplingConfig::greedy(), Attention::Cached, &mut rng);
    let codes: Vec<Tensor<2, Int>> = rolled.codes.into_iter().map(|frame| Tensor::cat(frame, 1)).collect();
    let n = codes[0].dims()[1];
    out.int("rollout_codes", Tensor::stack::<3>(codes, 1).reshape([b, cli.horizon, n]));
    out.float("rollout_frames", rolled.frames);

    let metadata = HashMap::from([
        ("context_frames".to_string(), tc.to_string()),
        ("tokenizer".to_string(), tok_path.display().to_string()),
        ("transformer".to_string(), model_path.display().to_string()),
    ]);
    out.write(&cli.out, metadata)?;
    println!("→ {}", cli.out.display());
    Ok(())
}
