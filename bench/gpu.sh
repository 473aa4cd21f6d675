#!/usr/bin/env bash
# SAMPO-S and -B transformer training steps on one GPU against the PyTorch reference
# (bench/python/torch_step.py: same model, shapes, loss and AdamW; bf16 autocast, SDPA), on
# the same GPU in the same run.
#
#   bash bench/gpu.sh build            # here: cargo build --features tch → bench/bin/
#   bash bench/gpu.sh check            # CI: the GPU code path compiles, the torch islands pass on CPU
#   bash bench/gpu.sh dry-run [OUT]    # here, after build: the recipe's stages, 2 steps each, on LibTorch's CPU
#   bash bench/gpu.sh cpu [OUT]        # here: the tiny step on flex and LibTorch's CPU against PyTorch's
#   bash bench/gpu.sh run [OUT_DIR] [BENCH_GPU_ARGS…]  # on the GPU machine (no Rust; its PyTorch for the reference): ours with and without --cuda-graphs, eager, compiled, reduce-overhead
#   bash bench/gpu.sh chunks [OUT_DIR] # on the GPU machine: our step at each attention_chunk_frames
#   bash bench/gpu.sh train [OUT_DIR]  # on the GPU machine: configs/runs/gpu_S_transformer.toml, and bench-gpu at its shapes
#   bash bench/gpu.sh test             # on the GPU machine: the LibTorch tests (fused attention)
#   bash bench/gpu.sh all [OUT_DIR]    # on the GPU machine: test, train and run in one go, OUT_DIR.tar.gz
#   bash bench/gpu.sh nccl             # on the GPU machine: bench-nccl, the device all-reduce
#   bash bench/gpu.sh pack DIR [NAME…] # here, after build: bench/bin's binaries (or those NAMEs) xz-packed into DIR
#   bash bench/gpu.sh unpack DIR       # on the GPU machine: DIR's binaries back into bench/bin
#   bash bench/gpu.sh recipe STAGE     # on the GPU machine: the Meta-World recipe (tokenizer, transformer, eval, all, finetune)
#   bash bench/gpu.sh sweep-budget OUT S  # on the GPU machine: each size's tokens/s, the budget S seconds allow
#   bash bench/gpu.sh sweep OUT S [TOKENS]  # on the GPU machine: SAMPO-S/B/L over the recipe's tokenizer, S seconds a call
#   bash bench/gpu.sh tokenizer [OUT]  # on the GPU machine: the tokenizer's training step, ours against PyTorch
#   bash bench/gpu.sh max-batch [OUT]  # on the GPU machine: the largest batch per size, with and without activation checkpointing
#   bash bench/gpu.sh rollout          # on the GPU machine: BAIR-protocol rollouts, ours against PyTorch
#   bash bench/gpu.sh profile [OUT] [SIZE]  # on the GPU machine: the step's kernels, ours beside PyTorch eager and compiled
#   bash bench/gpu.sh profile-rollout [OUT] # on the GPU machine: the same for a rollout and its tokenizer work
#   bash bench/gpu.sh scale [OUT_DIR]  # on a GPU host: SAMPO-B data-parallel on 1, 2, 4, 8 GPUs
#
# The GPU build leaves MPI out (the GPU machine has no Open MPI; one GPU needs no collective).
# The build links the libtorch of the PyPI torch wheel the GPU machine runs (2.11.0), unpacked
# once into .tools/libtorch (torch-sys 0.22 expects 2.9: its version check is bypassed, and the
# run below is the proof that it works); at run time the GPU machine's own torch/lib is used.
#
# `run` prints a table (tokens/s each, ratio, MFU against 989 TFLOP/s bf16 dense H100 SXM, peak
# memory) and leaves the JSON lines in OUT_DIR (default runs/gpu_bench).
set -euo pipefail

# The GPU recipe's 240 Meta-World episodes at 64 px: $SAMPO_DATA, else the renders of
# `bash scripts/metaworld.sh --out runs/data/metaworld64 --size 64 --episodes 40 --jobs 2`,
# else a copy kept beside the checkout.
recipe_data() {
    local d
    for d in "${SAMPO_DATA:-}" runs/data/metaworld64 ../shared/data/metaworld-expert; do
        [ -n "$d" ] && [ -d "$d" ] && { echo "$d"; return; }
    done
    echo "gpu.sh: no Meta-World episodes: set SAMPO_DATA, or render them with" \
        "bash scripts/metaworld.sh --out runs/data/metaworld64 --size 64 --episodes 40 --jobs 2" >&2
    return 1
}
cd "$(dirname "$0")/.."

# RECIPE_SET="key=value …": --set overrides that every training stage below appends to its own.
recipe_sets=()
for kv in ${RECIPE_SET:-}; do recipe_sets+=(--set "$kv"); done

# The GPU machine's PyTorch: its python for the reference, its libtorch for our binaries, the
# NVRTC its wheel brought (what compiles our fused kernels) and its NCCL (as libnccl.so, the
# name cudarc opens).
torch_libs() {
    py="${PYTHON:-python3}"
    local site nccl nvrtc
    site=$("$py" -c 'import torch, os; print(os.path.dirname(os.path.dirname(torch.__file__)))')
    export LD_LIBRARY_PATH="$site/torch/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    nvrtc=$(find "$site/nvidia" -name 'libnvrtc.so.*' 2>/dev/null | head -1)
    if [ -n "$nvrtc" ]; then
        export LD_LIBRARY_PATH="$(dirname "$nvrtc"):$LD_LIBRARY_PATH"
    fi
    nccl=$(find "$site/nvidia" -name 'libnccl.so*' 2>/dev/null | head -1)
    if [ -n "$nccl" ]; then
        mkdir -p runs/nccl_lib && ln -sf "$nccl" runs/nccl_lib/libnccl.so
        export LD_LIBRARY_PATH="$PWD/runs/nccl_lib:$LD_LIBRARY_PATH"
    fi
}

# The start of a stage on the GPU machine: its output folder OUT, torch's libraries, and the
# card's name in OUT/gpu.txt for the record.
on_gpu() {
    mkdir -p "$1"
    torch_libs
    nvidia-smi --query-gpu=name --format=csv,noheader | tee "$1/gpu.txt"
}

# fetch_libtorch (the GPU build's libtorch) and cpu_libtorch (the CPU build's).
source scripts/libtorch.sh

