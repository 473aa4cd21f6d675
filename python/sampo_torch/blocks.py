"""The tokenizer's building blocks, VQGAN's (`model/src/tokenizer/blocks.rs`): residual
blocks, self- and cross-attention (with the fixed 2-D sine-cosine position cross-attention
adds), down- and upsampling. Attribute names are the checkpoint's tensor names.
"""
from __future__ import annotations

from typing import Optional

from torch import Tensor, nn

from .ops import GroupNorm, Linear, attention, layer_norm, merge_heads, silu, sincos_2d, split_heads


def conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    """A 3×3 convolution padded by one on every side (so the stride-2 downsample pads
    symmetrically, where VQGAN pads right and bottom only)."""
    return nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1)


def group_norm(groups: int, channels: int) -> GroupNorm:
    return GroupNorm(groups, channels, eps=1e-6)


class ResBlock(nn.Module):
    """VQGAN residual block: GN → SiLU → conv → GN → SiLU → conv, plus a 1×1 skip on a width change."""

    def __init__(self, c_in: int, c_out: int, groups: int):
        super().__init__()
        self.norm1 = group_norm(groups, c_in)
        self.conv1 = conv3x3(c_in, c_out)
        self.norm2 = group_norm(groups, c_out)
        self.conv2 = conv3x3(c_out, c_out)
        self.nin_shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else None

    def forward(self, x: Tensor) -> Tensor:
        """Shapes: `[batch, c_in, h, w]` → `[batch, c_out, h, w]`"""
        h = self.conv1(silu(self.norm1(x)))
        h = self.conv2(silu(self.norm2(h)))
        skip = x if self.nin_shortcut is None else self.nin_shortcut(x)
        return skip + h


def tile(pos: Tensor, times: int) -> Tensor:
    """`pos: [len, C]` repeated `times` along the token axis, with a batch axis: `[1, times·len, C]`."""
    n, c = pos.shape
    return pos.reshape(1, 1, n, c).expand(1, times, n, c).reshape(1, times * n, c)


class AttnBlock(nn.Module):
    """VQGAN's self-attention (`cross=False`), or the future branch's cross-attention to the
    context features at the same resolution (`cross=True`, with `norm_ctx`). Cross-attention
    adds a fixed 2-D sine-cosine position to queries and keys, so a future position finds the
    same place in every context frame, whatever the number of context frames."""

    def __init__(self, channels: int, heads: int, groups: int, cross: bool):
        super().__init__()
        self.norm = group_norm(groups, channels)
        self.norm_ctx = nn.LayerNorm(channels) if cross else None
        # burn's own Linear here (bias added in a pass of its own), not ops/src/linear.rs.
        self.q = Linear(channels, channels, separate_bias=True)
        self.k = Linear(channels, channels, separate_bias=True)
        self.v = Linear(channels, channels, separate_bias=True)
        self.proj_out = Linear(channels, channels, separate_bias=True)
        self.heads = heads

    def forward(self, x: Tensor, memory: Optional[Tensor] = None) -> Tensor:
        """`x` holds `g` frames per memory row (the future frames of one clip): their queries
        are stacked along the token axis, the same attention as one query set per frame.

        Shapes: `x: [batch·g, C, h, w]`, `memory: [batch, Tc·h·w, C]` → `[batch·g, C, h, w]`
        """
        n, c, h, w = x.shape
        tokens = self.norm(x).reshape(n, c, h * w).transpose(1, 2)  # [n, hw, C]
        if self.norm_ctx is None:
            if memory is not None:
                raise ValueError("a self-attention block takes no context features")
            q_in = k_in = v_in = tokens
        else:
            if memory is None:
                raise ValueError("the future branch needs context features")
            b, m, _ = memory.shape
            g, tc = n // b, m // (h * w)
            pos = sincos_2d(h, w, c, device=x.device).to(x.dtype)  # [hw, C]
            q_in = tokens.reshape(b, g * h * w, c) + tile(pos, g)
            context = layer_norm(self.norm_ctx, memory)
            k_in, v_in = context + tile(pos, tc), context
        q = split_heads(self.q(q_in), self.heads)
        k = split_heads(self.k(k_in), self.heads)
        v = split_heads(self.v(v_in), self.heads)
        out = self.proj_out(merge_heads(attention(q, k, v)))  # [b, g·hw, C]
        return x + out.reshape(n, h * w, c).transpose(1, 2).reshape(n, c, h, w)


class Downsample(nn.Module):
    """A stride-2 3×3 convolution, padded symmetrically."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = conv3x3(channels, channels, stride=2)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class Upsample(nn.Module):
    """Nearest 2× upsampling, then a 3×3 convolution."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = conv3x3(channels, channels)

    def forward(self, x: Tensor) -> Tensor:
        """Shapes: `[batch, C, h, w]` → `[batch, C, 2h, 2w]`"""
        b, c, h, w = x.shape
        x = x.reshape(b, c, h, 1, w, 1).expand(b, c, h, 2, w, 2).reshape(b, c, 2 * h, 2 * w)
        return self.conv(x)
