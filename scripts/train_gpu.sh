#!/usr/bin/env bash
# Paper-scale training on one GPU machine, everything in one folder:
#   OUT/data (the recording), OUT/runs/* (checkpoints, metrics), OUT/models/*.onnx, OUT/logs/*.log,
#   and RESULTS (default OUT/results): what is worth bringing back, refreshed after every run.
# Generates the `paper` preset (16,000 training pairs), then trains, most valuable first:
#   1. the product model the service ships (the residual variant with clear->clear pairs,
#      augmentation and, when REAL names a folder of clean real frames, rainified real footage),
#   2. PilotNet (the steering judge),
#   3. derain_net with each batching scheme (the paper's network, for Table 1),
#   4. PReNet (the baseline),
# and exports every run to ONNX (models/derain.onnx = the product). Re-running continues where it
# stopped: finished frames are skipped, unfinished runs resume from their last epoch, finished runs
# are not retrained.
#
# DEADLINE_MIN fits the whole script into a lent machine's time: once the data is ready, the
# minutes left are planned once, PRODUCT_SHARE for the product model, STEER_SHARE for PilotNet, the
# rest to the schemes in equal parts (Table 1 compares them at one budget) but PRENET_SHARE of it,
# and PReNet takes what is left at the end. Each run gets `--time-budget` (derain train: as many of
# its epochs as fit, the schedule ending with them) of its planned minutes, or of the minutes left
# if fewer; a run that would get under a minute is skipped (said in the log). RESULTS holds at most five files, each a plain file under 16 MiB: derain.onnx, pilotnet.onnx,
# prenet.onnx (the ONNX files small enough; the width-64 scheme models are not), results.tar.gz (every
# run's config, metrics and summary, and the logs) and train_gpu.log, so a device call whose $OUT is
# RESULTS brings back whatever finished before it was stopped.
#
# Usage: scripts/train_gpu.sh OUT            (from the repository root, with the package installed)
# Settings (environment): PRESET=paper EPOCHS=100 WIDTH=64 SCHEMES="strb rtrb stsb" SEEDS="0"
#   RAIN=heavy_rain STEER_EPOCHS=30 PRENET_EPOCHS=10 DEVICE=cuda DERAIN=derain DATA=OUT/data
#   PRODUCT_EPOCHS=100 PRODUCT_WIDTH=16 PRODUCT_BATCH=10 REAL=<folder of clean real frames, optional>
#   DEADLINE_MIN=<minutes for the whole script, optional> RESULTS=OUT/results
#   PRODUCT_SHARE=0.5 STEER_SHARE=0.3 (of the minutes planned once the data is ready; the schemes
#   share the rest equally but for PRENET_SHARE=0.1 of it) WORKERS=<cores - 1, at most 12>
# The log (RESULTS/train_gpu.log) is written line by line and results.tar.gz as soon as the GPU is
# found, after the data and after every run, and on the way out, so a call stopped early still
# brings back what happened.
# DERAIN is the command, split into words: DERAIN="python3 -m derain.cli" where the package is on
# PYTHONPATH rather than installed.
# On a lent machine without the package: scripts/gpu_carry.sh here prepares .gpu/ and prints the one
# command to run there (carry [".gpu"]); that command, minus its dpkg and pip steps, ran the tiny
# smoke test below here to the end with the carried release build of the bindings (2026-12-24).
# A CPU smoke test of the whole script:
#   PRESET=tiny EPOCHS=1 WIDTH=4 STEER_EPOCHS=1 PRENET_EPOCHS=1 DEVICE=cpu EXTRA="--patch-size 32" \
#     scripts/train_gpu.sh /tmp/gpu-smoke
set -euo pipefail
OUT=${1:?usage: scripts/train_gpu.sh OUT}
PRESET=${PRESET:-paper}
EPOCHS=${EPOCHS:-100}
WIDTH=${WIDTH:-64}
SCHEMES=${SCHEMES:-"strb rtrb stsb"}
SEEDS=${SEEDS:-0}
RAIN=${RAIN:-heavy_rain}
STEER_EPOCHS=${STEER_EPOCHS:-30}
PRENET_EPOCHS=${PRENET_EPOCHS:-10}
DEVICE=${DEVICE:-cuda}
read -r -a DERAIN_CMD <<<"${DERAIN:-derain}"
DATA=${DATA:-$OUT/data}
EXTRA=${EXTRA:-}  # extra arguments for the PReNet run, e.g. a smaller --patch-size
PRODUCT_EPOCHS=${PRODUCT_EPOCHS:-100}
PRODUCT_WIDTH=${PRODUCT_WIDTH:-16}  # the service's real-time budget on 2 CPU cores
PRODUCT_BATCH=${PRODUCT_BATCH:-10}  # the paper's; a GPU may want more (and --lr with it)
REAL=${REAL:-}
DEADLINE_MIN=${DEADLINE_MIN:-}
RESULTS=${RESULTS:-$OUT/results}
PRODUCT_SHARE=${PRODUCT_SHARE:-0.5}
STEER_SHARE=${STEER_SHARE:-0.3}
PRENET_SHARE=${PRENET_SHARE:-0.1}
# data-loader processes: the first epoch of a cached run decodes every frame through them
WORKERS=${WORKERS:-$(($(nproc) > 13 ? 12 : $(nproc) - 1))}
failed=0  # runs and exports that failed; the script goes on and exits 1 at the end
mkdir -p "$OUT/runs" "$OUT/models" "$OUT/logs" "$RESULTS"
# every line also into RESULTS at once: a call killed mid-run still brings back its log
log() { echo "[$(date -u +%H:%M:%S)] $*" | tee -a "$OUT/logs/train_gpu.log" "$RESULTS/train_gpu.log"; }