# cpu_libtorch for binaries built against the full libtorch (bench/bin): they link
# libtorch_cuda and libc10_cuda for entry points the CPU device never calls (CUDA graphs,
# streams, the caching allocator, cuBLAS's handle). On a machine without CUDA one stub stands
# in for both, made from the CUDA symbols the binaries ask for and LibTorch's CPU libraries
# lack: each function aborts, the allocator (a variable) is null, and `warp_size` says 32, as a
# static initialiser asks it.
cpu_libtorch_for_gpu_binaries() {
    cpu_libtorch
    local stub=.tools/libtorch-cpu/stub lib=.tools/libtorch-cpu/lib
    mkdir -p "$stub"
    comm -23 <(nm -D --undefined-only bench/bin/* 2>/dev/null | awk '$1 == "U" && /cuda|CUDA/ {print $2}' | sort -u) \
        <(nm -D --defined-only "$lib/libtorch_cpu.so" "$lib/libc10.so" 2>/dev/null | awk 'NF == 3 {print $3}' | sort -u) |
        awk 'BEGIN {print "#include <stdlib.h>"}
             /^_ZN2at4cuda9warp_sizeEv$/ {print "int " $1 "(void) { return 32; }"; next}
             /CUDACachingAllocator9allocatorE$/ {print "void *" $1 " = 0;"; next}
             {print "void " $1 "(void) { abort(); }"}' > "$stub/cuda_stub.c"
    for name in libtorch_cuda.so libc10_cuda.so; do
        cc -shared -fPIC "$stub/cuda_stub.c" -o "$stub/$name" -Wl,-soname,$name
    done
    on_library_path "$PWD/$stub"
}

case "${1:-run}" in
check)
    # CI, without a GPU: the GPU build's crates and binaries compile (as unit-test harnesses,
    # so nothing lands on the CPU build's target/release/ binaries), and their unit tests pass
    # on LibTorch's CPU device, the LibTorch islands (torch's fused ops in burn's graph)
    # against burn's composed ops among them, and our fused kernels' source compiles (NVRTC)
    # and runs on the host as torch's ops do. In the workspace's own target dir: what this
    # build shares with the CPU one (gemm, burn's flex and autodiff backends, tokio, the TLS
    # stack, …) is compiled once.
    cpu_libtorch
    fetch_nvrtc
    cargo test --release --no-default-features --features sampo-bench/nccl,sampo-eval/tch,sampo-ops/nvrtc \
        -p sampo-ops -p sampo-trainer -p sampo-bench -p sampo-eval --lib --bins
    ;;
build)
    export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target-gpu}"
    fetch_libtorch
    fetch_cuda_headers
    export LIBTORCH="$PWD/.tools/libtorch" LIBTORCH_BYPASS_VERSION_CHECK=1
    cargo build --release --no-default-features --features nccl,cuda -p sampo-bench --bin bench-gpu --bin bench-nccl --bin bench-rollout
    cargo build --release --no-default-features --features nccl,cuda -p sampo-trainer --bin sampo-train
    cargo build --release --features cuda -p sampo-eval --bin sampo-eval
    mkdir -p bench/bin
    for b in bench-gpu bench-nccl bench-rollout sampo-train sampo-eval; do
        cp "$CARGO_TARGET_DIR/release/$b" bench/bin/ && strip bench/bin/$b
    done
    # The ops unit tests linked against libtorch (`torch::tests` need it to run).
    tests=$(cargo test --release --no-default-features --features cuda -p sampo-ops --lib --no-run 2>&1 \
        | sed -n 's/.*Executable .*(\(.*\))$/\1/p')
    cp "$tests" bench/bin/ops-tests && strip bench/bin/ops-tests
    # The trainer's LibTorch tests (the recorded micro-step against the run one).
    tests=$(cargo test --release --no-default-features --features cuda -p sampo-trainer --lib --no-run 2>&1 \
        | sed -n 's/.*Executable .*(\(.*\))$/\1/p')
    cp "$tests" bench/bin/trainer-tests && strip bench/bin/trainer-tests
    # sampo-data and sampo-launch link neither LibTorch nor MPI: the workspace's own builds run
    # there as they are (one worker is started without mpirun, which that machine lacks).
    (unset CARGO_TARGET_DIR; cargo build --release -p sampo-data --bin sampo-data -p sampo-launch --bin sampo-launch)
    for b in sampo-data sampo-launch; do cp "target/release/$b" bench/bin/ && strip "bench/bin/$b"; done
    ls -la bench/bin
    ;;
cpu)
    # Here: the tiny transformer step on this machine's CPU, ours on flex and on LibTorch's CPU
    # device (the CPU build's `device = "cpu"`, which scripts/demo.sh and scripts/test.sh build)
    # against bench/python/torch_step.py on PyTorch's CPU, all on the same threads (PYTHON: a
    # python with torch) and all in f32 (bf16 autocast on a CPU without bf16 arithmetic is
    # emulated, many times slower: no peer would train so). Batches 4 and 8, ROUNDS rounds
    # (default 3) of all three back to back: a shared VM's speed drifts by more than the
    # difference measured, so each backend's median round is what the table compares.
    out="${2:-runs/cpu_bench}"
    mkdir -p "$out"
    cpu_libtorch
    cargo build --release --bins "${CPU_BUILD_FEATURES[@]}"
    threads=$(nproc)
    : > "$out/results.jsonl"
    for batch in 4 8; do
        for round in $(seq "${ROUNDS:-3}"); do
            for dev in flex libtorch-cpu; do
                RAYON_NUM_THREADS=$threads target/release/bench-gpu --device $dev --sizes tiny --precision f32 --frames 4 --batch $batch --steps 20 \
                    | sed "s/^{/{\"backend\": \"$dev\", \"round\": $round, /" >> "$out/results.jsonl"
            done
            OMP_NUM_THREADS=$threads "${PYTHON:-python3}" bench/python/torch_step.py --depth 2 --frames 4 --device cpu --precision f32 --batch $batch --steps 20 \
                | sed "s/^{/{\"backend\": \"pytorch\", \"round\": $round, /" >> "$out/results.jsonl"
        done
    done
    python3 bench/python/cpu_table.py "$out/results.jsonl" "$threads"
    ;;
dry-run)
    # Here, without a GPU: the recipe's three stages, 2 steps of 2 clips each, through the
    # bench/bin binaries on LibTorch's CPU device (device = "libtorch-cpu"): the GPU code path
    # end to end before it spends GPU time.
    cpu_libtorch_for_gpu_binaries
    out="${2:-runs/dry_run}"
    data="$(recipe_data)"
    rm -rf "$out" && mkdir -p "$out"
    # f32: LibTorch's bf16 matmuls on this CPU take minutes a step.
    short=(--set device=libtorch-cpu --set train.precision=f32 --set "data.root=$data" --set train.steps=2 --set train.batch_size=2
        --set train.eval_batches=1 --set train.log_every=1)
    bench/bin/sampo-train --config configs/runs/metaworld_tokenizer.toml "${short[@]}" --set "run_dir=$out/tokenizer" 2>&1 | tail -2
    bench/bin/sampo-train --config configs/runs/metaworld_transformer.toml "${short[@]}" --set "run_dir=$out/transformer" \
        --set "tokenizer_checkpoint=$out/tokenizer" 2>&1 | tail -2
    bench/bin/sampo-eval --device libtorch-cpu --checkpoint "$out/transformer" --data "$data" --context 2 --horizon 10 \
        --samples 2 --batch 2 --videos 2 --out "$out/eval" 2>&1 | tail -3
    ;;
test)
    torch_libs
    # The fused kernels' host run needs a C++ compiler, which a GPU machine may lack: there the
    # kernel itself runs, so that test is left to CI's `check`.
    host=()
    command -v c++ >/dev/null || host=(--skip _on_the_host_matches_torchs_ops)
    # Both binaries run whatever the first returns: a GPU call is too dear to learn one half.
    rc=0
    bench/bin/ops-tests torch:: checkpoint:: graph:: attention:: ${host[@]+"${host[@]}"} || rc=$?
    # The trainer's tests read configs/ from the repository they run in; the bit-for-bit one
    # runs under torch's deterministic algorithms, which want cuBLAS's fixed workspaces.
    SAMPO_REPO="$PWD" CUBLAS_WORKSPACE_CONFIG=:4096:8 bench/bin/trainer-tests libtorch_step_tests || rc=$?
    exit $rc
    ;;
all)
    # The step's whole record in one call, most telling first (each part goes on when one
    # before it fails), packed into one file as it grows: a call cut short still leaves
    # what it measured.
    out="${2:-runs/gpu_all}"
    mkdir -p "$out"
    pack() { tar -czf "$out.tar.gz" -C "$(dirname "$out")" "$(basename "$out")"; }
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/gpu.txt"
    { bash "$0" test > "$out/test.txt" 2>&1; echo "test rc $?" >> "$out/test.txt"; } || true
    grep -E "test result|FAILED|rc " "$out/test.txt" || true
    pack
    bash "$0" train "$out/train" > "$out/train.txt" 2>&1 || echo "train failed" >> "$out/train.txt"
    rm -rf "$out/train/run/checkpoints"
    tail -1 "$out/train.txt"
    pack
    bash "$0" run "$out/run" > "$out/run.txt" 2>&1 || echo "run failed" >> "$out/run.txt"
    tail -19 "$out/run.txt"
    pack
    ;;
pack)
    # For a GPU machine without Rust: the built binaries, each xz-compressed (about a quarter
    # of their size), into a folder to copy there; `unpack` puts them back into bench/bin.
    dir="${2:?usage: bash bench/gpu.sh pack DIR [NAME…]}"
    names=("${@:3}")
    [ ${#names[@]} -gt 0 ] || names=($(ls bench/bin))
    mkdir -p "$dir"
    for name in "${names[@]}"; do
        xz -T2 -6 -c "bench/bin/$name" > "$dir/$name.xz"
    done
    du -sh "$dir"
    ;;
unpack)
    dir="${2:?usage: bash bench/gpu.sh unpack DIR}"
    mkdir -p bench/bin
    for packed in "$dir"/*.xz; do
        name=$(basename "$packed" .xz)
        xz -d -c "$packed" > "bench/bin/$name" && chmod +x "bench/bin/$name"
    done
    ls bench/bin
    ;;
nccl)
    torch_libs
    nvidia-smi --query-gpu=name --format=csv,noheader
    gpus=$(nvidia-smi --query-gpu=name --format=csv,noheader | wc -l)
    # Several GPUs: one rank each under mpirun (needs a build with --features nccl,mpi).
    if [ "$gpus" -gt 1 ] && command -v mpirun > /dev/null; then
        mpirun --allow-run-as-root --bind-to none -np "$gpus" -x LD_LIBRARY_PATH -x NCCL_NVLS_ENABLE=0 bench/bin/bench-nccl "${@:2}"
    else
        NCCL_NVLS_ENABLE=0 bench/bin/bench-nccl "${@:2}"
    fi
    ;;
scale)
    # SAMPO-B, bf16, 16 clips per GPU, 50 steps with the NCCL all-reduce, on 1 GPU and on as many
    # of 2, 4, 8 as the host has (one rank per GPU under mpirun: a build with --features nccl,mpi).
    torch_libs
    out="${2:-runs/gpu_scale}"
    mkdir -p "$out"
    gpus=$(nvidia-smi --query-gpu=name --format=csv,noheader | tee "$out/gpu.txt" | wc -l)
    for n in 1 2 4 8; do
        [ "$n" -le "$gpus" ] || break
        launch=()
        [ "$n" = 1 ] || launch=(mpirun --allow-run-as-root --bind-to none -np "$n" -x LD_LIBRARY_PATH -x NCCL_NVLS_ENABLE)
        NCCL_NVLS_ENABLE=0 ${launch[@]+"${launch[@]}"} bench/bin/bench-gpu --device cuda --sizes B --precision bf16 \
            --batch 16 --steps 50 --reduce nccl > "$out/ranks_$n.json"
    done
    "$py" - "$out" <<'PY'
import json, pathlib, sys
runs = sorted((json.loads(p.read_text()) for p in pathlib.Path(sys.argv[1]).glob("ranks_*.json")), key=lambda r: r["ranks"])
one = runs[0]["step_s"]
print("| GPUs | step s | steps/s | scaling efficiency | all-reduce share | weights equal across ranks |")
print("|---|---|---|---|---|---|")
for r in runs:
    print(f"| {r['ranks']} | {r['step_s']:.3f} | {1 / r['step_s']:.2f} | {100 * one / r['step_s']:.1f}% | "
          f"{100 * r['reduce_s'] / r['step_s']:.1f}% | {r['params_equal_across_ranks']} |")
PY
    ;;
train)
    out="${2:-runs/gpu_train}"
    mkdir -p "$out"
    torch_libs
    nvidia-smi --query-gpu=name --format=csv,noheader | tee "$out/gpu.txt"
    # A larger synthetic mixture than the CPU demo's (512 training episodes per dataset): an
    # 86 M-parameter model memorises 32 episodes within 100 steps.
    data=runs/data/synthetic_512
    [ -d "$data/synth_push" ] || bench/bin/sampo-data synth --out "$data" --mixture configs/mixtures/synthetic.toml --episodes 512 --test-episodes 8 > /dev/null
    # The run tokenizes over the demo's tiny tokenizer; on a fresh checkout it is trained here,
    # on the GPU (its 200 steps take seconds there, minutes on the CPU).
    [ -e runs/tiny_tokenizer/checkpoints/latest ] ||
        bench/bin/sampo-train --config configs/runs/tiny_tokenizer.toml --set device=cuda --set "data.root=$data" 2>&1 | tail -3
    # The benchmark's step at the run's shapes (tiny tokenizer, 8 frames, batch 16, bf16) and
    # with the run's dropout, before the run and after it (a shared card's speed drifts): the
    # trainer's tokens/s should be the benchmark's, less what the run adds to each step (the
    # loss parts riding back with the norm, the batches prepared beside it). After the run,
    # the same step without dropout, as the PyTorch comparison times it.
    same=(--device cuda:0 --sizes S --precision bf16 --batch 16 --frames 8 --steps 50 --tokenizer configs/tokenizer/tiny.toml)
    bench/bin/bench-gpu "${same[@]}" --dropout config > "$out/bench_same_shapes_before.json"
    bench/bin/sampo-train --config configs/runs/gpu_S_transformer.toml --set "run_dir=$out/run" --set "data.root=$data" 2>&1 | tail -20
    rm -rf "$out/run/checkpoints"
    bench/bin/bench-gpu "${same[@]}" --dropout config --train-run "$out/run" > "$out/bench_same_shapes.json"
    bench/bin/bench-gpu "${same[@]}" --dropout 0 > "$out/bench_same_shapes_no_dropout.json"
    "$py" - "$out" <<'PY'
import json, sys
d = sys.argv[1]
before, after, no_dropout = (json.load(open(f"{d}/{f}.json")) for f in ("bench_same_shapes_before", "bench_same_shapes", "bench_same_shapes_no_dropout"))
bench = (before["tokens_per_s"] + after["tokens_per_s"]) / 2
# The run's training windows less the first (it holds start-up); the trainer leaves
# validation's time out of its windows.
run = after["train_run"]
train, wait = run["median_tokens_per_s"], run["median_data_wait_share"]
print(f"sampo-train median window tokens/s {train:.0f} ({run['windows']} windows, median data-wait share {wait:.3f}), "
      f"bench-gpu {before['tokens_per_s']:.0f} before and {after['tokens_per_s']:.0f} after (dropout {after['dropout']}): "
      f"train / bench = {train / bench:.3f}; bench-gpu without dropout {no_dropout['tokens_per_s']:.0f}")
PY
    ;;
chunks)
    # Our S and B steps (bf16, batch 16) with the attention's query chunks of 1, 2, 3, 7 future
    # frames and with all future frames in one (the context is always a chunk of its own);
    # before them, bench/python/attention_chunks.py times the attention alone in PyTorch.
    out="${2:-runs/gpu_chunks}"
    mkdir -p "$out"
    torch_libs
    # The attention alone in PyTorch, whole mask against the same chunks (and SDPA's backends).
    for heads in 12 16; do
        "$py" bench/python/attention_chunks.py --heads $heads >> "$out/torch_attention.jsonl" || true
    done
    : > "$out/chunks.jsonl"
    for size in S B; do
        for frames in all 1 2 3 7; do
            bench/bin/bench-gpu --device cuda:0 --sizes $size --precision bf16 --batch 16 --steps 10 \
                --attention-chunk-frames $frames >> "$out/chunks.jsonl" || echo "{\"size\": \"$size\", \"chunk\": \"$frames\", \"failed\": true}" >> "$out/chunks.jsonl"
        done
    done
    "$py" - "$out/chunks.jsonl" <<'PY'
import json, sys
print("| size | future frames per chunk | tokens/s | step ms | forward ms | backward ms |")
print("|---|---|---|---|---|---|")
for r in map(json.loads, open(sys.argv[1])):
    if r.get("failed"):
        print(f"| {r['size']} | {r['chunk']} | failed | | | |")
        continue
    print(f"| {r['size']} | {r['attention_chunk_frames'] or 'all'} | {r['tokens_per_s']:.0f} | {1e3 * r['step_s']:.1f} | "
          f"{1e3 * r['forward_s']:.1f} | {1e3 * r['backward_s']:.1f} |")
PY
    ;;
max-batch)
    # The largest batch of 16-frame clips (1786 tokens) each SAMPO size trains at in bf16 on
    # this GPU, with every activation kept and with the blocks checkpointed: ours
    # (train.activation_checkpointing) beside PyTorch's (torch.utils.checkpoint), each try a
    # process of its own (bench/python/max_batch.py: a prediction from the peaks at batch 8 and
    # 16, then a bracket, bisected to within 2 %). SIZES picks the sizes (default S B L);
    # LABELS, an extended regex over the searches' labels ("sampo S none", "pytorch L
    # blocks", ...), picks searches, so a table can be filled over several calls.
    # MAX_BATCH_ARGS adds max_batch.py flags to each search (say "--time-limit 150
    # --resolution 0.05" where a call's minutes are short: a search cut short says so, and
    # "--bracket RAN FAILED" with its line's two batches resumes it in a later call).
    out="${2:-runs/gpu_max_batch}"
    on_gpu "$out"
    : > "$out/results.jsonl"
    wanted() { [ -z "${LABELS:-}" ] || grep -qxE "$LABELS" <<< "$1"; }
    for size in ${SIZES:-S B L}; do
        depth=$(sed -n 's/^depth *= *\([0-9]*\).*/\1/p' "configs/model/$size.toml")
        for ckpt in none blocks; do
            # shellcheck disable=SC2086 # MAX_BATCH_ARGS is split into its flags
            wanted "sampo $size $ckpt" && "$py" bench/python/max_batch.py --resolution 0.02 ${MAX_BATCH_ARGS:-} --label "sampo $size $ckpt" -- bench/bin/bench-gpu \
                --device cuda:0 --sizes "$size" --precision bf16 --frames 16 --steps 1 --checkpointing $ckpt --batch '{batch}' | tee -a "$out/results.jsonl"
            # shellcheck disable=SC2086
            wanted "pytorch $size $ckpt" && "$py" bench/python/max_batch.py --resolution 0.02 ${MAX_BATCH_ARGS:-} --label "pytorch $size $ckpt" -- "$py" bench/python/torch_step.py \
                --depth "$depth" --frames 16 --steps 1 --warmup 1 --checkpointing $ckpt --batch '{batch}' | tee -a "$out/results.jsonl"
        done
    done
    ;;
tokenizer)
    # The tokenizer's training step (the paper's 64 px tokenizer, the Meta-World recipe's 16
    # clips x 8 frames with 2 observed, L1 + VQ + LPIPS): ours in f32 and bf16 against
    # bench/python/torch_tokenizer_step.py eager and compiled, in f32 and under bf16 autocast,
    # on the same GPU. A run that fails leaves its error in OUT and no row. PRECISIONS (default
    # "f32 bf16") and PEERS (default "eager compiled") pick a subset, say one compiled peer in
    # a call of its own (its compilation takes minutes); ours runs in every call, for the ratio.
    out="${2:-runs/gpu_tokenizer}"
    on_gpu "$out"
    : > "$out/results.jsonl"
    shape=(--batch 16 --frames 8 --context 2 --steps 10)
    precisions="${PRECISIONS:-f32 bf16}"
    bench/bin/bench-gpu --device cuda:0 --stage tokenizer "${shape[@]}" --precision "${precisions// /,}" >> "$out/results.jsonl" 2> "$out/sampo.err" \
        || echo "bench-gpu --stage tokenizer failed: $out/sampo.err"
    # Eager first: the compiled runs, minutes of compilation each, come last.
    for peer in ${PEERS:-eager compiled}; do
        compile=""; [ "$peer" = compiled ] && compile=--compile
        for precision in $precisions; do
            "$py" bench/python/torch_tokenizer_step.py "${shape[@]}" --precision $precision $compile >> "$out/results.jsonl" \
                2> "$out/torch_$precision${compile}.err" || echo "torch_tokenizer_step.py $precision $compile failed: $out/torch_$precision${compile}.err"
        done
    done
    "$py" - "$out/results.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
name = lambda r: "sampo" if r["impl"] == "sampo" else ("PyTorch compiled" if r["compile"] else "PyTorch eager")
print("| impl | precision | frames/s | step s | forward s | backward s | peak GB | ratio to PyTorch eager | ratio to PyTorch compiled |")
print("|---|---|---|---|---|---|---|---|---|")
for r in rows:
    peers = {name(p): p for p in rows if p["impl"] == "pytorch" and p["precision"] == r["precision"]}
    ratio = lambda k: f"{r['frames_per_s'] / peers[k]['frames_per_s']:.2f}" if k in peers else "-"
    peak = f"{r['peak_mem_gb']:.1f}" if r.get("peak_mem_gb") else "-"
    print(f"| {name(r)} | {r['precision']} | {r['frames_per_s']:.0f} | {r['step_s']:.3f} | {r['forward_s']:.3f} | {r['backward_s']:.3f} | {peak} | "
          f"{ratio('PyTorch eager')} | {ratio('PyTorch compiled')} |")
PY
    ;;
profile)
    # Where a training step's GPU time goes, kernel by kernel: SAMPO-S (or SIZE) at batch 16 x
    # 1786 tokens in bf16, ours beside PyTorch eager and compiled, each 3 steps under torch's
    # profiler (bench-gpu --trace, torch_step.py --trace), summed by kernel kind by
    # bench/python/kernel_table.py into OUT/kernels.md. The traces (tens of MB) stay in
    # runs/gpu_traces.
    out="${2:-runs/gpu_profile}"
    size="${3:-S}"
    on_gpu "$out"
    traces=runs/gpu_traces
    mkdir -p "$traces"
    depth=$(sed -n 's/^depth *= *//p' "configs/model/$size.toml")
    bench/bin/bench-gpu --device cuda:0 --sizes "$size" --precision bf16 --batch 16 --steps 5 --trace "$traces" > "$out/sampo.json"
    "$py" bench/python/torch_step.py --depth "$depth" --batch 16 --steps 5 --trace "$traces/torch-eager.json" > "$out/torch_eager.json"
    "$py" bench/python/torch_step.py --depth "$depth" --batch 16 --steps 5 --compile --trace "$traces/torch-compiled.json" \
        > "$out/torch_compiled.json" 2> "$out/torch_compiled.err" || echo "torch.compile failed: $out/torch_compiled.err"
    compiled=(); [ -s "$traces/torch-compiled.json" ] && compiled=(compiled="$traces/torch-compiled.json")
    "$py" bench/python/kernel_table.py --top 25 ours="$traces/sampo-transformer-$size-bf16.json" eager="$traces/torch-eager.json" "${compiled[@]}" \
        | tee "$out/kernels.md"
    ;;
