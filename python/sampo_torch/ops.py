"""The tensor operators SAMPO's models are built from (`ops/src/*.rs` in the Rust workspace),
written as the Rust code composes them on LibTorch: the same torch kernels in the same order,
so that on the CPU in f32 the codes a frame is given, and the greedy rollout's picks, are the
Rust implementation's exactly, not merely close.

That is why some of these are spelt out where torch has a one-liner: `group_norm` is burn's
two-pass formula (torch's fused kernel rounds differently), `silu` is `x·sigmoid(x)`, the
resizes are burn's separable matrix products with weights computed as the Rust code computes
them, and `Linear` keeps burn's `[in, out]` memory layout behind PyTorch's `[out, in]` shape.
"""
from __future__ import annotations

import functools
import math
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

# ---------------------------------------------------------------------------------------------
# Layers whose arithmetic follows burn's


class Linear(nn.Linear):
    """`nn.Linear` (weight `[out, in]`, as the checkpoint stores it) whose weight lies in memory
    as burn's does, a contiguous `[in, out]` buffer seen transposed. `load_state_dict` copies
    into that layout, so the matrix products get the operands burn hands torch and round as
    they do (for products of a few rows, such as a rollout's first scale at batch 1 to 3, the
    BLAS kernel torch picks rounds differently for the two layouts). Such a weight is a
    non-contiguous view: save with `safetensors.torch.save_model`, not `save_file`.

    `separate_bias` adds the bias in a pass of its own, as burn's own `Linear` does (the
    tokenizer's attention); without it the bias rides in torch's `linear`, as in
    `ops/src/linear.rs` (the transformer).
    """

    def __init__(self, d_in: int, d_out: int, bias: bool = True, separate_bias: bool = False):
        super().__init__(d_in, d_out, bias=bias)
        self.weight = nn.Parameter(torch.empty(d_in, d_out).t())
        self.reset_parameters()
        self.separate_bias = separate_bias

    def forward(self, x: Tensor) -> Tensor:
        if self.separate_bias:
            y = torch.matmul(x, self.weight.t())
            return y if self.bias is None else y + self.bias
        return F.linear(x, self.weight, self.bias)


class GroupNorm(nn.GroupNorm):
    """GroupNorm as burn computes it: mean, then the mean of squared deviations, then
    `(x − mean) / sqrt(var + eps)`, then the affine (eps 1e-6 throughout the tokenizer)."""

    def forward(self, x: Tensor) -> Tensor:
        b, c = x.shape[:2]
        h = x.reshape(b, self.num_groups, -1)
        h = h - h.mean(dim=2, keepdim=True)
        var = (h * h).mean(dim=2, keepdim=True)
        h = (h / (var + self.eps).sqrt()).reshape(x.shape)
        affine = (1, c) + (1,) * (x.dim() - 2)
        return h * self.weight.reshape(affine) + self.bias.reshape(affine)


def layer_norm(ln: nn.LayerNorm, x: Tensor) -> Tensor:
    """Torch's fused layer norm, as `ops/src/norm.rs` calls it (burn's default eps, 1e-5)."""
    return F.layer_norm(x, ln.normalized_shape, ln.weight, ln.bias, ln.eps)


def silu(x: Tensor) -> Tensor:
    """burn's SiLU, `x · sigmoid(x)` (not torch's fused `silu`, which rounds differently)."""
    return x * torch.sigmoid(x)


# ---------------------------------------------------------------------------------------------
# Attention


def split_heads(x: Tensor, heads: int) -> Tensor:
    """`[batch, len, heads·d]` → `[batch, heads, len, d]` (a view)."""
    b, l, w = x.shape
    return x.reshape(b, l, heads, w // heads).transpose(1, 2)


def merge_heads(x: Tensor) -> Tensor:
    """`[batch, heads, len, d]` → `[batch, len, heads·d]`."""
    b, h, l, d = x.shape
    return x.transpose(1, 2).reshape(b, l, h * d)


def attention(q: Tensor, k: Tensor, v: Tensor, blocked: Optional[Tensor] = None) -> Tensor:
    """`softmax(q·kᵀ/√d + mask)·v` per head by torch's fused kernel, as `ops/src/attention.rs`.

    Shapes: `q: [batch, heads, len_q, d]`, `k, v: [batch, heads, len_k, d]`,
    `blocked: [1 or batch, len_q, len_k]` (`True` = may not attend) → `[batch, heads, len_q, d]`
    """
    allowed = None if blocked is None else (~blocked).unsqueeze(1)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)


