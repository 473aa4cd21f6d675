//! The scale-wise autoregressive transformer (paper §3.2, App. A.1; VAR's decoder-only GPT-2
//! design without class conditioning).
//!
//! Training sequence, for `Tc` context and `Tf` future frames of `K` scales (`N = Σ pn²`):
//!
//! ```text
//! [ctx f_hat: Tc × latent² vectors] [frame Tc: [S]+a, tf(scale 2..K)] … [frame T−1: …]
//!   level −1 (sees only context)     levels Tc·K .. (block-causal, see sampo_ops::mask)
//! ```
//!
//! Every token gets the fixed 1-D sine-cosine embedding of its frame index, a learned level
//! (scale) embedding, and a learned position within its frame. The output at the positions of
//! scale `s`'s input predicts scale `s`'s codes; the loss is the scale-weighted cross-entropy
//! over future frames only.

use std::sync::Arc;

use burn::module::Param;
use burn::nn::{Dropout, DropoutConfig, Embedding, EmbeddingConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::{DType, FloatDType};
use sampo_config::{Scales, TokenizerConfig, TransformerConfig};
use sampo_ops::attention::{from_qkv, merge_heads, scaled_dot_product, unpack_heads};
use sampo_ops::checkpoint::{checkpointed, Recompute};
use sampo_ops::loss::{scale_weighted_cross_entropy, scale_weights, ScaleLoss};
use sampo_ops::mask::{token_levels, SequenceMask};
use sampo_ops::norm::layer_norm;
use sampo_ops::{dropout, linear, mlp};

use crate::constants::{Constants, IdRow};

const INIT_STD: f64 = 0.02;

fn init_linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out).with_initializer(Initializer::Normal { mean: 0.0, std: INIT_STD }).init(device)
}

/// Multi-head self-attention with a fused `qkv` projection.
#[derive(Module, Debug)]
pub struct SelfAttention {
    qkv: Linear,
    proj: Linear,
    #[module(skip)]
    heads: usize,
}

/// Keys and values of every position run so far, per block: what lets a rollout feed one
/// scale at a time instead of the whole sequence.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    layers: Vec<Option<(Tensor<4>, Tensor<4>)>>,
}

impl KvCache {
    /// Positions cached.
    pub fn len(&self) -> usize {
        self.layers.first().and_then(|l| l.as_ref()).map_or(0, |(k, _)| k.dims()[2])
    }

    /// Whether nothing is cached yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl SelfAttention {
    /// Attention of new positions `x` to the cached ones and to each other (all of them:
    /// a chunk is one block of the block-causal mask), appending their keys and values.
    ///
    /// # Shapes
    /// `x: [batch, L_new, width]` → `[batch, L_new, width]`
    fn forward_cached(&self, x: Tensor<3>, cache: &mut Option<(Tensor<4>, Tensor<4>)>) -> Tensor<3> {
        let [q, mut k, mut v] = unpack_heads(linear::forward(&self.qkv, x), self.heads);
        if let Some((k0, v0)) = cache.take() {
            k = Tensor::cat(vec![k0, k], 2);
            v = Tensor::cat(vec![v0, v], 2);
        }
        let out = scaled_dot_product(q, k.clone(), v.clone(), None);
        *cache = Some((k, v));
        linear::forward(&self.proj, merge_heads(out))
    }

    /// # Shapes
    /// `x: [batch, L, width]`, `mask` over `L` → `[batch, L, width]`
    fn forward(&self, x: Tensor<3>, mask: &SequenceMask) -> Tensor<3> {
        linear::forward(&self.proj, from_qkv(linear::forward(&self.qkv, x), self.heads, mask))
    }
}

/// Pre-LN transformer block: `x += drop(attn(ln1(x)))`, `x += drop(mlp(ln2(x)))`.
#[derive(Module, Debug)]
pub struct Block {
    ln1: LayerNorm,
    attn: SelfAttention,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    drop: Dropout,
}

