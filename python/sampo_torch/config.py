"""The two model configs as a checkpoint's header stores them (`tokenizer_config`,
`transformer_config`: JSON of `configs/src/model.rs`), with the values that file derives from
them. Unknown keys are refused, as serde's `deny_unknown_fields` does, so a checkpoint of a
newer model fails here and not as a shape mismatch deep in `load_state_dict`.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, Optional


class ConfigError(ValueError):
    """A config in a checkpoint's header that this package cannot rebuild a model from."""


def scale_tokens(scales: list[int]) -> int:
    """Codes per frame, `N = Σ pₖ²`."""
    return sum(p * p for p in scales)


def scale_offset(scales: list[int], k: int) -> int:
    """Where scale `k`'s codes start within a frame, `Σ_{j<k} pⱼ²`."""
    return scale_tokens(scales[:k])


class _FromHeader:
    """Reading a config from a checkpoint header's JSON: every key known, every required one
    present, then the config's own checks. `HEADER_KEY` names it in errors."""

    HEADER_KEY = "config"

    @classmethod
    def from_dict(cls, data: dict[str, Any], what: Optional[str] = None):
        what = what or cls.HEADER_KEY
        if not isinstance(data, dict):
            raise ConfigError(f"{what}: expected a JSON object, found {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"{what}: unknown keys {unknown} (a newer SAMPO model than this package knows?)")
        required = [f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        missing = [n for n in required if n not in data]
        if missing:
            raise ConfigError(f"{what}: missing keys {missing}")
        cfg = cls(**data)
        cfg.check(what)
        return cfg

    @classmethod
    def from_json(cls, text: str, what: Optional[str] = None):
        return cls.from_dict(json.loads(text), what)


@dataclass(frozen=True)
class TokenizerConfig(_FromHeader):
    """The asymmetric multi-scale VQ tokenizer (paper table A); defaults as in model.rs."""

    HEADER_KEY = "tokenizer_config"

    image_size: int
    channels: list[int]
    embed_dim: int
    codebook_size: int
    context_scales: list[int]
    future_scales: list[int]
    res_blocks: int = 2
    norm_groups: int = 32
    beta: float = 0.25
    phi_count: int = 4
    phi_ratio: float = 0.5
    cross_attn_heads: int = 8
    cross_attn_max_resolution: int = 32

    @property
    def latent_size(self) -> int:
        """Side of the latent grid, `image_size / 2^(stages − 1)`."""
        return self.image_size >> (len(self.channels) - 1)

    @property
    def context_tokens(self) -> int:
        return scale_tokens(self.context_scales)

    @property
    def future_tokens(self) -> int:
        return scale_tokens(self.future_scales)

    def encoder_stage_resolution(self, i: int) -> int:
        """Side after encoder stage `i` (every stage but the last halves it)."""
        return self.image_size >> min(i + 1, len(self.channels) - 1)

    def decoder_stage_resolution(self, i: int) -> int:
        """Side after decoder stage `i`, counted from the latent up."""
        return self.latent_size << min(i + 1, len(self.channels) - 1)

    def check(self, what: str = "tokenizer_config") -> None:
        n = len(self.channels)
        if n < 1:
            raise ConfigError(f"{what}.channels: must list at least one stage")
        if self.image_size <= 0 or self.image_size % (1 << (n - 1)):
            raise ConfigError(f"{what}.image_size: {self.image_size} is not divisible by 2^{n - 1}")
        latent = self.latent_size
        for key in ("context_scales", "future_scales"):
            scales = getattr(self, key)
            if not scales or any(p < 1 or p > latent for p in scales) or any(b <= a for a, b in zip(scales, scales[1:])):
                raise ConfigError(f"{what}.{key}: {scales} must increase strictly within 1..{latent}")
        if self.context_scales[-1] != latent:
            raise ConfigError(f"{what}.context_scales: the last must equal the latent size {latent}")


@dataclass(frozen=True)
class TransformerConfig(_FromHeader):
    """The scale-wise autoregressive transformer (paper table B); `w = 64·d, h = d` unless set."""

    HEADER_KEY = "transformer_config"

    depth: int
    width: Optional[int] = None
    heads: Optional[int] = None
    mlp_ratio: float = 4.0
    dropout: Optional[float] = None
    action_dim: int = 7
    reward_head: bool = False
    motion_prompt: bool = False
    attention_chunk_frames: Optional[int] = None

    @property
    def resolved_width(self) -> int:
        return self.width if self.width is not None else 64 * self.depth

    @property
    def resolved_heads(self) -> int:
        return self.heads if self.heads is not None else self.depth

    @property
    def resolved_dropout(self) -> float:
        return self.dropout if self.dropout is not None else 0.1 * self.depth / 24.0

    @property
    def mlp_width(self) -> int:
        # Rust's `f64::round` rounds halves away from zero; Python's `round` to even.
        x = self.resolved_width * self.mlp_ratio
        whole = math.floor(x)
        return int(whole + 1 if x - whole >= 0.5 else whole)

    def check(self, what: str = "transformer_config") -> None:
        if self.depth < 1:
            raise ConfigError(f"{what}.depth: must be >= 1")
        if self.resolved_heads < 1 or self.resolved_width % self.resolved_heads:
            raise ConfigError(f"{what}.width: {self.resolved_width} is not divisible by heads {self.resolved_heads}")
        if self.attention_chunk_frames == 0:
            raise ConfigError(f"{what}.attention_chunk_frames: must be >= 1")
