use serde::{Deserialize, Serialize};

use crate::load::Check;

/// The decoder-only transformer (paper table B). Width, heads and dropout follow the
/// paper's scaling rule `w = 64·d, h = d, dr = 0.1·d/24` unless set explicitly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    /// Number of blocks `d` (S = 12, B = 16, L = 20).
    pub depth: usize,
    /// Hidden width; default `64·depth`.
    #[serde(default)]
    pub width: Option<usize>,
    /// Attention heads; default `depth`.
    #[serde(default)]
    pub heads: Option<usize>,
    /// Feed-forward width as a multiple of `width` (VAR and GPT-2 use 4).
    #[serde(default = "default_mlp_ratio")]
    pub mlp_ratio: f64,
    /// Dropout probability; default `0.1·depth/24`.
    #[serde(default)]
    pub dropout: Option<f64>,
    /// Width of the action vector projected onto each start token (datasets are padded to it).
    #[serde(default = "default_action_dim")]
    pub action_dim: usize,
    /// Adds the linear reward head on each frame's last hidden state (MSE loss).
    #[serde(default)]
    pub reward_head: bool,
    /// Reserves the motion-prompt slot after the context (paper §3.3): a learned separator
    /// token and the tokens of the prompt image.
    #[serde(default)]
    pub motion_prompt: bool,
    /// Future frames per query chunk of the training step's attention; the context is a
    /// chunk of its own. Each chunk attends only to the keys before its end, so what the
    /// block-causal mask blocks outright is never computed (the result is the same up to float
    /// rounding: torch may pick another attention kernel). Default: all future frames in one
    /// chunk.
    #[serde(default)]
    pub attention_chunk_frames: Option<usize>,
}

fn default_mlp_ratio() -> f64 {
    4.0
}
fn default_action_dim() -> usize {
    7
}

impl TransformerConfig {
    /// Resolved hidden width.
    pub fn width(&self) -> usize {
        self.width.unwrap_or(64 * self.depth)
    }
    /// Resolved head count.
    pub fn heads(&self) -> usize {
        self.heads.unwrap_or(self.depth)
    }
    /// Resolved dropout probability.
    pub fn dropout(&self) -> f64 {
        self.dropout.unwrap_or(0.1 * self.depth as f64 / 24.0)
    }
    /// Resolved feed-forward width.
    pub fn mlp_width(&self) -> usize {
        (self.width() as f64 * self.mlp_ratio).round() as usize
    }

    pub(crate) fn check(&self, c: &mut Check) {
        c.require(self.depth >= 1, "depth", "must be >= 1");
        c.require(self.heads() >= 1, "heads", "must be >= 1");
        c.require(self.width().is_multiple_of(self.heads().max(1)), "width", format!("width {} is not divisible by heads {}", self.width(), self.heads()));
        c.require(self.mlp_ratio > 0.0, "mlp_ratio", "must be > 0");
        c.require((0.0..1.0).contains(&self.dropout()), "dropout", "must be in [0, 1)");
        c.require(self.action_dim >= 1, "action_dim", "must be >= 1");
        c.require(self.attention_chunk_frames != Some(0), "attention_chunk_frames", "must be >= 1");
    }
}

