"""The asymmetric multi-scale tokenizer (paper §3.2 eq. 3, table A; `model/src/tokenizer/`):
two VQGAN-style CNN branches with separate parameters and codebooks. The context branch
quantises observed frames over all scales; the future branch quantises future frames over a
sparse set of coarse scales and cross-attends to the context at every resolution up to
`cross_attn_max_resolution`: its encoder, after each down stage, to the context encoder's
features there; its decoder, after the mid block and each up stage, to the context decoder's
(which runs on the context `f_hat`). So the few future codes carry what moved, and the
background's detail comes from the context.

```text
context:  frames ─ enc ─┬─ stage 0 ─┬─ … ─┬─ mid ─ f_hat ─ dec ─ mid ─┬─ up 0 ─┬─ … ─ frames
                        ▼ (≤ max)   ▼     ▼                           ▼        ▼ (≤ max)
future:   frames ─ enc ─ ✕ ─────── ✕ ─── ✕ ─ codes ─ dec ─ mid ─ ✕ ─ up 0 ─ ✕ ─ … ─ frames
```
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Optional

import torch
from torch import Tensor, nn

from .blocks import AttnBlock, Downsample, ResBlock, Upsample, conv3x3, group_norm
from .config import TokenizerConfig
from .ops import silu
from .quant import MultiScaleQuantizer


class _Meeting:
    """Context features handed from one branch to the other along a forward pass: the context
    branch records its feature maps at each meeting point (`taps`), the future branch takes
    the matching memory, in the same order."""

    def __init__(self, max_resolution: int, memory: Optional[list[Tensor]]):
        self.max_resolution = max_resolution
        self.memory: Optional[Iterator[Tensor]] = None if memory is None else iter(memory)
        self.taps: list[Tensor] = []

    def meet(self, h: Tensor, block: Optional[AttnBlock]) -> Tensor:
        if h.shape[2] > self.max_resolution:
            return h
        if block is not None and self.memory is not None:
            return block(h, next(self.memory))
        self.taps.append(h)
        return h

    def mid_memory(self) -> Optional[Tensor]:
        return None if self.memory is None else next(self.memory)


def _cross_block(cfg: TokenizerConfig, attends: bool, res: int, channels: int) -> Optional[AttnBlock]:
    """The cross-attention block of a stage ending at `res` (the future branch's, up to the maximum)."""
    if attends and res <= cfg.cross_attn_max_resolution:
        return AttnBlock(channels, cfg.cross_attn_heads, cfg.norm_groups, cross=True)
    return None


class Mid(nn.Module):
    """The latent-resolution middle: ResBlock, self-attention, [cross-attention], ResBlock."""

    def __init__(self, cfg: TokenizerConfig, cross: bool):
        super().__init__()
        c, g = cfg.channels[-1], cfg.norm_groups
        self.block_1 = ResBlock(c, c, g)
        self.attn_1 = AttnBlock(c, 1, g, cross=False)
        self.cross_attn = AttnBlock(c, cfg.cross_attn_heads, g, cross=True) if cross else None
        self.block_2 = ResBlock(c, c, g)

    def forward(self, x: Tensor, context: Optional[Tensor]) -> Tensor:
        x = self.attn_1(self.block_1(x))
        if self.cross_attn is not None:
            x = self.cross_attn(x, context)
        return self.block_2(x)


class EncoderStage(nn.Module):
    """Residual blocks, then a halving unless it is the last stage, then (future branch, at a
    resolution ≤ the maximum) cross-attention to the context."""

    def __init__(self, block: list[ResBlock], downsample: Optional[Downsample], cross_attn: Optional[AttnBlock]):
        super().__init__()
        self.block = nn.ModuleList(block)
        self.downsample = downsample
        self.cross_attn = cross_attn


class DecoderStage(nn.Module):
    """Residual blocks, then a doubling unless it is the last stage, then (future branch, at a
    resolution ≤ the maximum) cross-attention to the context decoder."""

    def __init__(self, block: list[ResBlock], upsample: Optional[Upsample], cross_attn: Optional[AttnBlock]):
        super().__init__()
        self.block = nn.ModuleList(block)
        self.upsample = upsample
        self.cross_attn = cross_attn


class Encoder(nn.Module):
    """Image → latent `[batch, embed_dim, latent, latent]`."""

    def __init__(self, cfg: TokenizerConfig, attends: bool):
        super().__init__()
        g, n = cfg.norm_groups, len(cfg.channels)
        stages, c_prev = [], cfg.channels[0]
        for i, c in enumerate(cfg.channels):
            block = [ResBlock(c_prev if j == 0 else c, c, g) for j in range(cfg.res_blocks)]
            c_prev = c
            down = Downsample(c) if i + 1 < n else None
            stages.append(EncoderStage(block, down, _cross_block(cfg, attends, cfg.encoder_stage_resolution(i), c)))
        top = cfg.channels[-1]
        self.conv_in = conv3x3(3, cfg.channels[0])
        self.down = nn.ModuleList(stages)
        self.mid = Mid(cfg, attends)
        self.norm_out = group_norm(g, top)
        self.conv_out = conv3x3(top, cfg.embed_dim)
        self.quant_conv = nn.Conv2d(cfg.embed_dim, cfg.embed_dim, 1)
        self.max_resolution = cfg.cross_attn_max_resolution

    def forward(self, x: Tensor, memory: Optional[list[Tensor]] = None) -> tuple[Tensor, list[Tensor]]:
        """Returns the latent and, for the context branch, its features at every meeting point
        (each stage ending at a resolution ≤ the maximum, then the mid block's output); the
        future branch attends to `memory`, the context encoder's, in the same order.

        Shapes: `x: [batch·T, 3, H, W]`, `memory[i]: [batch, Tc·h_i·w_i, C_i]` →
        (`[batch·T, embed_dim, h, w]`, `taps[i]: [batch·T, C_i, h_i, w_i]`)
        """
        meeting = _Meeting(self.max_resolution, memory)
        h = self.conv_in(x)
        for stage in self.down:
            for block in stage.block:
                h = block(h)
            if stage.downsample is not None:
                h = stage.downsample(h)
            h = meeting.meet(h, stage.cross_attn)
        mid = self.mid(h, meeting.mid_memory())
        z = self.conv_out(silu(self.norm_out(mid)))
        taps = meeting.taps
        if memory is None:
            taps.append(mid)
        return self.quant_conv(z), taps


class Decoder(nn.Module):
    """Latent → image in `[-1, 1]` (not clamped)."""

    def __init__(self, cfg: TokenizerConfig, attends: bool):
        super().__init__()
        g, n, top = cfg.norm_groups, len(cfg.channels), cfg.channels[-1]
        stages, c_prev = [], top
        # Stages from the latent resolution up; VQGAN gives the decoder one extra block each.
        for i, c in enumerate(reversed(cfg.channels)):
            block = [ResBlock(c_prev if j == 0 else c, c, g) for j in range(cfg.res_blocks + 1)]
            c_prev = c
            up = Upsample(c) if i + 1 < n else None
            stages.append(DecoderStage(block, up, _cross_block(cfg, attends, cfg.decoder_stage_resolution(i), c)))
        self.post_quant_conv = nn.Conv2d(cfg.embed_dim, cfg.embed_dim, 1)
        self.conv_in = conv3x3(cfg.embed_dim, top)
        self.mid = Mid(cfg, attends)
        self.up = nn.ModuleList(stages)
        self.norm_out = group_norm(g, cfg.channels[0])
        self.conv_out = conv3x3(cfg.channels[0], 3)
        self.max_resolution = cfg.cross_attn_max_resolution

    def forward(self, z: Tensor, memory: Optional[list[Tensor]] = None) -> tuple[Tensor, list[Tensor]]:
        """Returns the frames and, for the context branch, its features at every meeting point
        (the mid block's output, then each up stage ending at a resolution ≤ the maximum).

        Shapes: `z: [batch·T, embed_dim, h, w]`, `memory[i]: [batch, Tc·h_i·w_i, C_i]` →
        (`[batch·T, 3, H, W]`, `taps[i]: [batch·T, C_i, h_i, w_i]`)
        """
        meeting = _Meeting(self.max_resolution, memory)
        z = z.to(self.conv_in.weight.dtype)
        h = self.conv_in(self.post_quant_conv(z))
        h = self.mid(h, meeting.mid_memory())
        if memory is None:
            meeting.taps.append(h)
        for stage in self.up:
            for block in stage.block:
                h = block(h)
            if stage.upsample is not None:
                h = stage.upsample(h)
            h = meeting.meet(h, stage.cross_attn)
        return self.conv_out(silu(self.norm_out(h))), meeting.taps


class Branch(nn.Module):
    """One branch: encoder, multi-scale quantiser, decoder."""

    def __init__(self, cfg: TokenizerConfig, scales: list[int], attends: bool):
        super().__init__()
        self.encoder = Encoder(cfg, attends)
        self.quantize = MultiScaleQuantizer(cfg.embed_dim, cfg.codebook_size, scales, beta=cfg.beta,
                                            phi_count=cfg.phi_count, phi_ratio=cfg.phi_ratio)
        self.decoder = Decoder(cfg, attends)


@dataclass
class TokenizerOutput:
    """What `AsymmetricTokenizer.forward` returns."""

    recon_context: Tensor
    """Reconstructed context frames, `[batch, Tc, 3, H, W]`."""
    recon_future: Tensor
    """Reconstructed future frames, `[batch, Tf, 3, H, W]`."""
    l1: Tensor
    """Mean |x − x̂| over every pixel of the clip."""
    vq_context: Tensor
    vq_future: Tensor
    context_indices: list[Tensor]
    """Context codes per scale, each `[batch·Tc, pn²]`."""
    future_indices: list[Tensor]
    """Future codes per scale, each `[batch·Tf, pn²]`."""


@dataclass
class ClipCodes:
    """What the transformer needs from a clip (`AsymmetricTokenizer.encode_clip`)."""

    context_f_hat: Tensor
    """Quantised context latents as token vectors, `[batch, Tc, latent², embed_dim]`."""
    future_indices: list[Tensor]
    """Future codes per scale, each `[batch·Tf, pn²]`."""
    teacher_forcing: Tensor
    """Teacher-forcing inputs of scales 2..K, `[batch, Tf, N − 1, embed_dim]`."""
    targets: Tensor
    """Every future frame's codes scale by scale, `[batch, Tf·N]`."""


DecoderMemory = list[Tensor]
"""The context decoder's features the future decoder attends to: one `[batch, Tc·h·w, C]`
sequence per meeting point (the mid block, then each up stage ≤ the maximum)."""


def _frames_to_batch(x: Tensor) -> Tensor:
    b, t, c, h, w = x.shape
    return x.reshape(b * t, c, h, w)


def _as_memory(taps: list[Tensor], batch: int) -> list[Tensor]:
    """Context feature maps of every frame of each clip as one attention memory per clip.

    Shapes: `taps[i]: [batch·Tc, C, h, w]` → `[batch, Tc·h·w, C]`
    """
    out = []
    for m in taps:
        bt, c, h, w = m.shape
        tc = bt // batch
        out.append(m.reshape(batch, tc, c, h * w).transpose(2, 3).reshape(batch, tc * h * w, c))
    return out


class AsymmetricTokenizer(nn.Module):
    """The asymmetric tokenizer: `context` (observed frames, all scales) and `future` (future
    frames, sparse scales, cross-attending to the context)."""

    def __init__(self, cfg: TokenizerConfig):
        super().__init__()
        self.config = cfg
        self.context = Branch(cfg, cfg.context_scales, attends=False)
        self.future = Branch(cfg, cfg.future_scales, attends=True)
        self.latent = cfg.latent_size

    def _as_weights(self, frames: Tensor) -> Tensor:
        """Frames in the encoders' precision."""
        return frames.to(self.context.encoder.conv_in.weight.dtype)

    def forward(self, frames: Tensor, context_frames: int, replace: Optional[list[Tensor]] = None) -> TokenizerOutput:
        """Encodes, quantises and decodes a clip whose first `context_frames` frames are
        observed. With `replace`, the future decoder decodes other codes where it holds one
        (`>= 0`; `-1` keeps the frame's own), its input passing the encoder the gradient as the
        straight-through estimator does; the returned codes and VQ losses stay the frame's own.

        Shapes: `frames: [batch, T, 3, H, W]` in `[-1, 1]`; `replace[si]: [batch·Tf, pn²]`
        """
        frames = self._as_weights(frames)
        b, t, c, h, w = frames.shape
        tf = t - context_frames
        ctx, fut = frames[:, :context_frames], frames[:, context_frames:]

        z_ctx, encoder_taps = self.context.encoder(_frames_to_batch(ctx))
        q_ctx = self.context.quantize(z_ctx)
        recon_ctx, decoder_taps = self.context.decoder(q_ctx.f_st)
        recon_ctx = recon_ctx.reshape(b, context_frames, c, h, w)

        z_fut, _ = self.future.encoder(_frames_to_batch(fut), _as_memory(encoder_taps, b))
        q_fut = self.future.quantize(z_fut)
        decoder_input = q_fut.f_st
        if replace is not None:
            codes = [torch.where(r >= 0, r, own) for own, r in zip(q_fut.indices, replace)]
            replaced = self.future.quantize.f_hat_from_indices(codes, self.latent).detach()
            decoder_input = q_fut.f_st + (replaced - q_fut.f_hat.detach())
        recon_fut, _ = self.future.decoder(decoder_input, _as_memory(decoder_taps, b))
        recon_fut = recon_fut.reshape(b, tf, c, h, w)

        abs_err = (recon_ctx - ctx).abs().sum() + (recon_fut - fut).abs().sum()
        return TokenizerOutput(
            recon_context=recon_ctx,
            recon_future=recon_fut,
            l1=abs_err / (b * t * c * h * w),
            vq_context=q_ctx.vq_loss,
            vq_future=q_fut.vq_loss,
            context_indices=q_ctx.indices,
            future_indices=q_fut.indices,
        )

    def _context_latent(self, ctx: Tensor) -> tuple[Tensor, list[Tensor]]:
        """The context `f_hat` `[batch·Tc, e, latent, latent]` and the context encoder's taps,
        without gradients."""
        z_ctx, taps = self.context.encoder(_frames_to_batch(self._as_weights(ctx)))
        f_hat = self.context.quantize(z_ctx).f_hat.detach()
        return f_hat, [t.detach() for t in taps]

    def _as_tokens(self, f_hat: Tensor, batch: int) -> Tensor:
        """`[batch·Tc, e, latent, latent]` → `[batch, Tc, latent², e]`."""
        bt, e = f_hat.shape[:2]
        return f_hat.reshape(batch, bt // batch, e, self.latent * self.latent).transpose(2, 3)

    def encode_clip(self, frames: Tensor, context_frames: int) -> ClipCodes:
        """Tokenizes a clip for the transformer: context `f_hat`, future codes, teacher-forcing
        inputs and targets.

        Shapes: `frames: [batch, T, 3, H, W]` in `[-1, 1]`
        """
        b, t = frames.shape[:2]
        tf = t - context_frames
        e = self.future.quantize.embedding.embedding_dim
        f_hat, encoder_taps = self._context_latent(frames[:, :context_frames])
        context_f_hat = self._as_tokens(f_hat, b)
        z_fut, _ = self.future.encoder(_frames_to_batch(self._as_weights(frames[:, context_frames:])), _as_memory(encoder_taps, b))
        future_indices = self.future.quantize(z_fut).indices
        tf_inputs = torch.cat(self.future.quantize.teacher_forcing_inputs(future_indices, self.latent), 1)
        n_tf = tf_inputs.shape[1]
        return ClipCodes(
            context_f_hat=context_f_hat,
            future_indices=future_indices,
            teacher_forcing=tf_inputs.reshape(b, tf, n_tf, e),
            targets=torch.cat(future_indices, 1).reshape(b, tf * (n_tf + 1)),
        )

    def encode_context(self, frames: Tensor) -> tuple[Tensor, DecoderMemory]:
        """Tokenizes observed frames as a rollout starts: their `f_hat` as tokens and the
        decoder memory future frames are decoded against.

        Shapes: `frames: [batch, Tc, 3, H, W]` → `[batch, Tc, latent², embed_dim]`
        """
        b = frames.shape[0]
        f_hat, _ = self._context_latent(frames)
        _, taps = self.context.decoder(f_hat)
        memory = [m.detach() for m in _as_memory(taps, b)]
        return self._as_tokens(f_hat, b), memory

    def context_f_hat(self, frames: Tensor) -> Tensor:
        """The context `f_hat` of observed frames alone (a motion prompt's image, say).

        Shapes: `frames: [batch, Tc, 3, H, W]` → `[batch, Tc, latent², embed_dim]`
        """
        return self._as_tokens(self._context_latent(frames)[0], frames.shape[0])

    def decode_future(self, indices: list[Tensor], memory: DecoderMemory) -> Tensor:
        """Decodes future codes into frames (f32).

        Shapes: `indices[si]: [batch·Tf, pn²]` → `[batch, Tf, 3, H, W]`
        """
        b, bt = memory[0].shape[0], indices[0].shape[0]
        f_hat = self.future.quantize.f_hat_from_indices(indices, self.latent)
        x, _ = self.future.decoder(f_hat, memory)
        c, h, w = x.shape[1:]
        return x.reshape(b, bt // b, c, h, w).float()
