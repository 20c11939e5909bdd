#!/usr/bin/env bash
# Stop 39 (issue 18): selection "cascade" closed loop (the shipped critic's best few re-ranked by the run-time PDM
# scorer), the diagnose's cascade table on 96 held-out val scenes, and the sub-score-head critic on twice the states
# (a 256-scenario buffer scored by the run-time scorer).
# Run from the repository root:   bash results/critic/five-town-v11/run.sh RUNS_DIR
# with data/large (generate-data --size large --splits train), data/large-val (--splits val) and data/eval (--size eval).
set -euo pipefail
runs=${1:-runs/critic-v11}
out=results/critic/five-town-v11
diagnose=(--checkpoint checkpoints/synthetic-large --scorer run_time --data-root data/large-val
  --maps-root data/large-val/maps --split val --per-type 8 --max-scenarios 96 --no-progress)
rapid diagnose critic "${diagnose[@]}" --out "$out/diagnose96-shipped"
# the stop-38 sub-score-head critics (results/critic/five-town-v10/run.sh, RUNS_DIR runs/critic-v10), seeds 0-2, on the
# same 96 scenes:
for suffix in "" -s1 -s2; do
  rapid diagnose critic "${diagnose[@]}" --critic "runs/critic-v10/critic-pdm-heads-rt$suffix/critic.pt" \
    --out "$out/diagnose96-pdm-heads-rt$suffix"
done
rapid bench scorer --k 1 4 8 32 --repeats 30 --scorer run_time | tee "$out/bench_scorer.txt"
rapid build-buffer --data-root data/large --maps-root data/large/maps --config recipes/synthetic-small/buffer.yaml \
  --seed 0 --workers 2 --max-scenarios 256 --teacher checkpoints/synthetic-large/teacher.pt \
  --student checkpoints/synthetic-large/student.pt --scorer run_time --out "$runs/buffer-256-rt" --no-progress
features="agent_clearance static_clearance drivable_margin heading_error route_margin red_light_margin route_progress
  route_box_margin red_light_box_margin"
for seed in 0 1; do
  suffix=$([ "$seed" = 0 ] && echo "" || echo "-s$seed")
  # shellcheck disable=SC2086
  rapid train-critic --buffer "$runs/buffer-256-rt" --config recipes/synthetic-large/critic.yaml --seed "$seed" \
    --no-progress --interaction-features $features --ego-dynamics --subscore-heads no_collision drivable_area \
    driving_direction speed_limit centerline ttc comfort lane_following proximity --score pdm \
    --out "$runs/critic-pdm-heads-256$suffix"
  rapid diagnose critic "${diagnose[@]}" --critic "$runs/critic-pdm-heads-256$suffix/critic.pt" \
    --out "$out/diagnose96-pdm-heads-256$suffix"
done
# the shipped critic on 400 held-out val scenes (24 per type), for the resolution the targets need:
wide=(--checkpoint checkpoints/synthetic-large --scorer run_time --data-root data/large-val
  --maps-root data/large-val/maps --split val --per-type 24 --max-scenarios 400 --no-progress)
rapid diagnose critic "${wide[@]}" --out "$out/diagnose-wide-shipped"
# the stop-38 sub-score-head critics (seeds 0, 1; rebuilt by five-town-v10/run.sh) on the same 400 scenes:
for suffix in "" -s1; do
  rapid diagnose critic "${wide[@]}" --critic "runs/critic-v10/critic-pdm-heads-rt$suffix/critic.pt" \
    --out "$out/diagnose-wide-pdm-heads-rt$suffix"
done
rapid diagnose critic-compare --baseline "$out/diagnose-wide-shipped" "$out"/diagnose-wide-pdm-heads-rt{,-s1} \
  --names shipped heads-rt heads-rt-s1 --out "$out/compare400.md"
rapid bench latency --checkpoint checkpoints/synthetic-large --threads 1 --repeats 30 --no-official \
  --json "$out/latency_shipped.json"
# every figure with its scene-bootstrap SE, paired against the shipped critic on the same 96 scenes:
rapid diagnose critic-compare --baseline "$out/diagnose96-shipped" "$out"/diagnose96-pdm-heads-rt{,-s1,-s2} \
  "$out"/diagnose96-pdm-heads-256{,-s1} --names shipped heads-rt heads-rt-s1 heads-rt-s2 heads-256 heads-256-s1 \
  --out "$out/compare96.md"
# closed loop on the standard set (data/eval: generate-data --size eval), NR and R:
types="following_lane_with_lead stopping_with_lead starting_left_turn starting_right_turn
  starting_straight_traffic_light_intersection_traversal changing_lane stationary_in_traffic
  waiting_for_pedestrian_to_cross near_multiple_vehicles high_magnitude_speed low_magnitude_speed"
for agents in log idm; do
  # shellcheck disable=SC2086
  rapid simulate --data-root data/eval --maps-root data/eval/maps --split test --workers 1 --scenario-types $types \
    --timestamp-threshold 15 --per-type 46 --planner rapid --checkpoint checkpoints/synthetic-large \
    --selection cascade --cascade-top 4 --seed 0 --agents "$agents" \
    --label "RAPiD, five-town bundle, cascade: the shipped critic's 4 best of 32 re-ranked by the run-time PDM scorer" \
    --out "results/standard/sim/rapid-large-cascade4-$agents-s0" --no-progress
done