profile-rollout)
    # The same for a BAIR-protocol rollout (as `rollout` runs it) and its tokenizer work alone,
    # ours beside PyTorch eager and compiled: one traced pass each, into OUT/rollout_kernels.md
    # and OUT/tokenizer_kernels.md. The wall time against the kernels' says whether the GPU
    # waits on the host's launches.
    out="${2:-runs/gpu_profile}"
    on_gpu "$out"
    traces=runs/gpu_traces
    mkdir -p "$traces"
    bair=(--depth 12 --batch 16 --context 1 --horizon 15)
    bench/bin/bench-rollout --device cuda:0 --batch 16 --context 1 --horizon 15 --trace "$traces" > "$out/rollout_sampo.json"
    "$py" bench/python/torch_rollout.py "${bair[@]}" --trace "$traces/torch-eager" > "$out/rollout_torch.json"
    "$py" bench/python/torch_rollout.py "${bair[@]}" --compile default --trace "$traces/torch-compiled" > "$out/rollout_torch_default.json" \
        2> "$out/rollout_torch_default.err" || echo "torch.compile failed: $out/rollout_torch_default.err"
    for part in rollout tokenizer; do
        ours="$traces/sampo-rollout.json"; [ $part = tokenizer ] && ours="$traces/sampo-rollout-tokenizer.json"
        compiled=(); [ -s "$traces/torch-compiled-$part.json" ] && compiled=(compiled="$traces/torch-compiled-$part.json")
        "$py" bench/python/kernel_table.py --steps 1 --top 25 ours="$ours" eager="$traces/torch-eager-$part.json" "${compiled[@]}" \
            | tee "$out/${part}_kernels.md"
    done
    ;;
