//! What each training stage minimises and how it is validated.

use burn::module::Module;
use burn::prelude::*;
use burn::tensor::FloatDType;
use sampo_config::{RunConfig, Stage};
use sampo_data::Clip;
use sampo_model::pretrained::lpips::Lpips;
use sampo_model::tokenizer::AsymmetricTokenizer;
use sampo_model::transformer::{PromptBatch, SampoTransformer, TransformerBatch};

use crate::code_noise::CodeNoise;
use crate::parts::LossParts;
use crate::tally::Tally;
use crate::tensors::{leading_actions, leading_rewards, ClipTensors};
use sampo_data::loader::ClipBatch;

/// A stage: its model, how it prepares a batch, its training loss, its validation metrics.
/// The trainer prepares batches on a thread of their own, with a clone of the objective.
pub trait Objective: Clone + Send + 'static {
    /// The trained module.
    type Model: Module + Clone + Send + 'static;
    /// A micro-batch made ready for the loss on the training device: everything about it that
    /// does not depend on the weights under training.
    type Batch: crate::GraphInput + Send + 'static;
    /// The stage it trains.
    const STAGE: Stage;
    /// The sha256 of the tokenizer weights it trains over, for a stage that has one.
    fn tokenizer_sha256(&self) -> Option<String> {
        None
    }
    /// Uploads `clips` (and tokenizes them, for the transformer). On a GPU the trainer calls
    /// it up to two steps ahead on a stream of its own, elsewhere as the step asks for the
    /// batch; either way it reads nothing back from the device, since a read waits for all
    /// the work queued on its stream (the preparation's, or the steps' before it).
    fn prepare(&self, clips: &[Clip]) -> Self::Batch;
    /// Training loss on the autodiff device, plus named parts to log (read back by the step).
    fn loss(&self, model: &Self::Model, batch: &Self::Batch) -> (Tensor<1>, LossParts);
    /// Validation sums over this rank's held-out clips, in micro-batches (no dropout, no
    /// autodiff); [`Tally::reduce`] makes them the metrics over every rank's clips.
    fn evaluate(&self, model: &Self::Model, batches: &[Vec<Clip>]) -> Tally;
}

fn scalar(t: Tensor<1>) -> f64 {
    // note: a host sync point
    t.into_scalar::<f32>() as f64
}

/// Shape of a clip batch as the run config says.
#[derive(Debug, Clone, Copy)]
pub struct ClipShape {
    /// Frames per clip.
    pub frames: usize,
    /// Observed frames.
    pub context: usize,
    /// Side length.
    pub size: usize,
    /// Action width.
    pub action_dim: usize,
    /// Clip steps after the context that future frames come from (the future frames
    /// themselves for contiguous clips): the bins of the per-offset validation PSNR.
    pub future_window: usize,
}

impl ClipShape {
    /// Stacks clips of this shape.
    pub fn collate(&self, clips: &[Clip]) -> ClipBatch {
        ClipBatch::collate(clips, self.frames, self.size, self.action_dim)
    }

    /// From a run config; `action_dim` from the model (1 when the stage has none).
    pub fn of(cfg: &RunConfig) -> Self {
        ClipShape {
            frames: cfg.data.sequence_length,
            context: cfg.data.context_frames,
            size: cfg.data.image_size,
            action_dim: cfg.stage.model().map_or(1, |m| m.action_dim),
            future_window: cfg.data.future_span(),
        }
    }
}

/// Stage `tokenizer`: L1 reconstruction + both VQ losses (+ the weighted LPIPS of every
/// reconstructed frame); validated by PSNR and code usage.
#[derive(Clone)]
pub struct TokenizerObjective {
    /// Clip layout.
    pub shape: ClipShape,
    /// The training device without autodiff (validation runs there; training on its
    /// autodiff version).
    pub device: Device,
    /// The perceptual term: the LPIPS network (frozen, on the autodiff device) and its weight.
    pub perceptual: Option<(Lpips, f64)>,
    /// Future codes replaced in the decoder's input (`train.future_code_noise`), training only.
    pub code_noise: Option<CodeNoise>,
}

/// A tokenizer micro-batch: its clips, and the codes the future decoder is given in place of
/// its own when the run replaces some.
pub struct TokenizerBatch {
    /// The clips on the autodiff device.
    pub clips: ClipTensors,
    /// Per future scale `[batch·Tf, pn²]`, `-1` where a position keeps its own code.
    pub replaced_codes: Option<Vec<Tensor<2, Int>>>,
}

