//! The asymmetric multi-scale tokenizer (paper §3.2 eq. 3, table A): two VQGAN-style CNN
//! branches with separate parameters and codebooks. The context branch quantises observed
//! frames over all scales; the future branch quantises future frames over a sparse subset of
//! coarse scales and cross-attends to the context frames' latent features in its encoder and
//! decoder, so the few future codes carry what moved and the context carries the scene.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::silu;
use sampo_config::TokenizerConfig;
use sampo_ops::attention::{merge_heads, scaled_dot_product, split_heads};
use sampo_ops::{MultiScaleQuantizer, QuantizerConfig};
use sampo_ops::norm::layer_norm;

fn conv3x3(c_in: usize, c_out: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(device)
}

fn conv1x1(c_in: usize, c_out: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [1, 1]).init(device)
}

fn group_norm(groups: usize, channels: usize, device: &Device) -> GroupNorm {
    GroupNormConfig::new(groups, channels).with_epsilon(1e-6).init(device)
}

/// VQGAN residual block: GN → SiLU → conv → GN → SiLU → conv, plus a 1×1 skip on width change.
#[derive(Module, Debug)]
pub struct ResBlock {
    norm1: GroupNorm,
    conv1: Conv2d,
    norm2: GroupNorm,
    conv2: Conv2d,
    nin_shortcut: Option<Conv2d>,
}

impl ResBlock {
    fn new(c_in: usize, c_out: usize, groups: usize, device: &Device) -> Self {
        ResBlock {
            norm1: group_norm(groups, c_in, device),
            conv1: conv3x3(c_in, c_out, device),
            norm2: group_norm(groups, c_out, device),
            conv2: conv3x3(c_out, c_out, device),
            nin_shortcut: (c_in != c_out).then(|| conv1x1(c_in, c_out, device)),
        }
    }

    /// # Shapes
    /// `[batch, c_in, h, w]` → `[batch, c_out, h, w]`
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = self.conv1.forward(silu(self.norm1.forward(x.clone())));
        let h = self.conv2.forward(silu(self.norm2.forward(h)));
        let skip = match &self.nin_shortcut {
            Some(conv) => conv.forward(x),
            None => x,
        };
        skip + h
    }
}

/// Attention at the latent resolution: VQGAN's self-attention (`memory = None`) or the future
/// branch's cross-attention to the context frames' latent features.
#[derive(Module, Debug)]
pub struct AttnBlock {
    norm: GroupNorm,
    norm_ctx: Option<LayerNorm>,
    q: Linear,
    k: Linear,
    v: Linear,
    proj_out: Linear,
    #[module(skip)]
    heads: usize,
}

impl AttnBlock {
    fn new(channels: usize, heads: usize, groups: usize, cross: bool, device: &Device) -> Self {
        let lin = || LinearConfig::new(channels, channels).init(device);
        AttnBlock {
            norm: group_norm(groups, channels, device),
            norm_ctx: cross.then(|| LayerNormConfig::new(channels).init(device)),
            q: lin(),
            k: lin(),
            v: lin(),
            proj_out: LinearConfig::new(channels, channels).init(device),
            heads,
        }
    }

    /// # Shapes
    /// `x: [batch, C, h, w]`, `memory: [batch, n_ctx, C]` → `[batch, C, h, w]`
    fn forward(&self, x: Tensor<4>, memory: Option<Tensor<3>>) -> Tensor<4> {
        let [b, c, h, w] = x.dims();
        let tokens = self.norm.forward(x.clone()).reshape([b, c, h * w]).swap_dims(1, 2); // [b, hw, C]
        let context = match (&self.norm_ctx, memory) {
            (Some(norm), Some(memory)) => layer_norm(norm, memory),
            (None, None) => tokens.clone(),
            (Some(_), None) => panic!("the future branch needs context features"),
            (None, Some(_)) => panic!("a self-attention block takes no context features"),
        };
        let q = split_heads(self.q.forward(tokens), self.heads);
        let k = split_heads(self.k.forward(context.clone()), self.heads);
        let v = split_heads(self.v.forward(context), self.heads);
        let out = self.proj_out.forward(merge_heads(scaled_dot_product(q, k, v, None))); // [b, hw, C]
        x + out.swap_dims(1, 2).reshape([b, c, h, w])
    }
}

