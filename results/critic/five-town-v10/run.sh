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
common=(--buffer "$runs/buffer-128-rt" --config recipes/synthetic-large/critic.yaml --no-progress)
declare -A variants=(
  [shipped-rt]=""
  [all9-pps-rt]="--progress-per-state --interaction-features $features"
  [rank-ego-se8-rt]="--progress-per-state --interaction-features $features --ranking-weight 1 --alternatives-per-step 0
    --batch-size 64 --ego-dynamics --state-embed-dim 8 --state-dropout 0.2"
  [pdm-heads-rt]="--interaction-features $features --ego-dynamics --subscore-heads no_collision drivable_area
    driving_direction speed_limit centerline ttc comfort lane_following proximity --score pdm"
  [rank-heads-rt]="--progress-per-state --interaction-features $features --ranking-weight 1 --alternatives-per-step 0
    --batch-size 64 --ego-dynamics --state-embed-dim 8 --state-dropout 0.2 --subscore-heads no_collision drivable_area
    driving_direction speed_limit centerline ttc comfort lane_following proximity --score multipliers_x_q"
)
for name in "${!variants[@]}"; do
  # shellcheck disable=SC2086
  rapid train-critic "${common[@]}" --seed 0 ${variants[$name]} --out "$runs/critic-$name"
  rapid diagnose critic --checkpoint checkpoints/synthetic-large --critic "$runs/critic-$name/critic.pt" \
    --scorer run_time --data-root data/large-val --maps-root data/large-val/maps --split val --per-type 4 \
    --max-scenarios 48 --out "results/critic/five-town-v10/diagnose-$name" --no-progress
done
# more training seeds of the two critics run closed loop (the diagnose's spread over seeds):
for run in rank-ego-se8-rt:1 rank-ego-se8-rt:2 pdm-heads-rt:1 pdm-heads-rt:2; do
  name=${run%%:*}; seed=${run#*:}
  # shellcheck disable=SC2086
  rapid train-critic "${common[@]}" --seed "$seed" ${variants[$name]} --out "$runs/critic-$name-s$seed"
  rapid diagnose critic --checkpoint checkpoints/synthetic-large --critic "$runs/critic-$name-s$seed/critic.pt" \
    --scorer run_time --data-root data/large-val --maps-root data/large-val/maps --split val --per-type 4 \
    --max-scenarios 48 --out "results/critic/five-town-v10/diagnose-$name-s$seed" --no-progress
done
# closed loop on the standard set (data/eval: generate-data --size eval), NR and R:
types="following_lane_with_lead stopping_with_lead starting_left_turn starting_right_turn
  starting_straight_traffic_light_intersection_traversal changing_lane stationary_in_traffic
  waiting_for_pedestrian_to_cross near_multiple_vehicles high_magnitude_speed low_magnitude_speed"
declare -A sims=(
  [rank-rt]="rank-ego-se8-rt|ranking critic on the run-time scorer's buffer (per-state progress, 9 interactions, pairwise loss, ego dynamics, state embedding 8)"
  [pdmheads-rt]="pdm-heads-rt|sub-score-head critic on the run-time scorer's buffer (score pdm, with the [LANE] head)"
)
for sim in "${!sims[@]}"; do
  name=${sims[$sim]%%|*}
  for agents in log idm; do
    # shellcheck disable=SC2086
    rapid simulate --data-root data/eval --maps-root data/eval/maps --split test --workers 1 --scenario-types $types \
      --timestamp-threshold 15 --per-type 46 --planner rapid --checkpoint checkpoints/synthetic-large \
      --critic "$runs/critic-$name/critic.pt" --seed 0 --agents "$agents" \
      --label "RAPiD, five-town bundle, ${sims[$sim]#*|}" --out "results/standard/sim/rapid-large-$sim-$agents-s0" \
      --no-progress
  done
done