rollout)
    # The BAIR protocol (1 observed + 15 predicted frames, batch 16, SAMPO-S over the 64 px
    # tokenizer, KV cache, tokenize + generate + decode): ours against PyTorch eager and
    # compiled (with and without CUDA graphs), same GPU. A compiled run that fails leaves
    # its error in OUT and no row.
    out="${2:-runs/gpu_rollout}"
    mkdir -p "$out"
    torch_libs
    bair=(--depth 12 --batch 16 --context 1 --horizon 15)
    "$py" bench/python/torch_rollout.py "${bair[@]}" > "$out/rollout_torch.json"
    for mode in default reduce-overhead; do
        "$py" bench/python/torch_rollout.py "${bair[@]}" --compile $mode > "$out/rollout_torch_$mode.json" 2> "$out/rollout_torch_$mode.err" \
            || echo "torch.compile $mode failed: $out/rollout_torch_$mode.err"
    done
    bench/bin/bench-rollout --device cuda:0 --batch 16 --context 1 --horizon 15 > "$out/rollout_sampo.json"
    bench/bin/bench-rollout --device cuda:0 --batch 16 --context 1 --horizon 15 --precision f32 > "$out/rollout_sampo_f32.json"
    "$py" - "$out" <<'PY'
import json, sys
d = sys.argv[1]
torch_run, ours, ours_f32 = (json.load(open(f"{d}/rollout_{k}.json")) for k in ("torch", "sampo", "sampo_f32"))
print("| impl | s/batch of 16 | s/video | ratio (PyTorch time / ours) |")
print("|---|---|---|---|")
print(f"| PyTorch eager, bf16 autocast | {torch_run['s_per_batch']:.3f} | {torch_run['s_per_video']:.4f} | 1.00 |")
compiled = {}
for mode in ("default", "reduce-overhead"):
    try:
        compiled[mode] = run = json.load(open(f"{d}/rollout_torch_{mode}.json"))
    except (OSError, ValueError):
        continue
    print(f"| PyTorch torch.compile {mode}, bf16 autocast (warm-up {run['warmup_s']:.0f} s) | {run['s_per_batch']:.3f} | {run['s_per_video']:.4f} | "
          f"{torch_run['s_per_batch'] / run['s_per_batch']:.2f} |")
