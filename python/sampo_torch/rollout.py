"""Action-conditioned rollouts: observed frames in, predicted frames out, scale by scale
(`model/src/rollout.rs`).

For each future frame the transformer first sees the start token carrying that frame's action
and predicts the coarsest scale's codes; those join the running `f_hat`, whose area resize to
the next scale is that scale's input; and so on to the finest scale, after which the future
decoder turns the frame's codes into pixels. Each step's inputs are one block of the training
sequence's block-causal mask, so a KV cache runs them one block at a time (`"cached"`);
`"recompute"` runs the whole sequence so far under the mask at every scale, the reference the
cache must match.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import Tensor

from .config import scale_offset
from .sample import sample_codes
from .tokenizer import AsymmetricTokenizer
from .transformer import KvCache, SampoTransformer


class Rollout(NamedTuple):
    """A rollout's result."""

    frames: Tensor
    """Predicted frames, `[batch, horizon, 3, H, W]` in `[-1, 1]` (f32)."""
    codes: Tensor
    """The codes picked, `[batch, horizon, N]` (int64), each frame's scale by scale: scale
    `si` is `codes[..., offset(si):offset(si + 1)]`."""
    rewards: Optional[Tensor]
    """Each predicted frame's reward, `[batch, horizon]`, for a model with the reward head."""


@torch.no_grad()
def rollout(tok: AsymmetricTokenizer, model: SampoTransformer, context: Tensor, actions: Tensor, *,
            temperature: float = 0.0, top_k: int = 100, top_p: float = 1.0,
            generator: Optional[torch.Generator] = None, prompt: Optional[Tensor] = None,
            attention: str = "cached") -> Rollout:
    """Predicts `actions.shape[1]` frames after `context`, with the motion prompts `prompt`
    when given (a model without the prompt slot ignores them). `temperature = 0` is greedy.

    Shapes: `context: [batch, Tc, 3, H, W]` in `[-1, 1]`, `actions: [batch, horizon, A]` (the
    action leading into each predicted frame; zeros when action-free), `prompt: [batch, 3, H, W]`
    """
    if attention not in ("cached", "recompute"):
        raise ValueError(f"attention must be 'cached' or 'recompute', found {attention!r}")
    b, tc = context.shape[:2]
    horizon = actions.shape[1]
    context_f_hat, memory = tok.encode_context(context)
    prompt_f_hat = None
    if prompt is not None and model.has_prompt_slot:
        f = tok.context_f_hat(prompt.reshape(b, 1, *prompt.shape[1:]))
        prompt_f_hat = f.reshape(b, f.shape[2], f.shape[3])
    quant, latent, e = tok.future.quantize, tok.latent, context_f_hat.shape[3]
    scales = model.scales
    runner = _Cached(model, context_f_hat, prompt_f_hat) if attention == "cached" else _Recompute(model, context_f_hat, prompt_f_hat)
    frames, codes, rewards = [], [], []
    for k in range(horizon):
        action = actions[:, k]
        f_hat = torch.zeros(b, e, latent, latent, dtype=context_f_hat.dtype, device=context_f_hat.device)
        frame_codes = []
        for si in range(len(scales)):
            inputs = quant.scale_input(f_hat, si) if si > 0 else None
            hidden = runner.scale_hidden(action, inputs, k, si, tc)  # [b, pn², width]
            if si == len(scales) - 1 and model.predicts_rewards:
                rewards.append(model.frame_rewards(hidden[:, -1]).float().reshape(b, 1))
            idx = sample_codes(model.logits(hidden), temperature, top_k, top_p, generator)  # [b, pn²]
            f_hat = quant.add_scale(f_hat, idx, si)
            frame_codes.append(idx)
        frames.append(tok.decode_future(frame_codes, memory))
        runner.finish_frame(action)
        codes.append(torch.cat(frame_codes, 1))
    return Rollout(torch.cat(frames, 1), torch.stack(codes, 1), torch.cat(rewards, 1) if rewards else None)


class _Cached:
    """One block at a time against the cached keys and values."""

    def __init__(self, model: SampoTransformer, context_f_hat: Tensor, prompt_f_hat: Optional[Tensor]):
        self.model, self.cache = model, KvCache()
        model.prefix_cached(context_f_hat, prompt_f_hat, self.cache)

    def scale_hidden(self, action: Tensor, inputs: Optional[Tensor], k: int, si: int, tc: int) -> Tensor:
        x = self.model.embed_future_scale(action, inputs, si, tc + k)
        return self.model.blocks_forward_cached(x, self.cache)

    def finish_frame(self, action: Tensor) -> None:
        pass


class _Recompute:
    """The full masked forward over the finished frames and the current one at every scale
    (the current frame's inputs past scale `si` zero: the mask hides them from scale `si`)."""

    def __init__(self, model: SampoTransformer, context_f_hat: Tensor, prompt_f_hat: Optional[Tensor]):
        self.model, self.context_f_hat, self.prompt_f_hat = model, context_f_hat, prompt_f_hat
        self.done: list[tuple[Tensor, Tensor]] = []  # finished frames' actions and inputs
        self.current: list[Tensor] = []  # the current frame's inputs of scales 1..

    def scale_hidden(self, action: Tensor, inputs: Optional[Tensor], k: int, si: int, tc: int) -> Tensor:
        if inputs is not None:
            self.current.append(inputs)
        m = self.model
        b, e, n = action.shape[0], self.context_f_hat.shape[3], m.tokens_per_frame
        known = scale_offset(m.scales, si + 1) - scale_offset(m.scales, 1)
        pad = torch.zeros(b, n - 1 - known, e, dtype=self.context_f_hat.dtype, device=action.device)
        current = torch.cat(self.current + [pad], 1)
        actions = torch.stack([a for a, _ in self.done] + [action], 1)
        teacher_forcing = torch.stack([z for _, z in self.done] + [current], 1)
        _, hidden = m(self.context_f_hat, teacher_forcing, actions, prompt_f_hat=self.prompt_f_hat)
        frame = len(self.done) * n
        lo, hi = scale_offset(m.scales, si), scale_offset(m.scales, si + 1)
        return hidden[:, frame + lo:frame + hi]

    def finish_frame(self, action: Tensor) -> None:
        b, e = action.shape[0], self.context_f_hat.shape[3]
        inputs = torch.cat(self.current, 1) if self.current else torch.zeros(b, 0, e, dtype=self.context_f_hat.dtype, device=action.device)
        self.done.append((action, inputs))
        self.current = []
