#!/usr/bin/env bash
# The test suite: builds the workspace's binaries (the end-to-end tests run them), then every
# crate's tests, then checks that the GPU build compiles. Idempotent and incremental.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh

cargo build --release --bins
cargo test --release --workspace

# The GPU code path (feature tch, burn's LibTorch backend) compiles, without a GPU.
bash bench/gpu.sh check
