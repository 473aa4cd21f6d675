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

/// A config from the repository's `configs/`: that of `$SAMPO_REPO` where set (the test
/// binary carried to a GPU machine), else this checkout's.
fn load<T: serde::de::DeserializeOwned>(path: &str) -> T {
    let repo = std::env::var("SAMPO_REPO").unwrap_or_else(|_| format!("{}/..", env!("CARGO_MANIFEST_DIR")));
    let path = format!("{repo}/configs/{path}");
    sampo_config::load_toml(std::path::Path::new(&path)).unwrap()
}

fn random<const D: usize>(shape: [usize; D], rng: &mut impl Rng, device: &Device) -> Tensor<D> {
    let v: Vec<f32> = (0..shape.iter().product()).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn batch(tok: &TokenizerConfig, cfg: &TransformerConfig, device: &Device) -> TransformerBatch {
    let mut batch = random_batch(tok, cfg, 2, 7, device);
    let [b, _, n_lat, e] = batch.context_f_hat.dims();
    let f_hat = random([b, n_lat, e], &mut rand_chacha::ChaCha8Rng::seed_from_u64(8), device);
    batch.prompt = Some(PromptBatch { f_hat, keep: vec![true, false] });
    batch
}

/// `b` random clips' codes and actions, without rewards or prompts, drawn from `seed`.
fn random_batch(tok: &TokenizerConfig, cfg: &TransformerConfig, b: usize, seed: u64, device: &Device) -> TransformerBatch {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (tc, tf) = (2, 2);
    let (n_lat, n, e) = (tok.latent_size().pow(2), tok.future_tokens(), tok.embed_dim);
    let targets: Vec<i64> = (0..b * tf * n).map(|_| rng.random_range(0..tok.codebook_size as i64)).collect();
    TransformerBatch {
        context_f_hat: random([b, tc, n_lat, e], &mut rng, device),
        teacher_forcing: random([b, tf, n - 1, e], &mut rng, device),
        actions: random([b, tf, cfg.action_dim], &mut rng, device),
        targets: Tensor::from_data(TensorData::new(targets, [b, tf * n]), device),
        rewards: None,
        prompt: None,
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

/// The tiny tokenizer and transformer, the transformer with the prompt slot and `dropout`.
fn prompted_tiny(dropout: f64) -> (TokenizerConfig, TransformerConfig) {
    let mut cfg: TransformerConfig = load("model/tiny.toml");
    cfg.dropout = Some(dropout);
    cfg.motion_prompt = true;
    (load("tokenizer/tiny.toml"), cfg)
}

#[test]
fn fused_step_matches_the_composed_one() {
    let _rng = crate::lock_backend_rng();
    let (tok, cfg) = prompted_tiny(0.0);
    let (loss, values, composed) = step(&tok, &cfg, None, &Device::flex());
    let (fused_loss, _, fused) = step(&tok, &cfg, Some(&values), &Device::libtorch());
    assert!((fused_loss - loss).abs() <= 1e-5 * loss.abs(), "loss {fused_loss} vs {loss}");
    assert_close_at_scale(&fused, &composed, 1e-4);
}

/// A prompted model given no prompts hides its slot with one sample's mask, broadcast over the
/// batch: torch's attention island reads it as burn's composed attention does.
#[test]
fn a_batch_without_prompts_gives_the_composed_logits() {
    let _rng = crate::lock_backend_rng();
    let (tok, cfg) = prompted_tiny(0.0);
    let values = flat::gather_values(&transformer(&cfg, &tok, &Device::flex()));
    let logits = |device: &Device| {
        let model = flat::scatter_values(transformer(&cfg, &tok, device), &values);
        model.forward(&random_batch(&tok, &cfg, 2, 7, device)).0.into_data().convert::<f32>().to_vec::<f32>().unwrap()
    };
    assert_close_at_scale(&logits(&Device::libtorch()), &logits(&Device::flex()), 1e-5);
}

/// Every element of `got` within `rel` of the largest of `want` from `want`'s, which is not
/// all zeros.
fn assert_close_at_scale(got: &[f32], want: &[f32], rel: f32) {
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
    let (tok, cfg) = prompted_tiny(0.1);
    let device = Device::libtorch();
    let (loss, values, kept) = step(&tok, &cfg, None, &device);
    let (checkpointed_loss, _, recomputed) = step_with(&tok, &cfg, Some(&values), &device, true);
    assert_eq!(checkpointed_loss, loss);
    assert_close_at_scale(&recomputed, &kept, 1e-5);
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
    assert_close_at_scale(&recomputed, &kept, 1e-5);
}

/// The float inputs and the targets of `b`, read back.
fn batch_values(b: &TransformerBatch) -> (Vec<f32>, Vec<i64>) {
    let floats = [b.context_f_hat.clone().flatten::<1>(0, 3), b.teacher_forcing.clone().flatten(0, 3), b.actions.clone().flatten(0, 2)];
    let floats = Tensor::cat(floats.to_vec(), 0).cast(burn::tensor::FloatDType::F32).into_data().to_vec().unwrap();
    (floats, b.targets.clone().into_data().convert::<i64>().to_vec().unwrap())
}

/// A recorded micro-step's batch buffers are its own; a micro-batch of the same shape is
/// copied into them, one of another shape is refused with nothing copied, and a batch with
/// motion prompts (whose mask comes from the host) is never recorded.
#[test]
fn a_recorded_batch_is_refilled_only_where_it_fits() {
    use crate::GraphInput;
    let tok: TokenizerConfig = load("tokenizer/tiny.toml");
    let cfg: TransformerConfig = load("model/tiny.toml");
    let device = Device::libtorch();
    let first = random_batch(&tok, &cfg, 2, 1, &device);
    let recorded = first.static_copy().unwrap();
    let next = random_batch(&tok, &cfg, 2, 2, &device);
    assert_ne!(batch_values(&next), batch_values(&first));
    recorded.refill(&next).unwrap();
    assert_eq!(batch_values(&recorded), batch_values(&next));
    assert_eq!(batch_values(&first), batch_values(&random_batch(&tok, &cfg, 2, 1, &device)), "the first batch's own buffers are untouched");
    let wider = random_batch(&tok, &cfg, 3, 3, &device);
    let why = recorded.refill(&wider).unwrap_err();
    assert!(why.starts_with("context codes of shape [3,"), "{why}");
    assert_eq!(batch_values(&recorded), batch_values(&next), "nothing copied");
    let why = batch(&tok, &cfg, &device).static_copy().map(|_| ()).unwrap_err();
    assert!(why.starts_with("motion prompts"), "{why}");
}

/// SAMPO's tiny transformer under the trainer on `device` for `steps` steps of two
/// micro-batches of two clips each (new values every step, dropout on), in `dtype`, with the
/// micro-step recorded or not: the master weights and each step's loss.
fn train_tiny(device: &Device, dtype: burn::tensor::FloatDType, steps: u64, record: bool) -> (Vec<f32>, Vec<f64>, Option<Result<(), String>>) {
    let tok: TokenizerConfig = load("tokenizer/tiny.toml");
    let mut cfg: TransformerConfig = load("model/tiny.toml");
    cfg.dropout = Some(0.1);
    let optim: sampo_config::OptimConfig = toml::from_str("lr = 1e-3\nweight_decay = 0.1\n").unwrap();
    let settings = crate::StepSettings { grad_clip: 1.0, dtype, seed: 3 };
    sampo_ops::device::seed(device, 11);
    let model = transformer(&cfg, &tok, &device.clone().autodiff());
    let mut trainer = crate::Trainer::new(model, &optim, settings, &crate::SingleProcess, device);
    trainer.use_cuda_graphs(record);
    let loss =
        |m: &sampo_model::transformer::SampoTransformer, b: &TransformerBatch| (m.loss(&crate::stage::on_autodiff(b)).total(), crate::LossParts::default());
    let cast = |b: TransformerBatch| TransformerBatch {
        context_f_hat: b.context_f_hat.cast(dtype),
        teacher_forcing: b.teacher_forcing.cast(dtype),
        actions: b.actions.cast(dtype),
        ..b
    };
    let losses = (0..steps)
        .map(|step| {
            let micro_batches: Vec<_> = (0..2).map(|i| cast(random_batch(&tok, &cfg, 2, 100 + 2 * step + i, device))).collect();
            trainer.step(step, 1e-3, &micro_batches, loss).unwrap().loss
        })
        .collect();
    let status = trainer.cuda_graph().map(|s| s.map_err(str::to_string));
    (trainer.optimizer().download().0, losses, status)
}

/// `work` under torch's deterministic algorithms, switched off again whatever its outcome.
fn deterministically<T>(work: impl FnOnce() -> T) -> T {
    struct Deterministic;
    impl Drop for Deterministic {
        fn drop(&mut self) {
            sampo_ops::device::deterministic(false);
        }
    }
    sampo_ops::device::deterministic(true);
    let _deterministic = Deterministic;
    work()
}

/// Under torch's deterministic algorithms every buffer torch hands out unwritten (`empty`,
/// the gradient buffers of the attention node, the flat buffers) is filled with NaN, so a
/// step that read any such memory before writing it would change or turn NaN. On LibTorch's
/// CPU, in f32 and bf16, it trains bit for bit as without them (what the GPU's recorded-step
/// test runs under).
#[test]
fn no_step_reads_memory_before_writing_it() {
    let _rng = crate::lock_backend_rng();
    let device = Device::libtorch();
    for dtype in [burn::tensor::FloatDType::F32, burn::tensor::FloatDType::BF16] {
        let (weights, losses, _) = train_tiny(&device, dtype, 3, false);
        let (filled_weights, filled_losses, _) = deterministically(|| train_tiny(&device, dtype, 3, false));
        assert!(filled_losses.iter().all(|l| l.is_finite()), "{dtype:?}: {filled_losses:?}");
        let differing = weights.iter().zip(&filled_weights).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!((differing, &filled_losses), (0, &losses), "{dtype:?}: of {} master weights", weights.len());
    }
}

/// Off a GPU `train.cuda_graphs` is refused from the second step, with the reason, and the
/// steps are those of a trainer that never asked.
#[test]
fn cuda_graphs_off_a_gpu_are_refused_and_change_nothing() {
    let _rng = crate::lock_backend_rng();
    let device = Device::libtorch();
    let (weights, losses, status) = train_tiny(&device, burn::tensor::FloatDType::F32, 2, true);
    let why = status.expect("tried at the second step").unwrap_err();
    assert!(why.contains("CUDA graphs"), "{why}");
    let (eager_weights, eager_losses, eager_status) = train_tiny(&device, burn::tensor::FloatDType::F32, 2, false);
    assert!(eager_status.is_none());
    assert_eq!((weights, losses), (eager_weights, eager_losses));
}

/// On a GPU (the GPU build's `bash bench/gpu.sh test`): 20 steps with the micro-step
/// recorded and replayed leave the master weights bit for bit where the same steps run as they
/// are leave them, bf16 and dropout included, and report the same losses. Under torch's
/// deterministic algorithms, so that two runs without a recording agree bit for bit to begin
/// with (attention's backward adds atomically otherwise).
#[cfg(feature = "cuda")]
#[test]
fn recorded_micro_steps_train_bit_for_bit_as_run_ones() {
    let Ok(device) = sampo_ops::device::select(sampo_config::DeviceSpec::Cuda(Some(0)), 0) else {
        return;
    };
    let _rng = crate::lock_backend_rng();
    let bf16 = burn::tensor::FloatDType::BF16;
    let [(eager_weights, eager_losses, _), (weights, losses, status), (again_weights, again_losses, _)] =
        deterministically(|| [false, true, false].map(|record| train_tiny(&device, bf16, 20, record)));
    let differing = |a: &[f32], b: &[f32]| a.iter().zip(b).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
    assert_eq!((differing(&again_weights, &eager_weights), &again_losses), (0, &eager_losses), "two runs without a recording");
    assert_eq!(status, Some(Ok(())), "the micro-step is recorded");
    assert_eq!(losses, eager_losses);
    assert_eq!(differing(&weights, &eager_weights), 0, "of {} master weights", weights.len());
}