# ---------------------------------------------------------------------------------------------
# The block-causal mask (ops/src/mask.rs)


def token_levels(prefix: int, scales: Sequence[int], future_frames: int) -> list[int]:
    """Levels of a training sequence: `prefix` context/prompt tokens at −1, then the tokens of
    future frame `t` at scale `s` at `t·K + s`. A query attends to a key iff its level is ≥ the
    key's: bidirectional inside a scale, causal across scales and frames. For one context token
    and one frame of scales `[1, 2]`, levels `[-1, 0, 1, 1, 1, 1]`, blocked (`X`):

    ```text
           k: ctx s0 s1 s1 s1 s1
    q ctx     .   X  X  X  X  X
    q s0      .   .  X  X  X  X
    q s1      .   .  .  .  .  .   (×4 rows)
    ```
    """
    k = len(scales)
    levels = [-1] * prefix
    for t in range(future_frames):
        for s, pn in enumerate(scales):
            levels.extend([t * k + s] * (pn * pn))
    return levels


def block_causal_blocked(levels: Sequence[int], device=None) -> Tensor:
    """`[L, L]`, `True` where query `i` may not attend to key `j` (`level[i] < level[j]`)."""
    lv = torch.tensor(levels, dtype=torch.int64, device=device)
    return lv[:, None] < lv[None, :]


# ---------------------------------------------------------------------------------------------
# Resizes (ops/src/resize.rs): F.interpolate's `area` and `bicubic` (A = −0.75,
# align_corners=False), as two small matrix products whose weights are built as the Rust code
# builds them (f32 shares, f64 taps rounded to f32 and summed in f32 at clamped borders).


@functools.lru_cache(maxsize=None)
def area_weights(n_in: int, n_out: int) -> np.ndarray:
    """`[out, in]` weights of adaptive average pooling: output `i` averages inputs
    `floor(i·in/out) .. ceil((i+1)·in/out)`."""
    w = np.zeros((n_out, n_in), dtype=np.float32)
    for i in range(n_out):
        start = (i * n_in) // n_out
        end = -((-(i + 1) * n_in) // n_out)
        w[i, start:end] = np.float32(1.0) / np.float32(end - start)
    return w


@functools.lru_cache(maxsize=None)
def bicubic_weights(n_in: int, n_out: int) -> np.ndarray:
    """`[out, in]` weights of bicubic interpolation (Keys, A = −0.75), `align_corners=False`:
    the source coordinate is not clamped, only the taps."""
    a = -0.75

    def near(x: float) -> float:
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0

    def far(x: float) -> float:
        return ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a

    scale = n_in / n_out
    w = np.zeros((n_out, n_in), dtype=np.float32)
    for i in range(n_out):
        src = (i + 0.5) * scale - 0.5
        base = math.floor(src)
        t = src - base
        for k, tap in enumerate((far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t))):
            j = min(max(base - 1 + k, 0), n_in - 1)
            w[i, j] = np.float32(w[i, j] + np.float32(tap))
    return w


def _resize_separable(x: Tensor, w_h: np.ndarray, w_w: np.ndarray) -> Tensor:
    """Applies `[out_h, h]` and `[out_w, w]` weights to the last two axes.

    Shapes: `x: [b, c, h, w]` → `[b, c, out_h, out_w]`
    """
    b, c, h, w = x.shape
    out_h, out_w = w_h.shape[0], w_w.shape[0]
    w_h = torch.from_numpy(w_h).to(device=x.device, dtype=x.dtype)
    w_w = torch.from_numpy(w_w).to(device=x.device, dtype=x.dtype)
    x = x.reshape(b * c * h, w).matmul(w_w.t())  # [b·c·h, out_w]
    x = x.reshape(b, c, h, out_w).transpose(2, 3).reshape(b * c * out_w, h)
    x = x.matmul(w_h.t())  # [b·c·out_w, out_h]
    return x.reshape(b, c, out_w, out_h).transpose(2, 3)


def area_resize(x: Tensor, size: int) -> Tensor:
    """Area resize (adaptive average pooling) to `size × size`; identity when sizes match."""
    h, w = x.shape[-2:]
    if h == size and w == size:
        return x
    return _resize_separable(x, area_weights(h, size), area_weights(w, size))