/// A stride-2 3×3 convolution (VQGAN pads right/bottom only; we pad symmetrically, same size).
#[derive(Module, Debug)]
pub struct Downsample {
    conv: Conv2d,
}

/// Nearest 2× upsampling followed by a 3×3 convolution.
#[derive(Module, Debug)]
pub struct Upsample {
    conv: Conv2d,
}

impl Upsample {
    /// # Shapes
    /// `[batch, C, h, w]` → `[batch, C, 2h, 2w]`
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, c, h, w] = x.dims();
        let x = x.reshape([b, c, h, 1, w, 1]).expand([b, c, h, 2, w, 2]).reshape([b, c, 2 * h, 2 * w]);
        self.conv.forward(x)
    }
}

/// One encoder stage: residual blocks, then a halving unless it is the last stage.
#[derive(Module, Debug)]
pub struct EncoderStage {
    block: Vec<ResBlock>,
    downsample: Option<Downsample>,
}

/// One decoder stage: residual blocks, then a doubling unless it is the last stage.
#[derive(Module, Debug)]
pub struct DecoderStage {
    block: Vec<ResBlock>,
    upsample: Option<Upsample>,
}

/// The latent-resolution middle: ResBlock, self-attention, [cross-attention], ResBlock.
#[derive(Module, Debug)]
pub struct Mid {
    block_1: ResBlock,
    attn_1: AttnBlock,
    cross_attn: Option<AttnBlock>,
    block_2: ResBlock,
}

impl Mid {
    fn new(cfg: &TokenizerConfig, cross: bool, device: &Device) -> Self {
        let c = *cfg.channels.last().expect("validated");
        Mid {
            block_1: ResBlock::new(c, c, cfg.norm_groups, device),
            attn_1: AttnBlock::new(c, 1, cfg.norm_groups, false, device),
            cross_attn: cross.then(|| AttnBlock::new(c, cfg.cross_attn_heads, cfg.norm_groups, true, device)),
            block_2: ResBlock::new(c, c, cfg.norm_groups, device),
        }
    }

    fn forward(&self, x: Tensor<4>, context: Option<Tensor<3>>) -> Tensor<4> {
        let x = self.attn_1.forward(self.block_1.forward(x), None);
        let x = match &self.cross_attn {
            Some(attn) => attn.forward(x, context),
            None => x,
        };
        self.block_2.forward(x)
    }
}

/// Image → latent `[batch, embed_dim, latent, latent]`.
#[derive(Module, Debug)]
pub struct Encoder {
    conv_in: Conv2d,
    down: Vec<EncoderStage>,
    mid: Mid,
    norm_out: GroupNorm,
    conv_out: Conv2d,
    quant_conv: Conv2d,
}

impl Encoder {
    fn new(cfg: &TokenizerConfig, cross: bool, device: &Device) -> Self {
        let g = cfg.norm_groups;
        let mut c_prev = cfg.channels[0];
        let n = cfg.channels.len();
        let down = cfg
            .channels
            .iter()
            .enumerate()
            .map(|(i, &c)| {
                let block = (0..cfg.res_blocks)
                    .map(|j| ResBlock::new(if j == 0 { c_prev } else { c }, c, g, device))
                    .collect();
                c_prev = c;
                let downsample = (i + 1 < n).then(|| Downsample {
                    conv: Conv2dConfig::new([c, c], [3, 3])
                        .with_stride([2, 2])
                        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                        .init(device),
                });
                EncoderStage { block, downsample }
            })
            .collect();
        let top = *cfg.channels.last().expect("validated");
        Encoder {
            conv_in: conv3x3(3, cfg.channels[0], device),
            down,
            mid: Mid::new(cfg, cross, device),
            norm_out: group_norm(g, top, device),
            conv_out: conv3x3(top, cfg.embed_dim, device),
            quant_conv: conv1x1(cfg.embed_dim, cfg.embed_dim, device),
        }
    }