# Minutes left before DEADLINE_MIN, with 30 s kept for the exports.
minutes_left() {
  python3 -c "print(max(0.0, $DEADLINE_MIN - $SECONDS / 60 - 0.5))"
}
# The --time-budget arguments for a run planned PLANNED minutes (at most the minutes left), or
# nothing without a deadline; fails (so the caller skips the run) when that is under a minute.
budget_args() {
  [[ -z "$DEADLINE_MIN" ]] && return 0
  python3 -c "import sys; m = min($1, $(minutes_left)); print(f'--time-budget {m:.2f}') if m >= 1 else sys.exit(1)"
}
# PLANNED minutes of the plan: FRACTION of the minutes left once the data is ready.
planned() {
  python3 -c "print(f'{${PLAN_MIN:-0} * $1:.2f}')"
}
# Bring RESULTS up to date: the small ONNX files, every run's result files and the logs.
collect() {
  local file
  for file in derain.onnx pilotnet.onnx prenet.onnx; do
    if [[ -f "$OUT/models/$file" ]] && (($(stat -c %s "$OUT/models/$file") < 16 * 1024 * 1024)); then
      cp "$OUT/models/$file" "$RESULTS/$file"
    fi
  done
  (cd "$OUT" && find runs logs -maxdepth 2 \( -name '*.json' -o -name '*.jsonl' -o -name '*.csv' \
    -o -name '*.log' -o -name '*.txt' \) -print0 | tar --null -czf "$RESULTS/results.tar.gz.tmp" -T -)
  mv "$RESULTS/results.tar.gz.tmp" "$RESULTS/results.tar.gz"
}
trap 'collect || true' EXIT
trap 'exit 143' TERM INT  # so that the EXIT trap runs
# Train (or resume, or skip when finished) one run: train_run NAME PLANNED_MIN SUBCOMMAND ARGS...
# Returns 1 when the deadline leaves it no time.
train_run() {
  local name=$1 minutes=$2 subcommand=$3
  shift 3
  local run="$OUT/runs/$name"
  if [[ -f "$run/summary.json" ]] && grep -q '"complete": true' "$run/summary.json"; then
    log "$name: already trained"
    return
  fi
  local budget
  if ! budget=$(budget_args "$minutes"); then
    log "$name: skipped, $(minutes_left) minutes left before DEADLINE_MIN=$DEADLINE_MIN"
    return 1
  fi
  local resume=()
  [[ -f "$run/checkpoint.pt" ]] && resume=(--resume)
  log "$name: ${DERAIN_CMD[*]} $subcommand $* ${resume[*]} $budget"
  local started=$SECONDS
  # shellcheck disable=SC2086  # $budget is two words on purpose
  if ! "${DERAIN_CMD[@]}" "$subcommand" --data "$DATA" --out "$run" --device "$DEVICE" --workers "$WORKERS" --no-progress "$@" \
    "${resume[@]}" $budget 2>&1 | tee -a "$OUT/logs/$name.log"; then
    log "$name: FAILED after $((SECONDS - started)) s (its log: $OUT/logs/$name.log); going on with the next"
    failed=$((failed + 1))
    return 1
  fi
  log "$name: trained in $((SECONDS - started)) s"
}
# Export a run unless its ONNX file is already newer than its checkpoint: export_run RUN FILE
export_run() {
  [[ -f "$OUT/runs/$1/summary.json" ]] || return 0
  if [[ -f "$2" && "$2" -nt "$OUT/runs/$1/checkpoint.pt" ]]; then
    log "$1: $2 is up to date"
  elif ! "${DERAIN_CMD[@]}" export "$OUT/runs/$1" --out "$2" 2>&1 | tee -a "$OUT/logs/export.log"; then
    log "$1: export FAILED (its log: $OUT/logs/export.log)"
    failed=$((failed + 1))
    return 1
  fi
  collect
}

