#!/usr/bin/env bash
# Installs everything the Python side needs into .venv (idempotent): the system's EGL/Mesa libraries
# for the headless renderer, the Python dependencies, and the `derain` package with its native module
# (the Rust core, built by maturin). Called by scripts/test.sh; safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

log() { printf '\033[1m[setup]\033[0m %s\n' "$*" >&2; }

# The scene generator renders offscreen through EGL; Mesa's llvmpipe does it on the CPU.
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so'; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    log "installing Mesa EGL (headless OpenGL on the CPU)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
  else
    log "warning: Mesa's EGL (libEGL_mesa.so) not found; install libegl1 libegl-mesa0 libgl1-mesa-dri"
  fi
fi

# The live page's browser test drives headless Chromium, the system's package (never a download at
# test time); without it that one test is skipped and says why.
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    log "installing Chromium (headless, for the live page's browser test)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null \
      || log "warning: Chromium could not be installed; the browser test will be skipped"
  else
    log "warning: Chromium not found (apt-get install chromium); the browser test will be skipped"
  fi
fi

command -v cargo >/dev/null 2>&1 || { log "error: cargo not found: install Rust (rustup) first"; exit 1; }

# derain-core decodes camera JPEGs with libjpeg-turbo, built from the turbojpeg crate's bundled
# source: cmake drives it and nasm assembles its SIMD code (the build refuses to go without it).
if ! command -v nasm >/dev/null 2>&1 || ! command -v cmake >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    log "installing nasm and cmake (libjpeg-turbo's build)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nasm cmake >/dev/null
  else
    log "error: nasm and cmake are needed to build libjpeg-turbo (apt-get install nasm cmake),"
    log "       or build without it: cargo build --no-default-features -p derain-core"
    exit 1
  fi
fi

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  log "creating .venv"
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip

# Dev profile: dependencies and derain-core are optimised there (see Cargo.toml), and it shares the
# compiled tract with `cargo test`, so the bindings cost no second multi-minute build.
log "installing the derain package (builds the Rust core's Python module)"
MATURIN_PEP517_ARGS="--profile dev" .venv/bin/pip install -q -e "python[dev]"
.venv/bin/python -c "import derain._native" || { log "error: the native module did not build"; exit 1; }
log "ready: .venv"
