#!/usr/bin/env bash
# The critic of issue 18: the many-actions buffer, one critic per discount, each diagnosed on 48 held-out val scenes
# of the five-town world with the shipped bundle's student candidates. Run from the repository root:
#   bash results/critic/sweep.sh RUNS_DIR DATA_DIR VAL_DATA_DIR
set -euo pipefail
runs=${1:-runs/critic}
data=${2:-data/synthetic}
val=${3:-data/large}
rapid build-buffer --data-root "$data" --maps-root "$data/maps" --config recipes/synthetic-small/buffer.yaml --seed 0 \
  --checkpoint checkpoints/synthetic-small --out "$runs/buffer" --no-progress
for gamma in 0 0.5 0.9; do
  rapid train-critic --buffer "$runs/buffer" --out "$runs/critic-g$gamma" --config recipes/synthetic-small/critic.yaml \
    --gamma "$gamma" --seed 0 --no-progress
  rapid diagnose critic --checkpoint checkpoints/synthetic-small --critic "$runs/critic-g$gamma/critic.pt" \
    --data-root "$val" --maps-root "$val/maps" --split val --per-type 4 --max-scenarios 48 \
    --out "$runs/diagnose-g$gamma" --no-progress
done
