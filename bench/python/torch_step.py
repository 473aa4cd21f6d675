"""The PyTorch reference of SAMPO's transformer training step, for bench-gpu.

The same model as sampo-model's SampoTransformer (pre-LN GPT-2 blocks, fused qkv, 4x GELU
MLP, context/word/action embeddings, start token, level and position embeddings, fixed
sine-cosine time embedding, block-causal mask), the same shapes and loss (scale-weighted
cross-entropy, lambda_l = K * L_l^2 / sum L_k^2), as a researcher would write it: bf16
autocast, f32 master weights, fused AdamW, SDPA with the boolean block mask.

`--checkpointing blocks` wraps each block in torch.utils.checkpoint (non-reentrant), as a
researcher short of memory would.

`--compile-mode reduce-overhead` is torch.compile's CUDA-graph mode (the model's forward and
backward replayed as graphs), the peer of our `--cuda-graphs`.

usage: python3 torch_step.py --depth 12 --batch 16 [--steps 20] [--compile [--compile-mode default|reduce-overhead]]
       [--precision bf16|f32] [--checkpointing none|blocks]
prints one JSON line: tokens/s, step time, peak memory, FLOPs per step.
"""

import argparse
import json

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from sampo_torch import Block, sincos, backward_and_update, time_training_step

p = argparse.ArgumentParser()
p.add_argument("--depth", type=int, default=12)
p.add_argument("--batch", type=int, default=16)
p.add_argument("--context", type=int, default=2)
p.add_argument("--frames", type=int, default=16)
p.add_argument("--steps", type=int, default=20)
p.add_argument("--warmup", type=int, default=5)
p.add_argument("--trace", help="a path: the Chrome trace of 3 more steps under torch.profiler")
p.add_argument("--compile", action="store_true")
p.add_argument("--compile-mode", choices=["default", "reduce-overhead"], default="default")
p.add_argument("--device", default="cuda")
# f32 for a CPU without bf16 arithmetic, where autocast emulates it (and ours runs f32).
p.add_argument("--precision", choices=["bf16", "f32"], default="bf16")
p.add_argument("--checkpointing", choices=["none", "blocks"], default="none")
args = p.parse_args()

# The 64 px tokenizer (configs/tokenizer/64px.toml): latent 16x16, embed 64, codebook 8192,
# future scales 1..6 (91 codes per future frame).
LATENT, EMBED, VOCAB, ACTION = 16, 64, 8192, 7
SCALES = [1, 2, 3, 4, 5, 6]
N = sum(s * s for s in SCALES)
D = args.depth
W, H = 64 * D, D
TC, TF = args.context, args.frames - args.context
PREFIX = TC * LATENT * LATENT
L = PREFIX + TF * N
dev = args.device


class Sampo(nn.Module):
    def __init__(self):
        super().__init__()
        self.context_embed, self.word_embed = nn.Linear(EMBED, W), nn.Linear(EMBED, W)
        self.start = nn.Parameter(torch.randn(1, W) * 0.02)
        self.action_embed = nn.Linear(ACTION, W)
        self.level = nn.Embedding(len(SCALES) + 1, W)
        self.pos_context = nn.Parameter(torch.randn(LATENT * LATENT, W) * 0.02)
        self.pos_future = nn.Parameter(torch.randn(N, W) * 0.02)
        self.blocks = nn.ModuleList(Block(W, H) for _ in range(D))
        self.head_norm, self.head = nn.LayerNorm(W), nn.Linear(W, VOCAB)
        self.register_buffer("t_ctx", sincos(list(range(TC)), W))
        self.register_buffer("t_fut", sincos(list(range(TC, TC + TF)), W))
        ids = torch.cat([torch.full((s * s,), 1 + i) for i, s in enumerate(SCALES)])
        self.register_buffer("future_levels", ids)

    def forward(self, ctx, tf, actions, allowed):
        b = ctx.shape[0]
        c = self.context_embed(ctx) + self.level.weight[0] + self.pos_context + self.t_ctx[None, :, None]
        start = self.start + self.action_embed(actions)[:, :, None]
        f = torch.cat([start, self.word_embed(tf)], 2)
        f = f + self.level(self.future_levels) + self.pos_future + self.t_fut[None, :, None]
        x = torch.cat([c.reshape(b, -1, W), f.reshape(b, -1, W)], 1)
        for blk in self.blocks:
            x = checkpoint(blk, x, allowed, use_reentrant=False) if args.checkpointing == "blocks" else blk(x, allowed)
        return self.head(self.head_norm(x[:, PREFIX:]))


levels = torch.cat([torch.full((PREFIX,), -1)] + [torch.full((s * s,), t * len(SCALES) + i) for t in range(TF) for i, s in enumerate(SCALES)])
allowed = (levels[:, None] >= levels[None, :]).to(dev)  # True = may attend (SDPA's convention)
lam = torch.tensor([len(SCALES) * s * s / N for s in SCALES], device=dev)
scale_of = torch.cat([torch.full((s * s,), i) for i, s in enumerate(SCALES)]).repeat(TF).to(dev)

model = Sampo().to(dev)
params = sum(p.numel() for p in model.parameters())
opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=0.05, fused=dev.startswith("cuda"))
step_model = torch.compile(model, mode=args.compile_mode) if args.compile else model
graphed = args.compile and args.compile_mode == "reduce-overhead"

B = args.batch
g = torch.Generator(device=dev).manual_seed(0)
ctx = torch.randn(B, TC, LATENT * LATENT, EMBED, device=dev, generator=g)
tf = torch.randn(B, TF, N - 1, EMBED, device=dev, generator=g)
actions = torch.randn(B, TF, ACTION, device=dev, generator=g)
targets = torch.randint(0, VOCAB, (B, TF * N), device=dev, generator=g)


def step(mark):
    """One training step (see time_training_step)."""
    if graphed:
        # A new iteration: the graphs' outputs of the step before may be written over.
        torch.compiler.cudagraph_mark_step_begin()
    with torch.autocast(dev.split(":")[0], dtype=torch.bfloat16, enabled=args.precision == "bf16"):
        logits = step_model(ctx, tf, actions, allowed)
    nll = F.cross_entropy(logits.float().reshape(-1, VOCAB), targets.reshape(-1), reduction="none").view(B, TF * N)
    per_scale = torch.zeros(len(SCALES), device=dev).index_add_(0, scale_of, nll.mean(0)) / torch.tensor([TF * s * s for s in SCALES], device=dev)
    loss = (lam * per_scale).sum()
    return backward_and_update(loss, model, opt, mark)


dt, phases, loss, _ = time_training_step(step, args.steps, args.warmup, dev, args.trace)
# Training FLOPs: 6 per weight per token (matmuls) + attention (QK^T and AV, x3 for backward).
matmul_params = params - model.level.weight.numel() - model.pos_context.numel() - model.pos_future.numel() - model.start.numel()
flops = 6 * matmul_params * B * L + 3 * 4 * D * B * L * L * W
print(json.dumps({
    "impl": "pytorch", "torch": torch.__version__, "gpu": torch.cuda.get_device_name() if dev.startswith("cuda") else dev, "depth": D, "batch": B,
    "seq_len": L, "params": params, "step_s": dt, "forward_s": phases[0], "backward_s": phases[1], "update_s": phases[2], "tokens_per_s": B * L / dt, "flops_per_step": flops,
    "peak_mem_gb": torch.cuda.max_memory_allocated() / 1e9 if dev.startswith("cuda") else None, "loss": loss, "compile": args.compile, "compile_mode": args.compile_mode if args.compile else None, "precision": args.precision, "checkpointing": args.checkpointing,
}))
