//! The transformer's training step on LibTorch — attention, layer norm and the cross-entropy
//! as torch's fused kernels (`sampo_ops::torch`) — against the same step on burn's flex backend
//! with burn's composed ops: the same weights and batch give the same loss and gradients, with
//! a motion prompt kept by one sample and withheld by the other (a mask per sample). Runs on
//! LibTorch's CPU device: `bash bench/gpu.sh check`. A unit test rather than an integration
//! test: `cargo test` builds a package's binaries for its integration tests, and the check
//! must not put a build without MPI where the CPU build's `target/release/sampo-train` is.
#![allow(deprecated)] // burn's LibTorch backend (see the trainer's `tch` feature)

use crate::flat;
use burn::optim::GradientsParams;
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use sampo_config::{TokenizerConfig, TransformerConfig};
use sampo_model::tokenizer::tokenizer;
use sampo_model::transformer::{transformer, PromptBatch, TransformerBatch};

fn load<T: serde::de::DeserializeOwned>(path: &str) -> T {
    let path = format!("{}/../configs/{path}", env!("CARGO_MANIFEST_DIR"));
    sampo_config::load_toml(std::path::Path::new(&path)).unwrap()
}

fn random<const D: usize>(shape: [usize; D], rng: &mut impl Rng, device: &Device) -> Tensor<D> {
    let v: Vec<f32> = (0..shape.iter().product()).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn batch(tok: &TokenizerConfig, cfg: &TransformerConfig, device: &Device) -> TransformerBatch {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (b, tc, tf) = (2, 2, 2);
    let (n_lat, n, e) = (tok.latent_size().pow(2), tok.future_tokens(), tok.embed_dim);
    let targets: Vec<i64> = (0..b * tf * n).map(|_| rng.random_range(0..tok.codebook_size as i64)).collect();
    TransformerBatch {
        context_f_hat: random([b, tc, n_lat, e], &mut rng, device),
        teacher_forcing: random([b, tf, n - 1, e], &mut rng, device),
        actions: random([b, tf, cfg.action_dim], &mut rng, device),
        targets: Tensor::from_data(TensorData::new(targets, [b, tf * n]), device),
        rewards: None,
        prompt: Some(PromptBatch { f_hat: random([b, n_lat, e], &mut rng, device), keep: vec![true, false] }),
    }
}

/// Loss and flat gradient of one step on `device` from the weights `values`.
fn step(tok: &TokenizerConfig, cfg: &TransformerConfig, values: Option<&[f32]>, base: &Device) -> (f32, Vec<f32>, Vec<f32>) {
    step_with(tok, cfg, values, base, false)
}

/// [`step`], with the blocks checkpointed or kept whole.
fn step_with(tok: &TokenizerConfig, cfg: &TransformerConfig, values: Option<&[f32]>, base: &Device, checkpoint: bool) -> (f32, Vec<f32>, Vec<f32>) {
    let device = base.clone().autodiff();
    let mut model = transformer(cfg, tok, &device).with_checkpointed_blocks(checkpoint);
    if let Some(values) = values {
        model = flat::scatter_values(model, values);
    }
    // Every weight read once (burn draws a weight when it is first read), so dropout's draws
    // after the seed are the same in every run.
    let _ = flat::gather_values(&model);
    sampo_ops::device::seed(&device, 5);
    let loss = model.loss(&batch(tok, cfg, &device)).total();
    let value: f32 = loss.clone().into_scalar();
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    let grads = flat::gather_grads(&model, &grads, base).into_data().convert::<f32>().try_into_vec().unwrap();
    (value, flat::gather_values(&model), grads)
}

#[test]
fn fused_step_matches_the_composed_one() {
    let _rng = crate::lock_backend_rng();
    let tok: TokenizerConfig = load("tokenizer/tiny.toml");
    let mut cfg: TransformerConfig = load("model/tiny.toml");
    cfg.dropout = Some(0.0);
    cfg.motion_prompt = true;
    let (loss, values, composed) = step(&tok, &cfg, None, &Device::flex());
    let (fused_loss, _, fused) = step(&tok, &cfg, Some(&values), &Device::libtorch());
    assert!((fused_loss - loss).abs() <= 1e-5 * loss.abs(), "loss {fused_loss} vs {loss}");
    assert_gradients_close(&fused, &composed, 1e-4);
}

/// Every element of `got` within `rel` of the largest of `want` from `want`'s, which is not
/// all zeros.
fn assert_gradients_close(got: &[f32], want: &[f32], rel: f32) {
    let scale = want.iter().fold(0f32, |m, g| m.max(g.abs()));
    let (i, diff) = got.iter().zip(want).map(|(a, b)| (a - b).abs()).enumerate().fold((0, 0f32), |m, (i, d)| if d > m.1 { (i, d) } else { m });
    assert!(diff <= rel * scale, "gradient {i}: {} vs {} (largest {scale})", got[i], want[i]);
    assert!(scale > 0.0);
}

/// Checkpointed blocks (`train.activation_checkpointing = "blocks"`) give the step of the
/// blocks kept whole, dropout included: the same loss and, to rounding, the same gradient.
#[test]
fn checkpointed_blocks_give_the_kept_step() {
    let _rng = crate::lock_backend_rng();
    let tok: TokenizerConfig = load("tokenizer/tiny.toml");
    let mut cfg: TransformerConfig = load("model/tiny.toml");
    cfg.dropout = Some(0.1);
    cfg.motion_prompt = true;
    let device = Device::libtorch();
    let (loss, values, kept) = step(&tok, &cfg, None, &device);
    let (checkpointed_loss, _, recomputed) = step_with(&tok, &cfg, Some(&values), &device, true);
    assert_eq!(checkpointed_loss, loss);
    assert_gradients_close(&recomputed, &kept, 1e-5);
}

/// The tokenizer with its residual blocks checkpointed gives the loss and, to rounding, the
/// gradients of the blocks kept whole.
#[test]
fn checkpointed_tokenizer_blocks_give_the_kept_gradients() {
    let _rng = crate::lock_backend_rng();
    let tok: TokenizerConfig = load("tokenizer/tiny.toml");
    let base = Device::libtorch();
    let device = base.clone().autodiff();
    let values = flat::gather_values(&tokenizer(&tok, &device));
    let frames: Tensor<5> = random([2, 3, 3, 64, 64], &mut rand_chacha::ChaCha8Rng::seed_from_u64(3), &device);
    let run = |checkpoint: bool| {
        let model = flat::scatter_values(tokenizer(&tok, &device), &values).with_checkpointed_blocks(checkpoint);
        let loss = model.forward(frames.clone(), 2).loss();
        let value: f32 = loss.clone().into_scalar();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        (value, flat::gather_grads(&model, &grads, &base).into_data().convert::<f32>().try_into_vec::<f32>().unwrap())
    };
    let ((loss, kept), (checkpointed_loss, recomputed)) = (run(false), run(true));
    assert_eq!(checkpointed_loss, loss);
    assert_gradients_close(&recomputed, &kept, 1e-5);
}