for name, run in (("sampo, bf16 weights", ours), ("sampo, f32 weights", ours_f32)):
    print(f"| {name} | {run['s_per_batch']:.3f} | {run['s_per_video']:.4f} | {torch_run['s_per_batch'] / run['s_per_batch']:.2f} |")
print(f"the tokenizer's share (encode the context, decode {ours['horizon']} frames; decoders in bf16): ours {ours['tokenizer_s']:.3f} s, "
      f"PyTorch {torch_run['tokenizer_s']:.3f} s; the rest, transformer and sampling: "
      f"ours {ours['s_per_batch'] - ours['tokenizer_s']:.3f} s, PyTorch {torch_run['s_per_batch'] - torch_run['tokenizer_s']:.3f} s")
if compiled:
    mode, best = min(compiled.items(), key=lambda kv: kv[1]["s_per_batch"])
    print(f"ours (bf16 weights) against the fastest compiled PyTorch ({mode}): {best['s_per_batch'] / ours['s_per_batch']:.2f}x")
PY
    ;;
recipe)
    # The Meta-World recipe, each training stage resumable (train.time_limit_s stops it with a
    # checkpoint; the next call's --resume continues it):
    #   bash bench/gpu.sh recipe tokenizer|transformer [OUT_DIR] [SECONDS]   # trains for at most SECONDS
    #   bash bench/gpu.sh recipe tokenizer-contiguous [OUT_DIR] [SECONDS]    # the tokenizer on 2 + 4 contiguous frames
    #                                                                        # (the sampler before random selection), for comparison
    # RECIPE_SET="key=value …" adds --set overrides to a training stage (say equal step
    # budgets for a comparison: RECIPE_SET="train.steps=300 optim.warmup_steps=50").
    #   bash bench/gpu.sh recipe eval [OUT_DIR]                              # report.json, grid.png
    #   bash bench/gpu.sh recipe all [OUT_DIR] [TOKENIZER_S] [TRANSFORMER_S] # all three in one call
    #   bash bench/gpu.sh recipe finetune [OUT_DIR] [STEPS]                  # the fine-tuning comparison (below)
    # The data: $SAMPO_DATA, else runs/data/metaworld64 (scripts/metaworld.sh renders it).
    stage="${2:?tokenizer, transformer, eval, all or finetune}"
    out="${3:-runs/gpu_recipe}"
    on_gpu "$out"
    data="$(recipe_data)"
    case "$stage" in
    tokenizer | tokenizer-contiguous | transformer)
        secs="${4:-540}"
        # Without its LPIPS weights the trainer only warns and drops the perceptual term; a
        # recipe tokenizer trained so is a different recipe, so it is refused here.
        if [ "$stage" != transformer ] && [ ! -f weights/lpips_alexnet.safetensors ]; then
            echo "recipe: weights/lpips_alexnet.safetensors is missing (scripts/setup.sh converts it; carry it to the GPU machine)" >&2
            exit 2
        fi
        config="configs/runs/metaworld_${stage%-contiguous}.toml"
        extra=()
        if [ "$stage" = tokenizer-contiguous ]; then
            extra=(--set data.frame_selection=contiguous --set data.sequence_length=6 --set run_dir=runs/metaworld_tokenizer-contiguous)
        fi
        # timeout is the backstop should a step or the final checkpoint hang.
        rc=0
        timeout --signal=KILL $((${secs%.*} + 120)) bench/bin/sampo-train --config "$config" \
            --set "data.root=$data" --set "train.time_limit_s=$secs" "${extra[@]}" "${recipe_sets[@]}" --resume > "$out/$stage.log" 2>&1 || rc=$?
        tail -5 "$out/$stage.log"
        # The run's logs for the record: its run dir without the checkpoints.
        rm -rf "${out:?}/$stage" && cp -r "runs/metaworld_$stage" "$out/$stage" && rm -rf "$out/$stage/checkpoints"
        [ "$rc" = 0 ] || exit "$rc"
        ;;
    eval)
        bench/bin/sampo-eval --device cuda --checkpoint runs/metaworld_transformer --data "$data" \
            --context 2 --horizon 10 --samples 8 --out runs/metaworld_eval 2>&1 | tee "$out/eval.log" | tail -12
        cp runs/metaworld_eval/report.json runs/metaworld_eval/grid.png "$out/"
        ;;
    all)
        bash "$0" recipe tokenizer "$out" "${4:-550}"
        bash "$0" recipe transformer "$out" "${5:-420}"
        bash "$0" recipe eval "$out"
        ;;
    finetune)
        # The fine-tuning comparison, after the tokenizer and transformer stages ran with
        # RECIPE_SET="data.mixture=configs/mixtures/metaworld_five_tasks.toml" (plate-slide held
        # out of both): the transformer trained on plate-slide for STEPS steps from scratch and
        # from the five-task weights (train.init_from), both scored alike on its test episodes.
        #   bash bench/gpu.sh recipe finetune [OUT_DIR] [STEPS]
        steps="${4:-600}"
        for arm in scratch tuned; do
            extra=(--set "data.root=$data" --set data.mixture=configs/mixtures/metaworld_plate_slide.toml --set "run_dir=runs/finetune_$arm"
                --set "train.steps=$steps" --set "optim.warmup_steps=$((steps / 10))" --set "train.eval_every=$((steps / 4))" --set "train.checkpoint_every=$steps")
            if [ "$arm" = tuned ]; then extra+=(--set train.init_from=runs/metaworld_transformer); fi
            bench/bin/sampo-train --config configs/runs/metaworld_transformer.toml "${extra[@]}" "${recipe_sets[@]}" --resume > "$out/finetune_$arm.log" 2>&1
            tail -3 "$out/finetune_$arm.log"
            # EVAL_ARGS: more sampo-eval flags (say --lpips-net alexnet where only those weights travelled).
            # shellcheck disable=SC2086
            bench/bin/sampo-eval --device cuda --checkpoint "runs/finetune_$arm" --context 2 --horizon 10 --samples 8 ${EVAL_ARGS:-} \
                --out "runs/finetune_${arm}_eval" 2>&1 | tee "$out/finetune_${arm}_eval.log" | tail -12
            cp "runs/finetune_${arm}_eval/report.json" "$out/finetune_${arm}_report.json"
            rm -rf "${out:?}/finetune_$arm" && cp -r "runs/finetune_$arm" "$out/finetune_$arm" && rm -rf "$out/finetune_$arm/checkpoints"
        done
        ;;
    esac
    ;;