impl TokenizerObjective {
    /// Loads the perceptual term when the run asks for one; absent weights turn it off
    /// with a warning, never silently.
    pub fn perceptual(cfg: &RunConfig, autodiff: &Device) -> Option<(Lpips, f64)> {
        let weight = cfg.train.perceptual_weight;
        if weight == 0.0 {
            return None;
        }
        match Lpips::load(&cfg.train.perceptual_weights, autodiff) {
            Ok(net) => Some((net, weight)),
            Err(e) => {
                tracing::warn!("train.perceptual_weight = {weight} but the perceptual term is off: {e}");
                None
            }
        }
    }

    /// The code replacement a run asks for, over its tokenizer's future codes.
    pub fn code_noise(cfg: &RunConfig) -> Option<CodeNoise> {
        let share = cfg.train.future_code_noise;
        (share > 0.0).then(|| CodeNoise { share, scales: cfg.tokenizer.future_scales.0.clone(), codebook_size: cfg.tokenizer.codebook_size })
    }
}

/// PSNR of each frame for images in `[-1, 1]` (peak-to-peak 2), clip-major.
///
/// # Shapes
/// `recon, target: [batch, T, 3, H, W]` → `batch · T` values
fn frame_psnr(recon: Tensor<5>, target: Tensor<5>) -> Vec<f64> {
    let [b, t, c, h, w] = target.dims();
    let mse = (recon.clamp(-1.0, 1.0) - target).square().reshape([b * t, c * h * w]).mean_dim(1);
    let mse = sampo_ops::device::download(mse);
    mse.iter().map(|&m| 10.0 * (4.0 / (m as f64).max(1e-10)).log10()).collect()
}

impl Objective for TokenizerObjective {
    type Model = AsymmetricTokenizer;
    type Batch = TokenizerBatch;
    const STAGE: Stage = Stage::Tokenizer;

    fn prepare(&self, clips: &[Clip]) -> TokenizerBatch {
        let host = self.shape.collate(clips);
        let device = self.device.clone().autodiff();
        let replaced_codes = self.code_noise.as_ref().map(|noise| noise.draw(&host, self.shape.context, &device));
        TokenizerBatch { clips: ClipTensors::of(&host, &device), replaced_codes }
    }

    fn loss(&self, model: &Self::Model, batch: &TokenizerBatch) -> (Tensor<1>, LossParts) {
        let (batch, replaced) = (&batch.clips, batch.replaced_codes.as_deref());
        let out = model.forward_with_replaced_codes(batch.frames.clone(), self.shape.context, replaced);
        let mut parts = LossParts::default().one("l1", out.l1.clone()).one("vq_context", out.vq_context.clone()).one("vq_future", out.vq_future.clone());
        let mut loss = out.loss();
        if let Some((net, weight)) = &self.perceptual {
            let [b, t, c, h, w] = batch.frames.dims();
            let recon = Tensor::cat(vec![out.recon_context, out.recon_future], 1).reshape([b * t, c, h, w]);
            let lpips = net.distance(recon, batch.frames.clone().reshape([b * t, c, h, w])).mean();
            parts = parts.one("lpips", lpips.clone());
            loss = loss + lpips.mul_scalar(*weight);
        }
        (loss, parts)
    }

    fn evaluate(&self, model: &Self::Model, batches: &[Vec<Clip>]) -> Tally {
        let s = self.shape;
        let model = model.valid();
        let mut tally = Tally::default();
        for clips in batches {
            let batch = ClipTensors::of(&s.collate(clips), &self.device);
            let b = clips.len();
            let out = model.forward(batch.frames.clone(), s.context);
            tally.add("loss", scalar(out.loss()) * b as f64, b);
            let ctx = frame_psnr(out.recon_context, batch.frames.clone().slice([0..b, 0..s.context]));
            let fut = frame_psnr(out.recon_future, batch.frames.slice([0..b, s.context..s.frames]));
            let (ctx_sum, fut_sum) = (ctx.iter().sum::<f64>(), fut.iter().sum::<f64>());
            tally.add("psnr", ctx_sum + fut_sum, ctx.len() + fut.len());
            tally.add("psnr_context", ctx_sum, ctx.len());
            tally.add("psnr_future", fut_sum, fut.len());
            // Each future frame's PSNR by its offset from the last observed frame, bin `i` for
            // offset `i + 1` (clip step `context + i`): how far ahead the future branch
            // reconstructs well.
            let bins = clips.iter().flat_map(|c| c.steps[s.context..].iter().map(|&k| k - s.context));
            tally.add_binned("psnr_future_offset", s.future_window, bins.zip(fut.iter().copied()));
            let branches = [("codebook_usage_context", &model.context, &out.context_indices), ("codebook_usage_future", &model.future, &out.future_indices)];
            for (name, branch, indices) in branches {
                for idx in indices {
                    tally.mark(name, branch.quantize.codebook_size(), idx.to_data().convert::<i64>().try_into_vec::<i64>().expect("i64"));
                }
            }
        }
        tally
    }
}

