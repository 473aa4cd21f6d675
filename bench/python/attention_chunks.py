"""Block-causal attention on SAMPO's training sequence: SDPA with the full boolean mask (what
torch_step.py runs) against query chunks that each attend only to the keys before their end.

The mask is block-lower-triangular over levels (context −1, then frame × scale), so a chunk of
queries [a, b) cut at level boundaries sees every key before a and a block-causal [b − a, b]
corner: the tiles right of b are never computed. Prints one JSON line per variant: forward +
backward milliseconds, the SDPA backend forced (if any), and the largest deviation of output
and gradients from the full-mask run.

usage: python3 attention_chunks.py [--heads 12] [--batch 16] [--steps 20]
"""

import argparse
import contextlib
import json
import time

import torch
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel

p = argparse.ArgumentParser()
p.add_argument("--heads", type=int, default=12)
p.add_argument("--batch", type=int, default=16)
p.add_argument("--steps", type=int, default=20)
p.add_argument("--device", default="cuda")
args = p.parse_args()

SCALES = [1, 2, 3, 4, 5, 6]
N = sum(s * s for s in SCALES)
PREFIX, FRAMES = 512, 14
levels = torch.cat([torch.full((PREFIX,), -1)] + [torch.full((s * s,), t * len(SCALES) + i) for t in range(FRAMES) for i, s in enumerate(SCALES)])
L = len(levels)
dev, dt = args.device, torch.bfloat16
sync = torch.cuda.synchronize if dev.startswith("cuda") else (lambda: None)
allowed = (levels[:, None] >= levels[None, :]).to(dev)


def frame_chunks(per_chunk):
    """Query chunk ends: the context, then `per_chunk` future frames at a time."""
    ends = [PREFIX] + [PREFIX + N * min(f, FRAMES) for f in range(per_chunk, FRAMES + per_chunk, per_chunk)]
    return sorted(set(ends))


def level_chunks():
    return [int(e) for e in torch.nonzero(levels[1:] != levels[:-1]).flatten() + 1] + [L]


def chunked(ends):
    def attend(q, k, v):
        outs, a = [], 0
        for b in ends:
            m = allowed[a:b, :b]
            outs.append(F.scaled_dot_product_attention(q[:, :, a:b], k[:, :, :b], v[:, :, :b], attn_mask=None if bool(m.all()) else m))
            a = b
        return torch.cat(outs, 2)
    return attend


def full(q, k, v):
    return F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)


def unmasked(q, k, v):
    return F.scaled_dot_product_attention(q, k, v)


g = torch.Generator(device=dev).manual_seed(0)
q, k, v, w = (torch.randn(args.batch, args.heads, L, 64, device=dev, generator=g, dtype=dt) for _ in range(4))
leaves = [t.clone().requires_grad_(True) for t in (q, k, v)]


def run(attend):
    for t in leaves:
        t.grad = None
    out = attend(*leaves)
    (out.float() * w).sum().backward()
    return [out.detach()] + [t.grad for t in leaves]


def time_it(attend, backend):
    ctx = sdpa_kernel([backend]) if backend is not None else contextlib.nullcontext()
    with ctx:
        for _ in range(3):
            run(attend)
        sync()
        start = time.perf_counter()
        for _ in range(args.steps):
            got = run(attend)
        sync()
    return 1e3 * (time.perf_counter() - start) / args.steps, got


reference = None
variants = [("full mask", full, None), ("full mask", full, SDPBackend.EFFICIENT_ATTENTION), ("full mask", full, SDPBackend.CUDNN_ATTENTION)]
variants += [(f"chunks of {n} frames", chunked(frame_chunks(n)), None) for n in (1, 2, 3, 4, 7)]
variants += [("chunks of 2 frames", chunked(frame_chunks(2)), SDPBackend.EFFICIENT_ATTENTION), ("chunks of 2 frames", chunked(frame_chunks(2)), SDPBackend.CUDNN_ATTENTION)]
variants += [("one chunk per level", chunked(level_chunks()), None), ("no mask (not the model: the bound)", unmasked, None)]
for name, attend, backend in variants:
    try:
        ms, got = time_it(attend, backend)
    except RuntimeError as e:
        print(json.dumps({"variant": name, "backend": str(backend), "failed": str(e)[:200]}))
        continue
    if reference is None:
        reference = got
    dev_max = [float((a.float() - b.float()).abs().max() / b.float().abs().max()) for a, b in zip(got, reference)]
    print(json.dumps({"variant": name, "backend": str(backend), "heads": args.heads, "batch": args.batch, "len": L, "ms_fwd_bwd": ms, "max_rel_dev": dev_max}), flush=True)
