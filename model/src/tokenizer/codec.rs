//! The tokenizer's encoder and decoder, and where its two branches meet: the stages, the
//! latent-resolution middle, and the plumbing that hands the context branch's feature maps to
//! the future branch's cross-attention at each resolution up to the configured maximum.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{GroupNorm, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::FloatDType;
use sampo_config::TokenizerConfig;
use sampo_ops::conv::conv2d;
use sampo_ops::norm::{group_norm, silu};
use sampo_ops::{MultiScaleQuantizer, QuantizerConfig};

use super::blocks::*;

/// One encoder stage: residual blocks, then a halving unless it is the last stage; in the
/// future branch, cross-attention to the context when the stage ends at a resolution ≤ the
/// configured maximum.
#[derive(Module, Debug)]
pub struct EncoderStage {
    block: Vec<ResBlock>,
    downsample: Option<Downsample>,
    pub(crate) cross_attn: Option<AttnBlock>,
}

/// One decoder stage: residual blocks, then a doubling unless it is the last stage, then (in
/// the future branch, at resolutions ≤ the maximum) cross-attention to the context decoder.
#[derive(Module, Debug)]
pub struct DecoderStage {
    block: Vec<ResBlock>,
    upsample: Option<Upsample>,
    cross_attn: Option<AttnBlock>,
}

/// Where the branches meet: at a stage ending at resolution `res`, the context branch hands
/// its features over and the future branch attends to them.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CrossAt {
    max_resolution: usize,
    /// Whether this branch has the cross-attention blocks (the future branch).
    attends: bool,
}

impl CrossAt {
    pub(crate) fn of(cfg: &TokenizerConfig, attends: bool) -> Self {
        CrossAt { max_resolution: cfg.cross_attn_max_resolution, attends }
    }

    /// The block a stage ending at `res` with `channels` gets.
    pub(crate) fn block(&self, res: usize, channels: usize, cfg: &TokenizerConfig, device: &Device) -> Option<AttnBlock> {
        (self.attends && res <= self.max_resolution).then(|| AttnBlock::new(channels, cfg.cross_attn_heads, cfg.norm_groups, true, device))
    }
}

/// Context features handed from one branch to the other along a forward pass: the context
/// branch collects its feature maps at each meeting point (`taps`), the future branch takes
/// the matching memory in the same order.
pub(crate) struct Meeting<'a> {
    max_resolution: usize,
    memory: Option<std::slice::Iter<'a, Tensor<3>>>,
    taps: Vec<Tensor<4>>,
}

impl<'a> Meeting<'a> {
    pub(crate) fn new(max_resolution: usize, memory: Option<&'a [Tensor<3>]>) -> Self {
        Meeting { max_resolution, memory: memory.map(<[Tensor<3>]>::iter), taps: Vec::new() }
    }

    /// At a stage boundary: attends with `block` (future branch) or records `h` (context).
    pub(crate) fn meet(&mut self, h: Tensor<4>, block: Option<&AttnBlock>) -> Tensor<4> {
        if h.dims()[2] > self.max_resolution {
            return h;
        }
        match (block, self.memory.as_mut()) {
            (Some(attn), Some(memory)) => attn.forward(h, Some(memory.next().expect("one memory per meeting point").clone())),
            _ => {
                self.taps.push(h.clone());
                h
            }
        }
    }

    /// The mid block's context memory (the future branch's) or `None` (the context's).
    pub(crate) fn mid_memory(&mut self) -> Option<Tensor<3>> {
        self.memory.as_mut().map(|m| m.next().expect("one memory per meeting point").clone())
    }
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
    pub(crate) fn new(cfg: &TokenizerConfig, cross: bool, device: &Device) -> Self {
        let c = cfg.channels.top();
        Mid {
            block_1: ResBlock::new(c, c, cfg.norm_groups, device),
            attn_1: AttnBlock::new(c, 1, cfg.norm_groups, false, device),
            cross_attn: cross.then(|| AttnBlock::new(c, cfg.cross_attn_heads, cfg.norm_groups, true, device)),
            block_2: ResBlock::new(c, c, cfg.norm_groups, device),
        }
    }