impl Block {
    fn new(cfg: &TransformerConfig, device: &Device) -> Self {
        let w = cfg.width();
        Block {
            ln1: LayerNormConfig::new(w).init(device),
            attn: SelfAttention { qkv: init_linear(w, 3 * w, device), proj: init_linear(w, w, device), heads: cfg.heads() },
            ln2: LayerNormConfig::new(w).init(device),
            fc1: init_linear(w, cfg.mlp_width(), device),
            fc2: init_linear(cfg.mlp_width(), w, device),
            drop: DropoutConfig::new(cfg.dropout()).init(),
        }
    }

    fn forward(&self, x: Tensor<3>, mask: &SequenceMask) -> Tensor<3> {
        let x = x.clone() + dropout::forward(&self.drop, self.attn.forward(layer_norm(&self.ln1, x), mask));
        self.mlp(x)
    }

    fn forward_cached(&self, x: Tensor<3>, cache: &mut Option<(Tensor<4>, Tensor<4>)>) -> Tensor<3> {
        let x = x.clone() + dropout::forward(&self.drop, self.attn.forward_cached(layer_norm(&self.ln1, x), cache));
        self.mlp(x)
    }

    fn mlp(&self, x: Tensor<3>) -> Tensor<3> {
        let h = mlp::forward(&self.fc1, &self.fc2, layer_norm(&self.ln2, x.clone()));
        x + dropout::forward(&self.drop, h)
    }
}

/// One training batch for the transformer (see [`crate::tokenizer::ClipCodes`]).
#[derive(Debug, Clone)]
pub struct TransformerBatch {
    /// `[batch, Tc, latent², embed_dim]`.
    pub context_f_hat: Tensor<4>,
    /// `[batch, Tf, N − 1, embed_dim]`.
    pub teacher_forcing: Tensor<4>,
    /// The action leading into each future frame, `[batch, Tf, action_dim]`.
    pub actions: Tensor<3>,
    /// `[batch, Tf·N]`.
    pub targets: Tensor<2, Int>,
    /// Reward of each future frame, `[batch, Tf]`, when the data has rewards.
    pub rewards: Option<Tensor<2>>,
    /// The motion prompts, for a model with the prompt slot; `None` is every prompt withheld.
    pub prompt: Option<PromptBatch>,
}

/// Tokenized motion prompts and which samples keep theirs.
#[derive(Debug, Clone)]
pub struct PromptBatch {
    /// The prompt images' context-tokenizer `f_hat`, `[batch, latent², embed_dim]`.
    pub f_hat: Tensor<3>,
    /// Per sample: `false` masks its separator and prompt tokens out of every attention
    /// (prompt dropout, at a fixed sequence length).
    pub keep: Vec<bool>,
}

/// Losses of one transformer forward.
#[derive(Debug, Clone)]
pub struct TransformerLoss {
    /// The scale-weighted cross-entropy (and its per-scale parts).
    pub ce: ScaleLoss,
    /// MSE of the reward head, when present.
    pub reward_mse: Option<Tensor<1>>,
}

impl TransformerLoss {
    /// What the optimiser minimises.
    pub fn total(&self) -> Tensor<1> {
        match &self.reward_mse {
            Some(r) => self.ce.total.clone() + r.clone(),
            None => self.ce.total.clone(),
        }
    }
}

/// The SAMPO transformer.
#[derive(Module, Debug)]
pub struct SampoTransformer {
    // 1. inputs: context f_hat vectors and teacher-forcing vectors → width
    context_embed: Linear,
    word_embed: Linear,
    // 2. the per-frame start token [S] and the action projection added to it
    start_token: Param<Tensor<2>>,
    action_embed: Linear,
    // 2b. the motion-prompt slot: separator token [P] and a marker added to prompt tokens
    separator: Option<Param<Tensor<2>>>,
    prompt_marker: Option<Param<Tensor<2>>>,
    // 3. learned level (0 = context, 1 + s = scale s) and within-frame positions
    level_embed: Embedding,
    pos_context: Param<Tensor<2>>,
    pos_future: Param<Tensor<2>>,
    // 4. blocks
    blocks: Vec<Block>,
    // 5. heads
    head_norm: LayerNorm,
    head: Linear,
    reward_head: Option<Linear>,
    #[module(skip)]
    scales: Scales,
    #[module(skip)]
    width: usize,
    /// Future frames per query chunk of the training step's attention (`None`: all in one).
    #[module(skip)]
    attention_chunk_frames: Option<usize>,
    /// Whether a tracked forward recomputes each block in the backward instead of keeping its
    /// intermediates (`train.activation_checkpointing = "blocks"`).
    #[module(skip)]
    checkpoint_blocks: bool,
    /// The time embeddings, level ids and masks its forward has made.
    #[module(skip)]
    constants: Constants,
}

