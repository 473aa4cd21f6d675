"""SAMPO's 64 px tokenizer in PyTorch as a researcher would write it from the public code's
pieces, for the references of bench/gpu.sh (torch_rollout.py, torch_tokenizer_step.py).

The same network as sampo-model's AsymmetricTokenizer with configs/tokenizer/64px.toml: VQGAN
CNN [128, 256, 512] with GroupNorm(32) and a self-attention middle; two branches, each an
encoder, VAR's multi-scale residual quantiser (codebook 8192 x 64, four shared Phi) and a
decoder; the future branch's encoder and decoder cross-attend (8 heads, 2-D sine-cosine
positions) to the context branch's features at every resolution up to 32x32. Also the
LPIPS AlexNet the perceptual term runs (weights random unless loaded: the cost does not
depend on them).
"""

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

CH, GROUPS, EMBED, VOCAB, LATENT, IMAGE = [128, 256, 512], 32, 64, 8192, 16, 64
CTX_SCALES, FUT_SCALES = [1, 2, 3, 4, 5, 6, 8, 10, 13, 16], [1, 2, 3, 4, 5, 6]
CROSS_MAX, CROSS_HEADS = 32, 8


def gn(c):
    return nn.GroupNorm(GROUPS, c, eps=1e-6)


class Res(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.n1, self.c1, self.n2, self.c2 = gn(cin), nn.Conv2d(cin, cout, 3, padding=1), gn(cout), nn.Conv2d(cout, cout, 3, padding=1)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x):
        return self.skip(x) + self.c2(F.silu(self.n2(self.c1(F.silu(self.n1(x))))))


def sincos_2d(h, w, c):
    q = c // 4
    freq = 1.0 / 10000 ** (torch.arange(q, dtype=torch.float64) / q)
    rows = torch.arange(h * w) // w
    cols = torch.arange(h * w) % w
    parts = [f(coord[:, None] * freq[None]) for coord in (rows, cols) for f in (torch.sin, torch.cos)]
    return torch.cat(parts, 1).float()


