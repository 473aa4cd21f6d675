#!/usr/bin/env bash
# The test suite: builds the workspace's binaries (the end-to-end tests run them), then every
# crate's tests. Idempotent and incremental.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh

cargo build --release --bins
cargo test --release --workspace