    /// Returns the latent and the mid features that the future branch attends to.
    ///
    /// # Shapes
    /// `x: [batch, 3, H, W]` → (`[batch, embed_dim, h, w]`, `[batch, C_top, h, w]`)
    fn forward(&self, x: Tensor<4>, context: Option<Tensor<3>>) -> (Tensor<4>, Tensor<4>) {
        let mut h = self.conv_in.forward(x);
        for stage in &self.down {
            for block in &stage.block {
                h = block.forward(h);
            }
            if let Some(down) = &stage.downsample {
                h = down.conv.forward(h);
            }
        }
        let mid = self.mid.forward(h, context);
        let z = self.conv_out.forward(silu(self.norm_out.forward(mid.clone())));
        (self.quant_conv.forward(z), mid)
    }
}

/// Latent → image in `[-1, 1]` (not clamped).
#[derive(Module, Debug)]
pub struct Decoder {
    post_quant_conv: Conv2d,
    conv_in: Conv2d,
    mid: Mid,
    up: Vec<DecoderStage>,
    norm_out: GroupNorm,
    conv_out: Conv2d,
}

impl Decoder {
    fn new(cfg: &TokenizerConfig, cross: bool, device: &Device) -> Self {
        let g = cfg.norm_groups;
        let top = *cfg.channels.last().expect("validated");
        let mut c_prev = top;
        // Stages from the latent resolution up; VQGAN gives the decoder one extra block each.
        let up = cfg
            .channels
            .iter()
            .rev()
            .enumerate()
            .map(|(i, &c)| {
                let block = (0..cfg.res_blocks + 1)
                    .map(|j| ResBlock::new(if j == 0 { c_prev } else { c }, c, g, device))
                    .collect();
                c_prev = c;
                let upsample = (i + 1 < cfg.channels.len()).then(|| Upsample { conv: conv3x3(c, c, device) });
                DecoderStage { block, upsample }
            })
            .collect();
        Decoder {
            post_quant_conv: conv1x1(cfg.embed_dim, cfg.embed_dim, device),
            conv_in: conv3x3(cfg.embed_dim, top, device),
            mid: Mid::new(cfg, cross, device),
            up,
            norm_out: group_norm(g, cfg.channels[0], device),
            conv_out: conv3x3(cfg.channels[0], 3, device),
        }
    }

    /// # Shapes
    /// `z: [batch, embed_dim, h, w]` → `[batch, 3, H, W]`
    fn forward(&self, z: Tensor<4>, context: Option<Tensor<3>>) -> Tensor<4> {
        let h = self.conv_in.forward(self.post_quant_conv.forward(z));
        let mut h = self.mid.forward(h, context);
        for stage in &self.up {
            for block in &stage.block {
                h = block.forward(h);
            }
            if let Some(up) = &stage.upsample {
                h = up.forward(h);
            }
        }
        self.conv_out.forward(silu(self.norm_out.forward(h)))
    }
}

/// One branch: encoder, multi-scale quantiser, decoder.
#[derive(Module, Debug)]
pub struct Branch {
    /// Frames → latent.
    pub encoder: Encoder,
    /// Latent → codes over this branch's scales.
    pub quantize: MultiScaleQuantizer,
    /// Quantised latent → frames.
    pub decoder: Decoder,
}

impl Branch {
    fn new(cfg: &TokenizerConfig, scales: &[usize], cross: bool, device: &Device) -> Self {
        let quantize = QuantizerConfig::new(cfg.embed_dim, cfg.codebook_size, scales.to_vec())
            .with_beta(cfg.beta)
            .with_phi_count(cfg.phi_count)
            .with_phi_ratio(cfg.phi_ratio)
            .init(device);
        Branch { encoder: Encoder::new(cfg, cross, device), quantize, decoder: Decoder::new(cfg, cross, device) }
    }
}

/// Losses and outputs of one tokenizer training forward.
#[derive(Debug)]
pub struct TokenizerOutput {
    /// Reconstructed context frames, `[batch, Tc, 3, H, W]`.
    pub recon_context: Tensor<5>,
    /// Reconstructed future frames, `[batch, Tf, 3, H, W]`.
    pub recon_future: Tensor<5>,
    /// Mean |x − x̂| over every pixel of the clip.
    pub l1: Tensor<1>,
    /// VQ loss of the context codebook.
    pub vq_context: Tensor<1>,
    /// VQ loss of the future codebook.
    pub vq_future: Tensor<1>,
    /// Context codes per scale, each `[batch·Tc, pn²]`.
    pub context_indices: Vec<Tensor<2, Int>>,
    /// Future codes per scale, each `[batch·Tf, pn²]`.
    pub future_indices: Vec<Tensor<2, Int>>,
}

