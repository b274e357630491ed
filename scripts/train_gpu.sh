#!/usr/bin/env bash
# Fine-tune the shipped `outdoor` model for a fixed time on a machine with a GPU (or any device):
# generate synthetic LiDAR sequences on all cores, mix in the real Hilti keyframes 0-19, train with
# `dbenet train --device $DEVICE`, and copy the checkpoint and curves to $OUT.
#
#   MINUTES=8 OUT=$OUT bash scripts/train_gpu.sh            # on the device machine
#   DEVICE=cpu MINUTES=1 SEQUENCES=1 SCANS=12 bash scripts/train_gpu.sh   # the same on a CPU, as a check
#
# A run folder that exists ($RUN) is resumed. Environment: PY (python with the package installed),
# SHARED (the real data folder: $DBENET_SHARED_DATA, default ../shared/data), DATA (scratch folder), WORKERS (default: all cores).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DEVICE=${DEVICE:-cuda}
MINUTES=${MINUTES:-8}
SEQUENCES=${SEQUENCES:-32}
SCANS=${SCANS:-60}
WORKERS=${WORKERS:-$(nproc)}
SHARED=${SHARED:-${DBENET_SHARED_DATA:-../shared/data}}
DATA=${DATA:-/tmp/dbenet_train_data}
RUN=${RUN:-$DATA/run}
OUT=${OUT:-out/train_gpu}

if [ ! -d "$DATA/mix" ]; then
  "$PY" -m dbenet_core.cli synth outdoor --out "$DATA/synthetic" --sequences "$SEQUENCES" --scans "$SCANS" \
    --site mixed --sensor mixed --workers "$WORKERS" --seed 7
  "$PY" scripts/lidar_training_root.py --synthetic "$DATA/synthetic" --hilti "$SHARED/train/hilti_os0" \
    --out "$DATA/mix" --val-out "$DATA/hilti_val"
fi
RESUME=()
[ -f "$RUN/training_state.pt" ] && RESUME=(--resume)
"$PY" -m dbenet_core.cli train --dataset kitti --root "$DATA/mix" --val-root "$DATA/hilti_val" --config outdoor \
  --variant dbenet --init dbenet_core/model/weights/outdoor.safetensors --init-kind own --freeze none --lr 0.05 \
  --out "$RUN" --steps 1000000 --crop-voxels 1500 --checkpoint-every 25 --val-every 100 --val-pairs 8 \
  --min-distance 2.5 --time-limit-min "$MINUTES" --device "$DEVICE" --no-progress --seed 3 "${RESUME[@]}"
mkdir -p "$OUT"
cp "$RUN"/checkpoint.safetensors "$RUN"/checkpoint.json "$RUN"/metrics.csv "$RUN"/validation.csv "$RUN"/curves.png "$OUT"/
echo "checkpoint and curves in $OUT"
