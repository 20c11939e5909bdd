#!/usr/bin/env bash
# The lane-change part of the synthetic interPlan suite under interPlan's own runner (issue 19), one planner:
#   bash results/interplan/run_suite.sh PLANNER_OVERRIDES... (e.g. planner=idm_mobil_planner, or
#   planner=rapid planner.rapid.checkpoint=checkpoints/synthetic-small)
# Needs nuplan-devkit and interPlan installed (README), data/synthetic (`rapid generate-data --size default`)
# and config/scenario_filter/synthetic_interplan.yaml (`rapid interplan-suite`, committed beside this script).
set -euo pipefail
data=$(realpath "${DATA:-data/synthetic}")  # absolute: hydra runs the job in its output folder
exp=$(realpath -m "${EXP:-runs/interplan}")
NUPLAN_DATA_ROOT=$data NUPLAN_MAPS_ROOT=$data/maps NUPLAN_EXP_ROOT=$exp nuplan interplan_simulation \
  +simulation=default_interplan_benchmark scenario_filter=synthetic_interplan \
  scenario_builder.data_root=$data/nuplan-v1.1/splits/test worker=sequential \
  "main_callback=[time_callback,metric_file_callback,metric_aggregator_callback]" \
  --config-dir "$(realpath "$(dirname "$0")/config")" "$@"
