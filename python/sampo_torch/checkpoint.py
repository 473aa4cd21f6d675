"""Finding and loading SAMPO checkpoints: a run dir (`config.json`, `checkpoints/step_XXXXXXXX/`
folders, of which the newest whose manifest checks out is used), a checkpoint folder, or its
`model.safetensors` (bf16 tensors with PyTorch names and layouts; the header's metadata holds `stage`, `step`,
`tokenizer_config` and, for a transformer, `transformer_config`, from which the module is
rebuilt: the file alone is enough).
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file

from .config import ConfigError, TokenizerConfig, TransformerConfig
from .tokenizer import AsymmetricTokenizer
from .transformer import SampoTransformer

MODEL_FILE = "model.safetensors"
MANIFEST = "manifest.json"
PathLike = Union[str, os.PathLike]


class SampoCheckpointError(Exception):
    """A checkpoint that cannot be found or loaded; the message names the path."""


@dataclass(frozen=True)
class CheckpointMeta:
    """What a `model.safetensors` says about itself."""

    file: Path
    stage: str
    step: int
    tokenizer: TokenizerConfig
    transformer: Optional[TransformerConfig]
    tokenizer_sha256: Optional[str] = None
    """For a transformer: the sha256 of the tokenizer weights it was trained over."""
    model_sha256: Optional[str] = None
    """The file's own sha256, where its folder's manifest vouched for it."""

    @property
    def run_dir(self) -> Optional[Path]:
        """The run dir the checkpoint folder lies in (`RUN/checkpoints/step_X/model.safetensors`)."""
        run = self.file.parent.parent.parent
        return run if self.file.parent.parent.name == "checkpoints" and (run / "config.json").is_file() else None


def resolve(path: PathLike) -> Path:
    """The `model.safetensors` that `path` names: the file itself, a checkpoint folder's, or a
    run dir's newest valid one. A folder's `manifest.json` (the trainer writes it last) must
    list the file with its size and sha256, as the trainer checks before it resumes or
    evaluates: a torn or damaged checkpoint is refused, and in a run dir skipped for the
    next newest, with a warning."""
    return _resolve(path)[0]


def _resolve(path: PathLike) -> tuple[Path, Optional[str]]:
    """`resolve`, and the file's sha256 where a manifest vouched for it."""
    p = Path(path)
    if p.is_file():
        return p, _verify(p.parent) if (p.parent / MANIFEST).is_file() else None
    if not p.is_dir():
        raise SampoCheckpointError(f"{p}: no such checkpoint file, checkpoint folder or run dir")
    if (p / MODEL_FILE).is_file():
        return p / MODEL_FILE, _verify(p)
    checkpoints = p / "checkpoints"
    if not checkpoints.is_dir():
        raise SampoCheckpointError(f"{p}: neither a checkpoint folder (no {MODEL_FILE}) nor a run dir (no checkpoints/)")
    steps = sorted((d for d in checkpoints.glob("step_*") if d.is_dir() and not d.name.endswith(".tmp")), reverse=True)
    for d in steps:
        try:
            return d / MODEL_FILE, _verify(d)
        except SampoCheckpointError as e:
            warnings.warn(f"skipping checkpoint: {e}")
    raise SampoCheckpointError(f"{p}: no valid checkpoint in {checkpoints}")


