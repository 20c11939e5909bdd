#!/usr/bin/env bash
# Stop 35 (issue 18): a critic with multiplier heads on the stop-33 buffer (runs/critic-v5/buffer-128, format 5;
# rebuild it with results/critic/five-town-v5/sweep.sh), diagnosed with each of its scores on the 48 held-out val
# scenes. Run from the repository root:  bash results/critic/five-town-v7/run.sh [RUNS_DIR]
set -euo pipefail
runs=${1:-runs/critic-v7}
buffer=${BUFFER:-runs/critic-v5/buffer-128}
features="agent_clearance static_clearance drivable_margin heading_error route_margin red_light_margin route_progress
  route_box_margin red_light_box_margin"
# shellcheck disable=SC2086
rapid train-critic --buffer "$buffer" --config recipes/synthetic-large/critic.yaml --seed 0 \
  --interaction-features $features --ego-dynamics --multiplier-heads no_collision drivable_area driving_direction \
  --score multipliers_x_q --out "$runs/critic-heads" --no-progress
for score in multipliers_x_q multipliers_x_progress q; do
  rapid diagnose critic --checkpoint checkpoints/synthetic-large --critic "$runs/critic-heads/critic.pt" \
    --critic-score "$score" --data-root data/large-val --maps-root data/large-val/maps --split val --per-type 4 \
    --max-scenarios 48 --out "$runs/diagnose-heads-$score" --no-progress
done