sweep-budget)
    # On the GPU machine, after `recipe tokenizer`: the training rate of each size (sampo-train
    # itself, data loading included: 30 steps, the median of the last three 5-step windows)
    # and the token budget per size that SECONDS of sweep training allow, 90 % of them (the
    # rest for start-up, validation and checkpoints), rounded down to whole steps. The
    # arithmetic goes to OUT_DIR/budget.json, the budget to runs/metaworld_sweep_tokens.txt,
    # which `sweep` reads.
    #   bash bench/gpu.sh sweep-budget [OUT_DIR] [SECONDS]
    out="${2:-runs/gpu_sweep}"
    secs="${3:-700}"
    on_gpu "$out"
    data="$(recipe_data)"
    for size in S B L; do
        depth=$(sed -n 's/^depth *= *//p' "configs/model/$size.toml")
        rm -rf "runs/sweep_rate_$size"
        bench/bin/sampo-train --config configs/runs/metaworld_transformer.toml --set "data.root=$data" --set "model.depth=$depth" \
            --set "run_dir=runs/sweep_rate_$size" --set train.steps=30 --set train.log_every=5 --set train.eval_every=1000 \
            --set train.eval_batches=1 --set train.checkpoint_every=1000 "${recipe_sets[@]}" > "$out/rate_$size.log" 2>&1
        cp "runs/sweep_rate_$size/metrics.jsonl" "$out/rate_${size}_metrics.jsonl"
        rm -rf "runs/sweep_rate_$size"
    done
    "$py" - "$out" "$secs" <<'PY' | tee runs/metaworld_sweep_tokens.txt
