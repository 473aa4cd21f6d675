#!/usr/bin/env bash
# The test suite: builds the workspace's binaries (the end-to-end tests run them), then every
# crate's tests, then checks that the GPU build compiles. Idempotent and incremental.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/libtorch.sh
cpu_libtorch

# The tree as rustfmt.toml formats it: a misformatted line fails the suite before it builds.
cargo fmt --version >/dev/null 2>&1 || rustup component add rustfmt
cargo fmt --all -- --check

# The CPU build the demo runs (LibTorch's CPU kernels behind `device = "cpu"`), and its tests;
# flex, the fallback of a plain build, is tested through `device = "flex"` and the unit tests.
cargo build --release --bins "${CPU_BUILD_FEATURES[@]}"
cargo test --release --workspace "${CPU_BUILD_FEATURES[@]}"

# Clippy's lints, less the two allowed in Cargo.toml's [workspace.lints], as errors.
cargo clippy --version >/dev/null 2>&1 || rustup component add clippy
cargo clippy --release --workspace --all-targets "${CPU_BUILD_FEATURES[@]}" -- -D warnings

# The GPU code path (feature tch, burn's LibTorch backend) compiles, without a GPU.
bash bench/gpu.sh check