/// The asymmetric multi-scale VQ tokenizer (paper table A): a VQGAN-style CNN per branch,
/// one codebook for observed (context) frames over `context_scales` and one for future frames
/// over the sparser `future_scales`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenizerConfig {
    /// Input frames are `image_size × image_size` RGB.
    pub image_size: usize,
    /// Channels of each encoder stage; every stage but the last halves the resolution.
    pub channels: StageChannels,
    /// Residual blocks per stage.
    #[serde(default = "default_res_blocks")]
    pub res_blocks: usize,
    /// GroupNorm groups (32 in the paper).
    #[serde(default = "default_norm_groups")]
    pub norm_groups: usize,
    /// Code vector width (64 in the paper).
    pub embed_dim: usize,
    /// Entries per codebook (8192 in the paper).
    pub codebook_size: usize,
    /// Side lengths of the context codebook's scales, small to large; the last is the latent size.
    pub context_scales: Scales,
    /// Side lengths of the future codebook's scales, small to large.
    pub future_scales: Scales,
    /// Commitment weight β of the VQ loss.
    #[serde(default = "default_beta")]
    pub beta: f64,
    /// Number of shared Phi refiners (VAR uses 4).
    #[serde(default = "default_phi_count")]
    pub phi_count: usize,
    /// Phi(h) = (1 − r)·h + r·conv3x3(h), with r this ratio (0.5).
    #[serde(default = "default_phi_ratio")]
    pub phi_ratio: f64,
    /// Heads of the future branch's cross-attention to context features.
    #[serde(default = "default_cross_heads")]
    pub cross_attn_heads: usize,
    /// The future branch cross-attends to the context at every encoder and decoder
    /// resolution up to this one (32, the reference compressive tokenizer's; at least the
    /// latent size, where the mid blocks meet).
    #[serde(default = "default_cross_max_resolution")]
    pub cross_attn_max_resolution: usize,
}

fn default_res_blocks() -> usize {
    2
}
fn default_norm_groups() -> usize {
    32
}
fn default_beta() -> f64 {
    0.25
}
fn default_phi_count() -> usize {
    4
}
fn default_phi_ratio() -> f64 {
    0.5
}
fn default_cross_heads() -> usize {
    8
}
fn default_cross_max_resolution() -> usize {
    32
}

/// Channels of the encoder's stages, first to last (the decoder's, last to first): at least
/// one stage, so the latent's width always exists.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "Vec<usize>", into = "Vec<usize>")]
pub struct StageChannels(Vec<usize>);

impl StageChannels {
    /// The last encoder stage's width: the latent's, where the mid blocks work.
    pub fn top(&self) -> usize {
        self.0[self.0.len() - 1]
    }
}

impl TryFrom<Vec<usize>> for StageChannels {
    type Error = &'static str;

    fn try_from(channels: Vec<usize>) -> Result<Self, &'static str> {
        if channels.is_empty() {
            return Err("must list at least one stage");
        }
        Ok(StageChannels(channels))
    }
}

impl From<StageChannels> for Vec<usize> {
    fn from(channels: StageChannels) -> Self {
        channels.0
    }
}

impl std::ops::Deref for StageChannels {
    type Target = [usize];
    fn deref(&self) -> &[usize] {
        &self.0
    }
}

/// Side lengths `p₁ < … < p_K` of a codebook's scales, small to large: scale `k` holds
/// `pₖ²` codes, a frame `N = Σ pₖ²`, laid out scale by scale.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Scales(pub Vec<usize>);

impl Scales {
    /// Codes per frame, `N = Σ pₖ²`.
    pub fn tokens(&self) -> usize {
        self.offset(self.0.len())
    }

    /// Where scale `k`'s codes start within a frame, `Σ_{j<k} pⱼ²`.
    pub fn offset(&self, k: usize) -> usize {
        self.0[..k].iter().map(|p| p * p).sum()
    }

    /// Scale `k`'s codes within a frame.
    pub fn range(&self, k: usize) -> std::ops::Range<usize> {
        self.offset(k)..self.offset(k + 1)
    }
}

impl std::ops::Deref for Scales {
    type Target = [usize];
    fn deref(&self) -> &[usize] {
        &self.0
    }
}

impl TokenizerConfig {
    /// Side length of the latent grid: `image_size / 2^(stages − 1)`.
    pub fn latent_size(&self) -> usize {
        self.image_size >> (self.channels.len() - 1)
    }
    /// Codes per context frame, Σ pn².
    pub fn context_tokens(&self) -> usize {
        self.context_scales.tokens()
    }
    /// Codes per future frame, Σ pn².
    pub fn future_tokens(&self) -> usize {
        self.future_scales.tokens()
    }

