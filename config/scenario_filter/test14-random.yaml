# Test14-random (PlanTF, 2023): 20 scenarios per type of nuPlan's test split, 15 s apart,
# drawn by the devkit's deterministic equisampling (no shuffle), as published (a filter, not a token list).
# Use with scenario_builder=nuplan_test.
_target_: nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter
_convert_: 'all'

scenario_types:                     # the 14 scenario types of the nuPlan planning benchmarks
  - starting_left_turn
  - starting_right_turn
  - starting_straight_traffic_light_intersection_traversal
  - stopping_with_lead
  - high_lateral_acceleration
  - high_magnitude_speed
  - low_magnitude_speed
  - traversing_pickup_dropoff
  - waiting_for_pedestrian_to_cross
  - behind_long_vehicle
  - stationary_in_traffic
  - near_multiple_vehicles
  - changing_lane
  - following_lane_with_lead
scenario_tokens: null               # List of scenario tokens to include
log_names: null                     # Filter scenarios by log names
map_names: null                     # Filter scenarios by map names
num_scenarios_per_type: 20
limit_total_scenarios: null         # Limit total scenarios (float = fraction, int = num)
timestamp_threshold_s: 15            # at least this many seconds between two scenarios' start
ego_displacement_minimum_m: null
ego_start_speed_threshold: null
ego_stop_speed_threshold: null
speed_noise_tolerance: null

expand_scenarios: false             # Whether to expand multi-sample scenarios to multiple single-sample scenarios
remove_invalid_goals: true          # Whether to remove scenarios where the mission goal is invalid
shuffle: false                      # Whether to shuffle the scenarios