import json, statistics, sys
out, secs = sys.argv[1], float(sys.argv[2])
rates, step_tokens = {}, None
for size in "SBL":
    windows = [r for r in map(json.loads, open(f"{out}/rate_{size}_metrics.jsonl")) if r.get("split") == "train" and "tokens_per_s" in r]
    rates[size] = statistics.median(r["tokens_per_s"] for r in windows[-3:])
    step_tokens = round(windows[-1]["tokens_per_s"] * windows[-1]["step_s"])
seconds_per_token = sum(1 / r for r in rates.values())
steps = int(0.9 * secs / seconds_per_token / step_tokens)
if steps < 1:
    sys.exit(f"sweep-budget: {secs:.0f} s allow no whole step of every size ({seconds_per_token * step_tokens:.1f} s for one)")
tokens = steps * step_tokens
json.dump({"seconds": secs, "share_training": 0.9, "tokens_per_s": rates, "tokens_per_step": step_tokens,
           "seconds_per_token_all_sizes": seconds_per_token, "steps": steps, "tokens": tokens,
           "predicted_s": {s: tokens / r for s, r in rates.items()}}, open(f"{out}/budget.json", "w"), indent=1)
print(tokens)
PY
    ;;
sweep)
    # SAMPO-S, -B and -L over the recipe's tokenizer (bash bench/gpu.sh recipe tokenizer first,
    # on the same machine), on the same data stream and TOKENS per size (default: what
    # sweep-budget chose); resumable in slices: a call trains for at most SECONDS and exits 75
    # until every size is done, the same call continuing it. Then each size scored as the
    # recipe's eval scores. RECIPE_SET="key=value …" overrides the training config of every
    # size, EVAL_ARGS adds sampo-eval flags, EVAL_DEVICE replaces cuda (a dry run here).
    #   bash bench/gpu.sh sweep [OUT_DIR] [SECONDS] [TOKENS]
    out="${2:-runs/gpu_sweep}"
    secs="${3:-540}"
    tokens="${4:-$(cat runs/metaworld_sweep_tokens.txt 2>/dev/null || true)}"
    [ -n "$tokens" ] || { echo "sweep: no token budget: give TOKENS, or run bash bench/gpu.sh sweep-budget first" >&2; exit 2; }
    on_gpu "$out"
    data="$(recipe_data)"
    sweep_dir=runs/metaworld_sweep
    rc=0
    bench/bin/sampo-launch sweep --config configs/runs/metaworld_transformer.toml --set "data.root=$data" "${recipe_sets[@]}" \
        --sizes S,B,L --tokens "$tokens" --workers 1 --sweep-dir "$sweep_dir" --time-limit "$secs" >> "$out/sweep.log" 2>&1 || rc=$?
    tail -4 "$out/sweep.log"
    for f in sweep.csv fit.json sweep.png; do if [ -f "$sweep_dir/$f" ]; then cp "$sweep_dir/$f" "$out/"; fi; done
    for size in S B L; do if [ -f "$sweep_dir/$size/metrics.jsonl" ]; then cp "$sweep_dir/$size/metrics.jsonl" "$out/${size}_metrics.jsonl"; fi; done
    [ "$rc" = 0 ] || exit "$rc"
    for size in S B L; do
        # shellcheck disable=SC2086
        bench/bin/sampo-eval --device "${EVAL_DEVICE:-cuda}" --checkpoint "$sweep_dir/$size" --context 2 --horizon 10 --samples 8 ${EVAL_ARGS:-} \
            --out "runs/metaworld_sweep_eval/$size" 2>&1 | tee "$out/${size}_eval.log" | tail -8
        cp "runs/metaworld_sweep_eval/$size/report.json" "$out/${size}_report.json"
    done
    ;;
