#!/usr/bin/env bash
# Runs every check and test of the project, installing what it needs first:
# formatting and lints (cargo fmt, clippy, ruff), the Rust tests, the Python tests (which use the
# native module built by scripts/setup.sh), and the end-to-end tests in tests/.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n\033[1m== %s ==\033[0m\n' "$*"; }

step "setup"
bash scripts/setup.sh

step "rust: fmt + clippy"
cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings

step "rust: tests"
cargo test

step "python: ruff"
.venv/bin/ruff check python tests scripts
.venv/bin/ruff format --check python tests scripts

step "python: tests"
# pytest exits 5 when it collects nothing: that is a failure here too (set -e).
.venv/bin/python -m pytest python/tests tests -q
