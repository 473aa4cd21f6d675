#!/usr/bin/env bash
# The main job, end to end on the CPU (`device = "cpu"`: torch's CPU kernels through LibTorch,
# which this build links; a plain `cargo build` falls back to burn's pure-Rust flex backend):
# synthetic mixture → 2-worker tokenizer training → 2-worker transformer training (MPI,
# through sampo-launch) → checkpoints → evaluation report (sampo-eval: rollouts, PSNR, SSIM,
# LPIPS, FVD, PNG grid).
# Idempotent: installs nothing twice, regenerates nothing that exists.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/libtorch.sh
cpu_libtorch

cargo build --release --bins "${CPU_BUILD_FEATURES[@]}"

data=runs/data/synthetic
[ -d "$data/synth_push" ] || ./target/release/sampo-data synth --out "$data" --mixture configs/mixtures/synthetic.toml

rm -rf runs/tiny_tokenizer runs/tiny_transformer runs/tiny_eval
./target/release/sampo-launch --workers 2 --max-restarts 2 --config configs/runs/tiny_tokenizer.toml
./target/release/sampo-launch --workers 2 --max-restarts 2 --config configs/runs/tiny_transformer.toml

python3 - <<'PY'
import json
def val(run):
    return [m for m in map(json.loads, open(f"runs/{run}/metrics.jsonl")) if m["split"] == "val"]
t = val("tiny_tokenizer"); m = val("tiny_transformer")
print(f"tokenizer  validation PSNR {t[0]['psnr']:.2f} dB (step 0) -> {t[-1]['psnr']:.2f} dB (step {t[-1]['step']}): "
      f"context frames {t[-1]['psnr_context']:.2f} dB, future frames {t[-1]['psnr_future']:.2f} dB")
print(f"transformer validation CE  {m[0]['ce']:.3f} (step 0) -> {m[-1]['ce']:.3f} (step {m[-1]['step']}), "
      f"{100 * (1 - m[-1]['ce'] / m[0]['ce']):.0f}% lower")
print("per-scale CE at the end:", ", ".join(f"{c:.3f}" for c in m[-1]["ce_scale"]))
PY
echo "checkpoints: runs/tiny_tokenizer/checkpoints/latest, runs/tiny_transformer/checkpoints/latest"

# Every test video of the mixture (4 per dataset), 4 sampled rollouts each, 2 observed + 2
# predicted frames (the clip length the tiny configs train on).
./target/release/sampo-eval --checkpoint runs/tiny_transformer --samples 4 --context 2 --horizon 2 --out runs/tiny_eval
echo "evaluation: runs/tiny_eval/report.json, runs/tiny_eval/grid.png (rows: truth, first sample, best sample, copy-last)"

./target/release/sampo-data prompts --data "$data" --mixture configs/mixtures/synthetic.toml --context 4 --clips 6 --out runs/prompts.png