    pub(crate) fn forward(&self, x: Tensor<4>, context: Option<Tensor<3>>) -> Tensor<4> {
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
    pub(crate) conv_in: Conv2d,
    pub(crate) down: Vec<EncoderStage>,
    mid: Mid,
    norm_out: GroupNorm,
    conv_out: Conv2d,
    quant_conv: Conv2d,
    #[module(skip)]
    max_resolution: usize,
    /// Whether a tracked forward recomputes each stage's residual blocks in the backward.
    #[module(skip)]
    pub(crate) checkpoint_blocks: bool,
}

impl Encoder {
    pub(crate) fn new(cfg: &TokenizerConfig, cross: CrossAt, device: &Device) -> Self {
        let g = cfg.norm_groups;
        let mut c_prev = cfg.channels[0];
        let n = cfg.channels.len();
        let down = cfg
            .channels
            .iter()
            .enumerate()
            .map(|(i, &c)| {
                let block = (0..cfg.res_blocks).map(|j| ResBlock::new(if j == 0 { c_prev } else { c }, c, g, device)).collect();
                c_prev = c;
                let downsample = (i + 1 < n).then(|| Downsample {
                    conv: Conv2dConfig::new([c, c], [3, 3]).with_stride([2, 2]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(device),
                });
                EncoderStage { block, downsample, cross_attn: cross.block(cfg.encoder_stage_resolution(i), c, cfg, device) }
            })
            .collect();
        let top = cfg.channels.top();
        Encoder {
            conv_in: conv3x3(3, cfg.channels[0], device),
            down,
            mid: Mid::new(cfg, cross.attends, device),
            norm_out: group_norm_layer(g, top, device),
            conv_out: conv3x3(top, cfg.embed_dim, device),
            quant_conv: conv1x1(cfg.embed_dim, cfg.embed_dim, device),
            max_resolution: cfg.cross_attn_max_resolution,
            checkpoint_blocks: false,
        }
    }

    /// Returns the latent and, for the context branch, its features at every meeting point
    /// (each stage ending at a resolution ≤ the maximum, then the mid block's output); the
    /// future branch attends to `memory`, the context encoder's, in the same order.
    ///
    /// # Shapes
    /// `x: [batch·T, 3, H, W]`, `memory[i]: [batch, Tc·h_i·w_i, C_i]` →
    /// (`[batch·T, embed_dim, h, w]`, `taps[i]: [batch·T, C_i, h_i, w_i]`)
    pub(crate) fn forward(&self, x: Tensor<4>, memory: Option<&[Tensor<3>]>) -> (Tensor<4>, Vec<Tensor<4>>) {
        let mut meeting = Meeting::new(self.max_resolution, memory);
        // Frames come in f32; an encoder cast to bf16 takes them in its own precision.
        let mut h = conv2d(&self.conv_in, x.cast(self.conv_in.weight.val().dtype()));
        for stage in &self.down {
            for block in &stage.block {
                h = res_block(block, h, self.checkpoint_blocks);
            }
            if let Some(down) = &stage.downsample {
                h = conv2d(&down.conv, h);
            }
            h = meeting.meet(h, stage.cross_attn.as_ref());
        }
        let mid = self.mid.forward(h, meeting.mid_memory());
        let z = conv2d(&self.conv_out, silu(group_norm(&self.norm_out, mid.clone())));
        let mut taps = meeting.taps;
        if memory.is_none() {
            taps.push(mid);
        }
        (conv2d(&self.quant_conv, z), taps)
    }
}

/// Latent → image in `[-1, 1]` (not clamped), in f32 whatever the weights' precision.
#[derive(Module, Debug)]
pub struct Decoder {
    post_quant_conv: Conv2d,
    pub(crate) conv_in: Conv2d,
    mid: Mid,
    up: Vec<DecoderStage>,
    norm_out: GroupNorm,
    conv_out: Conv2d,
    #[module(skip)]
    max_resolution: usize,
    /// Whether a tracked forward recomputes each stage's residual blocks in the backward.
    #[module(skip)]
    pub(crate) checkpoint_blocks: bool,
}

impl Decoder {
    pub(crate) fn new(cfg: &TokenizerConfig, cross: CrossAt, device: &Device) -> Self {
        let g = cfg.norm_groups;
        let top = cfg.channels.top();
        let n = cfg.channels.len();
        let mut c_prev = top;
        // Stages from the latent resolution up; VQGAN gives the decoder one extra block each.
        let up = cfg
            .channels
            .iter()
            .rev()
            .enumerate()
            .map(|(i, &c)| {
                let block = (0..cfg.res_blocks + 1).map(|j| ResBlock::new(if j == 0 { c_prev } else { c }, c, g, device)).collect();
                c_prev = c;
                let upsample = (i + 1 < n).then(|| Upsample { conv: conv3x3(c, c, device) });
                DecoderStage { block, upsample, cross_attn: cross.block(cfg.decoder_stage_resolution(i), c, cfg, device) }
            })
            .collect();
        Decoder {
            post_quant_conv: conv1x1(cfg.embed_dim, cfg.embed_dim, device),
            conv_in: conv3x3(cfg.embed_dim, top, device),
            mid: Mid::new(cfg, cross.attends, device),
            up,
            norm_out: group_norm_layer(g, cfg.channels[0], device),
            conv_out: conv3x3(cfg.channels[0], 3, device),
            max_resolution: cfg.cross_attn_max_resolution,
            checkpoint_blocks: false,
        }
    }