def bicubic_resize(x: Tensor, size: int) -> Tensor:
    """Bicubic resize to `size × size`; identity when sizes match."""
    h, w = x.shape[-2:]
    if h == size and w == size:
        return x
    return _resize_separable(x, bicubic_weights(h, size), bicubic_weights(w, size))


# ---------------------------------------------------------------------------------------------
# Fixed sine-cosine positions


def sincos_2d(h: int, w: int, channels: int, device=None) -> Tensor:
    """MAE's 2-D sine-cosine position of every cell of an `h × w` grid, `[h·w, channels]` f32:
    the first half of the channels encode the row, the second the column, each as sines then
    cosines at wavelengths `10000^(i/quarter)`; channels past a multiple of 4 stay zero.
    Computed in f64 with the Rust code's torch ops and rounded once to f32."""
    cells, quarter = h * w, channels // 4
    if quarter == 0:
        return torch.zeros(cells, channels, device=device)
    index = torch.arange(cells, device=device)
    row, col = index // w, index % w
    exponent = torch.arange(quarter, device=device).float().double() / quarter
    wavelength = torch.full((quarter,), 10000.0, device=device).double().pow(exponent).reshape(1, quarter)
    parts = []
    for coord in (row, col):
        angle = coord.float().double().reshape(cells, 1) / wavelength  # [cells, quarter]
        parts += [angle.sin().float(), angle.cos().float()]
    if channels > 4 * quarter:
        parts.append(torch.zeros(cells, channels - 4 * quarter, device=device))
    return torch.cat(parts, 1)


def sincos_time_embedding(frames: Sequence[int], width: int, device=None) -> Tensor:
    """Fixed 1-D sine-cosine embedding of frame indices, `[len(frames), width]` f32: sines in
    the first half, cosines in the second, at frequencies `1/10000^(i/half)`. Evaluated on the
    host in f64 (Python's `math`, the C library's, as Rust's `f64::sin`) and rounded to f32."""
    half = width // 2
    data = np.zeros((len(frames), width), dtype=np.float32)
    for r, t in enumerate(frames):
        for i in range(half):
            freq = 1.0 / 10000.0 ** (i / half)
            data[r, i] = math.sin(t * freq)
            data[r, half + i] = math.cos(t * freq)
    return torch.from_numpy(data).to(device)


# ---------------------------------------------------------------------------------------------
# The quantiser's helpers (ops/src/quant.rs)


def linspace(start: float, stop: float, num: int) -> list[float]:
    """numpy's `linspace` to the bit: `i·step + start`, the last value set to `stop`."""
    if num == 1:
        return [start]
    step = (stop - start) / (num - 1)
    ticks = [i * step + start for i in range(num)]
    ticks[-1] = stop
    return ticks


def phi_ticks(k: int) -> list[float]:
    """VAR's Phi ticks: `linspace(1/3/K, 1 − 1/3/K, K)` for K = 4, else `linspace(1/2/K, …)`."""
    start = 1.0 / 3.0 / k if k == 4 else 1.0 / 2.0 / k
    return linspace(start, 1.0 - start, k)


def phi_index(si: int, sn: int, k: int) -> int:
    """Which of `k` shared Phi refines scale `si` of `sn`: the first tick nearest to
    `si/(sn − 1)` in f64 (VAR's `PhiPartiallyShared`; the ticks' last bits break exact ties,
    e.g. 10 scales give `[0,0,1,1,1,2,2,3,3,3]`)."""
    at = si / (sn - 1) if sn > 1 else 0.0
    ticks = phi_ticks(k)
    return min(range(k), key=lambda i: abs(ticks[i] - at))


def nearest_code(z_nc: Tensor, codebook_vc: Tensor) -> Tensor:
    """Index of the nearest codebook row for each row of `z` by `‖z‖² + ‖e‖² − 2·z·eᵀ`, ties to
    the lowest index (torch's argmin), in the Rust code's order of operations.

    Shapes: `z_nc: [n, C]`, `codebook_vc: [V, C]` → `[n]`
    """
    z_sq = (z_nc * z_nc).sum(dim=1, keepdim=True)  # [n, 1]
    e_sq = (codebook_vc * codebook_vc).sum(dim=1, keepdim=True).reshape(1, -1)  # [1, V]
    dist_nv = z_sq + e_sq - z_nc.matmul(codebook_vc.t()) * 2.0
    return dist_nv.argmin(dim=1)