/// Builds the transformer for a model config over a tokenizer's code layout.
pub fn transformer(cfg: &TransformerConfig, tok: &TokenizerConfig, device: &Device) -> SampoTransformer {
    let w = cfg.width();
    let n_future = tok.future_tokens();
    let n_latent = tok.latent_size() * tok.latent_size();
    let normal = |shape: [usize; 2]| Param::from_tensor(Tensor::random(shape, burn::tensor::Distribution::Normal(0.0, INIT_STD), device));
    SampoTransformer {
        context_embed: init_linear(tok.embed_dim, w, device),
        word_embed: init_linear(tok.embed_dim, w, device),
        start_token: normal([1, w]),
        action_embed: init_linear(cfg.action_dim, w, device),
        separator: cfg.motion_prompt.then(|| normal([1, w])),
        prompt_marker: cfg.motion_prompt.then(|| normal([1, w])),
        level_embed: EmbeddingConfig::new(tok.future_scales.len() + 1, w).with_initializer(Initializer::Normal { mean: 0.0, std: INIT_STD }).init(device),
        pos_context: normal([n_latent, w]),
        pos_future: normal([n_future, w]),
        blocks: (0..cfg.depth).map(|_| Block::new(cfg, device)).collect(),
        head_norm: LayerNormConfig::new(w).init(device),
        head: init_linear(w, tok.codebook_size, device),
        reward_head: cfg.reward_head.then(|| init_linear(w, 1, device)),
        scales: tok.future_scales.clone(),
        width: w,
        attention_chunk_frames: cfg.attention_chunk_frames,
        checkpoint_blocks: false,
        constants: Constants::default(),
    }
}

impl SampoTransformer {
    /// Future scales, small to large.
    pub fn scales(&self) -> &Scales {
        &self.scales
    }

    /// Whether it has the reward head (whose MSE its loss adds where a batch has rewards).
    pub fn predicts_rewards(&self) -> bool {
        self.reward_head.is_some()
    }

    /// Tokens per future frame, `N = Σ pn²`.
    pub fn tokens_per_frame(&self) -> usize {
        self.scales.tokens()
    }

    /// Level id (1 + scale) of each position within a future frame, `[N]`.
    fn future_level_ids(&self, device: &Device) -> Tensor<2, Int> {
        self.constants.ids(IdRow::FutureFrame, device, || {
            // Uploaded as floats (exact) and cast on the device: see `sampo_ops::device::upload`.
            let ids: Vec<f32> = self.scales.iter().enumerate().flat_map(|(s, &pn)| std::iter::repeat_n(1.0 + s as f32, pn * pn)).collect();
            let n = ids.len();
            sampo_ops::device::upload(&ids, [1, n], device).int()
        })
    }

    /// Embeds the context prefix.
    ///
    /// # Shapes
    /// `context_f_hat: [batch, Tc, latent², embed_dim]` → `[batch, Tc·latent², width]`
    pub fn embed_context(&self, context_f_hat: Tensor<4>) -> Tensor<3> {
        let [b, tc, n, _] = context_f_hat.dims();
        let device = context_f_hat.device();
        let w = self.width;
        let x = linear::forward(&self.context_embed, context_f_hat); // [b, Tc, n, w]
        let level = self.level_embed.weight.val().slice(0..1).reshape([1, 1, 1, w]);
        let pos = self.pos_context.val().reshape([1, 1, n, w]);
        let frames: Vec<usize> = (0..tc).collect();
        let time = self.constants.time(&frames, w, &device).reshape([1, tc, 1, w]).cast(x.dtype());
        (x + level + pos + time).reshape([b, tc * n, w])
    }

