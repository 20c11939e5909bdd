#!/usr/bin/env bash
# Stop 40 (issue 18): the critic stage's cost after the cheaper plan interactions and with the compiled critic, the
# shipped critic's picks on the 400 held-out val scenes re-checked, and the cascade at m = 8 closed loop.
# Run from the repository root:   bash results/critic/five-town-v12/run.sh RUNS_DIR
# with data/large-val (generate-data --size large --splits val) and data/eval (--size eval).
set -euo pipefail
runs=${1:-runs/critic-v12}
out=results/critic/five-town-v12
mkdir -p "$runs"
# the critic stage with the plan interactions of the commit before this stop's and of this one, interleaved:
python results/critic/five-town-v12/critic_stage_ab.py --before 64c8d89 --out "$out/critic_stage_ab.json"
# eager beside the compiled critic, in one run each (twice):
for i in 1 2; do
  rapid bench latency --checkpoint checkpoints/synthetic-large --threads 1 --repeats 30 --no-official \
    --compile-critic --k-sweep 1 32 --nfe-sweep 2 --json "$out/latency_compiled_critic-$i.json"
done
# the shipped critic on the 400 scenes of five-town-v11/diagnose-wide-shipped (the same picks expected):
rapid diagnose critic --checkpoint checkpoints/synthetic-large --scorer run_time --data-root data/large-val \
  --maps-root data/large-val/maps --split val --per-type 24 --max-scenarios 400 --no-progress \
  --out "$runs/diagnose-wide-shipped"
cp "$runs/diagnose-wide-shipped/diagnose.md" "$out/diagnose-wide-shipped.md"
# the cascade at m = 8 on the standard set, non-reactive and reactive (seed 0):
types="following_lane_with_lead stopping_with_lead starting_left_turn starting_right_turn
  starting_straight_traffic_light_intersection_traversal changing_lane stationary_in_traffic
  waiting_for_pedestrian_to_cross near_multiple_vehicles high_magnitude_speed low_magnitude_speed"
for agents in log idm; do
  # shellcheck disable=SC2086
  rapid simulate --data-root data/eval --maps-root data/eval/maps --split test --workers 1 --scenario-types $types \
    --timestamp-threshold 15 --per-type 46 --planner rapid --checkpoint checkpoints/synthetic-large --seed 0 \
    --agents "$agents" --selection cascade --cascade-top 8 --no-progress \
    --label "RAPiD, five-town bundle, cascade: the shipped critic's 8 best of 32 re-ranked by the run-time PDM scorer" \
    --out "results/standard/sim/rapid-large-cascade8-$agents-s0"
done
# the cascade at m = 4 behind the stop-38 sub-score-head critic (rebuilt by results/critic/five-town-v10/run.sh,
# RUNS_DIR runs/critic-v10):
for agents in log idm; do
  # shellcheck disable=SC2086
  rapid simulate --data-root data/eval --maps-root data/eval/maps --split test --workers 1 --scenario-types $types \
    --timestamp-threshold 15 --per-type 46 --planner rapid --checkpoint checkpoints/synthetic-large --seed 0 \
    --agents "$agents" --selection cascade --cascade-top 4 --critic runs/critic-v10/critic-pdm-heads-rt/critic.pt \
    --no-progress --label "RAPiD, five-town bundle, cascade: the sub-score-head critic's 4 best of 32 (stop 38, run-time buffer) re-ranked by the run-time PDM scorer" \
    --out "results/standard/sim/rapid-large-heads-cascade4-$agents-s0"
done
