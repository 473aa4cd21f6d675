"""Top-k / top-p (nucleus) sampling of code indices with a temperature, by the rules of
`ops/src/sample.rs`: candidates by descending logit, ties to the lower code; the `top_k` best
kept (0 keeps all); probabilities in f64; the shortest prefix whose mass reaches `top_p` (at
least one code); one uniform draw over what is kept. Greedy (`temperature <= 0` or
`top_k == 1`) is the argmax, ties to the lowest index, exactly as the Rust rollout picks.

The draws come from a `torch.Generator`, not Rust's ChaCha stream: a sampled rollout here is
distributed as ours, not equal to it draw for draw.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor


def is_greedy(temperature: float, top_k: int) -> bool:
    return temperature <= 0.0 or top_k == 1


def sample_codes(logits: Tensor, temperature: float = 1.0, top_k: int = 100, top_p: float = 1.0,
                 generator: Optional[torch.Generator] = None) -> Tensor:
    """One code per row of `logits` (any leading shape), int64 of that shape.

    Shapes: `logits: [..., V]` → `[...]`
    """
    if is_greedy(temperature, top_k):
        return logits.argmax(dim=-1)
    lead, v = logits.shape[:-1], logits.shape[-1]
    rows = logits.reshape(-1, v).double()
    # Descending, ties in index order (a stable sort): the Rust rule "ties by code".
    values, order = torch.sort(rows, dim=1, descending=True, stable=True)
    if 0 < top_k < v:
        values, order = values[:, :top_k], order[:, :top_k]
    scaled = values / temperature
    probs = (scaled - scaled[:, :1]).exp()
    probs = probs / probs.sum(dim=1, keepdim=True)
    mass = probs.cumsum(dim=1)
    reached = mass >= top_p - 1e-12
    # Shortest prefix reaching top_p: up to the first position where the mass reaches it.
    keep = torch.where(reached.any(dim=1), reached.int().argmax(dim=1) + 1, probs.shape[1])
    positions = torch.arange(probs.shape[1], device=probs.device)
    probs = torch.where(positions[None, :] < keep[:, None], probs, torch.zeros_like(probs))
    mass = probs.cumsum(dim=1)
    u = torch.rand(rows.shape[0], dtype=torch.float64, generator=generator, device=generator.device if generator is not None else rows.device)
    u = u.to(rows.device) * mass[:, -1]
    # The first code whose running mass passes u; where none does (float round-off), the last
    # kept one, as the Rust loop falls back to.
    passed = mass > u[:, None]
    pick = torch.where(passed.any(dim=1), passed.int().argmax(dim=1), keep - 1)
    return order.gather(1, pick[:, None]).reshape(lead)
