#!/usr/bin/env bash
# The fine-tuning recipe at the demo's size, on the CPU: the demo's transformer pre-trained on
# five Meta-World tasks (configs/mixtures/metaworld_five_tasks.toml), then trained on the
# sixth, plate-slide, which it never saw (configs/runs/demo_finetune.toml), once from those
# weights (train.init_from) and once from scratch, the same steps; both scored by sampo-eval
# the same way on plate-slide's test episodes. Needs the demo's tokenizer and renders
# (bash scripts/demo.sh). Resumable: a rerun continues each unfinished run, skips finished ones.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/libtorch.sh
cpu_libtorch
cargo build --release --bins "${CPU_BUILD_FEATURES[@]}"
if [ ! -e runs/demo_tokenizer/checkpoints/latest ] || [ ! -d runs/data/metaworld32 ]; then
    echo "finetune: the demo's tokenizer and renders are missing: run bash scripts/demo.sh first" >&2
    exit 2
fi

launch() { ./target/release/sampo-launch --workers 2 --max-restarts 2 --resume "$@"; }
# Pre-training: the demo's transformer on five tasks, as the README's "Fine-tuning" comparison
# was measured: 900 steps over runs/demo_tokenizer (the demo itself now trains 1800 steps
# over the decoders trained on from it).
launch --config configs/runs/demo_transformer.toml --set run_dir=runs/finetune_pretrain \
    --set data.mixture=configs/mixtures/metaworld_five_tasks.toml --set tokenizer_checkpoint=runs/demo_tokenizer \
    --set train.steps=900 --set train.eval_every=300 --set train.checkpoint_every=300
launch --config configs/runs/demo_finetune.toml --set run_dir=runs/finetune_scratch
launch --config configs/runs/demo_finetune.toml --set run_dir=runs/finetune_tuned --set train.init_from=runs/finetune_pretrain

# One greedy rollout per test video (2 observed + 10 predicted frames), as the demo scores.
for run in scratch tuned; do
    echo "== $run"
    ./target/release/sampo-eval --checkpoint "runs/finetune_$run" --temperature 0 --samples 1 --context 2 --horizon 10 \
        --out "runs/finetune_${run}_eval"
done
./target/release/sampo-plot runs/finetune_scratch runs/finetune_tuned --out runs/finetune_curves.png