impl TokenizerOutput {
    /// L1 + both VQ losses.
    pub fn loss(&self) -> Tensor<1> {
        self.l1.clone() + self.vq_context.clone() + self.vq_future.clone()
    }
}

/// What the transformer needs from a clip, computed without gradients.
#[derive(Debug, Clone)]
pub struct ClipCodes {
    /// Quantised context latents as token vectors, `[batch, Tc, latent², embed_dim]`.
    pub context_f_hat: Tensor<4>,
    /// Future codes per scale, each `[batch·Tf, pn²]`.
    pub future_indices: Vec<Tensor<2, Int>>,
    /// Teacher-forcing inputs of scales 2..K, `[batch, Tf, N − 1, embed_dim]`.
    pub teacher_forcing: Tensor<4>,
    /// Targets: every future frame's codes scale by scale, `[batch, Tf·N]`.
    pub targets: Tensor<2, Int>,
    /// Context mid features the future decoder attends to, `[batch, Tc·latent², C_top]`.
    pub context_memory: Tensor<3>,
}

/// The asymmetric tokenizer: a context branch and a future branch.
#[derive(Module, Debug)]
pub struct AsymmetricTokenizer {
    /// Observed frames, all scales.
    pub context: Branch,
    /// Future frames, sparse scales, cross-attending to the context.
    pub future: Branch,
    #[module(skip)]
    latent: usize,
}

/// Builds the tokenizer described by a config.
pub fn tokenizer(cfg: &TokenizerConfig, device: &Device) -> AsymmetricTokenizer {
    AsymmetricTokenizer {
        context: Branch::new(cfg, &cfg.context_scales, false, device),
        future: Branch::new(cfg, &cfg.future_scales, true, device),
        latent: cfg.latent_size(),
    }
}

fn frames_to_batch(x: Tensor<5>) -> Tensor<4> {
    let [b, t, c, h, w] = x.dims();
    x.reshape([b * t, c, h, w])
}

impl AsymmetricTokenizer {
    /// Latent side length.
    pub fn latent(&self) -> usize {
        self.latent
    }

    /// Context features as attention memory for each future frame.
    ///
    /// # Shapes
    /// `mid: [batch·Tc, C, h, w]` → `[batch·Tf, Tc·h·w, C]`
    fn memory_per_future_frame(mid: Tensor<4>, batch: usize, future_frames: usize) -> Tensor<3> {
        let [bt, c, h, w] = mid.dims();
        let tc = bt / batch;
        let mem = mid.reshape([batch, tc, c, h * w]).swap_dims(2, 3).reshape([batch, 1, tc * h * w, c]);
        mem.expand([batch, future_frames, tc * h * w, c]).reshape([batch * future_frames, tc * h * w, c])
    }

    /// Encodes, quantises and decodes a clip whose first `context_frames` frames are observed.
    ///
    /// # Shapes
    /// `frames: [batch, T, 3, H, W]` in `[-1, 1]`
    pub fn forward(&self, frames: Tensor<5>, context_frames: usize) -> TokenizerOutput {
        let [b, t, c, h, w] = frames.dims();
        let tf = t - context_frames;
        let ctx = frames.clone().slice([0..b, 0..context_frames]);
        let fut = frames.slice([0..b, context_frames..t]);

        let (z_ctx, mid_ctx) = self.context.encoder.forward(frames_to_batch(ctx.clone()), None);
        let q_ctx = self.context.quantize.forward(z_ctx);
        let recon_ctx = self.context.decoder.forward(q_ctx.f_st, None).reshape([b, context_frames, c, h, w]);

        let memory = Self::memory_per_future_frame(mid_ctx, b, tf);
        let (z_fut, _) = self.future.encoder.forward(frames_to_batch(fut.clone()), Some(memory.clone()));
        let q_fut = self.future.quantize.forward(z_fut);
        let recon_fut = self.future.decoder.forward(q_fut.f_st, Some(memory)).reshape([b, tf, c, h, w]);

        let abs_err = (recon_ctx.clone() - ctx).abs().sum() + (recon_fut.clone() - fut).abs().sum();
        let l1 = abs_err.div_scalar((b * t * c * h * w) as f64);
        TokenizerOutput {
            recon_context: recon_ctx,
            recon_future: recon_fut,
            l1,
            vq_context: q_ctx.vq_loss,
            vq_future: q_fut.vq_loss,
            context_indices: q_ctx.indices,
            future_indices: q_fut.indices,
        }
    }