    /// Whether the sequence has the motion-prompt slot.
    pub fn has_prompt_slot(&self) -> bool {
        self.separator.is_some()
    }

    /// Embeds the prompt slot: `[P]`, then the prompt image's tokens, which carry the context
    /// level, the within-frame positions, the time of the last observed frame and the marker.
    ///
    /// # Shapes
    /// `f_hat: [batch, latent², embed_dim]` → `[batch, 1 + latent², width]`
    pub fn embed_prompt(&self, f_hat: Tensor<3>, context_frames: usize) -> Tensor<3> {
        let (separator, marker) = match (&self.separator, &self.prompt_marker) {
            (Some(s), Some(m)) => (s.val(), m.val()),
            _ => panic!("embed_prompt on a model without the motion-prompt slot"),
        };
        let [b, n, _] = f_hat.dims();
        let device = f_hat.device();
        let w = self.width;
        let level = self.level_embed.weight.val().slice(0..1).reshape([1, 1, w]);
        let time = self.constants.time(&[context_frames - 1], w, &device).reshape([1, 1, w]).cast(level.dtype());
        let sep = (separator.reshape([1, 1, w]) + level.clone() + time.clone()).expand([b, 1, w]);
        let pos = self.pos_context.val().reshape([1, n, w]);
        let tokens = linear::forward(&self.context_embed, f_hat) + level + pos + time + marker.reshape([1, 1, w]);
        Tensor::cat(vec![sep, tokens], 1)
    }

    /// The context prefix: context tokens, then the prompt slot when the model has one, and
    /// the prompt slot's position range.
    fn prefix(&self, context_f_hat: Tensor<4>, prompt: Option<&PromptBatch>) -> (Tensor<3>, std::ops::Range<usize>) {
        let [b, tc, n, e] = context_f_hat.dims();
        let device = context_f_hat.device();
        let ctx = self.embed_context(context_f_hat);
        if !self.has_prompt_slot() {
            return (ctx, tc * n..tc * n);
        }
        let f_hat = prompt.map_or_else(|| Tensor::zeros([b, n, e], &device), |p| p.f_hat.clone());
        (Tensor::cat(vec![ctx, self.embed_prompt(f_hat, tc)], 1), tc * n..tc * n + 1 + n)
    }

    /// Embeds future frames `first_frame..` from their actions and teacher-forcing inputs.
    ///
    /// # Shapes
    /// `actions: [batch, Tf, A]`, `teacher_forcing: [batch, Tf, N − 1, embed_dim]` → `[batch, Tf·N, width]`
    pub fn embed_future(&self, actions: Tensor<3>, teacher_forcing: Tensor<4>, first_frame: usize) -> Tensor<3> {
        let [b, tf, _] = actions.dims();
        let device = actions.device();
        let w = self.width;
        let n = self.tokens_per_frame();
        let start = self.start_token.val().reshape([1, 1, 1, w]) + linear::forward(&self.action_embed, actions).reshape([b, tf, 1, w]);
        let x = if n > 1 { Tensor::cat(vec![start, linear::forward(&self.word_embed, teacher_forcing)], 2) } else { start };
        let level = self.level_embed.forward(self.future_level_ids(&device)).reshape([1, 1, n, w]);
        let pos = self.pos_future.val().reshape([1, 1, n, w]);
        let frames: Vec<usize> = (first_frame..first_frame + tf).collect();
        let time = self.constants.time(&frames, w, &device).reshape([1, tf, 1, w]).cast(x.dtype());
        (x + level + pos + time).reshape([b, tf * n, w])
    }