    /// Returns the frames and, for the context branch, its features at every meeting point
    /// (the mid block's output, then each up stage ending at a resolution ≤ the maximum).
    ///
    /// # Shapes
    /// `z: [batch·T, embed_dim, h, w]`, `memory[i]: [batch, Tc·h_i·w_i, C_i]` →
    /// (`[batch·T, 3, H, W]`, `taps[i]: [batch·T, C_i, h_i, w_i]`)
    pub(crate) fn forward(&self, z: Tensor<4>, memory: Option<&[Tensor<3>]>) -> (Tensor<4>, Vec<Tensor<4>>) {
        let mut meeting = Meeting::new(self.max_resolution, memory);
        // The quantiser's latent is f32; a decoder cast to bf16 takes it in its own precision.
        let z = z.cast(self.conv_in.weight.val().dtype());
        let h = conv2d(&self.conv_in, conv2d(&self.post_quant_conv, z));
        let mut h = self.mid.forward(h, meeting.mid_memory());
        if memory.is_none() {
            meeting.taps.push(h.clone());
        }
        for stage in &self.up {
            for block in &stage.block {
                h = res_block(block, h, self.checkpoint_blocks);
            }
            if let Some(up) = &stage.upsample {
                h = up.forward(h);
            }
            h = meeting.meet(h, stage.cross_attn.as_ref());
        }
        let frames = conv2d(&self.conv_out, silu(group_norm(&self.norm_out, h))).cast(FloatDType::F32);
        (frames, meeting.taps)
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
    pub(crate) fn new(cfg: &TokenizerConfig, scales: &[usize], cross: bool, device: &Device) -> Self {
        let quantize = QuantizerConfig::new(cfg.embed_dim, cfg.codebook_size, scales.to_vec())
            .with_beta(cfg.beta)
            .with_phi_count(cfg.phi_count)
            .with_phi_ratio(cfg.phi_ratio)
            .init(device);
        let cross = CrossAt::of(cfg, cross);
        Branch { encoder: Encoder::new(cfg, cross, device), quantize, decoder: Decoder::new(cfg, cross, device) }
    }
}