/// Stage `transformer`: scale-weighted CE on a frozen tokenizer's codes.
#[derive(Clone)]
pub struct TransformerObjective {
    /// The frozen tokenizer (inner backend, no gradients).
    pub tokenizer: AsymmetricTokenizer,
    /// Its weights' sha256, recorded in every checkpoint.
    pub tokenizer_sha256: String,
    /// Clip layout.
    pub shape: ClipShape,
    /// Where the tokenizer runs (the training device without autodiff).
    pub device: Device,
    /// Precision of the transformer's inputs (its weights' precision).
    pub dtype: FloatDType,
}

impl TransformerObjective {
    /// The batch's float inputs in the model's precision (the tokenizer works in f32; a cast
    /// to the dtype a tensor already has is a no-op).
    fn cast(&self, b: TransformerBatch) -> TransformerBatch {
        let d = self.dtype;
        TransformerBatch {
            context_f_hat: b.context_f_hat.cast(d),
            teacher_forcing: b.teacher_forcing.cast(d),
            actions: b.actions.cast(d),
            targets: b.targets,
            rewards: b.rewards,
            prompt: b.prompt.map(|p| PromptBatch { f_hat: p.f_hat.cast(d), keep: p.keep }),
        }
    }
}

impl Objective for TransformerObjective {
    type Model = SampoTransformer;
    type Batch = TransformerBatch;
    const STAGE: Stage = Stage::Transformer;

    fn tokenizer_sha256(&self) -> Option<String> {
        Some(self.tokenizer_sha256.clone())
    }

    /// Tokenizes clips on the inner backend and lays them out for the transformer.
    fn prepare(&self, clips: &[Clip]) -> TransformerBatch {
        let s = self.shape;
        let host = s.collate(clips);
        let clip = ClipTensors::of(&host, &self.device);
        let codes = self.tokenizer.encode_clip(clip.frames, s.context);
        let b = clips.len();
        // Each future frame's start token carries the action leading into it.
        let actions = leading_actions(&host, s.context, &self.device);
        let rewards = leading_rewards(&host, s.context, &self.device);
        let prompt = clip.prompts.map(|(images, keep)| {
            let [_, c, h, w] = images.dims();
            let f_hat = self.tokenizer.context_f_hat(images.reshape([b, 1, c, h, w]));
            let [_, _, n, e] = f_hat.dims();
            PromptBatch { f_hat: f_hat.reshape([b, n, e]), keep }
        });
        let batch =
            TransformerBatch { context_f_hat: codes.context_f_hat, teacher_forcing: codes.teacher_forcing, actions, targets: codes.targets, rewards, prompt };
        self.cast(batch)
    }

    fn loss(&self, model: &Self::Model, batch: &TransformerBatch) -> (Tensor<1>, LossParts) {
        let loss = model.loss(&on_autodiff(batch));
        let mut parts = LossParts::default().one("ce", loss.ce.total.clone()).each("ce_scale", loss.ce.per_scale.clone());
        if let Some(r) = &loss.reward_mse {
            parts = parts.one("reward_mse", r.clone());
        }
        (loss.total(), parts)
    }

    fn evaluate(&self, model: &Self::Model, batches: &[Vec<Clip>]) -> Tally {
        let model = model.valid();
        let mut tally = Tally::default();
        for clips in batches {
            let b = clips.len();
            let loss = model.loss(&self.prepare(clips));
            tally.add("ce", scalar(loss.ce.total) * b as f64, b);
            let per_scale: Vec<f64> = loss.ce.per_scale.into_iter().map(|ce| scalar(ce) * b as f64).collect();
            tally.add_list("ce_scale", &per_scale, b);
            // Tallied by every rank with the head, so the ranks' sums line up, whether or
            // not its clips have rewards (a micro-batch with any clip without one has none).
            if model.predicts_rewards() {
                let (sum, clips) = loss.reward_mse.map_or((0.0, 0), |r| (scalar(r) * b as f64, b));
                tally.add("reward_mse", sum, clips);
            }
        }
        tally
    }
}