class Attn(nn.Module):
    """VQGAN self-attention, or cross-attention to context memory with 2-D sin-cos positions."""

    def __init__(self, c, heads, cross):
        super().__init__()
        self.norm, self.heads, self.cross = gn(c), heads, cross
        self.norm_ctx = nn.LayerNorm(c) if cross else None
        self.q, self.k, self.v, self.out = (nn.Linear(c, c) for _ in range(4))

    def forward(self, x, memory=None):
        n, c, h, w = x.shape
        t = self.norm(x).flatten(2).transpose(1, 2)  # [n, hw, c]
        if self.cross:
            b = memory.shape[0]
            pos = sincos_2d(h, w, c).to(x)
            q_in = t.reshape(b, -1, c) + pos.repeat(n // b, 1)
            ctx = self.norm_ctx(memory)
            k_in, v_in = ctx + pos.repeat(memory.shape[1] // (h * w), 1), ctx
        else:
            q_in = k_in = v_in = t
        split = lambda z: z.view(z.shape[0], z.shape[1], self.heads, c // self.heads).transpose(1, 2)
        a = F.scaled_dot_product_attention(split(self.q(q_in)), split(self.k(k_in)), split(self.v(v_in)))
        a = self.out(a.transpose(1, 2).reshape(a.shape[0], -1, c))
        return x + a.reshape(n, h * w, c).transpose(1, 2).reshape(n, c, h, w)


class Mid(nn.Module):
    def __init__(self, c, cross):
        super().__init__()
        self.b1, self.attn, self.b2 = Res(c, c), Attn(c, 1, False), Res(c, c)
        self.cross = Attn(c, CROSS_HEADS, True) if cross else None

    def forward(self, x, memory=None):
        x = self.attn(self.b1(x))
        return self.b2(self.cross(x, memory) if self.cross is not None else x)


def as_memory(taps, b):
    """Feature maps `[b*T, C, h, w]` as one attention memory per clip, `[b, T*h*w, C]`."""
    return [m.reshape(b, -1, m.shape[1], m.shape[2] * m.shape[3]).transpose(2, 3).reshape(b, -1, m.shape[1]) for m in taps]


class Decoder(nn.Module):
    """Returns frames and, for the context decoder, its features where the future one attends
    (the middle's output, then each stage ending at 32x32 or less)."""

    def __init__(self, cross):
        super().__init__()
        self.post, self.conv_in, self.mid = nn.Conv2d(EMBED, EMBED, 1), nn.Conv2d(EMBED, CH[-1], 3, padding=1), Mid(CH[-1], cross)
        self.stages, c_prev = nn.ModuleList(), CH[-1]
        for i, c in enumerate(reversed(CH)):
            st = nn.Module()
            st.blocks = nn.ModuleList(Res(c_prev if j == 0 else c, c) for j in range(3))
            st.up = nn.Conv2d(c, c, 3, padding=1) if i + 1 < len(CH) else None
            res = LATENT << min(i + 1, len(CH) - 1)
            st.cross = Attn(c, CROSS_HEADS, True) if cross and res <= CROSS_MAX else None
            self.stages.append(st)
            c_prev = c
        self.norm_out, self.conv_out = gn(CH[0]), nn.Conv2d(CH[0], 3, 3, padding=1)

    def forward(self, z, memory=None):
        mem = iter(memory or [])
        h = self.mid(self.conv_in(self.post(z)), next(mem, None))
        taps = [h]
        for st in self.stages:
            for blk in st.blocks:
                h = blk(h)
            if st.up is not None:
                h = st.up(F.interpolate(h, scale_factor=2, mode="nearest"))
            if h.shape[-1] <= CROSS_MAX:
                h = st.cross(h, next(mem)) if st.cross is not None else h
                taps.append(h)
        return self.conv_out(F.silu(self.norm_out(h))), taps


class Encoder(nn.Module):
    """Returns the latent and, for the context encoder, its features where the future one
    attends (each stage ending at 32x32 or less, then the middle's output)."""

    def __init__(self, cross=False):
        super().__init__()
        self.conv_in, self.stages, c_prev = nn.Conv2d(3, CH[0], 3, padding=1), nn.ModuleList(), CH[0]
        for i, c in enumerate(CH):
            st = nn.Module()
            st.blocks = nn.ModuleList(Res(c_prev if j == 0 else c, c) for j in range(2))
            st.down = nn.Conv2d(c, c, 3, stride=2, padding=1) if i + 1 < len(CH) else None
            res = IMAGE >> min(i + 1, len(CH) - 1)
            st.cross = Attn(c, CROSS_HEADS, True) if cross and res <= CROSS_MAX else None
            self.stages.append(st)
            c_prev = c
        self.mid, self.norm_out = Mid(CH[-1], cross), gn(CH[-1])
        self.conv_out, self.quant_conv = nn.Conv2d(CH[-1], EMBED, 3, padding=1), nn.Conv2d(EMBED, EMBED, 1)

    def forward(self, x, memory=None):
        mem = iter(memory or [])
        h, taps = self.conv_in(x), []
        for st in self.stages:
            for blk in st.blocks:
                h = blk(h)
            if st.down is not None:
                h = st.down(h)
            if h.shape[-1] <= CROSS_MAX:
                if st.cross is not None:
                    h = st.cross(h, next(mem))
                else:
                    taps.append(h)
        h = self.mid(h, next(mem, None))
        taps.append(h)
        return self.quant_conv(self.conv_out(F.silu(self.norm_out(h)))), taps


class Quantizer(nn.Module):
    """VAR's multi-scale residual quantiser with four shared Phi."""

    def __init__(self, scales, beta=1.0):
        super().__init__()
        self.scales, self.beta, self.codebook = scales, beta, nn.Embedding(VOCAB, EMBED)
        self.phi = nn.ModuleList(nn.Conv2d(EMBED, EMBED, 3, padding=1) for _ in range(4))
        self.ticks = np.linspace(1 / 12, 11 / 12, 4)

    def residual(self, idx, si):
        pn = self.scales[si]
        h = self.codebook(idx).view(idx.shape[0], pn, pn, EMBED).permute(0, 3, 1, 2)
        h = h if pn == LATENT else F.interpolate(h, size=(LATENT, LATENT), mode="bicubic")
        k = int(np.argmin(np.abs(self.ticks - si / (len(self.scales) - 1))))
        return 0.5 * h + 0.5 * self.phi[k](h)

    def codes(self, z):
        return torch.cdist(z.float(), self.codebook.weight.float()).argmin(1)

    def encode(self, f):
        f_rest, f_hat = f, torch.zeros_like(f)
        for si, pn in enumerate(self.scales):
            z = f_rest if pn == LATENT else F.interpolate(f_rest, size=(pn, pn), mode="area")
            idx = self.codes(z.permute(0, 2, 3, 1).reshape(-1, EMBED)).view(f.shape[0], pn * pn)
            h = self.residual(idx, si)
            f_hat, f_rest = f_hat + h, f_rest - h
        return f_hat

    def forward(self, f):
        """Training: the straight-through latent and the VQ loss (commitment, weighted by
        beta, plus codebook, averaged over scales), VAR's."""
        f = f.float()
        f_rest, f_hat, vq = f.detach(), torch.zeros_like(f), 0.0
        for si, pn in enumerate(self.scales):
            z = f_rest if pn == LATENT else F.interpolate(f_rest, size=(pn, pn), mode="area")
            with torch.no_grad():
                idx = self.codes(z.permute(0, 2, 3, 1).reshape(-1, EMBED)).view(f.shape[0], pn * pn)
            h = self.residual(idx, si).float()
            f_hat = f_hat + h
            f_rest = f_rest - h.detach()
            vq = vq + self.beta * F.mse_loss(f_hat.detach(), f) + F.mse_loss(f_hat, f.detach())
        return f + (f_hat - f).detach(), vq / len(self.scales)


class LpipsAlex(nn.Module):
    """LPIPS over AlexNet's five ReLU taps (frozen): unit-normalised channels, squared
    differences, a 1x1 head per tap, the spatial mean, summed."""

    def __init__(self):
        super().__init__()
        shapes = [(3, 64, 11, 4, 2), (64, 192, 5, 1, 2), (192, 384, 3, 1, 1), (384, 256, 3, 1, 1), (256, 256, 3, 1, 1)]
        self.convs = nn.ModuleList(nn.Conv2d(i, o, k, stride=s, padding=p) for i, o, k, s, p in shapes)
        self.heads = nn.ModuleList(nn.Conv2d(o, 1, 1, bias=False) for _, o, _, _, _ in shapes)
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))
        self.requires_grad_(False)

    def features(self, x):
        taps = []
        for i, conv in enumerate(self.convs):
            if i in (1, 2):
                x = F.max_pool2d(x, 3, stride=2)
            x = F.relu(conv(x))
            taps.append(x)
        return taps

    def forward(self, a, b):
        fa, fb = self.features((a - self.shift) / self.scale), self.features((b - self.shift) / self.scale)
        unit = lambda t: t / (t.norm(dim=1, keepdim=True) + 1e-10)
        return sum(head((unit(x) - unit(y)) ** 2).mean((2, 3)) for x, y, head in zip(fa, fb, self.heads)).flatten()