if [[ "$DEVICE" == cuda* ]]; then
  # say so at once, not after the data has been rendered
  if ! command -v nvidia-smi >/dev/null; then
    log "DEVICE=$DEVICE, but this machine has no nvidia-smi (no NVIDIA GPU or driver); DEVICE=cpu trains on the CPU"
    exit 1
  fi
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/logs/gpu.txt"
  collect
fi

log "generating the $PRESET preset into $DATA"
started=$SECONDS
"${DERAIN_CMD[@]}" data generate --preset "$PRESET" --out "$DATA" 2>&1 | tee -a "$OUT/logs/generate.log"
if [[ -n "$DEADLINE_MIN" ]]; then
  PLAN_MIN=$(minutes_left)
  scheme_runs=$(($(wc -w <<<"$SEEDS") * $(wc -w <<<"$SCHEMES")))
  PRODUCT_MIN=$(planned "$PRODUCT_SHARE")
  STEER_MIN=$(planned "$STEER_SHARE")
  SCHEME_MIN=$(planned "(1 - $PRODUCT_SHARE - $STEER_SHARE) * (1 - $PRENET_SHARE) / $scheme_runs")
  log "data ready in $((SECONDS - started)) s; $PLAN_MIN minutes left, planned: product $PRODUCT_MIN," \
    "PilotNet $STEER_MIN, each of $scheme_runs scheme runs $SCHEME_MIN, PReNet what is left"
else
  PRODUCT_MIN=0 STEER_MIN=0 SCHEME_MIN=0  # no deadline: no budgets
  log "data ready in $((SECONDS - started)) s"
fi
collect

# 1. The product model: input + learnt correction, do-no-harm training (see models/README.md).
product_extra=()
if [[ -n "$REAL" ]]; then
  if [[ ! -f "$OUT/real/meta.json" ]]; then
    log "rainifying $REAL into $OUT/real"
    "${DERAIN_CMD[@]}" data rainify --in "$REAL" --out "$OUT/real" --width 640 --intensity random --seed 0 \
      2>&1 | tee -a "$OUT/logs/rainify.log"
  fi
  product_extra=(--extra-data "$OUT/real")
fi
if train_run product "$PRODUCT_MIN" train --residual --width "$PRODUCT_WIDTH" --rain both \
  --identity-share 0.2 --augment --lr 3e-4 --lr-schedule cosine --epochs "$PRODUCT_EPOCHS" --seed 0 \
  --batch-size "$PRODUCT_BATCH" \
  --cache device "${product_extra[@]}"; then
  if export_run product "$OUT/models/product.onnx"; then
    cp "$OUT/models/product.onnx" "$OUT/models/derain.onnx"
    collect
  fi
fi

# 2. The shipped PilotNet's recipe (models/README.md): no shift augmentation, half the frames mirrored.
if train_run pilotnet "$STEER_MIN" train-steering --epochs "$STEER_EPOCHS" --lr-schedule cosine \
  --dropout 0.3 --weight-decay 1e-4 --keep-best --max-shift 0 --mirror-share 0.5; then
  export_run pilotnet "$OUT/models/pilotnet.onnx" || true
fi

# 3. Table 1: the paper's network with each batching scheme, each the same planned minutes.
for seed in $SEEDS; do
  for scheme in $SCHEMES; do
    name="derain_${scheme}_seed${seed}"
    if train_run "$name" "$SCHEME_MIN" train --scheme "$scheme" --width "$WIDTH" --epochs "$EPOCHS" \
      --seed "$seed" --rain "$RAIN" --cache device; then
      export_run "$name" "$OUT/models/$name.onnx" || true
    fi
  done
done

# 4. The PReNet baseline, with whatever is left.
# shellcheck disable=SC2086  # EXTRA is a list of words on purpose
if train_run prenet 1e9 train --model prenet --epochs "$PRENET_EPOCHS" --rain "$RAIN" --cache device $EXTRA; then
  export_run prenet "$OUT/models/prenet.onnx" || true
fi
log "done: models in $OUT/models, runs in $OUT/runs, logs in $OUT/logs, results in $RESULTS"
collect
if ((failed > 0)); then
  log "$failed run(s) failed"
  exit 1
fi
