"""SAMPO world models in PyTorch: the trained checkpoints of the Rust trainer (`runs/NAME/`)
rebuilt as `torch.nn.Module`s, with the same parameter names, so that researchers can run,
probe and fine-tune them from Python.

Brief overview
- `load(path)`: a run dir, checkpoint folder or `model.safetensors` → `AsymmetricTokenizer`,
  or `(AsymmetricTokenizer, SampoTransformer)` for a transformer checkpoint.
- `AsymmetricTokenizer`: frames → context codes over all scales and future codes over sparse
  scales, and back (`forward`, `encode_context`, `encode_clip`, `decode_future`).
- `SampoTransformer`: teacher-forced logits under the block-causal mask (`forward`), and the
  KV-cached scale-by-scale path a rollout runs.
- `rollout(tok, model, context, actions, temperature=0, ...)`: predicted frames and codes.
- `TokenizerConfig`, `TransformerConfig`: the configs in a checkpoint's header.

On the CPU in f32 the codes, and the greedy rollout's picks, are the Rust implementation's
exactly (`tests/python/check_sampo_torch.py` checks it against `reference_outputs`).

```python
import torch, sampo_torch
tok, model = sampo_torch.load("runs/demo_transformer")        # its tokenizer from config.json
frames = torch.rand(1, 5, 3, 32, 32) * 2 - 1                   # [batch, T, 3, H, W] in [-1, 1]
actions = torch.zeros(1, 3, model.config.action_dim)           # leading into each future frame
out = sampo_torch.rollout(tok, model, frames[:, :2], actions)  # greedy
out.frames.shape, out.codes.shape                              # [1, 3, 3, 32, 32], [1, 3, N]
```
"""
from .checkpoint import CheckpointMeta, SampoCheckpointError, load, read_meta, resolve
from .config import ConfigError, TokenizerConfig, TransformerConfig
from .quant import MultiScaleQuantizer
from .rollout import Rollout, rollout
from .sample import sample_codes
from .tokenizer import AsymmetricTokenizer, ClipCodes, TokenizerOutput
from .transformer import KvCache, SampoTransformer

__all__ = [
    "AsymmetricTokenizer", "CheckpointMeta", "ClipCodes", "ConfigError", "KvCache", "MultiScaleQuantizer",
    "Rollout", "SampoCheckpointError", "SampoTransformer", "TokenizerConfig", "TokenizerOutput",
    "TransformerConfig", "load", "read_meta", "resolve", "rollout", "sample_codes",
]
__version__ = "0.1.0"
