#!/usr/bin/env bash
# Stop 33 (issue 18): the five-town bundle's 128-scenario buffer rebuilt in format 5 (the alternatives' sub-scores
# stored), then six critics on it, each diagnosed on the 48 held-out val scenes. Run from the repository root:
#   bash results/critic/five-town-v5/sweep.sh RUNS_DIR
# with data/large (generate-data --size large --splits train) and data/large-val (--splits val).
set -euo pipefail
runs=${1:-runs/critic-v5}
rapid build-buffer --data-root data/large --maps-root data/large/maps --config recipes/synthetic-small/buffer.yaml \
  --seed 0 --workers 2 --max-scenarios 128 --teacher checkpoints/synthetic-large/teacher.pt \
  --student checkpoints/synthetic-large/student.pt --out "$runs/buffer-128" --no-progress
features="agent_clearance static_clearance drivable_margin heading_error route_margin red_light_margin route_progress
  route_box_margin red_light_box_margin"
common=(--buffer "$runs/buffer-128" --config recipes/synthetic-large/critic.yaml --seed 0 --progress-per-state
        --interaction-features $features --no-progress)
ranking=(--ranking-weight 1 --alternatives-per-step 0 --batch-size 64)
declare -A variants=(
  [all9]=""
  [all9-ego]="--ego-dynamics"
  [rank]="${ranking[*]}"
  [rank-ego]="${ranking[*]} --ego-dynamics"
  [rank-ego-se8]="${ranking[*]} --ego-dynamics --state-embed-dim 8 --state-dropout 0.2"
  [rankd-ego]="${ranking[*]} --ego-dynamics --ranking-by-difference"
)
for name in "${!variants[@]}"; do
  # shellcheck disable=SC2086
  rapid train-critic "${common[@]}" ${variants[$name]} --out "$runs/critic-$name"
  rapid diagnose critic --checkpoint checkpoints/synthetic-large --critic "$runs/critic-$name/critic.pt" \
    --data-root data/large-val --maps-root data/large-val/maps --split val --per-type 4 --max-scenarios 48 \
    --out "$runs/diagnose-$name" --no-progress
done
# on the buffer's own rewards (no --progress-per-state), ranking weight 1 and 0.25:
for w in 1 0.25; do
  name=refrank$([ "$w" = 1 ] || echo 025)-ego-se8
  rapid train-critic --buffer "$runs/buffer-128" --config recipes/synthetic-large/critic.yaml --seed 0 \
    --interaction-features $features --ranking-weight "$w" --alternatives-per-step 0 --batch-size 64 --ego-dynamics \
    --state-embed-dim 8 --state-dropout 0.2 --no-progress --out "$runs/critic-$name"
  rapid diagnose critic --checkpoint checkpoints/synthetic-large --critic "$runs/critic-$name/critic.pt" \
    --data-root data/large-val --maps-root data/large-val/maps --split val --per-type 4 --max-scenarios 48 \
    --out "$runs/diagnose-$name" --no-progress
done
# the state-free probe of the losses (held-out buffer states; no critic is written):
python results/critic/five-town-v5/ranking_probe.py "$runs/buffer-128" "I,E,A@c;I,E,A@cp1;I,E,A@cp1d;I,E,A@cp4d" 2
# closed loop, the best-ranking critic, the standard set (data/eval: generate-data --size eval), NR and R:
types="following_lane_with_lead stopping_with_lead starting_left_turn starting_right_turn
  starting_straight_traffic_light_intersection_traversal changing_lane stationary_in_traffic
  waiting_for_pedestrian_to_cross near_multiple_vehicles high_magnitude_speed low_magnitude_speed"
for agents in log idm; do
  # shellcheck disable=SC2086
  rapid simulate --data-root data/eval --maps-root data/eval/maps --split test --workers 1 --scenario-types $types \
    --timestamp-threshold 15 --per-type 46 --planner rapid --checkpoint checkpoints/synthetic-large \
    --critic "$runs/critic-rank-ego-se8/critic.pt" --seed 0 --agents "$agents" \
    --label "RAPiD, five-town bundle, ranking critic (per-state progress, route / box features, pairwise loss)" \
    --out "results/standard/sim/rapid-large-rank-$agents-s0" --no-progress
done
