# nuPlan's test split ($NUPLAN_DATA_ROOT/nuplan-v1.1/splits/test; Test14-hard / Test14-random are drawn from it).
_target_: nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder.NuPlanScenarioBuilder
_convert_: 'all'

data_root: ${oc.env:NUPLAN_DATA_ROOT}/nuplan-v1.1/splits/test
map_root: ${oc.env:NUPLAN_MAPS_ROOT}
sensor_root: ${oc.env:NUPLAN_DATA_ROOT}/nuplan-v1.1/sensor_blobs

db_files: null                        # if db file(s) exist locally, the data_root is ignored
map_version: nuplan-maps-v1.0
include_cameras: false

max_workers: null
verbose: ${verbose}

defaults:
  - vehicle_parameters: nuplan_vehicle_parameters
  - scenario_mapping: nuplan_scenario_mapping
