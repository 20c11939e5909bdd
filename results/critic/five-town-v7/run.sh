#!/usr/bin/env bash
# Stop 35 (issue 18): critics with sub-score heads on the stop-33 buffer (runs/critic-v5/buffer-128, format 5;
# rebuild it with results/critic/five-town-v5/sweep.sh) and on a 256-scenario buffer, probed on the diagnose's 48
# held-out val scenes, the 128-scenario one diagnosed and run closed loop on the standard set. Run from the
# repository root (data/large, data/large-val and data/eval as in results/standard):
#   bash results/critic/five-town-v7/run.sh [RUNS_DIR]
# (The first critic of this stop, three multiplier heads, was trained at commit 877ea92 with
#  `--multiplier-heads no_collision drivable_area driving_direction --score multipliers_x_q`; its files are
#  score_probe_three_multiplier_heads.* and diagnose-three-heads-*.)
set -euo pipefail
runs=${1:-runs/critic-v7}
features="agent_clearance static_clearance drivable_margin heading_error route_margin red_light_margin route_progress
  route_box_margin red_light_box_margin"
heads="no_collision drivable_area driving_direction speed_limit ttc comfort lane_following proximity"
rapid build-buffer --data-root data/large --maps-root data/large/maps --config recipes/synthetic-small/buffer.yaml \
  --seed 0 --workers 2 --max-scenarios 256 --teacher checkpoints/synthetic-large/teacher.pt \
  --student checkpoints/synthetic-large/student.pt --out "$runs/buffer-256" --no-progress
for b in 128 256; do
  buffer=$([ "$b" = 128 ] && echo "${BUFFER128:-runs/critic-v5/buffer-128}" || echo "$runs/buffer-256")
  out="$runs/critic-pdm$([ "$b" = 128 ] || echo -256)"
  # shellcheck disable=SC2086
  rapid train-critic --buffer "$buffer" --config recipes/synthetic-large/critic.yaml --seed 0 \
    --interaction-features $features --ego-dynamics --subscore-heads $heads --score pdm --out "$out" --no-progress
  python results/critic/five-town-v7/score_probe.py --checkpoint checkpoints/synthetic-large --critic "$out/critic.pt" \
    --data-root data/large-val --maps-root data/large-val/maps --out "results/critic/five-town-v7/score_probe_pdm_$b.json"
done
for name in shipped pdm; do
  critic=$([ "$name" = pdm ] && echo "--critic $runs/critic-pdm/critic.pt" || echo "")
  # shellcheck disable=SC2086
  rapid diagnose critic --checkpoint checkpoints/synthetic-large $critic --data-root data/large-val \
    --maps-root data/large-val/maps --split val --per-type 4 --max-scenarios 48 \
    --out "results/standard/diagnose/critic/five-town-v7-$name" --no-progress
done
types="following_lane_with_lead stopping_with_lead starting_left_turn starting_right_turn
  starting_straight_traffic_light_intersection_traversal changing_lane stationary_in_traffic
  waiting_for_pedestrian_to_cross near_multiple_vehicles high_magnitude_speed low_magnitude_speed"
for agents in log idm; do
  # shellcheck disable=SC2086
  rapid simulate --data-root data/eval --maps-root data/eval/maps --split test --workers 1 --scenario-types $types \
    --timestamp-threshold 15 --per-type 46 --planner rapid --checkpoint checkpoints/synthetic-large \
    --critic "$runs/critic-pdm/critic.pt" --seed 0 --agents "$agents" \
    --label "RAPiD, five-town bundle, sub-score-head critic (score pdm), 128-scenario buffer" \
    --out "results/standard/sim/rapid-large-pdmheads-$agents-s0" --no-progress
done
# the same critic re-saved with its other scores (what costs closed loop: the score or the critic), NR and R
for score in q multipliers_x_q; do
  python - "$runs" "$score" <<'PY'
import dataclasses, sys
from rapid_planner.models.critic import load_critic, save_critic
runs, score = sys.argv[1:]
c = load_critic(f"{runs}/critic-pdm/critic.pt")
c.config = dataclasses.replace(c.config, score=score)
save_critic(f"{runs}/critic-pdm-{score}/critic.pt", c, {**c.metadata, "rescored_from": f"{runs}/critic-pdm/critic.pt"})
PY
  # shellcheck disable=SC2086
  rapid simulate --data-root data/eval --maps-root data/eval/maps --split test --workers 1 --scenario-types $types \
    --timestamp-threshold 15 --per-type 46 --planner rapid --checkpoint checkpoints/synthetic-large \
    --critic "$runs/critic-pdm-$score/critic.pt" --seed 0 --agents log \
    --label "RAPiD, five-town bundle, sub-score-head critic (score $score), 128-scenario buffer" \
    --out "results/standard/sim/rapid-large-heads-$score-log-s0" --no-progress
  # shellcheck disable=SC2086
  rapid simulate --data-root data/eval --maps-root data/eval/maps --split test --workers 1 --scenario-types $types \
    --timestamp-threshold 15 --per-type 46 --planner rapid --checkpoint checkpoints/synthetic-large \
    --critic "$runs/critic-pdm-$score/critic.pt" --seed 0 --agents idm \
    --label "RAPiD, five-town bundle, sub-score-head critic (score $score), 128-scenario buffer" \
    --out "results/standard/sim/rapid-large-heads-$score-idm-s0" --no-progress
done
