#!/usr/bin/env bash
# The main job, end to end on the CPU (`device = "cpu"`: torch's CPU kernels through LibTorch,
# which this build links; a plain `cargo build` falls back to burn's pure-Rust flex backend):
# real-physics Meta-World episodes rendered here once (scripts/metaworld.sh, 32 px) →
# 2-worker tokenizer training → 2-worker transformer training (MPI, through sampo-launch) →
# checkpoints → evaluation report on the held-out episodes (sampo-eval: the model's rollouts
# beside copy-last-frame and the tokenizer's ceiling, PSNR, SSIM, LPIPS, FVD, PNG grid).
# Idempotent: installs nothing twice, renders nothing that exists.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/libtorch.sh
cpu_libtorch

cargo build --release --bins "${CPU_BUILD_FEATURES[@]}"

# 6 tasks × 40 episodes (36 train, 4 test), 32 frames of 32 px each, one process per core.
data=runs/data/metaworld32
bash scripts/metaworld.sh --out "$data" --size 32 --supersample 2 --episodes 40 --jobs 2

rm -rf runs/demo_tokenizer runs/demo_decoders runs/demo_transformer runs/demo_eval
./target/release/sampo-launch --workers 2 --max-restarts 2 --config configs/runs/demo_tokenizer.toml
# Then its two decoders alone, as long again, over its frozen encoders and codebooks
# (train.decoders_only): every code stays what it was, so the transformer's task is the same,
# and the frames drawn from those codes get sharper (the future frames' PSNR 23.5 → 25.2 dB).
./target/release/sampo-launch --workers 2 --max-restarts 2 --config configs/runs/demo_tokenizer.toml \
    --set run_dir=runs/demo_decoders --set train.init_from=runs/demo_tokenizer --set train.decoders_only=true
./target/release/sampo-launch --workers 2 --max-restarts 2 --config configs/runs/demo_transformer.toml

echo "checkpoints: runs/demo_decoders/checkpoints/latest (the tokenizer), runs/demo_transformer/checkpoints/latest"

# Every test episode (4 per task), one greedy rollout each (temperature 0: on the validation
# episodes, `--split val`, it scored above sampled rollouts): 2 observed + 10 predicted frames.
./target/release/sampo-eval --checkpoint runs/demo_transformer --temperature 0 --samples 1 --context 2 --horizon 10 --out runs/demo_eval
echo "evaluation: runs/demo_eval/report.json, runs/demo_eval/grid.png (rows: truth, first sample, best sample, copy-last)"

# Last, what validation found in each run, and both runs' curves.
./target/release/sampo-plot runs/demo_tokenizer runs/demo_decoders runs/demo_transformer --out runs/curves.png