/// `batch` on the autodiff device, as the transformer's loss takes it (the same buffers).
pub(crate) fn on_autodiff(batch: &TransformerBatch) -> TransformerBatch {
    let batch = batch.clone();
    TransformerBatch {
        context_f_hat: batch.context_f_hat.autodiff(),
        teacher_forcing: batch.teacher_forcing.autodiff(),
        actions: batch.actions.autodiff(),
        targets: batch.targets.autodiff(),
        rewards: batch.rewards.map(Tensor::autodiff),
        prompt: batch.prompt.map(|p| PromptBatch { f_hat: p.f_hat.autodiff(), keep: p.keep }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::step::{StepSettings, Trainer};
    use sampo_config::{OptimConfig, TokenizerConfig, TransformerConfig};
    use sampo_model::tokenizer::tokenizer;
    use sampo_model::transformer::transformer;

    const SHAPE: ClipShape = ClipShape { frames: 4, context: 1, size: 8, action_dim: 2, future_window: 3 };
    const W: [f32; 2] = [0.8, -0.6];

    fn lcg(state: &mut u64) -> f32 {
        *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// Clips of static frames with random actions, `reward[t] = action[t]·w` (BAIR convention).
    fn clips(n: usize, seed: u64) -> Vec<Clip> {
        let mut rng = seed;
        let s = SHAPE;
        (0..n)
            .map(|_| {
                let frames = vec![0.25; s.frames * 3 * s.size * s.size];
                let actions: Vec<f32> = (0..s.frames * s.action_dim).map(|_| lcg(&mut rng)).collect();
                let rewards = actions.chunks(s.action_dim).map(|a| a[0] * W[0] + a[1] * W[1]).collect();
                Clip { frames, actions, rewards: Some(rewards), prompt: None, steps: (0..s.frames).collect() }
            })
            .collect()
    }

    /// The reward head can only learn `reward = f(action)` if each frame's target is the
    /// reward of the action that led into it, the one its start token carries; targets one
    /// frame off answer an action the model has not seen, and the MSE stays at their variance.
    #[test]
    fn reward_head_learns_the_reward_of_the_action_leading_into_each_frame() {
        let tok_cfg: TokenizerConfig = toml::from_str(
            "image_size = 8\nchannels = [8]\nres_blocks = 1\nnorm_groups = 4\nembed_dim = 8\n\
             codebook_size = 16\ncontext_scales = [1, 2, 4, 8]\nfuture_scales = [1, 2]\ncross_attn_heads = 2\n",
        )
        .unwrap();
        let model_cfg: TransformerConfig = toml::from_str("depth = 1\nwidth = 32\nheads = 2\ndropout = 0.0\naction_dim = 2\nreward_head = true\n").unwrap();
        let optim: OptimConfig = toml::from_str("lr = 1e-2\nweight_decay = 0.0\n").unwrap();
        let _rng = crate::lock_backend_rng();
        let device = Device::flex();
        device.seed(7);
        let objective = TransformerObjective {
            tokenizer: tokenizer(&tok_cfg, &device),
            tokenizer_sha256: String::new(),
            shape: SHAPE,
            device: device.clone(),
            dtype: FloatDType::F32,
        };
        let model = transformer(&model_cfg, &tok_cfg, &device.clone().autodiff());
        let settings = StepSettings { grad_clip: 0.0, dtype: FloatDType::F32, seed: 7 };
        let mut trainer = Trainer::new(model, &optim, settings, &crate::SingleProcess, &device);
        let train: Vec<TransformerBatch> = (0..4).map(|i| objective.prepare(&clips(16, i))).collect();
        for step in 0..300 {
            let batch = std::slice::from_ref(&train[step % train.len()]);
            trainer.step(step as u64, optim.lr, batch, |m, b| objective.loss(m, b)).unwrap();
        }
        let held_out = objective.evaluate(trainer.model(), &[clips(64, 99)]).reduce(&crate::SingleProcess);
        let mse = held_out["reward_mse"].one().unwrap();
        // reward = a·w with a uniform in [−1, 1]²: variance |w|²/3 = 1/3.
        // Off by one frame the targets answer an unseen action: the MSE stays near 0.33 or above.
        assert!(mse < 0.05, "held-out reward MSE {mse} (variance of the reward 0.333)");
    }
}
