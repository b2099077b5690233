#!/usr/bin/env bash
# Paper-scale training on one GPU machine, everything in one folder:
#   OUT/data (the recording), OUT/runs/* (checkpoints, metrics), OUT/models/*.onnx, OUT/logs/*.log.
# Generates the `paper` preset (16,000 training pairs), trains derain_net with each batching scheme
# (the paper's network, for Table 1), the product model the service ships (the residual variant with
# clear->clear pairs, augmentation and, when REAL names a folder of clean real frames, rainified real
# footage), PilotNet and PReNet, and exports every run to ONNX (models/derain.onnx = the product). Re-running continues where it stopped: finished
# frames are skipped, unfinished runs resume from their last epoch, finished runs are not retrained.
#
# Usage: scripts/train_gpu.sh OUT            (from the repository root, with the package installed)
# Settings (environment): PRESET=paper EPOCHS=100 WIDTH=64 SCHEMES="strb rtrb stsb" SEEDS="0"
#   RAIN=heavy_rain STEER_EPOCHS=30 PRENET_EPOCHS=10 DEVICE=cuda DERAIN=derain DATA=OUT/data
#   PRODUCT_EPOCHS=100 PRODUCT_WIDTH=16 REAL=<folder of clean real frames, optional>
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
DERAIN=${DERAIN:-derain}
DATA=${DATA:-$OUT/data}
EXTRA=${EXTRA:-}  # extra arguments for the PReNet run, e.g. a smaller --patch-size
PRODUCT_EPOCHS=${PRODUCT_EPOCHS:-100}
PRODUCT_WIDTH=${PRODUCT_WIDTH:-16}  # the service's real-time budget on 2 CPU cores
REAL=${REAL:-}

mkdir -p "$OUT/runs" "$OUT/models" "$OUT/logs"
log() { echo "[$(date -u +%H:%M:%S)] $*" | tee -a "$OUT/logs/train_gpu.log"; }

if [[ "$DEVICE" == cuda* ]]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/logs/gpu.txt"
fi

# Train (or resume, or skip when finished) one run: train_run NAME SUBCOMMAND ARGS...
train_run() {
  local name=$1 subcommand=$2
  shift 2
  local run="$OUT/runs/$name"
  if [[ -f "$run/summary.json" ]] && grep -q '"complete": true' "$run/summary.json"; then
    log "$name: already trained"
    return
  fi
  local resume=()
  [[ -f "$run/checkpoint.pt" ]] && resume=(--resume)
  log "$name: $DERAIN $subcommand $* ${resume[*]}"
  local started=$SECONDS
  "$DERAIN" "$subcommand" --data "$DATA" --out "$run" --device "$DEVICE" --no-progress "$@" "${resume[@]}" \
    2>&1 | tee -a "$OUT/logs/$name.log"
  log "$name: trained in $((SECONDS - started)) s"
}

# Export a run unless its ONNX file is already newer than its checkpoint: export_run RUN FILE
export_run() {
  if [[ -f "$2" && "$2" -nt "$OUT/runs/$1/checkpoint.pt" ]]; then
    log "$1: $2 is up to date"
    return
  fi
  "$DERAIN" export "$OUT/runs/$1" --out "$2" | tee -a "$OUT/logs/export.log"
}

log "generating the $PRESET preset into $DATA"
started=$SECONDS
"$DERAIN" data generate --preset "$PRESET" --out "$DATA" 2>&1 | tee -a "$OUT/logs/generate.log"
log "data ready in $((SECONDS - started)) s"

for seed in $SEEDS; do
  for scheme in $SCHEMES; do
    name="derain_${scheme}_seed${seed}"
    train_run "$name" train --scheme "$scheme" --width "$WIDTH" --epochs "$EPOCHS" --seed "$seed" \
      --rain "$RAIN" --cache device
    export_run "$name" "$OUT/models/$name.onnx"
  done
done

# The product model: input + learnt correction, do-no-harm training (see models/README.md).
product_extra=()
if [[ -n "$REAL" ]]; then
  if [[ ! -f "$OUT/real/meta.json" ]]; then
    log "rainifying $REAL into $OUT/real"
    "$DERAIN" data rainify --in "$REAL" --out "$OUT/real" --width 640 --intensity random --seed 0 \
      2>&1 | tee -a "$OUT/logs/rainify.log"
  fi
  product_extra=(--extra-data "$OUT/real")
fi
train_run product train --residual --width "$PRODUCT_WIDTH" --rain both --identity-share 0.2 --augment \
  --lr 3e-4 --lr-schedule cosine --epochs "$PRODUCT_EPOCHS" --seed 0 --cache device "${product_extra[@]}"
export_run product "$OUT/models/product.onnx"
cp "$OUT/models/product.onnx" "$OUT/models/derain.onnx"

# the shipped PilotNet's recipe (models/README.md): no shift augmentation, half the frames mirrored
train_run pilotnet train-steering --epochs "$STEER_EPOCHS" --lr-schedule cosine --dropout 0.3 --weight-decay 1e-4 \
    --keep-best --max-shift 0 --mirror-share 0.5
export_run pilotnet "$OUT/models/pilotnet.onnx"

# shellcheck disable=SC2086  # EXTRA is a list of words on purpose
train_run prenet train --model prenet --epochs "$PRENET_EPOCHS" --rain "$RAIN" --cache device $EXTRA
export_run prenet "$OUT/models/prenet.onnx"

log "done: models in $OUT/models, runs in $OUT/runs, logs in $OUT/logs"