    /// Embeds the inputs of scale `si` of the future frame with index `frame` (counting the
    /// context frames): the start token plus the action for `si = 0`, else the scale's
    /// teacher-forcing vectors — the same sums [`Self::embed_future`] forms for that block.
    ///
    /// # Shapes
    /// `action: [batch, A]`, `inputs: [batch, pn_si², embed_dim]` (ignored for `si = 0`) → `[batch, pn_si², width]`
    pub fn embed_future_scale(&self, action: Tensor<2>, inputs: Option<Tensor<3>>, si: usize, frame: usize) -> Tensor<3> {
        let b = action.dims()[0];
        let device = action.device();
        let w = self.width;
        let scale = self.scales.range(si);
        let (offset, n) = (scale.start, scale.len());
        let x = match inputs {
            Some(z) if si > 0 => linear::forward(&self.word_embed, z),
            _ => self.start_token.val().reshape([1, 1, w]) + linear::forward(&self.action_embed, action).reshape([b, 1, w]),
        };
        let ids = self.constants.ids(IdRow::Scale(si), &device, || Tensor::full([1, 1], 1 + si as i64, &device));
        let level = self.level_embed.forward(ids).reshape([1, 1, w]);
        let pos = self.pos_future.val().slice(offset..offset + n).reshape([1, n, w]);
        let time = self.constants.time(&[frame], w, &device).reshape([1, 1, w]).cast(x.dtype());
        x + level + pos + time
    }

    /// Runs the blocks over the next chunk of the sequence, which attends to everything in
    /// `cache` and to itself, and appends its keys and values.
    pub fn blocks_forward_cached(&self, mut x: Tensor<3>, cache: &mut KvCache) -> Tensor<3> {
        cache.layers.resize(self.blocks.len(), None);
        for (block, layer) in self.blocks.iter().zip(cache.layers.iter_mut()) {
            x = block.forward_cached(x, layer);
        }
        x
    }

    /// Where the training sequence's queries are cut into attention chunks: after the
    /// `prefix` (context and prompt slot), then every `attention_chunk_frames` future frames.
    fn chunk_cuts(&self, prefix: usize, future_frames: usize) -> Vec<usize> {
        let frames = self.attention_chunk_frames.unwrap_or(future_frames).max(1);
        let n = self.tokens_per_frame();
        std::iter::once(prefix).chain((frames..future_frames).step_by(frames).map(|f| prefix + f * n)).collect()
    }

    /// Runs the blocks over an embedded sequence.
    pub fn blocks_forward(&self, mut x: Tensor<3>, mask: &SequenceMask) -> Tensor<3> {
        let recompute = self.checkpoint_blocks.then(|| {
            let mask = mask.clone();
            let forward: Recompute<Block, 3> = Arc::new(move |block: &Block, x| block.forward(x, &mask));
            forward
        });
        for block in &self.blocks {
            x = match &recompute {
                Some(forward) => checkpointed(block, x, forward),
                None => block.forward(x, mask),
            };
        }
        x
    }

    /// This model with every block checkpointed in a tracked forward (`on`) or kept whole:
    /// the memory of one block's intermediates instead of all of them, for a second forward
    /// of each block in the backward.
    pub fn with_checkpointed_blocks(self, on: bool) -> Self {
        Self { checkpoint_blocks: on, ..self }
    }

    /// The precision of the weights: f32, or bf16 after [`Self::cast_weights`].
    pub fn weight_dtype(&self) -> DType {
        self.start_token.val().dtype()
    }

    /// The model with every weight in `dtype` (bf16 weights for a GPU rollout). Inputs must
    /// then come in the same precision, and so do the logits (the loss takes its softmax in
    /// f32 from them).
    pub fn cast_weights(self, dtype: FloatDType) -> Self {
        crate::cast_weights(self, dtype)
    }

    /// Code logits from hidden states, `[batch, len, width]` → `[batch, len, V]`.
    pub fn logits(&self, hidden: Tensor<3>) -> Tensor<3> {
        linear::forward(&self.head, layer_norm(&self.head_norm, hidden))
    }