run)
    out="${2:-runs/gpu_bench}"
    mkdir -p "$out"
    torch_libs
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
    depth() { [ "$1" = S ] && echo 12 || echo 16; }
    # row IMPL SIZE COMMAND…: runs the command under `peak` into OUT/IMPL_SIZE.json (its
    # errors beside it) and adds its results line; a run that fails (out of memory, no
    # compiler) is recorded as such, not fatal.
    row() {
        local impl=$1 size=$2 mib; shift 2
        mib=$( { peak "$@" > "$out/${impl}_$size.json" 2> "$out/${impl}_$size.err" || true; } 3>&1 )
        [ -s "$out/${impl}_$size.json" ] || echo '{"failed": true}' > "$out/${impl}_$size.json"
        echo "{\"size\": \"$size\", \"impl\": \"$impl\", \"smi_peak_mib\": $mib, \"run\": $(cat "$out/${impl}_$size.json")}" >> "$out/results.jsonl"
    }
    # Eager PyTorch and ours first, for both sizes: the comparison that matters most comes
    # back even if the call is cut short while torch.compile compiles.
    for size in S B; do
        mib=$( { peak "$py" bench/python/torch_step.py --depth "$(depth $size)" --batch 16 > "$out/torch_$size.json"; } 3>&1 )
        echo "{\"size\": \"$size\", \"impl\": \"pytorch\", \"smi_peak_mib\": $mib, \"run\": $(cat "$out/torch_$size.json")}" >> "$out/results.jsonl"
        # Ours in bf16 (f32 at batch 16 does not fit: see BENCHMARKS.md), then with the
        # micro-step recorded as a CUDA graph (train.cuda_graphs).
        row sampo $size bench/bin/bench-gpu --device cuda:0 --sizes $size --precision bf16 --batch 16 "${@:3}"
        row graphed $size bench/bin/bench-gpu --device cuda:0 --sizes $size --precision bf16 --batch 16 --cuda-graphs "${@:3}"
    done
    # torch.compile of the same model: the strongest thing a PyTorch user would try, in its
    # default mode for both sizes, then in reduce-overhead (its CUDA graphs, the peer of the
    # recorded micro-step). It needs Triton and a C compiler on the machine.
    for size in S B; do row compiled $size "$py" bench/python/torch_step.py --depth "$(depth $size)" --batch 16 --compile; done
    for size in S B; do
        row compiled-graphed $size "$py" bench/python/torch_step.py --depth "$(depth $size)" --batch 16 --compile --compile-mode reduce-overhead
    done
    "$py" - "$out/results.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
by = {(r["size"], r["impl"]): r for r in rows}
print("| size | seq | ours tokens/s | PyTorch tokens/s | ratio | torch.compile tokens/s | ratio to compiled | our MFU | PyTorch MFU "
      "| our peak GiB, tensors / process | PyTorch peak GiB, tensors / process |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
# Tensors: the caching allocator's peak (torch.cuda.max_memory_allocated, over the timed steps);
# process: nvidia-smi's peak over the whole run (CUDA context and the allocator's cache too).
def peaks(r):
    tensors = r["run"].get("peak_mem_gb")
    return f"{'—' if tensors is None else f'{tensors * 1e9 / 2**30:.1f}'} / {r['smi_peak_mib'] / 1024:.1f}"
mfu = lambda r: r["run"]["flops_per_step"] / r["run"]["step_s"] / 989e12
tokens = lambda r: None if r["run"].get("failed") else r["run"]["tokens_per_s"]
ratio = lambda a, b: "—" if a is None or b is None else f"{a / b:.3f}"
for size in ["S", "B"]:
    o, t, c = by[(size, "sampo")], by[(size, "pytorch")], by.get((size, "compiled"), {"run": {"failed": True}})
    ours, eager, compiled = tokens(o), tokens(t), tokens(c)
    cell = lambda v, err: f"failed (see {err}_{size}.err)" if v is None else f"{v:.0f}"
    print(f"| {size} | {t['run']['seq_len']} | {cell(ours, 'sampo')} | {eager:.0f} | {ratio(ours, eager)} | "
          f"{cell(compiled, 'compiled')} | {ratio(ours, compiled)} | {'—' if ours is None else f'{100 * mfu(o):.1f}%'} | {100 * mfu(t):.1f}% | "
          f"{peaks(o)} | {peaks(t)} |")
# The coarse profile: each phase of the step ended by a sync, ours against PyTorch's.
print()
print("| size | phase | ours ms | PyTorch ms | ours / PyTorch |")
print("|---|---|---|---|---|")
for size in ["S", "B"]:
    o, t = by[(size, "sampo")]["run"], by[(size, "pytorch")]["run"]
    if o.get("failed"):
        continue
    for phase in ["forward_s", "backward_s", "update_s"]:
        print(f"| {size} | {phase[:-2]} | {1e3 * o[phase]:.1f} | {1e3 * t[phase]:.1f} | {o[phase] / t[phase]:.2f} |")
# CUDA graphs on both sides: our recorded micro-step, torch.compile's reduce-overhead mode.
print()
print("| size | ours recorded tokens/s | recorded / ours | reduce-overhead tokens/s | ours / it | ours recorded / it | ours recorded peak GiB, tensors / process |")
print("|---|---|---|---|---|---|---|")
failed = {"run": {"failed": True}}
for size in ["S", "B"]:
    ours, graphed, overhead = (tokens(by.get((size, i), failed)) for i in ("sampo", "graphed", "compiled-graphed"))
    value = lambda v: "failed" if v is None else f"{v:.0f}"
    g = by.get((size, "graphed"), failed)
    print(f"| {size} | {value(graphed)} | {ratio(graphed, ours)} | {value(overhead)} | {ratio(ours, overhead)} | {ratio(graphed, overhead)} | "
          f"{'—' if graphed is None else peaks(g)} |")
PY
    ;;
*)
    echo "usage: bash bench/gpu.sh build | check | test | nccl [FLOATS] | run [OUT_DIR] | chunks [OUT_DIR] | scale [OUT_DIR] | train [OUT_DIR]" >&2
    exit 2
    ;;
esac
