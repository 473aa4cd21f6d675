"""The scale-wise autoregressive transformer (paper §3.2, App. A.1; VAR's decoder-only GPT-2
design without class conditioning; `model/src/transformer.rs`).

Training sequence, for `Tc` context and `Tf` future frames of `K` scales (`N = Σ pn²`):

```text
[ctx f_hat: Tc × latent² vectors] [P, prompt]? [frame Tc: [S]+a, tf(scale 2..K)] … [frame T−1: …]
  level −1 (sees only the prefix)               levels 0.. (block-causal, see ops.token_levels)
```

Every token gets the fixed 1-D sine-cosine embedding of its frame index, a learned level
(scale) embedding and a learned position within its frame. The output at the positions of
scale `s`'s inputs predicts scale `s`'s codes.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import TokenizerConfig, TransformerConfig, scale_offset, scale_tokens
from .ops import Linear, attention, block_causal_blocked, layer_norm, merge_heads, sincos_time_embedding, split_heads, token_levels


class SelfAttention(nn.Module):
    """Multi-head self-attention with a fused `qkv` projection."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.qkv = Linear(width, 3 * width)
        self.proj = Linear(width, width)
        self.heads = heads

    def _qkv(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        b, l, w = x.shape
        qkv = self.qkv(x).reshape(b, l, 3, w)
        return tuple(split_heads(qkv[:, :, i:i + 1].reshape(b, l, w), self.heads) for i in range(3))

    def forward(self, x: Tensor, chunks: list["QueryChunk"]) -> Tensor:
        """Shapes: `x: [batch, L, width]` → `[batch, L, width]`"""
        q, k, v = self._qkv(x)  # [b, heads, L, head_dim]
        if len(chunks) == 1:
            out = attention(q, k, v, chunks[0].blocked)
        else:
            # Each chunk of queries over the keys before its end only: what the mask blocks
            # outright is never computed (ops/src/attention.rs `masked`).
            out = torch.cat([attention(q[:, :, c.start:c.end], k[:, :, :c.end], v[:, :, :c.end], c.blocked) for c in chunks], 2)
        return self.proj(merge_heads(out))

    def forward_cached(self, x: Tensor, layer: list) -> Tensor:
        """New positions `x` attend to the cached ones and to each other (all of them: a chunk
        is one block of the block-causal mask); their keys and values join `layer[0]`.

        Shapes: `x: [batch, L_new, width]` → `[batch, L_new, width]`
        """
        q, k, v = self._qkv(x)
        if layer[0] is not None:
            k0, v0 = layer[0]
            k, v = torch.cat([k0, k], 2), torch.cat([v0, v], 2)
        out = attention(q, k, v)
        layer[0] = (k, v)
        return self.proj(merge_heads(out))


class Block(nn.Module):
    """Pre-LN transformer block: `x += drop(attn(ln1(x)))`, `x += drop(mlp(ln2(x)))`, GELU (erf)."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        w = cfg.resolved_width
        self.ln1 = nn.LayerNorm(w)
        self.attn = SelfAttention(w, cfg.resolved_heads)
        self.ln2 = nn.LayerNorm(w)
        self.fc1 = Linear(w, cfg.mlp_width)
        self.fc2 = Linear(cfg.mlp_width, w)
        self.drop = nn.Dropout(cfg.resolved_dropout)

    def forward(self, x: Tensor, chunks: list["QueryChunk"]) -> Tensor:
        x = x + self.drop(self.attn(layer_norm(self.ln1, x), chunks))
        return self._mlp(x)

    def forward_cached(self, x: Tensor, layer: list) -> Tensor:
        x = x + self.drop(self.attn.forward_cached(layer_norm(self.ln1, x), layer))
        return self._mlp(x)

    def _mlp(self, x: Tensor) -> Tensor:
        h = self.fc2(F.gelu(self.fc1(layer_norm(self.ln2, x))))
        return x + self.drop(h)


@dataclass
class QueryChunk:
    """Queries `start..end`, none of which attends to a key at or after `end`; `blocked`
    (`[1 or batch, end − start, end]`, `True` = may not attend) or `None` where nothing is."""

    start: int
    end: int
    blocked: Optional[Tensor]


def sequence_chunks(levels: Sequence[int], cuts: Sequence[int], device=None,
                    hidden: range = range(0), keep: Optional[Sequence[bool]] = None) -> list[QueryChunk]:
    """The block-causal mask of `levels` cut into query chunks at `cuts` (level boundaries),
    with the keys `hidden` also blocked for the samples whose `keep` is false (a withheld
    motion prompt's slot): `SequenceMask::block_causal(..).hide_keys(..)` of ops/src/mask.rs."""
    n = len(levels)
    blocked = block_causal_blocked(levels, device).reshape(1, n, n)
    bounds = [0] + [c for c in cuts if 0 < c < n] + [n]
    spans = list(zip(bounds, bounds[1:]))
    for _, end in spans:
        assert end == n or levels[end - 1] < levels[end], f"query chunk cut at {end} inside a level"
    chunks = [QueryChunk(s, e, None if levels[s] == levels[e - 1] else blocked[:, s:e, :e]) for s, e in spans]
    if len(hidden) == 0 or keep is None or all(keep):
        return chunks
    hide = torch.zeros(len(keep), n, dtype=torch.bool, device=device)
    drop = torch.tensor([not k for k in keep], device=device)
    hide[:, hidden.start:hidden.stop] = drop[:, None]
    blocked = blocked.expand(len(keep), n, n) | hide[:, None, :]
    return [c if c.blocked is None and hidden.start >= c.end else QueryChunk(c.start, c.end, blocked[:, c.start:c.end, :c.end])
            for c in chunks]


@dataclass
class KvCache:
    """Keys and values of every position run so far, per block: what lets a rollout feed one
    scale at a time instead of the whole sequence."""

    layers: list = field(default_factory=list)

    def __len__(self) -> int:
        return 0 if not self.layers or self.layers[0][0] is None else self.layers[0][0][0].shape[2]


class SampoTransformer(nn.Module):
    """The SAMPO transformer over a tokenizer's code layout."""

    def __init__(self, cfg: TransformerConfig, tok: TokenizerConfig):
        super().__init__()
        if tok.future_scales[0] != 1:
            raise ValueError(f"the first future scale must be 1 (one start token per frame), found {tok.future_scales}")
        self.config, self.tokenizer_config = cfg, tok
        w = cfg.resolved_width
        n_latent = tok.latent_size ** 2
        # 1. inputs: context f_hat vectors and teacher-forcing vectors → width
        self.context_embed = Linear(tok.embed_dim, w)
        self.word_embed = Linear(tok.embed_dim, w)
        # 2. the per-frame start token [S] and the action projection added to it
        self.start_token = nn.Parameter(torch.randn(1, w) * 0.02)
        self.action_embed = Linear(cfg.action_dim, w)
        # 2b. the motion-prompt slot: separator token [P] and a marker added to prompt tokens
        self.separator = nn.Parameter(torch.randn(1, w) * 0.02) if cfg.motion_prompt else None
        self.prompt_marker = nn.Parameter(torch.randn(1, w) * 0.02) if cfg.motion_prompt else None
        # 3. learned level (0 = context, 1 + s = scale s) and within-frame positions
        self.level_embed = nn.Embedding(len(tok.future_scales) + 1, w)
        self.pos_context = nn.Parameter(torch.randn(n_latent, w) * 0.02)
        self.pos_future = nn.Parameter(torch.randn(tok.future_tokens, w) * 0.02)
        # 4. blocks
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        # 5. heads
        self.head_norm = nn.LayerNorm(w)
        self.head = Linear(w, tok.codebook_size)
        self.reward_head = Linear(w, 1) if cfg.reward_head else None
        self.scales = list(tok.future_scales)
        self.width = w

    # --- shapes of the sequence -------------------------------------------------------------

    @property
    def tokens_per_frame(self) -> int:
        """`N = Σ pn²` of the future scales."""
        return scale_tokens(self.scales)

    @property
    def has_prompt_slot(self) -> bool:
        return self.separator is not None

    @property
    def predicts_rewards(self) -> bool:
        return self.reward_head is not None

    def _dtype(self) -> torch.dtype:
        return self.start_token.dtype

    def _time(self, frames: Sequence[int], x: Tensor) -> Tensor:
        return sincos_time_embedding(frames, self.width, device=x.device).to(x.dtype)

    # --- embeddings -------------------------------------------------------------------------

    def embed_context(self, context_f_hat: Tensor) -> Tensor:
        """Shapes: `context_f_hat: [batch, Tc, latent², embed_dim]` → `[batch, Tc·latent², width]`"""
        b, tc, n, _ = context_f_hat.shape
        w = self.width
        x = self.context_embed(context_f_hat.to(self._dtype()))  # [b, Tc, n, w]
        level = self.level_embed.weight[0:1].reshape(1, 1, 1, w)
        pos = self.pos_context.reshape(1, 1, n, w)
        time = self._time(range(tc), x).reshape(1, tc, 1, w)
        return (x + level + pos + time).reshape(b, tc * n, w)

    def embed_prompt(self, f_hat: Tensor, context_frames: int) -> Tensor:
        """The prompt slot: `[P]`, then the prompt image's tokens, which carry the context
        level, the within-frame positions, the time of the last observed frame and the marker.

        Shapes: `f_hat: [batch, latent², embed_dim]` → `[batch, 1 + latent², width]`
        """
        if not self.has_prompt_slot:
            raise ValueError("embed_prompt on a model without the motion-prompt slot")
        b, n, _ = f_hat.shape
        w = self.width
        level = self.level_embed.weight[0:1].reshape(1, 1, w)
        time = self._time([context_frames - 1], level).reshape(1, 1, w)
        sep = (self.separator.reshape(1, 1, w) + level + time).expand(b, 1, w)
        pos = self.pos_context.reshape(1, n, w)
        tokens = self.context_embed(f_hat.to(self._dtype())) + level + pos + time + self.prompt_marker.reshape(1, 1, w)
        return torch.cat([sep, tokens], 1)

    def _prefix(self, context_f_hat: Tensor, prompt_f_hat: Optional[Tensor]) -> tuple[Tensor, range]:
        """The context prefix (context tokens, then the prompt slot if the model has one) and
        the slot's position range; an absent prompt fills the slot with zeros."""
        b, tc, n, e = context_f_hat.shape
        ctx = self.embed_context(context_f_hat)
        if not self.has_prompt_slot:
            return ctx, range(tc * n, tc * n)
        if prompt_f_hat is None:
            prompt_f_hat = torch.zeros(b, n, e, dtype=ctx.dtype, device=ctx.device)
        return torch.cat([ctx, self.embed_prompt(prompt_f_hat, tc)], 1), range(tc * n, tc * n + 1 + n)

    def _future_level_ids(self, device) -> Tensor:
        ids = [1 + s for s, pn in enumerate(self.scales) for _ in range(pn * pn)]
        return torch.tensor([ids], dtype=torch.int64, device=device)  # [1, N]

    def embed_future(self, actions: Tensor, teacher_forcing: Tensor, first_frame: int) -> Tensor:
        """Future frames `first_frame..` from their actions and teacher-forcing inputs.

        Shapes: `actions: [batch, Tf, A]`, `teacher_forcing: [batch, Tf, N − 1, embed_dim]` →
        `[batch, Tf·N, width]`
        """
        b, tf, _ = actions.shape
        w, n = self.width, self.tokens_per_frame
        dtype = self._dtype()
        start = self.start_token.reshape(1, 1, 1, w) + self.action_embed(actions.to(dtype)).reshape(b, tf, 1, w)
        x = torch.cat([start, self.word_embed(teacher_forcing.to(dtype))], 2) if n > 1 else start
        level = self.level_embed(self._future_level_ids(x.device)).reshape(1, 1, n, w)
        pos = self.pos_future.reshape(1, 1, n, w)
        time = self._time(range(first_frame, first_frame + tf), x).reshape(1, tf, 1, w)
        return (x + level + pos + time).reshape(b, tf * n, w)

    def embed_future_scale(self, action: Tensor, inputs: Optional[Tensor], si: int, frame: int) -> Tensor:
        """The inputs of scale `si` of the future frame with index `frame` (counting the context
        frames): the start token plus the action for `si = 0`, else the scale's teacher-forcing
        vectors; the same sums `embed_future` forms for that block.

        Shapes: `action: [batch, A]`, `inputs: [batch, pn_si², embed_dim]` → `[batch, pn_si², width]`
        """
        b = action.shape[0]
        w, dtype = self.width, self._dtype()
        offset, n = scale_offset(self.scales, si), self.scales[si] ** 2
        if si > 0 and inputs is not None:
            x = self.word_embed(inputs.to(dtype))
        else:
            x = self.start_token.reshape(1, 1, w) + self.action_embed(action.to(dtype)).reshape(b, 1, w)
        ids = torch.full((1, 1), 1 + si, dtype=torch.int64, device=x.device)
        level = self.level_embed(ids).reshape(1, 1, w)
        pos = self.pos_future[offset:offset + n].reshape(1, n, w)
        time = self._time([frame], x).reshape(1, 1, w)
        return x + level + pos + time

    # --- running the blocks ------------------------------------------------------------------

    def _chunk_cuts(self, prefix: int, future_frames: int) -> list[int]:
        """Query chunks: after the prefix, then every `attention_chunk_frames` future frames."""
        frames = max(self.config.attention_chunk_frames or future_frames, 1)
        n = self.tokens_per_frame
        return [prefix] + [prefix + f * n for f in range(frames, future_frames, frames)]

    def logits(self, hidden: Tensor) -> Tensor:
        """Code logits, `[batch, len, width]` → `[batch, len, V]`."""
        return self.head(layer_norm(self.head_norm, hidden))

    def forward(self, context_f_hat: Tensor, teacher_forcing: Tensor, actions: Tensor,
                prompt_f_hat: Optional[Tensor] = None, prompt_keep: Optional[Sequence[bool]] = None) -> tuple[Tensor, Tensor]:
        """Teacher-forced logits of every future token, under the block-causal mask.

        `prompt_f_hat` (`[batch, latent², embed_dim]`, a model with the prompt slot) are the
        motion prompts' context `f_hat`; `prompt_keep[i] = False` masks sample `i`'s slot out of
        every attention (no prompt at all: every sample's).

        Shapes: `context_f_hat: [batch, Tc, latent², e]`, `teacher_forcing: [batch, Tf, N − 1, e]`,
        `actions: [batch, Tf, A]` → (logits `[batch, Tf·N, V]`, hidden `[batch, Tf·N, width]`)
        """
        tc, tf = context_f_hat.shape[1], actions.shape[1]
        ctx, slot = self._prefix(context_f_hat, prompt_f_hat)
        fut = self.embed_future(actions, teacher_forcing, tc)
        prefix = ctx.shape[1]
        x = torch.cat([ctx, fut], 1)
        b = x.shape[0]
        keep = list(prompt_keep) if prompt_f_hat is not None and prompt_keep is not None else [prompt_f_hat is not None] * b
        chunks = sequence_chunks(token_levels(prefix, self.scales, tf), self._chunk_cuts(prefix, tf), x.device, slot, keep)
        for block in self.blocks:
            x = block(x, chunks)
        hidden = x[:, prefix:]
        return self.logits(hidden), hidden

    def blocks_forward_cached(self, x: Tensor, cache: KvCache) -> Tensor:
        """Runs the blocks over the next chunk of the sequence, which attends to everything in
        `cache` and to itself, and appends its keys and values."""
        while len(cache.layers) < len(self.blocks):
            cache.layers.append([None])
        for block, layer in zip(self.blocks, cache.layers):
            x = block.forward_cached(x, layer)
        return x

    def prefix_cached(self, context_f_hat: Tensor, prompt_f_hat: Optional[Tensor], cache: KvCache) -> None:
        """Runs the prefix into `cache` as a rollout starts: the context tokens, then `[P]` and
        the prompt when one is given (a withheld prompt is left out, which is what masking its
        slot amounts to)."""
        tc = context_f_hat.shape[1]
        x = self.embed_context(context_f_hat)
        if prompt_f_hat is not None and self.has_prompt_slot:
            x = torch.cat([x, self.embed_prompt(prompt_f_hat, tc)], 1)
        self.blocks_forward_cached(x, cache)

    def frame_rewards(self, last_hidden: Tensor) -> Optional[Tensor]:
        """The reward head on each frame's last token's hidden state (§3.4), `[n, width]` →
        `[n]`; `None` without the head."""
        if self.reward_head is None:
            return None
        return self.reward_head(last_hidden).reshape(last_hidden.shape[0])

    # --- the training loss -------------------------------------------------------------------

    def scale_weights(self) -> list[float]:
        """`λ_l = K · L_l² / Σ_k L_k²` (App. A.2); they sum to K."""
        k, total = len(self.scales), self.tokens_per_frame
        return [k * (p * p) / total for p in self.scales]

    def loss(self, logits: Tensor, targets: Tensor) -> tuple[Tensor, list[Tensor]]:
        """The scale-weighted cross-entropy (paper eq. 6): `Σ_l λ_l · mean CE of scale l`, the
        softmax in f32; returns the total and each scale's CE.

        Shapes: `logits: [batch, Tf·N, V]`, `targets: [batch, Tf·N]`
        """
        b, l, v = logits.shape
        n = self.tokens_per_frame
        nll = F.cross_entropy(logits.float().reshape(-1, v), targets.reshape(-1), reduction="none").reshape(b, l // n, n)
        per_scale, total, start = [], None, 0
        for pn, lam in zip(self.scales, self.scale_weights()):
            ce = nll[:, :, start:start + pn * pn].mean()
            start += pn * pn
            per_scale.append(ce)
            total = ce * lam if total is None else total + ce * lam
        return total, per_scale
