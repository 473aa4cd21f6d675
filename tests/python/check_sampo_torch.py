"""Checks the PyTorch port (`python/sampo_torch`) against what our Rust implementation computes
for the same checkpoints and clips (`eval/examples/reference_outputs.rs`, f32 on the CPU with
LibTorch's kernels): every context and future code equal, both reconstructions and the
teacher-forced logits within 1e-4, and the greedy KV-cache rollout's codes equal (its frames
within 1e-4; and the no-cache rollout's codes equal the cached one's).

    ./target/release/examples/reference_outputs --tokenizer runs/demo_tokenizer \
        --transformer runs/demo_transformer --data runs/data/metaworld32 \
        --mixture configs/mixtures/metaworld_expert.toml --out /tmp/reference_demo.safetensors
    python tests/python/check_sampo_torch.py --reference /tmp/reference_demo.safetensors \
        --tokenizer runs/demo_tokenizer --transformer runs/demo_transformer

Exit status 1, with each failed check named, when any disagrees.
"""
import argparse
import os
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file

try:
    import sampo_torch
except ImportError:  # not installed: the package beside this repository's tests
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "python"))
    import sampo_torch

TOLERANCE = 1e-4


class Checks:
    """Collects each comparison's outcome and prints one line per check."""

    def __init__(self):
        self.failures = []

    def codes(self, name, got, want):
        got, want = got.to(torch.int64), want.to(torch.int64)
        if got.shape != want.shape:
            self.fail(name, f"shape {tuple(got.shape)} vs reference {tuple(want.shape)}")
            return
        differ = int((got != want).sum())
        print(f"{name:<24} {differ:>6} of {want.numel():>6} codes differ")
        if differ:
            first = tuple(int(i) for i in (got != want).nonzero()[0])
            self.fail(name, f"{differ} codes differ, first at {first}: {int(got[first])} vs reference {int(want[first])}")

    def close(self, name, got, want, tolerance=TOLERANCE):
        if got.shape != want.shape:
            self.fail(name, f"shape {tuple(got.shape)} vs reference {tuple(want.shape)}")
            return
        gap = float((got.float() - want.float()).abs().max())
        print(f"{name:<24} max |diff| {gap:.3e} (tolerance {tolerance:.0e})")
        if not gap <= tolerance:
            self.fail(name, f"max |diff| {gap:.3e} above {tolerance:.0e}")

    def fail(self, name, message):
        self.failures.append(f"{name}: {message}")


@torch.no_grad()
def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", required=True, help="reference_outputs' safetensors file")
    parser.add_argument("--tokenizer", required=True, help="the tokenizer checkpoint (run dir, folder or file)")
    parser.add_argument("--transformer", required=True, help="the transformer checkpoint over it")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch's CPU threads; default $RAYON_NUM_THREADS (what our binaries give LibTorch), "
                             "else torch's own. Its reductions split their work by thread count: equal to the "
                             "reference's, the outputs are equal to the bit; otherwise they differ by ~1e-6")
    args = parser.parse_args()
    threads = args.threads or int(os.environ.get("RAYON_NUM_THREADS", "0") or 0)
    if threads > 0:
        torch.set_num_threads(threads)

    ref = load_file(args.reference)
    with safe_open(args.reference, framework="pt") as f:
        made_from = f.metadata() or {}
    tc = int(made_from["context_frames"])
    tok, model = sampo_torch.load(args.transformer, tokenizer=args.tokenizer, dtype=torch.float32)
    for what, loaded in (("tokenizer", tok.meta.file), ("transformer", model.meta.file)):
        named = Path(made_from.get(what, ""))
        if named.is_file() and named.resolve() != loaded.resolve():
            print(f"note: the reference was made from the {what} {named}, not {loaded}")
    frames, actions = ref["frames"], ref["actions"]
    b, t = frames.shape[:2]
    print(f"{b} clips of {t} frames ({tc} observed), actions {tuple(actions.shape)}; "
          f"tokenizer step {tok.meta.step}, transformer step {model.meta.step}; {torch.get_num_threads()} torch threads")
    check = Checks()

    coded = tok(frames, tc)
    for si, codes in enumerate(coded.context_indices):
        check.codes(f"context_codes.{si}", codes, ref[f"context_codes.{si}"])
    for si, codes in enumerate(coded.future_indices):
        check.codes(f"future_codes.{si}", codes, ref[f"future_codes.{si}"])
    check.close("recon_context", coded.recon_context, ref["recon_context"])
    check.close("recon_future", coded.recon_future, ref["recon_future"])

    clip = tok.encode_clip(frames, tc)
    logits, _ = model(clip.context_f_hat, clip.teacher_forcing, actions)
    check.close("logits", logits, ref["logits"])

    rolled = sampo_torch.rollout(tok, model, frames[:, :tc], actions, temperature=0.0)
    check.codes("rollout_codes", rolled.codes, ref["rollout_codes"])
    check.close("rollout_frames", rolled.frames, ref["rollout_frames"])
    recomputed = sampo_torch.rollout(tok, model, frames[:, :tc], actions, temperature=0.0, attention="recompute")
    check.codes("rollout (recompute)", recomputed.codes, rolled.codes)

    if check.failures:
        print(f"\nFAILED: {len(check.failures)} check(s) disagree with {args.reference}:", file=sys.stderr)
        for line in check.failures:
            print(f"  {line}", file=sys.stderr)
        sys.exit(1)
    print(f"\nok: sampo_torch matches {args.reference}")


if __name__ == "__main__":
    main()
