# @package _global_
# Closed loop, nonreactive agents, on the synthetic town's test split (the devkit's closed_loop_nonreactive_agents experiment
# with the synthetic scenario builder and filter). Data: `rapid generate-data --out $NUPLAN_DATA_ROOT`.
#   nuplan run_simulation +simulation=synthetic_closed_loop_nonreactive_agents planner=rapid planner.rapid.…=…
job_name: synthetic_closed_loop_nonreactive_agents

defaults:
  - override /observation: box_observation
  - override /ego_controller: two_stage_controller
  - override /simulation_metric: simulation_closed_loop_nonreactive_agents
  - override /metric_aggregator:
      - closed_loop_nonreactive_agents_weighted_average
  - override /scenario_builder: synthetic_test
  - override /scenario_filter: synthetic_test