    /// Side length after encoder stage `i` (every stage but the last halves it).
    pub fn encoder_stage_resolution(&self, i: usize) -> usize {
        self.image_size >> (i + 1).min(self.channels.len() - 1)
    }

    /// Side length after decoder stage `i`, counted from the latent up (every stage but the
    /// last doubles it).
    pub fn decoder_stage_resolution(&self, i: usize) -> usize {
        self.latent_size() << (i + 1).min(self.channels.len() - 1)
    }

    /// Widths of the future branch's cross-attention blocks: each encoder stage ending at a
    /// resolution ≤ `cross_attn_max_resolution`, both mid blocks, each such decoder stage.
    pub fn cross_attn_widths(&self) -> Vec<usize> {
        let n = self.channels.len();
        let max = self.cross_attn_max_resolution;
        let top = Some(self.channels.top()).into_iter();
        let encoder = (0..n).filter(|&i| self.encoder_stage_resolution(i) <= max).map(|i| self.channels[i]);
        let decoder = (0..n).filter(|&i| self.decoder_stage_resolution(i) <= max).map(|i| self.channels[n - 1 - i]);
        encoder.chain(top.clone()).chain(top).chain(decoder).collect()
    }

    pub(crate) fn check(&self, c: &mut Check) {
        let stages = self.channels.len() as u32;
        c.require(
            self.image_size > 0 && self.image_size.is_multiple_of(2usize.pow(stages - 1)),
            "image_size",
            format!("{} is not divisible by 2^{} (one halving per stage after the first)", self.image_size, stages - 1),
        );
        for (i, ch) in self.channels.iter().enumerate() {
            c.require(
                self.norm_groups > 0 && ch % self.norm_groups == 0,
                &format!("channels[{i}]"),
                format!("{ch} is not divisible by norm_groups {}", self.norm_groups),
            );
        }
        c.require(self.embed_dim >= 1, "embed_dim", "must be >= 1");
        c.require(self.codebook_size >= 2, "codebook_size", "must be >= 2");
        let latent = self.latent_size();
        check_scales(c, "context_scales", &self.context_scales, latent);
        check_scales(c, "future_scales", &self.future_scales, latent);
        c.require(
            self.context_scales.last() == Some(&latent),
            "context_scales",
            format!("the last context scale must equal the latent size {latent}, found {:?}", self.context_scales.last()),
        );
        c.require(
            self.future_scales.first().is_none_or(|&pn| pn == 1),
            "future_scales",
            "must start at 1: a future frame's start token, which carries its action, predicts the first scale's single code",
        );
        c.require(self.phi_count >= 1, "phi_count", "must be >= 1");
        c.require((0.0..=1.0).contains(&self.phi_ratio), "phi_ratio", "must be in [0, 1]");
        c.require(
            self.cross_attn_max_resolution >= latent,
            "cross_attn_max_resolution",
            format!("{} is below the latent size {latent}, where the mid blocks cross-attend", self.cross_attn_max_resolution),
        );
        for ch in self.cross_attn_widths() {
            c.require(
                self.cross_attn_heads >= 1 && ch % self.cross_attn_heads == 0,
                "cross_attn_heads",
                format!("{} does not divide {ch}, the width of a stage that cross-attends", self.cross_attn_heads),
            );
        }
    }
}

fn check_scales(c: &mut Check, key: &str, scales: &[usize], latent: usize) {
    c.require(!scales.is_empty(), key, "must list at least one scale");
    for (i, &pn) in scales.iter().enumerate() {
        c.require(pn >= 1 && pn <= latent, &format!("{key}[{i}]"), format!("scale {pn} is larger than the latent {latent}×{latent}"));
        if i > 0 {
            c.require(pn > scales[i - 1], &format!("{key}[{i}]"), "scales must increase strictly");
        }
    }
}
