#!/usr/bin/env bash
# The synthetic interPlan suite under interPlan's own runner (issue 19), one planner:
#   bash results/interplan/run_suite.sh PLANNER_OVERRIDES... (e.g. planner=idm_mobil_planner, or
#   planner=rapid planner.rapid.checkpoint=checkpoints/synthetic-small)
# PART=lane_change or PART=special runs only the lane-change (`-d…`) or the special (`-s<N>`) tokens of the filter.
# Needs nuplan-devkit and interPlan installed (README), data/synthetic (`rapid generate-data --size default`)
# and config/scenario_filter/synthetic_interplan.yaml (`rapid interplan-suite`, committed beside this script).
set -euo pipefail
data=$(realpath "${DATA:-data/synthetic}")  # absolute: hydra runs the job in its output folder
exp=$(realpath -m "${EXP:-runs/interplan}")
config=$(realpath "$(dirname "$0")/config")
only=()
if [ -n "${PART:-}" ]; then
  pattern=$([ "$PART" = special ] && echo '-s[0-9]+$' || echo '-d[lmh]g')
  tokens=$(python -c "import re, sys, yaml; t = yaml.safe_load(open(sys.argv[1]))['scenario_tokens']; \
print(','.join(x for x in t if re.search(sys.argv[2], x)))" "$config/scenario_filter/synthetic_interplan.yaml" "$pattern")
  only=("scenario_filter.scenario_tokens=[$tokens]")
fi
NUPLAN_DATA_ROOT=$data NUPLAN_MAPS_ROOT=$data/maps NUPLAN_EXP_ROOT=$exp nuplan interplan_simulation \
  +simulation=default_interplan_benchmark scenario_filter=synthetic_interplan \
  scenario_builder.data_root=$data/nuplan-v1.1/splits/test worker=sequential \
  "main_callback=[time_callback,metric_file_callback,metric_aggregator_callback]" \
  --config-dir "$config" "${only[@]}" "$@"
