#!/usr/bin/env bash
# SAMPO-S and -B transformer training steps on one GPU against the PyTorch reference
# (bench/python/torch_step.py: same model, shapes, loss and AdamW; bf16 autocast, SDPA), on
# the same GPU in the same run.
#
#   bash bench/gpu.sh build          # here: cargo build --features cuda → bench/bin/
#   bash bench/gpu.sh run [OUT_DIR]  # on the GPU machine (no Rust needed; PyTorch for the reference)
#
# `run` prints a table (tokens/s each, ratio, MFU against 989 TFLOP/s bf16 dense H100 SXM, peak
# memory) and leaves the JSON lines in OUT_DIR (default runs/gpu_bench).
set -euo pipefail
cd "$(dirname "$0")/.."

case "${1:-run}" in
build)
    export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target-gpu}"
    cargo build --release --features cuda -p sampo-bench --bin bench-gpu
    cargo build --release --features cuda -p sampo-trainer --bin sampo-train
    mkdir -p bench/bin
    for b in bench-gpu sampo-train; do
        cp "$CARGO_TARGET_DIR/release/$b" bench/bin/ && strip bench/bin/$b
    done
    ls -la bench/bin
    ;;
run)
    out="${2:-runs/gpu_bench}"
    mkdir -p "$out"
    py="${PYTHON:-/opt/torch/.venv/bin/python}"
    # NVRTC for burn's CUDA backend: the toolkit's, or the one PyTorch's wheels ship.
    nvrtc=$(dirname "$( (ls /usr/local/cuda/lib64/libnvrtc.so* 2>/dev/null; find / -name 'libnvrtc.so*' 2>/dev/null) | head -1)")
    export LD_LIBRARY_PATH="$nvrtc:${LD_LIBRARY_PATH:-}"
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/gpu.txt"
    peak() { # runs "$@" while sampling the GPU's used memory; prints the peak MiB to fd 3
        local f; f=$(mktemp)
        (while true; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits >> "$f"; sleep 0.2; done) &
        local sampler=$!
        local rc=0; "$@" || rc=$?
        kill $sampler; wait $sampler 2>/dev/null || true
        sort -n "$f" | tail -1 >&3; rm -f "$f"; return $rc
    }
    : > "$out/results.jsonl"
    for size in S B; do
        depth=$([ $size = S ] && echo 12 || echo 16)
        mib=$( { peak "$py" bench/python/torch_step.py --depth $depth --batch 16 > "$out/torch_$size.json"; } 3>&1 )
        echo "{\"size\": \"$size\", \"impl\": \"pytorch\", \"smi_peak_mib\": $mib, \"run\": $(cat "$out/torch_$size.json")}" >> "$out/results.jsonl"
        mib=$( { peak bench/bin/bench-gpu --device cuda:0 --sizes $size --batch 16 > "$out/sampo_$size.json"; } 3>&1 )
        echo "{\"size\": \"$size\", \"impl\": \"sampo\", \"smi_peak_mib\": $mib, \"run\": $(cat "$out/sampo_$size.json")}" >> "$out/results.jsonl"
    done
    "$py" - "$out/results.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
by = {(r["size"], r["impl"]): r for r in rows}
print("| size | seq | ours tokens/s | PyTorch tokens/s | ratio | our MFU | PyTorch MFU | our peak GiB | PyTorch peak GiB |")
print("|---|---|---|---|---|---|---|---|---|")
for size in ["S", "B"]:
    o, t = by[(size, "sampo")], by[(size, "pytorch")]
    mfu = lambda r: r["run"]["flops_per_step"] / r["run"]["step_s"] / 989e12
    print(f"| {size} | {o['run']['seq_len']} | {o['run']['tokens_per_s']:.0f} | {t['run']['tokens_per_s']:.0f} | "
          f"{o['run']['tokens_per_s'] / t['run']['tokens_per_s']:.3f} | {100 * mfu(o):.1f}% | {100 * mfu(t):.1f}% | "
          f"{o['smi_peak_mib'] / 1024:.1f} | {t['smi_peak_mib'] / 1024:.1f} |")
PY
    ;;
*)
    echo "usage: bash bench/gpu.sh build | run [OUT_DIR]" >&2
    exit 2
    ;;
esac
