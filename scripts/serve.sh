#!/usr/bin/env bash
# Builds derain-server (release) and serves the shipped models on 127.0.0.1:8080.
# Extra arguments go to derain-server, e.g. `scripts/serve.sh --addr 127.0.0.1:9000 --workers 2`.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo >/dev/null 2>&1 || { echo "error: cargo not found: install Rust (rustup) first" >&2; exit 1; }
cargo build --release -p derain-server
target_dir=$(cargo metadata --format-version 1 --no-deps | sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')
exec "$target_dir/release/derain-server" --model models/derain.onnx "$@"