    /// Tokenizes a clip for the transformer: context `f_hat`, future codes, teacher-forcing inputs.
    ///
    /// # Shapes
    /// `frames: [batch, T, 3, H, W]` in `[-1, 1]`
    pub fn encode_clip(&self, frames: Tensor<5>, context_frames: usize) -> ClipCodes {
        let [b, t, _, _, _] = frames.dims();
        let tf = t - context_frames;
        let e = self.future.quantize.embedding.weight.val().dims()[1];
        let fut = frames.clone().slice([0..b, context_frames..t]);
        let (context_f_hat, context_memory, mid_ctx) = self.context_codes(frames.slice([0..b, 0..context_frames]));
        let memory = Self::memory_per_future_frame(mid_ctx, b, tf);
        let (z_fut, _) = self.future.encoder.forward(frames_to_batch(fut), Some(memory));
        let future_indices = self.future.quantize.forward(z_fut).indices;

        let tf_inputs = Tensor::cat(self.future.quantize.teacher_forcing_inputs(&future_indices, self.latent), 1);
        let n_tf = tf_inputs.dims()[1];
        let teacher_forcing = tf_inputs.reshape([b, tf, n_tf, e]);
        let targets = Tensor::cat(future_indices.clone(), 1).reshape([b, tf * (n_tf + 1)]);
        ClipCodes { context_f_hat, future_indices, teacher_forcing, targets, context_memory }
    }

    /// Tokenizes observed frames alone, as a rollout starts: (`context_f_hat`, `context_memory`).
    ///
    /// # Shapes
    /// `frames: [batch, Tc, 3, H, W]` → (`[batch, Tc, latent², embed_dim]`, `[batch, Tc·latent², C_top]`)
    pub fn encode_context(&self, frames: Tensor<5>) -> (Tensor<4>, Tensor<3>) {
        let (f_hat, memory, _) = self.context_codes(frames);
        (f_hat, memory)
    }

    /// Context `f_hat`, its cross-attention memory, and the raw mid features `[batch·Tc, C, h, w]`.
    fn context_codes(&self, ctx: Tensor<5>) -> (Tensor<4>, Tensor<3>, Tensor<4>) {
        let [b, tc, _, _, _] = ctx.dims();
        let n_lat = self.latent * self.latent;
        let (z_ctx, mid_ctx) = self.context.encoder.forward(frames_to_batch(ctx), None);
        let f_hat = self.context.quantize.forward(z_ctx).f_hat.detach(); // [b·Tc, C, h, w]
        let e = f_hat.dims()[1];
        let context_f_hat = f_hat.reshape([b, tc, e, n_lat]).swap_dims(2, 3);
        let [_, c_top, _, _] = mid_ctx.dims();
        let memory = mid_ctx.clone().reshape([b, tc, c_top, n_lat]).swap_dims(2, 3).reshape([b, tc * n_lat, c_top]);
        (context_f_hat, memory.detach(), mid_ctx)
    }

    /// Decodes future codes into frames.
    ///
    /// # Shapes
    /// `indices[si]: [batch·Tf, pn²]`, `context_memory: [batch, Tc·latent², C_top]` → `[batch, Tf, 3, H, W]`
    pub fn decode_future(&self, indices: &[Tensor<2, Int>], context_memory: Tensor<3>) -> Tensor<5> {
        let [b, n_ctx, c_top] = context_memory.dims();
        let bt = indices[0].dims()[0];
        let tf = bt / b;
        let memory = context_memory.reshape([b, 1, n_ctx, c_top]).expand([b, tf, n_ctx, c_top]).reshape([bt, n_ctx, c_top]);
        let f_hat = self.future.quantize.f_hat_from_indices(indices, self.latent);
        let x = self.future.decoder.forward(f_hat, Some(memory));
        let [_, c, h, w] = x.dims();
        x.reshape([b, tf, c, h, w])
    }
}