def _verify(folder: Path) -> str:
    """Checks the folder's `model.safetensors` against its `manifest.json`; its sha256."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        entry = next(e for e in manifest["files"] if e["file"] == MODEL_FILE)
    except (OSError, ValueError, KeyError, TypeError, StopIteration) as e:
        raise SampoCheckpointError(f"{folder}: no valid {MANIFEST} listing {MODEL_FILE} ({e!r}); the checkpoint is incomplete") from e
    file = folder / MODEL_FILE
    size = file.stat().st_size if file.is_file() else None
    if size != entry["size"]:
        raise SampoCheckpointError(f"{file}: size differs from {MANIFEST} (expected {entry['size']}, found {size})")
    found = _sha256(file)
    if found != entry["sha256"]:
        raise SampoCheckpointError(f"{file}: sha256 differs from {MANIFEST} (expected {entry['sha256']}, found {found})")
    return found


def _sha256(file: Path) -> str:
    digest = hashlib.sha256()
    with open(file, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_meta(path: PathLike) -> CheckpointMeta:
    """The header of the checkpoint `path` names (its tensors are not read)."""
    file, sha256 = _resolve(path)
    try:
        with safe_open(str(file), framework="pt") as f:
            header = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise SampoCheckpointError(f"{file}: not a safetensors file ({e})") from e
    for key in ("stage", "tokenizer_config"):
        if key not in header:
            raise SampoCheckpointError(f"{file}: no {key!r} in its metadata (not a SAMPO checkpoint?)")
    stage = header["stage"]
    if stage not in ("tokenizer", "transformer"):
        raise SampoCheckpointError(f"{file}: stage {stage!r} is neither 'tokenizer' nor 'transformer'")
    try:
        tokenizer = TokenizerConfig.from_json(header["tokenizer_config"])
        transformer = None
        if stage == "transformer":
            if "transformer_config" not in header:
                raise SampoCheckpointError(f"{file}: a transformer checkpoint without 'transformer_config' in its metadata")
            transformer = TransformerConfig.from_json(header["transformer_config"])
    except (ConfigError, json.JSONDecodeError, TypeError) as e:
        raise SampoCheckpointError(f"{file}: metadata: {e}") from e
    step = int(header["step"]) if header.get("step", "").isdigit() else 0
    return CheckpointMeta(file=file, stage=stage, step=step, tokenizer=tokenizer, transformer=transformer,
                          tokenizer_sha256=header.get("tokenizer_sha256"), model_sha256=sha256)


def _count_and_first_three(names: list[str]) -> str:
    shown = ", ".join(names[:3]) + (", …" if len(names) > 3 else "")
    return f"{len(names)} tensor{'s' if len(names) != 1 else ''} ({shown})"


def _load_weights(module: torch.nn.Module, meta: CheckpointMeta, dtype: torch.dtype, device) -> torch.nn.Module:
    """The file's tensors into `module` (every parameter present, every tensor used), then the
    module in `dtype` on `device`, in eval mode."""
    state = load_file(str(meta.file))
    want = set(module.state_dict())
    missing, unused = sorted(want - set(state)), sorted(set(state) - want)
    if missing or unused:
        what = f"{_count_and_first_three(missing)} missing" if missing else f"{_count_and_first_three(unused)} fit no parameter"
        raise SampoCheckpointError(f"{meta.file}: the model's structure differs from the checkpoint's: {what}")
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise SampoCheckpointError(f"{meta.file}: tensors that do not load: {e}") from e
    module.meta = meta
    return module.to(device=device, dtype=dtype).eval()


def _tokenizer_source(meta: CheckpointMeta, cwd: Path) -> Path:
    """The tokenizer checkpoint a transformer run was trained over: its `config.json`'s
    `tokenizer_checkpoint`, relative to the directory the run was launched from (tried as the
    current directory, then each folder above the run dir)."""
    run = meta.run_dir
    if run is None:
        raise SampoCheckpointError(f"{meta.file}: not inside a run dir, so its tokenizer is unknown: pass tokenizer=")
    config = json.loads((run / "config.json").read_text())
    named = config.get("tokenizer_checkpoint")
    if not named:
        raise SampoCheckpointError(f"{run / 'config.json'}: no tokenizer_checkpoint: pass tokenizer=")
    named = Path(named)
    if named.is_absolute():
        candidates = [named]
    else:
        candidates = [cwd / named] + [base / named for base in run.resolve().parents]
    for c in candidates:
        if c.exists():
            return c
    raise SampoCheckpointError(f"{run / 'config.json'}: tokenizer_checkpoint {str(named)!r} is not found relative to "
                               f"{cwd} or any folder above {run}: pass tokenizer=")


def _config_difference(recorded: TokenizerConfig, found: TokenizerConfig) -> str:
    keys = [k for k in recorded.__dataclass_fields__ if getattr(recorded, k) != getattr(found, k)]
    return "; ".join(f"{k} = {getattr(recorded, k)!r} in its header, {getattr(found, k)!r} in the tokenizer's" for k in keys)


def load(path: PathLike, tokenizer: Union[None, PathLike, AsymmetricTokenizer] = None,
         dtype: torch.dtype = torch.float32, device: Union[str, torch.device] = "cpu"):
    """Rebuilds a SAMPO model from its checkpoint, in eval mode.

    `path`: a run dir, a checkpoint folder or a `model.safetensors`. Returns the
    `AsymmetricTokenizer` of a tokenizer checkpoint, or `(tokenizer, transformer)` of a
    transformer checkpoint, whose tokenizer is `tokenizer` (a checkpoint path or a loaded
    tokenizer) or else the run's `tokenizer_checkpoint`; it must have the tokenizer config
    the transformer's header records. Weights are bf16 on disk and load into `dtype`.
    """
    meta = read_meta(path)
    if meta.stage == "tokenizer":
        if tokenizer is not None:
            raise ValueError(f"{meta.file} is a tokenizer checkpoint: tokenizer= is for a transformer's")
        return _load_weights(AsymmetricTokenizer(meta.tokenizer), meta, dtype, device)

    if isinstance(tokenizer, AsymmetricTokenizer):
        tok, where = tokenizer, getattr(getattr(tokenizer, "meta", None), "file", "the tokenizer given")
        tok_cfg = tokenizer.config
    else:
        source = Path(tokenizer) if tokenizer is not None else _tokenizer_source(meta, Path.cwd())
        tok_meta = read_meta(source)
        if tok_meta.stage != "tokenizer":
            raise SampoCheckpointError(f"{tok_meta.file}: a {tok_meta.stage} checkpoint, where {meta.file} needs its tokenizer")
        tok, where, tok_cfg = None, tok_meta.file, tok_meta.tokenizer
        # The same config retrained gives other codes: the header names the weights it means.
        if meta.tokenizer_sha256 is not None and (tok_meta.model_sha256 or _sha256(tok_meta.file)) != meta.tokenizer_sha256:
            raise SampoCheckpointError(f"{tok_meta.file}: not the tokenizer {meta.file} was trained over (its header names "
                                       f"weights of sha256 {meta.tokenizer_sha256}): retrained since?")
    if tok_cfg != meta.tokenizer:
        raise SampoCheckpointError(f"{meta.file} was trained over another tokenizer than {where}: "
                                   f"{_config_difference(meta.tokenizer, tok_cfg)}")
    if tok is None:
        tok = _load_weights(AsymmetricTokenizer(tok_meta.tokenizer), tok_meta, dtype, device)
    model = _load_weights(SampoTransformer(meta.transformer, meta.tokenizer), meta, dtype, device)
    return tok, model