    /// Teacher-forced logits of every future token.
    ///
    /// # Shapes
    /// → (`[batch, Tf·N, V]`, future hidden states `[batch, Tf·N, width]`)
    pub fn forward(&self, batch: &TransformerBatch) -> (Tensor<3>, Tensor<3>) {
        let tc = batch.context_f_hat.dims()[1];
        let tf = batch.actions.dims()[1];
        let device = batch.actions.device();
        let (ctx, slot) = self.prefix(batch.context_f_hat.clone(), batch.prompt.as_ref());
        let fut = self.embed_future(batch.actions.clone(), batch.teacher_forcing.clone(), tc);
        let prefix = ctx.dims()[1];
        let x = Tensor::cat(vec![ctx, fut], 1);
        let [b, l, w] = x.dims();
        let causal = || SequenceMask::block_causal(&token_levels(prefix, &self.scales, tf), &self.chunk_cuts(prefix, tf), &device);
        // Withheld prompts: nobody attends to their slot's keys. A batch without prompts
        // withholds every sample's, so its mask is one sample's, broadcast, and kept like the
        // causal one: a forward that uploads nothing can be recorded as a CUDA graph.
        let mask = match &batch.prompt {
            Some(p) => self.constants.mask(prefix, tf, false, &device, causal).hide_keys(slot, &p.keep),
            // Without a slot nothing is hidden: the causal mask itself, kept under its key.
            None => self.constants.mask(prefix, tf, !slot.is_empty(), &device, || causal().hide_keys(slot, &[false])),
        };
        let hidden = self.blocks_forward(x, &mask).slice([0..b, prefix..l, 0..w]);
        (self.logits(hidden.clone()), hidden)
    }

    /// Runs the context prefix into `cache` at the start of a rollout: the context tokens,
    /// then `[P]` and the prompt when one is given (a withheld prompt is left out, which is
    /// what masking its slot amounts to).
    pub fn prefix_cached(&self, context_f_hat: Tensor<4>, prompt: Option<Tensor<3>>, cache: &mut KvCache) {
        let tc = context_f_hat.dims()[1];
        let mut x = self.embed_context(context_f_hat);
        if let Some(f_hat) = prompt.filter(|_| self.has_prompt_slot()) {
            x = Tensor::cat(vec![x, self.embed_prompt(f_hat, tc)], 1);
        }
        self.blocks_forward_cached(x, cache);
    }

    /// Scale-weighted cross-entropy (plus reward MSE when the head and rewards exist).
    pub fn loss(&self, batch: &TransformerBatch) -> TransformerLoss {
        let (logits, hidden) = self.forward(batch);
        // In the weights' precision: the cross-entropy takes its softmax in f32 whatever the
        // logits' (as autocast does), and a cast here would copy the logits both ways.
        let ce = scale_weighted_cross_entropy(logits, batch.targets.clone(), &self.scales, &scale_weights(&self.scales));
        let reward_mse = batch.rewards.as_ref().filter(|_| self.predicts_rewards()).map(|rewards| {
            let [b, tf] = rewards.dims();
            let n = self.tokens_per_frame();
            let last = hidden.reshape([b, tf, n, self.width]).slice([0..b, 0..tf, n - 1..n]).reshape([b * tf, self.width]);
            let pred = self.frame_rewards(last).expect("the reward head").reshape([b, tf]);
            (pred - rewards.clone()).square().mean()
        });
        TransformerLoss { ce, reward_mse }
    }

    /// The reward head's prediction for each frame from its last token's hidden state (§3.4:
    /// a linear head there), when the model has the head.
    ///
    /// # Shapes
    /// `last_hidden: [n, width]` → `[n]`
    pub fn frame_rewards(&self, last_hidden: Tensor<2>) -> Option<Tensor<1>> {
        let head = self.reward_head.as_ref()?;
        let [n, _] = last_hidden.dims();
        Some(linear::forward(head, last_hidden).reshape([n]))
    }
}

#[cfg(test)]
mod tests;
