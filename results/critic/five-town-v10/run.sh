#!/usr/bin/env bash
# Stop 38 (issue 18): the five-town bundle's 128-scenario buffer rebuilt with the run-time selection's scorer as the
# reward (`--scorer run_time`: the latest leaver of the road keeps DA, the [LANE] multiplier on), critics trained on
# it, each diagnosed against the same scorer on the 48 held-out val scenes, and the best closed loop.
# Run from the repository root:   bash results/critic/five-town-v10/run.sh RUNS_DIR
# with data/large (generate-data --size large --splits train), data/large-val (--splits val) and data/eval (--size eval).
set -euo pipefail
runs=${1:-runs/critic-v10}
rapid build-buffer --data-root data/large --maps-root data/large/maps --config recipes/synthetic-small/buffer.yaml \
  --seed 0 --workers 2 --max-scenarios 128 --teacher checkpoints/synthetic-large/teacher.pt \
  --student checkpoints/synthetic-large/student.pt --scorer run_time --out "$runs/buffer-128-rt" --no-progress
features="agent_clearance static_clearance drivable_margin heading_error route_margin red_light_margin route_progress
  route_box_margin red_light_box_margin"
common=(--buffer "$runs/buffer-128-rt" --config recipes/synthetic-large/critic.yaml --seed 0 --no-progress)
declare -A variants=(
  [shipped-rt]=""
  [all9-pps-rt]="--progress-per-state --interaction-features $features"
  [rank-ego-se8-rt]="--progress-per-state --interaction-features $features --ranking-weight 1 --alternatives-per-step 0
    --batch-size 64 --ego-dynamics --state-embed-dim 8 --state-dropout 0.2"
)
for name in "${!variants[@]}"; do
  # shellcheck disable=SC2086
  rapid train-critic "${common[@]}" ${variants[$name]} --out "$runs/critic-$name"
  rapid diagnose critic --checkpoint checkpoints/synthetic-large --critic "$runs/critic-$name/critic.pt" \
    --scorer run_time --data-root data/large-val --maps-root data/large-val/maps --split val --per-type 4 \
    --max-scenarios 48 --out "results/critic/five-town-v10/diagnose-$name" --no-progress
done
