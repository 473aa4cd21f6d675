#!/usr/bin/env bash
# The test suite: builds the workspace's binaries (the end-to-end tests run them), then every
# crate's tests, then checks that the GPU build compiles. Idempotent and incremental.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/libtorch.sh
cpu_libtorch

# PyTorch (the PyPI torch 2.11.0 wheel, on the CPU here) in a venv of its own, once, and the
# Python package python/sampo_torch installed into it afresh on every run: its equivalence
# test (tests/tests/python_package.rs) checks the code as it is now.
venv=.tools/torch-venv
if ! "$venv/bin/python" -c "import torch, wheel" 2>/dev/null; then
    echo "setup: pip install torch==2.11.0 into $venv (once)"
    python3 -m venv --system-site-packages "$venv"
    "$venv/bin/pip" install -q --disable-pip-version-check torch==2.11.0 wheel
fi
"$venv/bin/pip" install -q --disable-pip-version-check --no-deps --no-build-isolation ./python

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
