#!/usr/bin/env bash
# The large world and the official-size teacher on a GPU machine, from the seed (nothing is copied there):
#   bash recipes/synthetic-large/gpu.sh OUT [WORKERS]
# Writes OUT/data (the dataset), OUT/cache/{train,val} and OUT/teacher (teacher.pt, last.pt, history.json,
# loss_curve.png). Every step resumes: rerun the same line after an interruption.
set -euo pipefail
out=${1:?usage: gpu.sh OUT [WORKERS]}
workers=${2:-$(nproc)}
here=$(cd "$(dirname "$0")" && pwd)
rapid generate-data --out "$out/data" --size large --seed 0 --workers "$workers" --no-progress \
  || test -f "$out/data/synthetic_manifest.json"
for split in val train; do
  stride=1; [ "$split" = val ] && stride=10
  rapid cache-features --data-root "$out/data" --maps-root "$out/data/maps" --split "$split" \
    --config "$here/cache-cuda.yaml" --stride "$stride" --workers "$workers" --no-progress --out "$out/cache/$split"
done
rapid train-teacher --cache "$out/cache/train" --val-cache "$out/cache/val" --out "$out/teacher" \
  --config "$here/teacher-cuda.yaml" --no-progress
