"""VAR-style multi-scale residual quantisation (paper §3.2; VAR's `VectorQuantizer2`), as
`ops/src/quant.rs`. Encoding a latent `f` walks the scales from small to large:

```text
f_rest = f, f_hat = 0
for (si, pn) in scales:                    # from small to large
    z      = area(f_rest → pn×pn)          # identity at the latent size
    idx    = nearest code of z
    h      = Phi_k(bicubic(e[idx] → H×W))  # k by the nearest tick of si/(SN−1)
    f_hat += h;  f_rest −= h
```

with `Phi(h) = (1 − r)·h + r·conv3x3(h)` and `phi_count` shared Phi.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .ops import area_resize, bicubic_resize, nearest_code, phi_index


@dataclass
class Quantized:
    """What `MultiScaleQuantizer.forward` returns."""

    f_st: Tensor
    """Straight-through output `f + sg(f_hat − f)`: the value of `f_hat`, the gradient of `f`
    (what the tokenizer's decoders take in `forward`; its floats differ from `f_hat`'s in the
    last bits, as the Rust code's do)."""
    f_hat: Tensor
    """The reconstruction `f_hat`, `[batch, C, H, H]`."""
    vq_loss: Tensor
    """Mean over scales of `β·mse(sg(f_hat), f) + mse(f_hat, sg(f))`."""
    indices: list[Tensor]
    """Code indices per scale, each `[batch, pn·pn]` (int64), row-major."""


class MultiScaleQuantizer(nn.Module):
    """A codebook (`embedding.weight: [V, C]`) plus the shared Phi convolutions (`quant_resi`)."""

    def __init__(self, embed_dim: int, codebook_size: int, scales: list[int], beta: float = 0.25,
                 phi_count: int = 4, phi_ratio: float = 0.5):
        super().__init__()
        self.embedding = nn.Embedding(codebook_size, embed_dim)
        self.quant_resi = nn.ModuleList(nn.Conv2d(embed_dim, embed_dim, 3, padding=1) for _ in range(phi_count))
        self.scales = list(scales)
        self.beta = beta
        self.phi_ratio = phi_ratio

    @property
    def codebook_size(self) -> int:
        return self.embedding.num_embeddings

    def phi(self, h: Tensor, si: int) -> Tensor:
        """`Phi_k(h)` with `k = phi_index(si, SN, K)`."""
        k = phi_index(si, len(self.scales), len(self.quant_resi))
        r = self.phi_ratio
        return h * (1.0 - r) + self.quant_resi[k](h) * r

    def scale_residual(self, idx_bl: Tensor, si: int, latent: int) -> Tensor:
        """`h` of scale `si`: codes looked up, bicubic-upsampled to the latent, refined by Phi.

        Shapes: `idx_bl: [batch, pn·pn]` → `[batch, C, latent, latent]`
        """
        pn = self.scales[si]
        b = idx_bl.shape[0]
        c = self.embedding.embedding_dim
        h = self.embedding(idx_bl)  # [b, pn·pn, C]
        h = h.transpose(1, 2).reshape(b, c, pn, pn)
        return self.phi(bicubic_resize(h, latent), si)

    def forward(self, f_bchw: Tensor) -> Quantized:
        """Quantises `f` over all scales.

        Shapes: `f_bchw: [batch, C, H, H]`, `H` ≥ every scale.
        """
        b, c, h, w = f_bchw.shape
        assert h == w, f"the quantiser needs a square latent, got {h=} × {w=}"
        sn = len(self.scales)
        f_no_grad = f_bchw.detach()
        f_rest = f_no_grad.clone()
        f_hat = torch.zeros_like(f_bchw)
        vq_loss = f_bchw.new_zeros(1)
        indices = []
        for si, pn in enumerate(self.scales):  # from small to large
            z = area_resize(f_rest, pn)  # [b, C, pn, pn]
            z_nc = z.permute(0, 2, 3, 1).reshape(b * pn * pn, c)
            idx_bl = nearest_code(z_nc, self.embedding.weight.detach()).reshape(b, pn * pn)
            h_bchw = self.scale_residual(idx_bl, si, h)
            f_hat = f_hat + h_bchw
            f_rest = f_rest - h_bchw.detach()
            commit = (f_hat.detach() - f_bchw).square().mean() * self.beta
            codebook = (f_hat - f_no_grad).square().mean()
            vq_loss = vq_loss + commit + codebook
            indices.append(idx_bl)
        vq_loss = vq_loss / sn
        f_st = f_hat.detach() - f_no_grad + f_bchw
        return Quantized(f_st=f_st, f_hat=f_hat, vq_loss=vq_loss, indices=indices)

    def f_hat_from_indices(self, indices: list[Tensor], latent: int) -> Tensor:
        """`f_hat` rebuilt from the codes of the first `len(indices)` scales.

        Shapes: each `indices[si]: [batch, pn·pn]` → `[batch, C, latent, latent]`
        """
        f_hat = None
        for si, idx in enumerate(indices):
            h = self.scale_residual(idx, si, latent)
            f_hat = h if f_hat is None else f_hat + h
        assert f_hat is not None, "at least one scale"
        return f_hat

    def teacher_forcing_inputs(self, indices: list[Tensor], latent: int) -> list[Tensor]:
        """Inputs of scales 2..K (VAR's `idxBl_to_var_input`): after adding the residuals of
        the scales before `si`, the running `f_hat` area-resized to scale `si`.

        Shapes: each `indices[si]: [batch, pn·pn]` → K − 1 tensors `[batch, pn_si², C]`, si = 1..K−1
        """
        inputs, f_hat = [], None
        for si in range(len(self.scales) - 1):
            h = self.scale_residual(indices[si], si, latent)
            f_hat = h if f_hat is None else f_hat + h
            inputs.append(self.scale_input(f_hat, si + 1))
        return inputs

    def scale_input(self, f_hat: Tensor, si: int) -> Tensor:
        """The input of scale `si` given the running `f_hat` of the scales before it.

        Shapes: `f_hat: [batch, C, latent, latent]` → `[batch, pn_si², C]`
        """
        pn = self.scales[si]
        b, c = f_hat.shape[:2]
        return area_resize(f_hat, pn).reshape(b, c, pn * pn).transpose(1, 2)

    def add_scale(self, f_hat: Tensor, idx_bl: Tensor, si: int) -> Tensor:
        """The running `f_hat` with scale `si`'s codes added (a rollout, one scale at a time)."""
        return f_hat + self.scale_residual(idx_bl, si, f_hat.shape[2])
